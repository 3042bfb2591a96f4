//! Wire ⇄ domain conversion, shared by the gRPC and HTTP/JSON edges (HTTP bodies are the same
//! messages in proto3 JSON). Every structural check of a request lives here and names the field
//! ("parse, don't validate"); decoding image bytes happens later, in `service::input`.

use std::collections::{HashMap, HashSet};

use sa6d_proto::v1 as pb;

use crate::engine::contract::{
    pose_from_rotation_matrix, EstimateOptions, MaskRle, Presence, RegisterOptions, RegisterReport,
    SymmetryKind, SymmetryReport, Track,
};
use crate::error::{Error, Result};
use crate::math::{Intrinsics, Iso3};
use crate::service::input::{prefixed, MAX_IMAGE_SIDE};
use crate::service::{
    validate_object_id, ColorInput, DepthInput, FrameInput, ListQuery, ObjectAnswer, ObjectInfo,
    ObjectPage, ObjectState, ObjectUpdate, ReferenceInput,
};

fn check_size(field: &str, width: u32, height: u32) -> Result<()> {
    if width == 0 || height == 0 || width > MAX_IMAGE_SIDE || height > MAX_IMAGE_SIDE {
        return Err(Error::invalid(
            field,
            format!("size {width}×{height} must be between 1 and {MAX_IMAGE_SIDE} per side"),
        ));
    }
    Ok(())
}

impl TryFrom<pb::Intrinsics> for Intrinsics {
    type Error = Error;

    fn try_from(k: pb::Intrinsics) -> Result<Self> {
        for (name, v) in [("fx", k.fx), ("fy", k.fy), ("cx", k.cx), ("cy", k.cy)] {
            if !v.is_finite() {
                return Err(Error::invalid(
                    format!("intrinsics.{name}"),
                    "must be finite",
                ));
            }
        }
        for (name, v) in [("fx", k.fx), ("fy", k.fy)] {
            if v <= 0.0 {
                return Err(Error::invalid(
                    format!("intrinsics.{name}"),
                    format!("must be > 0, got {v}"),
                ));
            }
        }
        Ok(Intrinsics {
            fx: k.fx,
            fy: k.fy,
            cx: k.cx,
            cy: k.cy,
        })
    }
}

impl TryFrom<pb::Frame> for FrameInput {
    type Error = Error;

    fn try_from(f: pb::Frame) -> Result<Self> {
        let rgb = match f.rgb.and_then(|c| c.data) {
            None => return Err(Error::invalid("rgb", "missing (set encoded or raw)")),
            Some(pb::color_image::Data::Encoded(bytes)) if bytes.is_empty() => {
                return Err(Error::invalid("rgb.encoded", "empty"))
            }
            Some(pb::color_image::Data::Encoded(bytes)) => ColorInput::Encoded(bytes),
            Some(pb::color_image::Data::Raw(r)) => {
                check_size("rgb.raw", r.width, r.height)?;
                let expected = r.width as usize * r.height as usize * 3;
                if r.rgb8.len() != expected {
                    return Err(Error::invalid(
                        "rgb.raw.rgb8",
                        format!(
                            "{} bytes, expected {}×{}×3 = {expected}",
                            r.rgb8.len(),
                            r.width,
                            r.height
                        ),
                    ));
                }
                ColorInput::Raw {
                    width: r.width,
                    height: r.height,
                    rgb8: r.rgb8,
                }
            }
        };
        let depth_msg = f.depth.ok_or_else(|| Error::invalid("depth", "missing"))?;
        let scale = depth_msg.depth_scale_mm;
        if !scale.is_finite() || scale <= 0.0 {
            return Err(Error::invalid(
                "depth.depth_scale_mm",
                format!("must be finite and > 0, got {scale}"),
            ));
        }
        let depth = match depth_msg.data {
            None => return Err(Error::invalid("depth", "missing (set png16 or raw)")),
            Some(pb::depth_image::Data::Png16(bytes)) if bytes.is_empty() => {
                return Err(Error::invalid("depth.png16", "empty"))
            }
            Some(pb::depth_image::Data::Png16(bytes)) => DepthInput::Png16(bytes),
            Some(pb::depth_image::Data::Raw(r)) => {
                check_size("depth.raw", r.width, r.height)?;
                let expected = r.width as usize * r.height as usize * 2;
                if r.u16_le.len() != expected {
                    return Err(Error::invalid(
                        "depth.raw.u16_le",
                        format!(
                            "{} bytes, expected {}×{}×2 = {expected}",
                            r.u16_le.len(),
                            r.width,
                            r.height
                        ),
                    ));
                }
                DepthInput::Raw {
                    width: r.width,
                    height: r.height,
                    values: r
                        .u16_le
                        .chunks_exact(2)
                        .map(|b| u16::from_le_bytes([b[0], b[1]]))
                        .collect(),
                }
            }
        };
        if let (
            ColorInput::Raw { width, height, .. },
            DepthInput::Raw {
                width: dw,
                height: dh,
                ..
            },
        ) = (&rgb, &depth)
        {
            if (width, height) != (dw, dh) {
                return Err(Error::invalid(
                    "depth.raw",
                    format!("size {dw}×{dh} does not match rgb {width}×{height}"),
                ));
            }
        }
        let intrinsics = f
            .intrinsics
            .ok_or_else(|| Error::invalid("intrinsics", "missing"))?
            .try_into()?;
        Ok(FrameInput {
            rgb,
            depth,
            depth_scale_mm: scale,
            intrinsics,
        })
    }
}

/// A required frame, with `field` in front of every error.
pub fn frame(field: &str, f: Option<pb::Frame>) -> Result<FrameInput> {
    let f = f.ok_or_else(|| Error::invalid(field, "missing"))?;
    FrameInput::try_from(f).map_err(|e| prefixed(e, field))
}

/// A required pose named `field`.
pub fn pose(field: &str, p: Option<&pb::Pose>) -> Result<Iso3> {
    let p = p.ok_or_else(|| Error::invalid(field, "missing"))?;
    let rotation: [f64; 9] = p.rotation.as_slice().try_into().map_err(|_| {
        Error::invalid(
            format!("{field}.rotation"),
            format!("needs 9 values (row-major 3×3), got {}", p.rotation.len()),
        )
    })?;
    let translation: [f64; 3] = p.translation_mm.as_slice().try_into().map_err(|_| {
        Error::invalid(
            format!("{field}.translation_mm"),
            format!("needs 3 values, got {}", p.translation_mm.len()),
        )
    })?;
    let checked =
        pose_from_rotation_matrix(field, &rotation, &translation).map_err(|e| match e {
            // The contract names the translation `translation`; the wire calls it `translation_mm`.
            Error::InvalidInput { field: f, reason } if f.ends_with(".translation") => {
                Error::InvalidInput {
                    field: format!("{f}_mm"),
                    reason,
                }
            }
            other => other,
        })?;
    // Re-orthonormalised in f64 exactly as the BOP loader does, so that a pose sent with a
    // dataset's own `cam_R_m2c` values is bit for bit the pose the in-process tools load.
    let rotation =
        crate::dataset::json::rotation_from_row_major(&rotation, &format!("{field}.rotation"))?;
    Ok(Iso3::from_parts(checked.translation, rotation))
}

/// One reference; `index` is its position in the request or stream.
pub fn reference(index: usize, r: pb::ReferenceFrame) -> Result<ReferenceInput> {
    let prefix = format!("references[{index}]");
    let camera_from_object = pose(
        &format!("{prefix}.camera_from_object"),
        r.camera_from_object.as_ref(),
    )?;
    let frame = frame(&format!("{prefix}.frame"), r.frame)?;
    Ok(ReferenceInput {
        frame,
        camera_from_object,
    })
}

/// A validated object id under `field`.
pub fn object_id(field: &str, id: &str) -> Result<String> {
    validate_object_id(field, id)?;
    Ok(id.to_owned())
}

/// Registration options; unset fields keep the defaults.
pub fn register_options(r: &pb::RegisterRequest) -> Result<RegisterOptions> {
    let mut o = RegisterOptions::default();
    if let Some(n) = r.max_adaptation_iterations {
        if n > 10_000 {
            return Err(Error::invalid(
                "max_adaptation_iterations",
                format!("{n} exceeds 10000"),
            ));
        }
        o.max_adaptation_iterations = n;
    }
    if let Some(l) = r.loss_stop {
        if !l.is_finite() || l < 0.0 {
            return Err(Error::invalid(
                "loss_stop",
                format!("must be finite and >= 0, got {l}"),
            ));
        }
        o.loss_stop = l;
    }
    if let Some(s) = r.seed {
        o.seed = s;
    }
    Ok(o)
}

/// A decoded estimate request: ids, frame, one option set per id.
pub struct EstimateInput {
    /// Distinct, validated object ids in request order.
    pub object_ids: Vec<String>,
    /// The frame (not decoded yet).
    pub frame: FrameInput,
    /// Options per object.
    pub options: Vec<EstimateOptions>,
}

/// Checks an estimate request; `previous` fills unset ids and priors (streams).
pub fn estimate_request(
    r: pb::EstimateRequest,
    previous_ids: &[String],
    previous_poses: &HashMap<String, Iso3>,
) -> Result<EstimateInput> {
    let ids: Vec<String> = if r.object_ids.is_empty() && !previous_ids.is_empty() {
        previous_ids.to_vec()
    } else {
        let mut seen = HashSet::new();
        let mut ids = Vec::with_capacity(r.object_ids.len());
        for (n, id) in r.object_ids.iter().enumerate() {
            let field = format!("object_ids[{n}]");
            validate_object_id(&field, id)?;
            if !seen.insert(id.as_str()) {
                return Err(Error::invalid(field, format!("{id} is named twice")));
            }
            ids.push(id.clone());
        }
        if ids.is_empty() {
            return Err(Error::invalid("object_ids", "name at least one object"));
        }
        ids
    };
    let min_confidence = match r.min_confidence {
        Some(c) if !(-1.0..=1.0).contains(&c) => {
            return Err(Error::invalid(
                "min_confidence",
                format!("is a cosine and must lie in -1..1, got {c}"),
            ))
        }
        other => other,
    };
    let mut priors = HashMap::new();
    for (id, p) in &r.priors {
        let field = format!("priors[{id}]");
        if !ids.contains(id) {
            return Err(Error::invalid(
                field,
                "names an object that is not in object_ids",
            ));
        }
        priors.insert(id.clone(), pose(&field, Some(p))?);
    }
    let frame = frame("frame", r.frame)?;
    let options = ids
        .iter()
        .map(|id| EstimateOptions {
            min_confidence,
            prior_camera_from_object: priors.get(id).or_else(|| previous_poses.get(id)).copied(),
        })
        .collect();
    Ok(EstimateInput {
        object_ids: ids,
        frame,
        options,
    })
}

/// A transform on the wire.
pub fn pose_to_pb(p: &Iso3) -> pb::Pose {
    let r = p.rotation.to_rotation_matrix();
    let m = r.matrix();
    let t = p.translation.vector;
    pb::Pose {
        rotation: (0..3)
            .flat_map(|i| (0..3).map(move |j| m[(i, j)] as f64))
            .collect(),
        translation_mm: vec![t.x as f64, t.y as f64, t.z as f64],
    }
}

fn report_to_pb(r: &RegisterReport) -> pb::RegisterReport {
    pb::RegisterReport {
        loss: r.loss,
        iterations: r.iterations,
        canonical_points: r.canonical_points,
        diameter_mm: r.diameter_mm,
        time_ms: r.time_ms,
        symmetry: Some(symmetry_to_pb(&r.symmetry)),
    }
}

fn symmetry_to_pb(s: &SymmetryReport) -> pb::Symmetry {
    let kind = match s.kind {
        SymmetryKind::Unknown => pb::SymmetryKind::Unspecified,
        SymmetryKind::None => pb::SymmetryKind::None,
        SymmetryKind::TextureFixed => pb::SymmetryKind::TextureFixed,
        SymmetryKind::Continuous => pb::SymmetryKind::Continuous,
        SymmetryKind::Discrete => pb::SymmetryKind::Discrete,
    };
    let [axis_x, axis_y, axis_z] = s.axis_in_object;
    let [point_x_mm, point_y_mm, point_z_mm] = s.axis_point_mm;
    pb::Symmetry {
        kind: kind as i32,
        axis_x,
        axis_y,
        axis_z,
        point_x_mm,
        point_y_mm,
        point_z_mm,
    }
}

/// An object on the wire.
pub fn object_to_pb(o: &ObjectInfo) -> pb::Object {
    let state = match o.state {
        ObjectState::Collecting => pb::ObjectState::Collecting,
        ObjectState::Registered => pb::ObjectState::Registered,
    };
    pb::Object {
        object_id: o.meta.object_id.clone(),
        display_name: o.meta.display_name.clone(),
        state: state as i32,
        reference_count: o.reference_count as u32,
        report: o.report.as_ref().map(report_to_pb),
        model_size_bytes: o.model_size_bytes as u64,
        created_unix_ms: o.meta.created_unix_ms,
        labels: o.meta.labels.clone().into_iter().collect(),
        model_version: o.model_version,
    }
}

/// Labels from the wire, ordered by key.
pub fn labels(map: HashMap<String, String>) -> crate::store::Labels {
    map.into_iter().collect()
}

/// An `UpdateObject` request as a service update; an unknown mask path is refused.
pub fn object_update(r: pb::UpdateObjectRequest) -> Result<(String, ObjectUpdate)> {
    let id = object_id("object_id", &r.object_id)?;
    let mut update = ObjectUpdate::default();
    if r.update_mask.is_empty() {
        update.display_name = (!r.display_name.is_empty()).then_some(r.display_name);
        update.labels = (!r.labels.is_empty()).then(|| labels(r.labels));
    } else {
        let (mut name, mut labels_in) = (Some(r.display_name), Some(r.labels));
        for path in &r.update_mask {
            // The proto name or its proto3-JSON (camelCase) spelling.
            let taken = match path.as_str() {
                "display_name" | "displayName" => {
                    update.display_name = name.take();
                    update.display_name.is_some()
                }
                "labels" => {
                    update.labels = labels_in.take().map(labels);
                    update.labels.is_some()
                }
                other => {
                    return Err(Error::invalid(
                        "update_mask",
                        format!("unknown field {other:?} (use display_name, labels)"),
                    ))
                }
            };
            if !taken {
                return Err(Error::invalid(
                    "update_mask",
                    format!("field {path:?} named twice"),
                ));
            }
        }
    }
    if update == ObjectUpdate::default() {
        return Err(Error::invalid(
            "update_mask",
            "nothing to change: set display_name or labels, or name them in update_mask",
        ));
    }
    Ok((id, update))
}

/// A `ListObjects` request as a service query.
pub fn list_query(r: pb::ListObjectsRequest) -> Result<ListQuery> {
    let state = match pb::ObjectState::try_from(r.state) {
        Ok(pb::ObjectState::Unspecified) => None,
        Ok(pb::ObjectState::Collecting) => Some(ObjectState::Collecting),
        Ok(pb::ObjectState::Registered) => Some(ObjectState::Registered),
        Err(_) => {
            return Err(Error::invalid(
                "state",
                format!("unknown object state {}", r.state),
            ))
        }
    };
    Ok(ListQuery {
        page_size: r.page_size as usize,
        page_token: r.page_token,
        state,
    })
}

/// One page of objects on the wire.
pub fn page_to_pb(page: &ObjectPage) -> pb::ListObjectsResponse {
    pb::ListObjectsResponse {
        objects: page.objects.iter().map(object_to_pb).collect(),
        next_page_token: page.next_page_token.clone(),
    }
}

fn mask_to_pb(m: &MaskRle) -> pb::Mask {
    pb::Mask {
        width: m.width,
        height: m.height,
        runs: m.runs.clone(),
    }
}

/// One object's estimate on the wire.
pub fn answer_to_pb(a: &ObjectAnswer) -> pb::ObjectEstimate {
    let e = &a.estimate;
    let status = match e.status {
        Presence::Found => pb::Presence::Found,
        Presence::NotPresent => pb::Presence::NotPresent,
    };
    pb::ObjectEstimate {
        object_id: a.object_id.clone(),
        model_version: a.model_version,
        status: status as i32,
        camera_from_object: e.camera_from_object.as_ref().map(pose_to_pb),
        confidence: e.confidence,
        conf_seg: e.conf_seg,
        mask: e.mask.as_ref().map(mask_to_pb),
        roi: e.roi.map(|r| pb::Roi {
            center_u_px: r.center_u_px,
            center_v_px: r.center_v_px,
            size_px: r.size_px,
        }),
        stage_timings: e
            .stage_timings
            .iter()
            .map(|t| pb::StageTiming {
                stage: t.stage.to_owned(),
                ms: t.ms,
            })
            .collect(),
        track: track_to_pb(e.track) as i32,
    }
}

/// The wire's track state.
fn track_to_pb(t: Track) -> pb::TrackState {
    match t {
        Track::Unspecified => pb::TrackState::Unspecified,
        Track::Tracking => pb::TrackState::Tracking,
        Track::Redetected => pb::TrackState::Redetected,
        Track::Lost => pb::TrackState::Lost,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_report_carries_its_symmetry_to_the_wire_and_json() {
        let report = RegisterReport {
            loss: 0.1,
            iterations: 3,
            canonical_points: 100,
            diameter_mm: 80.0,
            time_ms: 5.0,
            symmetry: SymmetryReport {
                kind: SymmetryKind::TextureFixed,
                axis_in_object: [0.0, 0.0, 1.0],
                axis_point_mm: [1.0, 2.0, 3.0],
            },
        };
        let wire = report_to_pb(&report).symmetry.unwrap();
        assert_eq!(wire.kind(), pb::SymmetryKind::TextureFixed);
        assert_eq!((wire.axis_x, wire.axis_y, wire.axis_z), (0.0, 0.0, 1.0));
        assert_eq!(
            (wire.point_x_mm, wire.point_y_mm, wire.point_z_mm),
            (1.0, 2.0, 3.0)
        );
        let json = serde_json::to_value(report_to_pb(&report)).unwrap();
        assert_eq!(json["symmetry"]["kind"], "SYMMETRY_KIND_TEXTURE_FIXED");
        assert_eq!(json["symmetry"]["axisZ"], 1.0);
        assert_eq!(json["symmetry"]["pointYMm"], 2.0);
        let unknown = report_to_pb(&RegisterReport {
            symmetry: SymmetryReport::default(),
            ..report
        });
        assert_eq!(
            unknown.symmetry.unwrap().kind(),
            pb::SymmetryKind::Unspecified
        );
    }

    #[test]
    fn an_update_mask_names_each_field_once_in_either_spelling() {
        let request = |mask: &[&str]| pb::UpdateObjectRequest {
            object_id: "mug".into(),
            display_name: "Mug".into(),
            labels: [("sku".to_string(), "1".to_string())].into(),
            update_mask: mask.iter().map(|m| m.to_string()).collect(),
        };
        let (_, u) = object_update(request(&["displayName"])).unwrap();
        assert_eq!((u.display_name.as_deref(), u.labels), (Some("Mug"), None));
        let e = object_update(request(&["labels", "display_name", "labels"])).unwrap_err();
        assert!(
            e.to_string().contains("update_mask") && e.to_string().contains("twice"),
            "{e}"
        );
    }

    fn identity() -> pb::Pose {
        pb::Pose {
            rotation: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            translation_mm: vec![0.0, 0.0, 500.0],
        }
    }

    fn raw_frame(w: u32, h: u32) -> pb::Frame {
        pb::Frame {
            rgb: Some(pb::ColorImage {
                data: Some(pb::color_image::Data::Raw(pb::RawRgb {
                    width: w,
                    height: h,
                    rgb8: vec![0; (w * h * 3) as usize],
                })),
            }),
            depth: Some(pb::DepthImage {
                data: Some(pb::depth_image::Data::Raw(pb::RawDepth {
                    width: w,
                    height: h,
                    u16_le: vec![0; (w * h * 2) as usize],
                })),
                depth_scale_mm: 1.0,
            }),
            intrinsics: Some(pb::Intrinsics {
                fx: 100.0,
                fy: 100.0,
                cx: 2.0,
                cy: 2.0,
            }),
        }
    }

    fn field_of(e: Error) -> String {
        match e {
            Error::InvalidInput { field, .. } => field,
            other => panic!("expected InvalidInput, got {other}"),
        }
    }

    #[test]
    fn pose_round_trips_and_bad_poses_name_the_field() {
        let p = pose("p", Some(&identity())).unwrap();
        assert_eq!(pose_to_pb(&p), identity());
        let mut short = identity();
        short.rotation.pop();
        assert_eq!(field_of(pose("p", Some(&short)).unwrap_err()), "p.rotation");
        let mut nan = identity();
        nan.translation_mm[1] = f64::NAN;
        assert_eq!(
            field_of(pose("p", Some(&nan)).unwrap_err()),
            "p.translation_mm"
        );
        assert_eq!(field_of(pose("p", None).unwrap_err()), "p");
    }

    #[test]
    fn frame_checks_name_the_field() {
        assert!(frame("frame", Some(raw_frame(4, 4))).is_ok());
        let mut f = raw_frame(4, 4);
        f.depth.as_mut().unwrap().depth_scale_mm = 0.0;
        assert_eq!(
            field_of(frame("frame", Some(f)).unwrap_err()),
            "frame.depth.depth_scale_mm"
        );
        let mut f = raw_frame(4, 4);
        if let Some(pb::color_image::Data::Raw(r)) = &mut f.rgb.as_mut().unwrap().data {
            r.rgb8.pop();
        }
        assert_eq!(
            field_of(frame("frame", Some(f)).unwrap_err()),
            "frame.rgb.raw.rgb8"
        );
        let mut f = raw_frame(4, 4);
        f.intrinsics.as_mut().unwrap().fx = f64::NAN;
        assert_eq!(
            field_of(frame("frame", Some(f)).unwrap_err()),
            "frame.intrinsics.fx"
        );
        let mut f = raw_frame(4, 4);
        f.depth = raw_frame(4, 3).depth;
        assert_eq!(
            field_of(frame("frame", Some(f)).unwrap_err()),
            "frame.depth.raw"
        );
    }

    #[test]
    fn estimate_request_checks_ids_and_priors() {
        let req = |ids: &[&str]| pb::EstimateRequest {
            object_ids: ids.iter().map(|s| s.to_string()).collect(),
            frame: Some(raw_frame(4, 4)),
            ..Default::default()
        };
        assert_eq!(
            field_of(
                estimate_request(req(&["a", "a"]), &[], &HashMap::new())
                    .err()
                    .unwrap()
            ),
            "object_ids[1]"
        );
        assert_eq!(
            field_of(
                estimate_request(req(&["../x"]), &[], &HashMap::new())
                    .err()
                    .unwrap()
            ),
            "object_ids[0]"
        );
        let mut r = req(&["a"]);
        r.priors.insert("b".into(), identity());
        assert_eq!(
            field_of(estimate_request(r, &[], &HashMap::new()).err().unwrap()),
            "priors[b]"
        );
        let prev = HashMap::from([("a".to_string(), Iso3::identity())]);
        let ok = estimate_request(req(&[]), &["a".to_string()], &prev).unwrap();
        assert_eq!(ok.object_ids, vec!["a"]);
        assert_eq!(
            ok.options[0].prior_camera_from_object,
            Some(Iso3::identity())
        );
    }
}
