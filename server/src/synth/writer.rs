//! Writing generated data in BOP layout: PNG images (fast compression), per-scene JSON files,
//! `models/` (PLY in mm + `models_info.json` with the true diameter and symmetries).

use std::collections::BTreeMap;
use std::io::BufWriter;
use std::path::Path;

use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::{GrayImage, ImageBuffer, Luma, RgbImage};
use serde_json::{json, Value};

use crate::dataset::json::rotation_to_row_major;
use crate::dataset::ply::write_ply;
use crate::error::{Error, Result};
use crate::math::{Intrinsics, Iso3, Point3};
use crate::synth::mesh::{ObjectModel, Symmetry};

fn encoder(path: &Path) -> Result<PngEncoder<BufWriter<std::fs::File>>> {
    let f = std::fs::File::create(path)
        .map_err(|e| Error::Internal(format!("create {}: {e}", path.display())))?;
    Ok(PngEncoder::new_with_quality(
        BufWriter::new(f),
        CompressionType::Fast,
        FilterType::Sub,
    ))
}

fn img_err(path: &Path, e: image::ImageError) -> Error {
    Error::Internal(format!("write {}: {e}", path.display()))
}

/// Writes an RGB PNG.
pub fn write_rgb(path: &Path, img: &RgbImage) -> Result<()> {
    img.write_with_encoder(encoder(path)?)
        .map_err(|e| img_err(path, e))
}

/// Writes a 16-bit depth PNG of raw values.
pub fn write_depth(path: &Path, width: u32, height: u32, raw: Vec<u16>) -> Result<()> {
    let img: ImageBuffer<Luma<u16>, Vec<u16>> = ImageBuffer::from_raw(width, height, raw)
        .ok_or_else(|| Error::invalid("depth", "buffer size does not match the image size"))?;
    img.write_with_encoder(encoder(path)?)
        .map_err(|e| img_err(path, e))
}

/// Writes an 8-bit mask PNG.
pub fn write_mask(path: &Path, img: &GrayImage) -> Result<()> {
    img.write_with_encoder(encoder(path)?)
        .map_err(|e| img_err(path, e))
}

/// Writes JSON, pretty enough to read and diff.
pub fn write_json(path: &Path, value: &Value) -> Result<()> {
    let text = serde_json::to_string_pretty(value).map_err(|e| Error::Internal(e.to_string()))?;
    std::fs::write(path, text)
        .map_err(|e| Error::Internal(format!("write {}: {e}", path.display())))
}

/// Ground truth of one instance as written to `scene_gt.json` / `scene_gt_info.json`.
#[derive(Debug, Clone)]
pub struct InstanceRecord {
    /// Model id.
    pub obj_id: u32,
    /// Pose in the camera, t in mm.
    pub camera_from_object: Iso3,
    /// `[x, y, w, h]` of the full silhouette (zeros when outside the image).
    pub bbox_obj: [i64; 4],
    /// `[x, y, w, h]` of the visible part.
    pub bbox_visib: [i64; 4],
    /// Silhouette pixels inside the image.
    pub px_count_all: u64,
    /// Visible pixels with a depth reading.
    pub px_count_valid: u64,
    /// Visible pixels.
    pub px_count_visib: u64,
}

impl InstanceRecord {
    /// Visible share of the silhouette (0 when the silhouette is out of view).
    pub fn visib_fract(&self) -> f64 {
        if self.px_count_all == 0 {
            0.0
        } else {
            self.px_count_visib as f64 / self.px_count_all as f64
        }
    }
}

/// One written image: camera and instances.
#[derive(Debug, Clone)]
pub struct FrameRecord {
    /// Image id.
    pub im_id: u32,
    /// Intrinsics.
    pub intrinsics: Intrinsics,
    /// raw × scale = mm.
    pub depth_scale_mm: f64,
    /// World-to-camera pose (the table frame), t in mm.
    pub camera_from_world: Iso3,
    /// Instances in mask order.
    pub instances: Vec<InstanceRecord>,
}

/// `[x, y, w, h]` of the non-zero pixels of a mask.
pub fn mask_bbox(mask: &GrayImage) -> [i64; 4] {
    let (mut x0, mut y0, mut x1, mut y1) = (i64::MAX, i64::MAX, -1i64, -1i64);
    for (x, y, p) in mask.enumerate_pixels() {
        if p.0[0] > 0 {
            x0 = x0.min(x as i64);
            y0 = y0.min(y as i64);
            x1 = x1.max(x as i64);
            y1 = y1.max(y as i64);
        }
    }
    if x1 < 0 {
        [-1, -1, 0, 0]
    } else {
        [x0, y0, x1 - x0 + 1, y1 - y0 + 1]
    }
}

fn pose_json(p: &Iso3, r_key: &str, t_key: &str) -> (String, Value, String, Value) {
    let t = p.translation.vector;
    (
        r_key.to_string(),
        json!(rotation_to_row_major(p)),
        t_key.to_string(),
        json!([t.x as f64, t.y as f64, t.z as f64]),
    )
}

/// Writes `scene_camera.json`, `scene_gt.json` and `scene_gt_info.json` of a scene folder.
pub fn write_scene_json(dir: &Path, frames: &[FrameRecord]) -> Result<()> {
    let mut cam = serde_json::Map::new();
    let mut gt = serde_json::Map::new();
    let mut info = serde_json::Map::new();
    let mut sorted: Vec<&FrameRecord> = frames.iter().collect();
    sorted.sort_by_key(|f| f.im_id);
    for f in sorted {
        let key = f.im_id.to_string();
        let (rk, rv, tk, tv) = pose_json(&f.camera_from_world, "cam_R_w2c", "cam_t_w2c");
        cam.insert(
            key.clone(),
            json!({"cam_K": f.intrinsics.to_cam_k(), "depth_scale": f.depth_scale_mm, rk: rv, tk: tv}),
        );
        let mut g = Vec::new();
        let mut inf = Vec::new();
        for r in &f.instances {
            let (rk, rv, tk, tv) = pose_json(&r.camera_from_object, "cam_R_m2c", "cam_t_m2c");
            g.push(json!({rk: rv, tk: tv, "obj_id": r.obj_id}));
            inf.push(json!({
                "bbox_obj": r.bbox_obj,
                "bbox_visib": r.bbox_visib,
                "px_count_all": r.px_count_all,
                "px_count_valid": r.px_count_valid,
                "px_count_visib": r.px_count_visib,
                "visib_fract": r.visib_fract(),
            }));
        }
        gt.insert(key.clone(), Value::Array(g));
        info.insert(key, Value::Array(inf));
    }
    write_json(&dir.join("scene_camera.json"), &Value::Object(cam))?;
    write_json(&dir.join("scene_gt.json"), &Value::Object(gt))?;
    write_json(&dir.join("scene_gt_info.json"), &Value::Object(info))
}

/// Largest distance between two points (mm): exact for up to 4000 points; beyond that, exact
/// among the extreme points along 1000 directions (relative error below ~0.1 %).
pub fn diameter_mm(points: &[Point3]) -> f64 {
    let brute = |pts: &[Point3]| {
        let mut best = 0f64;
        for (i, a) in pts.iter().enumerate() {
            for b in &pts[i + 1..] {
                best = best.max((a - b).norm_squared() as f64);
            }
        }
        best.sqrt()
    };
    if points.len() <= 4000 {
        return brute(points);
    }
    let n_dir = 1000;
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    let mut idx: Vec<usize> = Vec::new();
    for k in 0..n_dir {
        let z = 1.0 - (k as f64 + 0.5) / n_dir as f64; // upper hemisphere: ±d gives both ends
        let r = (1.0 - z * z).sqrt();
        let th = golden * k as f64;
        let d = [r * th.cos(), r * th.sin(), z];
        let proj = |p: &Point3| p.x as f64 * d[0] + p.y as f64 * d[1] + p.z as f64 * d[2];
        let (mut lo, mut hi) = (0usize, 0usize);
        for (i, p) in points.iter().enumerate() {
            if proj(p) < proj(&points[lo]) {
                lo = i;
            }
            if proj(p) > proj(&points[hi]) {
                hi = i;
            }
        }
        idx.push(lo);
        idx.push(hi);
    }
    idx.sort_unstable();
    idx.dedup();
    let cand: Vec<Point3> = idx.iter().map(|&i| points[i]).collect();
    brute(&cand)
}

/// Writes `models/obj_XXXXXX.ply` (mm, vertex colours) and `models/models_info.json`; object
/// `models[i]` gets id `i + 1`.
pub fn write_models(models_dir: &Path, models: &[ObjectModel]) -> Result<Vec<f64>> {
    std::fs::create_dir_all(models_dir)?;
    let mut info = BTreeMap::new();
    let mut diameters = Vec::with_capacity(models.len());
    for (i, m) in models.iter().enumerate() {
        let id = i as u32 + 1;
        let mesh = m.to_model_mesh();
        write_ply(&models_dir.join(format!("obj_{id:06}.ply")), &mesh)?;
        let d = diameter_mm(&mesh.vertices_mm);
        diameters.push(d);
        let (lo, hi) = mesh
            .bounds_mm()
            .unwrap_or((Point3::origin(), Point3::origin()));
        let mut e = json!({
            "diameter": d,
            "min_x": lo.x, "min_y": lo.y, "min_z": lo.z,
            "size_x": hi.x - lo.x, "size_y": hi.y - lo.y, "size_z": hi.z - lo.z,
            "name": m.name,
        });
        match &m.symmetry {
            Symmetry::None => {}
            Symmetry::ContinuousZ => {
                e["symmetries_continuous"] = json!([{"axis": [0, 0, 1], "offset": [0, 0, 0]}]);
            }
            Symmetry::Continuous { axis, offset_mm } => {
                e["symmetries_continuous"] = json!([{
                    "axis": [axis.x, axis.y, axis.z],
                    "offset": [offset_mm.x, offset_mm.y, offset_mm.z],
                }]);
            }
            Symmetry::Discrete(rots) => {
                let list: Vec<Value> = rots
                    .iter()
                    .map(|q| {
                        let r = rotation_to_row_major(&Iso3::from_parts(Default::default(), *q));
                        json!([
                            r[0], r[1], r[2], 0, r[3], r[4], r[5], 0, r[6], r[7], r[8], 0, 0, 0, 0,
                            1
                        ])
                    })
                    .collect();
                e["symmetries_discrete"] = Value::Array(list);
            }
        }
        info.insert(id.to_string(), e);
    }
    // Numeric key order, as BOP tools write it.
    let mut obj = serde_json::Map::new();
    let mut keys: Vec<&String> = info.keys().collect();
    keys.sort_by_key(|k| k.parse::<u32>().unwrap_or(0));
    for k in keys {
        obj.insert(k.clone(), info[k].clone());
    }
    write_json(&models_dir.join("models_info.json"), &Value::Object(obj))?;
    Ok(diameters)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn diameter_exact_and_approximate_agree() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let pts: Vec<Point3> = (0..6000)
            .map(|_| {
                Point3::new(
                    rng.gen_range(-50.0..50.0),
                    rng.gen_range(-20.0..20.0),
                    rng.gen_range(-10.0..10.0),
                )
            })
            .collect();
        let approx = diameter_mm(&pts);
        let exact = {
            let mut best = 0f64;
            for (i, a) in pts.iter().enumerate() {
                for b in &pts[i + 1..] {
                    best = best.max((a - b).norm() as f64);
                }
            }
            best
        };
        assert!(
            approx <= exact + 1e-3 && approx > exact * 0.999,
            "{approx} vs {exact}"
        );
    }
}
