//! Registration of one object from posed references (design: registration steps 1–5):
//! segment every reference → positives/negatives → self-adaptation → target segments, made
//! consistent across references (`geometry::fusion::segments`: split-off parts and missing
//! positives added, fused-in neighbours cut) → fused canonical cloud and d̂ (beside the cloud
//! of the targets a second segmentor cut, [`crate::engine::cut`]) → reference crops
//! (embeddings over in-plane rolls, 3D keypoints). Fusion and the crops need only the target
//! masks, so they run beside the second adaptation round, and the references' crops are cut and
//! embedded side by side; each reference's crops still form one batch, so the model is the same
//! bit for bit as when the stages ran one after another.
//!
//! Poses arrive here in metres (the engine converts at the contract boundary).

use std::time::Instant;

use rayon::prelude::*;

use crate::engine::contract::CancelFlag;
use crate::engine::crops::CropWindow;
use crate::engine::cut::{cut_mask, NEIGHBOUR_GROWTH};
use crate::engine::initial_pose::{
    lift_keypoints, roll_angles, CROP_EXTENT_DIAMETERS, CROP_SIDE_PX, KEYPOINTS_PER_CROP,
};
use crate::engine::model::{CanonicalCloud, ObjectModel, ReferenceView, MODEL_VERSION};
use crate::engine::nets::Networks;
use crate::engine::rpm::registration_params;
use crate::engine::sa6d::pose_m_to_mm;
use crate::engine::select::viewing_direction_in_object;
use crate::error::{Error, Result};
use crate::frame::{DepthMm, RgbdFrame};
use crate::geometry::cloud::from_rgbd;
use crate::geometry::fusion::segments::{select_object_segments, SegmentSelection, SegmentedView};
use crate::geometry::fusion::{
    extent_consistent_views, fuse_views, CanonicalCloud as FusedCloud, FusionParams, PosedView,
};
use crate::geometry::pipeline::{downsample_with_normals, with_features, NormalHint};
use crate::math::{Intrinsics, Iso3, Point3};
use crate::units::mm_from_m;
use crate::vision::adapt::{adapt, AdaptConfig, AdaptedState, Reference};
use crate::vision::features::{colour_geometry_features, FeatureGrid};
use crate::vision::identify::identify;
use crate::vision::segment::{Segmentation, Segmentor};

/// Pixels around the projected centre searched for the positive segment.
pub const POSITIVE_RADIUS_PX: u32 = 12;
/// A target mask with fewer pixels is treated as no target in that reference.
const MIN_MASK_PX: usize = 10;
/// Cell size of the frozen features.
pub const FEATURE_CELL_PX: u32 = 8;

/// Figures of one registration, per stage (ms) and overall.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RegistrationTimings {
    /// Segmentation and frozen features of all references.
    pub segment_ms: f64,
    /// Self-adaptation (both rounds) and the cross-view target selection between them; the
    /// second round runs beside fusion and the crops.
    pub adapt_ms: f64,
    /// Back-projection, fusion, diameter, descriptors of the canonical cloud.
    pub fuse_ms: f64,
    /// Crops, embeddings and keypoints.
    pub crops_ms: f64,
}

/// What registration hands back besides the model.
#[derive(Debug, Clone, PartialEq)]
pub struct Registered {
    /// The model.
    pub model: ObjectModel,
    /// Final adaptation loss.
    pub loss: f32,
    /// Adaptation steps.
    pub iterations: u32,
    /// Where the time went.
    pub timings: RegistrationTimings,
}

/// One reference as registration sees it: frame and pose in metres.
pub struct RefInput<'a> {
    /// The frame.
    pub frame: &'a RgbdFrame,
    /// camera_from_object, metres.
    pub camera_from_object: Iso3,
}

/// One segmented reference as the target selection sees it.
#[derive(Clone, Copy)]
pub struct TargetView<'a> {
    /// Its segmentation.
    pub seg: &'a Segmentation,
    /// Its frozen features (as given to [`Reference::from_segmentation`]).
    pub features: &'a FeatureGrid,
    /// Its depth, mm.
    pub depth_mm: &'a DepthMm,
    /// Its intrinsics.
    pub intrinsics: Intrinsics,
    /// camera_from_object, metres.
    pub camera_from_object: Iso3,
}

/// What [`adapt_to_whole_object`] found: the final state and the whole-object target segments.
pub struct WholeObjectTargets {
    /// The adapted state the query uses (whole-object positives).
    pub state: AdaptedState,
    /// The first adaptation, with the projected centre's segment as the positive.
    pub centre_state: AdaptedState,
    /// The references the final state was adapted on (positive = the selected segments).
    pub references: Vec<Reference>,
    /// The references' target segments made consistent across views.
    pub selection: SegmentSelection,
}

/// What the first half of [`adapt_to_whole_object`] found: the centre-positive adaptation and
/// the target segments made consistent across references (all that fusion and the crops need).
pub struct CentreTargets {
    /// The first adaptation, with the projected centre's segment as the positive.
    pub centre_state: AdaptedState,
    /// The references' target segments made consistent across views.
    pub selection: SegmentSelection,
}

/// Registration step 3, first half: adapt with the projected centre's segment as the positive,
/// seed each reference's target with it (or, where the adaptation set it aside, with the
/// adapted identification), and make the targets consistent across the posed views
/// ([`select_object_segments`]: split-off parts added, fused-in neighbours cut).
pub fn centre_targets(
    views: &[TargetView<'_>],
    centre_refs: &[Reference],
    cfg: &AdaptConfig,
    cancel: &CancelFlag,
) -> Result<CentreTargets> {
    if views.len() != centre_refs.len() {
        return Err(Error::invalid(
            "references",
            format!("{} views for {} references", views.len(), centre_refs.len()),
        ));
    }
    let t0 = Instant::now();
    let centre_state = adapt(centre_refs, cfg)?;
    cancel.check("target selection")?;
    // Seed segment per reference: the positive unless the adaptation rejected it, else the
    // adapted identification (it survives a wrong positive), else none.
    let seeds: Vec<Vec<u32>> = views
        .iter()
        .zip(centre_refs)
        .enumerate()
        .map(|(i, (v, ar))| {
            let dropped = centre_state.stats.dropped_references.contains(&i);
            match (ar.positive, dropped) {
                (Some(p), false) => Ok(vec![ar.segments[p].segment_id]),
                _ => {
                    let id = identify(&centre_state, v.seg, v.features, None)?;
                    Ok(match (id.present, id.segment_id) {
                        (true, Some(s)) => vec![s],
                        _ => Vec::new(),
                    })
                }
            }
        })
        .collect::<Result<_>>()?;
    // The selection votes with back-projected pixels: band pixels (often table) stay out, so
    // its masks (fusion, d̂, crops, keypoints) are geometry masks.
    let geometry_labels: Vec<_> = views.iter().map(|v| v.seg.geometry_labels()).collect();
    let segmented_views: Vec<SegmentedView<'_>> = views
        .iter()
        .zip(&geometry_labels)
        .map(|(v, labels)| SegmentedView {
            depth_mm: v.depth_mm,
            intrinsics: v.intrinsics,
            camera_from_object: v.camera_from_object,
            labels,
        })
        .collect();
    let selection = select_object_segments(&segmented_views, &seeds, &cfg.selection)?;
    tracing::debug!(
        added_segments = selection.added,
        removed_px = selection.removed_px,
        ?seeds,
        segments = ?selection.segments,
        ms = ms(t0),
        "target segments made consistent across references"
    );
    Ok(CentreTargets {
        centre_state,
        selection,
    })
}

/// Registration step 3, second half: adapt again with the whole-object targets
/// (`segments[i]`: reference i's selected segment ids) as the positives, so that r* and the
/// size prior describe the whole object rather than whichever part the centre fell on. Hands
/// back the state and the references it was adapted on; with no reference left with a
/// positive, the centre state and references.
pub fn adapt_whole_object(
    views: &[TargetView<'_>],
    centre_refs: &[Reference],
    centre_state: &AdaptedState,
    segments: &[Vec<u32>],
    cfg: &AdaptConfig,
    cancel: &CancelFlag,
) -> Result<(AdaptedState, Vec<Reference>)> {
    if views.len() != centre_refs.len() || segments.len() != centre_refs.len() {
        return Err(Error::invalid(
            "references",
            format!(
                "{} views and {} target lists for {} references",
                views.len(),
                segments.len(),
                centre_refs.len()
            ),
        ));
    }
    cancel.check("adaptation to whole objects")?;
    let references: Vec<Reference> = views
        .iter()
        .zip(centre_refs)
        .zip(segments)
        .map(|((v, r), ids)| {
            let centre_z_mm = mm_from_m(v.camera_from_object.translation.vector.z);
            r.with_positive_segments(v.seg, ids, Some(centre_z_mm))
        })
        .collect::<Result<_>>()?;
    let state = if references.iter().any(|r| r.positive.is_some()) {
        let whole_cfg = AdaptConfig {
            // Its targets are already made consistent across the posed views: an outlier check
            // that drops views unlike the rest could only drop real but unusual views.
            reject_outliers: false,
            ..cfg.clone()
        };
        adapt(&references, &whole_cfg)?
    } else {
        centre_state.clone()
    };
    Ok((state, references))
}

/// Registration steps 3–4 in one call ([`centre_targets`], then [`adapt_whole_object`]):
/// centre positives → targets made consistent across the posed views → adaptation with those
/// whole-object targets as the positives. `eval-seg` runs this
/// path; [`register`] runs the same two halves with fusion and the crops beside the second.
pub fn adapt_to_whole_object(
    views: &[TargetView<'_>],
    centre_refs: &[Reference],
    cfg: &AdaptConfig,
    cancel: &CancelFlag,
) -> Result<WholeObjectTargets> {
    let CentreTargets {
        centre_state,
        selection,
    } = centre_targets(views, centre_refs, cfg, cancel)?;
    let (state, references) = adapt_whole_object(
        views,
        centre_refs,
        &centre_state,
        &selection.segments,
        cfg,
        cancel,
    )?;
    Ok(WholeObjectTargets {
        state,
        centre_state,
        references,
        selection,
    })
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// Registers an object; see the module docs. `cut_with` segments the references a second time
/// to cut the targets ([`crate::engine::cut`]).
pub fn register(
    refs: &[RefInput<'_>],
    segmentor: &dyn Segmentor,
    cut_with: Option<&dyn Segmentor>,
    nets: &dyn Networks,
    adapt_config: &AdaptConfig,
    roll_steps: usize,
    cancel: &CancelFlag,
) -> Result<Registered> {
    if refs.is_empty() {
        return Err(Error::invalid("references", "need at least one"));
    }
    let mut timings = RegistrationTimings::default();
    let t0 = Instant::now();
    let segmented: Vec<(Segmentation, FeatureGrid)> = refs
        .par_iter()
        .map(|r| {
            let features = colour_geometry_features(r.frame, FEATURE_CELL_PX)?;
            let seg = segmentor.segment(r.frame)?;
            Ok((seg, features))
        })
        .collect::<Result<_>>()?;
    let adapt_refs: Vec<Reference> = segmented
        .iter()
        .zip(refs)
        .map(|((seg, feat), r)| {
            // The vision module works in mm (its centre-gap check compares the pose's depth
            // with the segment's mean depth in mm); the pipeline's poses are in metres.
            Reference::from_segmentation(
                seg,
                feat.clone(),
                &pose_m_to_mm(&r.camera_from_object),
                &r.frame.intrinsics,
                POSITIVE_RADIUS_PX,
            )
        })
        .collect::<Result<_>>()?;
    timings.segment_ms = ms(t0);
    cancel.check("adaptation")?;

    let t1 = Instant::now();
    let views: Vec<TargetView<'_>> = refs
        .iter()
        .zip(&segmented)
        .map(|(r, (seg, feat))| TargetView {
            seg,
            features: feat,
            depth_mm: &r.frame.depth_mm,
            intrinsics: r.frame.intrinsics,
            camera_from_object: r.camera_from_object,
        })
        .collect();
    let CentreTargets {
        centre_state,
        mut selection,
    } = centre_targets(&views, &adapt_refs, adapt_config, cancel)?;
    let centre_ms = ms(t1);
    let masks: Vec<Option<Vec<bool>>> = std::mem::take(&mut selection.masks)
        .into_iter()
        .map(|m| (m.iter().filter(|x| **x).count() >= MIN_MASK_PX).then_some(m))
        .collect();
    cancel.check("fusion")?;
    // The second adaptation needs only the selected segments; fusion and the crops need only
    // the masks: run them side by side (the crops mostly wait for the inference thread, the
    // adaptation is partly serial, so neither keeps both cores busy alone).
    let (adapted, built) = rayon::join(
        || {
            let t = Instant::now();
            let state = adapt_whole_object(
                &views,
                &adapt_refs,
                &centre_state,
                &selection.segments,
                adapt_config,
                cancel,
            )
            .map(|(state, _)| state);
            (state, ms(t))
        },
        || {
            let cut_masks = cut_targets(refs, &masks, cut_with)?;
            fuse_and_crop(refs, &masks, cut_masks.as_deref(), nets, roll_steps, cancel)
        },
    );
    let (state, whole_ms) = adapted;
    let state = state?;
    let (diameter_m, canonical, mut references, fuse_ms, crops_ms) = built?;
    timings.adapt_ms = centre_ms + whole_ms;
    timings.fuse_ms = fuse_ms;
    timings.crops_ms = crops_ms;
    for (i, (view, mask)) in references.iter_mut().zip(&masks).enumerate() {
        view.positive_kept = mask.is_some() && !state.stats.dropped_references.contains(&i);
    }
    let (loss, iterations) = (state.stats.final_loss, state.stats.iterations);
    let model = ObjectModel {
        version: MODEL_VERSION,
        diameter_m,
        canonical,
        references,
        embedding_dim: nets.embedding_dim() as u32,
        descriptor_dim: nets.descriptor_dim() as u32,
        adapted: state,
        canonical_index: Default::default(),
    };
    model.validate()?;
    Ok(Registered {
        loss,
        iterations,
        model,
        timings,
    })
}

/// Each target cut by `cut_with`'s segmentation of its reference ([`cut_mask`]); `None`
/// without a cutter or where the cut changes no mask. It runs beside the second adaptation.
fn cut_targets(
    refs: &[RefInput<'_>],
    masks: &[Option<Vec<bool>>],
    cut_with: Option<&dyn Segmentor>,
) -> Result<Option<Vec<Option<Vec<bool>>>>> {
    let Some(cutter) = cut_with else {
        return Ok(None);
    };
    let cut: Vec<Option<Vec<bool>>> = refs
        .par_iter()
        .zip(masks)
        .map(|(r, m)| {
            let Some(m) = m else { return Ok(None) };
            let seg = cutter.segment(r.frame)?;
            let t = r.camera_from_object.translation.vector;
            let centre = r.frame.intrinsics.project(&Point3::from(t));
            let cut = cut_mask(m, &seg, centre, MIN_MASK_PX);
            Ok(Some(cut.unwrap_or_else(|| m.clone())))
        })
        .collect::<Result<_>>()?;
    Ok((cut != masks).then_some(cut))
}

/// What [`fuse_and_crop`] builds: d̂ (m), the canonical cloud, the reference views (their
/// `positive_kept` still unset) and the two stages' wall times (ms).
type FusedAndCropped = (f32, CanonicalCloud, Vec<ReferenceView>, f64, f64);

/// Registration steps 4–5 from the target masks (geometry masks: no support-band pixels):
/// fused canonical cloud and d̂, then the reference crops (embeddings over `roll_steps`
/// in-plane rolls, 3D keypoints). With `cut_masks`, both sets are fused and the cut one is
/// kept when the uncut cloud is [`NEIGHBOUR_GROWTH`] times larger.
fn fuse_and_crop(
    refs: &[RefInput<'_>],
    masks: &[Option<Vec<bool>>],
    cut_masks: Option<&[Option<Vec<bool>>]>,
    nets: &dyn Networks,
    roll_steps: usize,
    cancel: &CancelFlag,
) -> Result<FusedAndCropped> {
    let t2 = Instant::now();
    let mut fused = fuse_canonical(refs, masks)?;
    let mut masks = masks;
    if let Some(cut) = cut_masks {
        // A cut that leaves no usable target keeps the uncut cloud.
        if let Ok(cut_fused) = fuse_canonical(refs, cut) {
            let used = fused.diameter_m > NEIGHBOUR_GROWTH * cut_fused.diameter_m;
            tracing::debug!(
                diameter_m = fused.diameter_m,
                cut_diameter_m = cut_fused.diameter_m,
                used,
                "cut targets fused"
            );
            if used {
                (fused, masks) = (cut_fused, cut);
            }
        }
    }
    let (diameter_m, canonical) = model_cloud(&fused)?;
    let fuse_ms = ms(t2);
    cancel.check("reference crops")?;

    let t3 = Instant::now();
    let rolls = roll_angles(roll_steps);
    // References side by side: while one waits for its embeddings, the next cuts its crops.
    // Each reference's crops still go to the networks as one batch, as before, so the
    // embeddings are the same numbers.
    let references: Vec<ReferenceView> = refs
        .par_iter()
        .zip(masks)
        .map(|(r, mask)| {
            cancel.check("reference crops")?;
            reference_view(r, mask.as_deref(), diameter_m, &rolls, nets)
        })
        .collect::<Result<_>>()?;
    Ok((diameter_m, canonical, references, fuse_ms, ms(t3)))
}

/// Registration step 4 from the target masks (`None` = no target in that reference): the
/// references' target clouds, less those far larger than the others', fused in the object frame
/// ([`fuse_views`], 3 mm voxels, a point kept on two views' support, clusters detached from the
/// object's body dropped). Hands back the fused cloud, its d̂ included; [`model_cloud`] makes
/// the model's cloud of it.
pub fn fuse_canonical(refs: &[RefInput<'_>], masks: &[Option<Vec<bool>>]) -> Result<FusedCloud> {
    if refs.len() != masks.len() {
        return Err(Error::invalid(
            "masks",
            format!("{} masks for {} references", masks.len(), refs.len()),
        ));
    }
    let clouds: Vec<Option<crate::geometry::cloud::PointCloud>> = refs
        .iter()
        .zip(masks)
        .map(|(r, m)| match m {
            Some(m) => from_rgbd(r.frame, Some(m)).map(Some),
            None => Ok(None),
        })
        .collect::<Result<_>>()?;
    // Targets far larger than the other views' (merged with the support or a neighbour) are
    // left out of the fusion.
    let in_object: Vec<Option<Vec<crate::math::Point3>>> = refs
        .iter()
        .zip(&clouds)
        .map(|(r, c)| {
            let c = c.as_ref().filter(|c| c.len() >= 10)?;
            let object_from_camera = r.camera_from_object.inverse();
            Some(c.points.iter().map(|p| object_from_camera * p).collect())
        })
        .collect();
    let consistent =
        extent_consistent_views(&in_object.iter().map(|v| v.as_deref()).collect::<Vec<_>>())?;
    tracing::debug!(
        targets = in_object.iter().flatten().count(),
        fused = consistent.iter().filter(|c| **c).count(),
        "oversized targets left out of the fusion"
    );
    let views: Vec<PosedView<'_>> = refs
        .iter()
        .zip(&clouds)
        .zip(masks)
        .zip(&consistent)
        .filter_map(|(((r, c), m), ok)| {
            // Only targets of at least 10 points are ever consistent (`in_object`).
            let c = c.as_ref().filter(|_| *ok)?;
            Some(PosedView {
                points_in_camera: &c.points,
                colors: c.colors.as_deref(),
                object_from_camera: r.camera_from_object.inverse(),
                depth_mm: &r.frame.depth_mm,
                intrinsics: r.frame.intrinsics,
                mask: m.as_deref(),
            })
        })
        .collect();
    if views.is_empty() {
        return Err(Error::FailedPrecondition(
            "no reference had a usable target segment".into(),
        ));
    }
    let fused = fuse_views(
        &views,
        &FusionParams {
            voxel_m: 0.003,
            min_support: if views.len() >= 3 { 2 } else { 1 },
            ..Default::default()
        },
    )?;
    Ok(fused)
}

/// The model's canonical cloud from a fused cloud: downsampled with normals, with FPFH for
/// registration. Hands back d̂ (m) and the cloud.
fn model_cloud(fused: &FusedCloud) -> Result<(f32, CanonicalCloud)> {
    let diameter_m = fused.diameter_m;
    let params = registration_params(diameter_m, 0);
    let (down, tree) = downsample_with_normals(
        &fused.cloud,
        NormalHint::Existing,
        &params,
        "canonical cloud",
    )?;
    let prepared = with_features(down, tree, &params)?;
    let n = prepared.cloud.points.len();
    let canonical = CanonicalCloud {
        normals_in_object: prepared.cloud.normals.clone().unwrap_or_default(),
        colors: prepared
            .cloud
            .colors
            .clone()
            .unwrap_or_else(|| vec![[128, 128, 128]; n]),
        fpfh: prepared.features.iter().flatten().copied().collect(),
        points_in_object: prepared.cloud.points,
        voxel_m: params.voxel_m,
    };
    Ok((diameter_m, canonical))
}

/// One reference's crops over `rolls`, their embeddings and the first crop's keypoints lifted to
/// the object frame; `positive_kept` is left false for the caller to set.
fn reference_view(
    r: &RefInput<'_>,
    mask: Option<&[bool]>,
    diameter_m: f32,
    rolls: &[f32],
    nets: &dyn Networks,
) -> Result<ReferenceView> {
    let extent = CROP_EXTENT_DIAMETERS * diameter_m;
    let windows: Vec<CropWindow> = rolls
        .iter()
        .map(|&a| {
            CropWindow::for_pose(
                &r.frame.intrinsics,
                &r.camera_from_object,
                extent,
                a,
                CROP_SIDE_PX,
            )
        })
        .collect::<Result<_>>()?;
    let crops: Vec<image::RgbImage> = windows
        .iter()
        .map(|w| w.cut(&r.frame.rgb, mask))
        .collect::<Result<_>>()?;
    let embeddings = nets.embed(&crops)?;
    let kps = nets.keypoints(&crops[0], KEYPOINTS_PER_CROP)?;
    let lifted = lift_keypoints(&kps, &windows[0], r.frame, mask);
    let object_from_camera = r.camera_from_object.inverse();
    Ok(ReferenceView {
        camera_from_object: r.camera_from_object,
        viewing_direction_in_object: viewing_direction_in_object(&r.camera_from_object),
        crop_rolls_rad: rolls.to_vec(),
        crop_embeddings: embeddings.into_iter().flatten().collect(),
        keypoints_in_object: lifted.iter().map(|(p, _)| object_from_camera * p).collect(),
        keypoint_descriptors: lifted
            .iter()
            .flat_map(|(_, k)| kps[*k].descriptor.iter().copied())
            .collect(),
        positive_kept: false,
    })
}
