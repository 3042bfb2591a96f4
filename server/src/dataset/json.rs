//! The JSON files of a BOP dataset (`models_info.json`, `scene_camera.json`, `scene_gt.json`,
//! `scene_gt_info.json`): parsing with validation (every error names file, key and field).

use std::collections::BTreeMap;
use std::path::Path;

use serde::Deserialize;

use crate::dataset::bop::{ContinuousSymmetry, GtInfo, GtInstance, ModelInfo, SceneCamera};
use crate::error::{Error, Result};
use crate::math::{Intrinsics, Iso3, Mat3, Real, Vec3};

/// Largest |R Rᵀ − I| entry accepted for a rotation read from JSON (files store ~7 digits).
pub const ROTATION_TOLERANCE: f64 = 1e-3;

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| Error::NotFound(format!("{}: {e}", path.display())))?;
    serde_json::from_str(&text)
        .map_err(|e| Error::invalid(path.display().to_string(), e.to_string()))
}

fn parse_key(path: &Path, key: &str) -> Result<u32> {
    key.parse().map_err(|_| {
        Error::invalid(
            path.display().to_string(),
            format!("key {key:?} is not an id"),
        )
    })
}

#[derive(Deserialize)]
struct RawModelInfo {
    diameter: f64,
    #[serde(default)]
    min_x: Option<f64>,
    #[serde(default)]
    min_y: Option<f64>,
    #[serde(default)]
    min_z: Option<f64>,
    #[serde(default)]
    size_x: Option<f64>,
    #[serde(default)]
    size_y: Option<f64>,
    #[serde(default)]
    size_z: Option<f64>,
    #[serde(default)]
    name: Option<String>,
    #[serde(default)]
    symmetries_continuous: Vec<RawContinuous>,
    #[serde(default)]
    symmetries_discrete: Vec<Vec<f64>>,
}

#[derive(Deserialize)]
struct RawContinuous {
    axis: [f64; 3],
    #[serde(default)]
    offset: [f64; 3],
}

/// Reads `models_info.json`, checking diameters and symmetry axes.
pub fn read_models_info(path: &Path) -> Result<BTreeMap<u32, ModelInfo>> {
    let raw: BTreeMap<String, RawModelInfo> = read_json(path)?;
    let mut out = BTreeMap::new();
    for (key, r) in raw {
        let id = parse_key(path, &key)?;
        let field = |f: &str| format!("{}[{key}].{f}", path.display());
        if !r.diameter.is_finite() || r.diameter <= 0.0 {
            return Err(Error::invalid(
                field("diameter"),
                format!("must be > 0, got {}", r.diameter),
            ));
        }
        let mut cont = Vec::new();
        for (i, c) in r.symmetries_continuous.iter().enumerate() {
            let axis = Vec3::new(c.axis[0] as Real, c.axis[1] as Real, c.axis[2] as Real);
            let n = axis.norm();
            if !n.is_finite() || n < 1e-6 {
                return Err(Error::invalid(
                    field(&format!("symmetries_continuous[{i}].axis")),
                    "zero or non-finite",
                ));
            }
            cont.push(ContinuousSymmetry {
                axis: axis / n,
                offset_mm: Vec3::new(
                    c.offset[0] as Real,
                    c.offset[1] as Real,
                    c.offset[2] as Real,
                ),
            });
        }
        let mut disc = Vec::new();
        for (i, m) in r.symmetries_discrete.iter().enumerate() {
            let arr: [f64; 16] = m.as_slice().try_into().map_err(|_| {
                Error::invalid(
                    field(&format!("symmetries_discrete[{i}]")),
                    format!("{} values, expected 16", m.len()),
                )
            })?;
            let rot = [
                arr[0], arr[1], arr[2], arr[4], arr[5], arr[6], arr[8], arr[9], arr[10],
            ];
            rotation_from_row_major(&rot, &field(&format!("symmetries_discrete[{i}]")))?;
            disc.push(arr);
        }
        let tri = |a: Option<f64>, b: Option<f64>, c: Option<f64>| Some([a?, b?, c?]);
        out.insert(
            id,
            ModelInfo {
                diameter_mm: r.diameter,
                symmetries_continuous: cont,
                symmetries_discrete: disc,
                min_mm: tri(r.min_x, r.min_y, r.min_z),
                size_mm: tri(r.size_x, r.size_y, r.size_z),
                name: r.name,
            },
        );
    }
    Ok(out)
}

#[derive(Deserialize)]
#[allow(non_snake_case)]
struct RawCamera {
    #[serde(rename = "cam_K")]
    cam_k: Vec<f64>,
    #[serde(default = "one")]
    depth_scale: f64,
    #[serde(default)]
    cam_R_w2c: Option<Vec<f64>>,
    #[serde(default)]
    cam_t_w2c: Option<Vec<f64>>,
}

fn one() -> f64 {
    1.0
}

/// Reads `scene_camera.json` (per image: intrinsics and depth scale).
pub fn read_scene_camera(path: &Path) -> Result<BTreeMap<u32, SceneCamera>> {
    let raw: BTreeMap<String, RawCamera> = read_json(path)?;
    let mut out = BTreeMap::new();
    for (key, c) in raw {
        let id = parse_key(path, &key)?;
        let field = |f: &str| format!("{}[{key}].{f}", path.display());
        let k: [f64; 9] = c.cam_k.as_slice().try_into().map_err(|_| {
            Error::invalid(
                field("cam_K"),
                format!("{} values, expected 9", c.cam_k.len()),
            )
        })?;
        if k.iter().any(|v| !v.is_finite()) || k[0] <= 0.0 || k[4] <= 0.0 {
            return Err(Error::invalid(
                field("cam_K"),
                "needs finite values and fx, fy > 0",
            ));
        }
        if !c.depth_scale.is_finite() || c.depth_scale <= 0.0 {
            return Err(Error::invalid(
                field("depth_scale"),
                format!("must be > 0, got {}", c.depth_scale),
            ));
        }
        let camera_from_world = match (&c.cam_R_w2c, &c.cam_t_w2c) {
            (Some(r), Some(t)) => Some(pose_from_json(
                r,
                t,
                &field("cam_R_w2c"),
                &field("cam_t_w2c"),
            )?),
            _ => None,
        };
        out.insert(
            id,
            SceneCamera {
                intrinsics: Intrinsics::from_cam_k(&k),
                depth_scale_mm: c.depth_scale,
                camera_from_world,
            },
        );
    }
    Ok(out)
}

#[derive(Deserialize)]
#[allow(non_snake_case)]
struct RawGt {
    obj_id: u32,
    cam_R_m2c: Vec<f64>,
    cam_t_m2c: Vec<f64>,
}

/// Reads `scene_gt.json` (per image: instances with model-to-camera poses, t in mm).
pub fn read_scene_gt(path: &Path) -> Result<BTreeMap<u32, Vec<GtInstance>>> {
    let raw: BTreeMap<String, Vec<RawGt>> = read_json(path)?;
    let mut out = BTreeMap::new();
    for (key, list) in raw {
        let id = parse_key(path, &key)?;
        let mut instances = Vec::with_capacity(list.len());
        for (k, g) in list.iter().enumerate() {
            let field = |f: &str| format!("{}[{key}][{k}].{f}", path.display());
            instances.push(GtInstance {
                obj_id: g.obj_id,
                camera_from_object: pose_from_json(
                    &g.cam_R_m2c,
                    &g.cam_t_m2c,
                    &field("cam_R_m2c"),
                    &field("cam_t_m2c"),
                )?,
                info: None,
            });
        }
        out.insert(id, instances);
    }
    Ok(out)
}

#[derive(Deserialize)]
struct RawInfo {
    #[serde(default)]
    bbox_visib: Option<[i64; 4]>,
    #[serde(default)]
    bbox_obj: Option<[i64; 4]>,
    #[serde(default)]
    px_count_all: Option<u64>,
    #[serde(default)]
    px_count_valid: Option<u64>,
    #[serde(default)]
    px_count_visib: Option<u64>,
    #[serde(default)]
    visib_fract: Option<f64>,
}

/// Reads `scene_gt_info.json`; fills `visib_fract` from the pixel counts when the file lacks it.
pub fn read_scene_gt_info(path: &Path) -> Result<BTreeMap<u32, Vec<GtInfo>>> {
    let raw: BTreeMap<String, Vec<RawInfo>> = read_json(path)?;
    let mut out = BTreeMap::new();
    for (key, list) in raw {
        let id = parse_key(path, &key)?;
        let mut infos = Vec::with_capacity(list.len());
        for (k, r) in list.iter().enumerate() {
            let visib_fract = match (r.visib_fract, r.px_count_visib, r.px_count_all) {
                (Some(f), _, _) => {
                    if !f.is_finite() || !(0.0..=1.0 + 1e-9).contains(&f) {
                        return Err(Error::invalid(
                            format!("{}[{key}][{k}].visib_fract", path.display()),
                            format!("must be in [0, 1], got {f}"),
                        ));
                    }
                    Some(f)
                }
                (None, Some(v), Some(a)) if a > 0 => Some(v as f64 / a as f64),
                (None, _, Some(0)) => Some(0.0),
                _ => None,
            };
            infos.push(GtInfo {
                bbox_visib: r.bbox_visib,
                bbox_obj: r.bbox_obj,
                px_count_all: r.px_count_all,
                px_count_valid: r.px_count_valid,
                px_count_visib: r.px_count_visib,
                visib_fract,
            });
        }
        out.insert(id, infos);
    }
    Ok(out)
}

/// Builds a pose from BOP's row-major `R` (9 values) and `t` (3 values, mm), validating both.
pub fn pose_from_json(r: &[f64], t: &[f64], r_field: &str, t_field: &str) -> Result<Iso3> {
    let r: [f64; 9] = r
        .try_into()
        .map_err(|_| Error::invalid(r_field, format!("{} values, expected 9", r.len())))?;
    let t: [f64; 3] = t
        .try_into()
        .map_err(|_| Error::invalid(t_field, format!("{} values, expected 3", t.len())))?;
    if t.iter().any(|v| !v.is_finite()) {
        return Err(Error::invalid(t_field, "non-finite value"));
    }
    let rotation = rotation_from_row_major(&r, r_field)?;
    Ok(Iso3::from_parts(
        Vec3::new(t[0] as Real, t[1] as Real, t[2] as Real).into(),
        rotation,
    ))
}

/// Validates a row-major rotation (orthonormal within [`ROTATION_TOLERANCE`], det +1) and
/// returns it re-orthonormalised.
pub fn rotation_from_row_major(
    r: &[f64; 9],
    field: &str,
) -> Result<nalgebra::UnitQuaternion<Real>> {
    if r.iter().any(|v| !v.is_finite()) {
        return Err(Error::invalid(field, "non-finite value"));
    }
    let m = nalgebra::Matrix3::<f64>::from_row_slice(r);
    let err = (m * m.transpose() - nalgebra::Matrix3::identity())
        .abs()
        .max();
    if err > ROTATION_TOLERANCE {
        return Err(Error::invalid(
            field,
            format!("not orthonormal (max |R Rᵀ − I| = {err:.2e})"),
        ));
    }
    let det = m.determinant();
    if det < 0.0 {
        return Err(Error::invalid(
            field,
            format!("determinant {det:.3}, expected +1 (a reflection)"),
        ));
    }
    let rot = nalgebra::Rotation3::from_matrix_eps(&m, 1e-12, 100, nalgebra::Rotation3::identity());
    let m32: Mat3 = rot.matrix().cast::<Real>();
    Ok(nalgebra::UnitQuaternion::from_matrix(&m32))
}

/// BOP's row-major 9 values of a pose's rotation.
pub fn rotation_to_row_major(pose: &Iso3) -> [f64; 9] {
    let m = pose.rotation.to_rotation_matrix();
    let m = m.matrix();
    std::array::from_fn(|i| m[(i / 3, i % 3)] as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotations_are_validated() {
        let ok = [0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0];
        let q = rotation_from_row_major(&ok, "R").unwrap();
        let back = rotation_to_row_major(&Iso3::from_parts(Vec3::zeros().into(), q));
        for (a, b) in ok.iter().zip(back) {
            assert!((a - b).abs() < 1e-6);
        }
        let scaled = [2.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
        let e = rotation_from_row_major(&scaled, "scene_gt.json[1][0].cam_R_m2c").unwrap_err();
        assert!(
            e.to_string().contains("cam_R_m2c") && e.to_string().contains("orthonormal"),
            "{e}"
        );
        let mirror = [-1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
        let e = rotation_from_row_major(&mirror, "R").unwrap_err();
        assert!(e.to_string().contains("determinant"), "{e}");
        let nan = [f64::NAN, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
        assert!(rotation_from_row_major(&nan, "R").is_err());
    }

    #[test]
    fn bad_scene_gt_names_the_field() {
        let dir = std::env::temp_dir().join(format!("sa6d-bop-bad-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("scene_gt.json");
        std::fs::write(
            &p,
            r#"{"3": [{"obj_id": 1, "cam_R_m2c": [1,0,0, 0,1,0, 0,0,1.5], "cam_t_m2c": [0,0,500]}]}"#,
        )
        .unwrap();
        let e = read_scene_gt(&p).unwrap_err();
        assert!(matches!(e, Error::InvalidInput { .. }));
        assert!(e.to_string().contains("[3][0].cam_R_m2c"), "{e}");
        std::fs::write(
            &p,
            r#"{"3": [{"obj_id": 1, "cam_R_m2c": [1,0,0], "cam_t_m2c": [0,0,500]}]}"#,
        )
        .unwrap();
        assert!(read_scene_gt(&p)
            .unwrap_err()
            .to_string()
            .contains("expected 9"));
        let c = dir.join("scene_camera.json");
        std::fs::write(
            &c,
            r#"{"0": {"cam_K": [500,0,320,0,500,240,0,0,1], "depth_scale": 0}}"#,
        )
        .unwrap();
        assert!(read_scene_camera(&c)
            .unwrap_err()
            .to_string()
            .contains("depth_scale"));
        std::fs::remove_dir_all(&dir).ok();
    }
}
