//! Minimal BOP frame loading for `eval-seg` (colour, depth, camera, GT poses, visible masks).
//! Temporary: replaced by the `dataset` module's BOP reader once it lands on main.

use anyhow::{bail, Context, Result};
use sa6d::frame::{DepthMm, RgbdFrame};
use sa6d::math::{Intrinsics, Iso3};
use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// One GT instance of a frame.
pub struct GtInstance {
    pub obj_id: u32,
    pub camera_from_object: Iso3,
    /// Visible fraction when the dataset gives it (`scene_gt_info.json: visib_fract`).
    pub visib_fract: Option<f64>,
    /// Visible mask, full resolution.
    pub mask_visib: Vec<bool>,
}

/// A frame and its ground truth.
pub struct GtFrame {
    pub scene_id: u32,
    pub im_id: u32,
    pub frame: RgbdFrame,
    pub gt: Vec<GtInstance>,
}

#[derive(Deserialize)]
struct Camera {
    #[serde(rename = "cam_K")]
    cam_k: [f64; 9],
    depth_scale: f64,
}

#[derive(Deserialize)]
struct Gt {
    obj_id: u32,
    #[serde(rename = "cam_R_m2c")]
    cam_r_m2c: [f64; 9],
    cam_t_m2c: [f64; 3],
}

#[derive(Deserialize)]
struct GtInfo {
    visib_fract: Option<f64>,
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
}

/// `(scene_id, im_id)` of every frame of a split, sorted.
pub fn list_frames(split_dir: &Path) -> Result<Vec<(u32, u32)>> {
    let mut out = Vec::new();
    let mut scenes: Vec<PathBuf> = std::fs::read_dir(split_dir)
        .with_context(|| format!("listing {}", split_dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("scene_gt.json").is_file())
        .collect();
    scenes.sort();
    for s in scenes {
        let scene_id: u32 = s
            .file_name()
            .and_then(|n| n.to_str())
            .and_then(|n| n.parse().ok())
            .with_context(|| format!("scene folder name {} is not a number", s.display()))?;
        let gt: BTreeMap<String, serde_json::Value> = read_json(&s.join("scene_gt.json"))?;
        for k in gt.keys() {
            out.push((
                scene_id,
                k.parse().with_context(|| format!("image id {k}"))?,
            ));
        }
    }
    out.sort();
    Ok(out)
}

fn image_path(dir: &Path, im_id: u32) -> Result<PathBuf> {
    for ext in ["png", "jpg", "tif"] {
        let p = dir.join(format!("{im_id:06}.{ext}"));
        if p.is_file() {
            return Ok(p);
        }
    }
    bail!("no image {im_id:06} in {}", dir.display())
}

/// Loads one frame with its GT and visible masks.
pub fn load_frame(split_dir: &Path, scene_id: u32, im_id: u32) -> Result<GtFrame> {
    let scene = split_dir.join(format!("{scene_id:06}"));
    let key = im_id.to_string();
    let cams: BTreeMap<String, Camera> = read_json(&scene.join("scene_camera.json"))?;
    let cam = cams
        .get(&key)
        .with_context(|| format!("no camera for image {im_id}"))?;
    let k = cam.cam_k;
    let gts: BTreeMap<String, Vec<Gt>> = read_json(&scene.join("scene_gt.json"))?;
    let infos: BTreeMap<String, Vec<GtInfo>> = if scene.join("scene_gt_info.json").is_file() {
        read_json(&scene.join("scene_gt_info.json"))?
    } else {
        BTreeMap::new()
    };
    let rgb = image::open(image_path(&scene.join("rgb"), im_id)?)?.to_rgb8();
    let depth_img = image::open(image_path(&scene.join("depth"), im_id)?)?.to_luma16();
    let (w, h) = rgb.dimensions();
    let depth = DepthMm::from_raw_u16(
        depth_img.width(),
        depth_img.height(),
        depth_img.as_raw(),
        cam.depth_scale,
    )?;
    let frame = RgbdFrame::new(rgb, depth, Intrinsics::from_cam_k(&k))?;
    let mut gt = Vec::new();
    for (i, g) in gts
        .get(&key)
        .map(|v| v.as_slice())
        .unwrap_or(&[])
        .iter()
        .enumerate()
    {
        let r = &g.cam_r_m2c;
        let m = nalgebra::Matrix3::new(
            r[0] as f32,
            r[1] as f32,
            r[2] as f32,
            r[3] as f32,
            r[4] as f32,
            r[5] as f32,
            r[6] as f32,
            r[7] as f32,
            r[8] as f32,
        );
        let rot = nalgebra::UnitQuaternion::from_matrix(&m);
        let t = nalgebra::Translation3::new(
            g.cam_t_m2c[0] as f32,
            g.cam_t_m2c[1] as f32,
            g.cam_t_m2c[2] as f32,
        );
        let mask_path = scene
            .join("mask_visib")
            .join(format!("{im_id:06}_{i:06}.png"));
        let mask_img = image::open(&mask_path)
            .with_context(|| format!("reading {}", mask_path.display()))?
            .to_luma8();
        if mask_img.dimensions() != (w, h) {
            bail!("{} has the wrong size", mask_path.display());
        }
        gt.push(GtInstance {
            obj_id: g.obj_id,
            camera_from_object: Iso3::from_parts(t, rot),
            visib_fract: infos
                .get(&key)
                .and_then(|v| v.get(i))
                .and_then(|x| x.visib_fract),
            mask_visib: mask_img.as_raw().iter().map(|&v| v > 127).collect(),
        });
    }
    Ok(GtFrame {
        scene_id,
        im_id,
        frame,
        gt,
    })
}
