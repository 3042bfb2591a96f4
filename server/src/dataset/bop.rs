//! Reading BOP datasets: `models/models_info.json` and meshes, and per split and scene
//! `scene_camera.json`, `scene_gt.json`, `scene_gt_info.json`, rgb/, depth/, mask/, mask_visib/.
//!
//! ```no_run
//! # fn main() -> sa6d::Result<()> {
//! use sa6d::dataset::bop::Dataset;
//! let ds = Dataset::open(std::path::Path::new("data/ycbv-real-dev"))?;
//! for scene_id in ds.scene_ids("test")? {
//!     let scene = ds.scene("test", scene_id)?;
//!     for im_id in scene.image_ids() {
//!         let view = scene.load_view(im_id)?; // frame + ground truth
//!         let mask = scene.load_mask_visib(im_id, 0)?; // Option<GrayImage>
//!     }
//! }
//! # Ok(()) }
//! ```

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::dataset::json::{
    read_models_info, read_scene_camera, read_scene_gt, read_scene_gt_info,
};
use crate::dataset::ply::{read_ply, ModelMesh};
use crate::error::{Error, Result};
use crate::frame::{DepthMm, RgbdFrame};
use crate::math::{Intrinsics, Iso3, Vec3};

/// A continuous symmetry: rotation about `axis` through `offset_mm` leaves the model unchanged.
#[derive(Debug, Clone, PartialEq)]
pub struct ContinuousSymmetry {
    /// Unit axis in the object frame.
    pub axis: Vec3,
    /// A point on the axis, object frame, mm.
    pub offset_mm: Vec3,
}

/// One entry of `models_info.json`: what evaluation needs to know about a model.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelInfo {
    /// Largest distance between two model points, mm (the "d" of ADD-0.1d).
    pub diameter_mm: f64,
    /// Continuous symmetries (cans, bowls); non-empty means "use ADD-S".
    pub symmetries_continuous: Vec<ContinuousSymmetry>,
    /// Discrete symmetries as 4×4 row-major transforms (t in mm); non-empty means "use ADD-S".
    pub symmetries_discrete: Vec<[f64; 16]>,
    /// Bounding box minimum corner (mm), when the file gives it.
    pub min_mm: Option<[f64; 3]>,
    /// Bounding box size (mm), when the file gives it.
    pub size_mm: Option<[f64; 3]>,
    /// Human-readable name, when the file gives it.
    pub name: Option<String>,
}

impl ModelInfo {
    /// Whether the model has any symmetry, so ADD-S is the fair metric.
    pub fn is_symmetric(&self) -> bool {
        !self.symmetries_continuous.is_empty() || !self.symmetries_discrete.is_empty()
    }
}

/// Camera of one image (`scene_camera.json`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SceneCamera {
    /// Pinhole intrinsics from `cam_K`.
    pub intrinsics: Intrinsics,
    /// raw depth × `depth_scale_mm` = mm.
    pub depth_scale_mm: f64,
    /// World-to-camera transform (t in mm) when the file has `cam_R_w2c`/`cam_t_w2c`.
    pub camera_from_world: Option<Iso3>,
}

/// Visibility statistics of one instance (`scene_gt_info.json`).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct GtInfo {
    /// Box of the visible part `[x, y, w, h]` in pixels.
    pub bbox_visib: Option<[i64; 4]>,
    /// Box of the whole silhouette `[x, y, w, h]` in pixels.
    pub bbox_obj: Option<[i64; 4]>,
    /// Pixels of the full silhouette (also where hidden).
    pub px_count_all: Option<u64>,
    /// Pixels of the silhouette with a valid depth reading.
    pub px_count_valid: Option<u64>,
    /// Visible pixels.
    pub px_count_visib: Option<u64>,
    /// Visible share of the silhouette: from the file, else `px_count_visib / px_count_all`,
    /// else `None` (then nothing says how occluded the instance is).
    pub visib_fract: Option<f64>,
}

/// One annotated object instance in an image (`scene_gt.json` entry + its info).
#[derive(Debug, Clone, PartialEq)]
pub struct GtInstance {
    /// Model id (`obj_id`).
    pub obj_id: u32,
    /// Pose of the model in the camera; translation in mm (BOP units).
    pub camera_from_object: Iso3,
    /// Visibility statistics when `scene_gt_info.json` exists.
    pub info: Option<GtInfo>,
}

/// A loaded image of a scene: the frame and its ground truth, in file order (index = mask index).
#[derive(Debug, Clone)]
pub struct View {
    /// Scene id (folder name).
    pub scene_id: u32,
    /// Image id (file stem).
    pub im_id: u32,
    /// Colour, depth (mm) and intrinsics.
    pub frame: RgbdFrame,
    /// Annotated instances; `gt[k]` goes with `mask_visib/<im>_<k>.png`.
    pub gt: Vec<GtInstance>,
}

/// A BOP dataset root (holds `models/` and one folder per split).
#[derive(Debug, Clone)]
pub struct Dataset {
    root: PathBuf,
    models: BTreeMap<u32, ModelInfo>,
}

impl Dataset {
    /// Opens a dataset; reads `models/models_info.json` when present (else no models are known).
    pub fn open(root: &Path) -> Result<Self> {
        if !root.is_dir() {
            return Err(Error::NotFound(format!("dataset {}", root.display())));
        }
        let info_path = root.join("models/models_info.json");
        let models = if info_path.is_file() {
            read_models_info(&info_path)?
        } else {
            BTreeMap::new()
        };
        Ok(Self {
            root: root.to_path_buf(),
            models,
        })
    }

    /// The dataset's root folder.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// All models of `models_info.json`, by id.
    pub fn models(&self) -> &BTreeMap<u32, ModelInfo> {
        &self.models
    }

    /// Info of one model.
    pub fn model_info(&self, obj_id: u32) -> Result<&ModelInfo> {
        self.models
            .get(&obj_id)
            .ok_or_else(|| Error::NotFound(format!("obj_id {obj_id} in models_info.json")))
    }

    /// Path of a model mesh (`models/obj_XXXXXX.ply`).
    pub fn model_path(&self, obj_id: u32) -> PathBuf {
        self.root.join(format!("models/obj_{obj_id:06}.ply"))
    }

    /// Loads a model mesh (vertices in mm).
    pub fn load_model(&self, obj_id: u32) -> Result<ModelMesh> {
        read_ply(&self.model_path(obj_id))
    }

    /// Scene ids of a split (numeric folder names under `<root>/<split>/`), sorted.
    pub fn scene_ids(&self, split: &str) -> Result<Vec<u32>> {
        let dir = self.root.join(split);
        let rd = std::fs::read_dir(&dir)
            .map_err(|e| Error::NotFound(format!("split {}: {e}", dir.display())))?;
        let mut ids: Vec<u32> = rd
            .filter_map(|e| e.ok())
            .filter(|e| {
                e.path().join("scene_gt.json").is_file()
                    || e.path().join("scene_camera.json").is_file()
            })
            .filter_map(|e| e.file_name().to_str()?.parse().ok())
            .collect();
        ids.sort_unstable();
        Ok(ids)
    }

    /// Opens one scene: reads its camera, ground truth and (if present) ground-truth info.
    pub fn scene(&self, split: &str, scene_id: u32) -> Result<Scene> {
        Scene::open(
            &self.root.join(split).join(format!("{scene_id:06}")),
            scene_id,
        )
    }
}

/// One scene folder: per-image cameras and ground truth, and lazy image loading.
#[derive(Debug, Clone)]
pub struct Scene {
    /// The scene folder.
    pub dir: PathBuf,
    /// Scene id.
    pub scene_id: u32,
    /// Camera per image id.
    pub cameras: BTreeMap<u32, SceneCamera>,
    /// Ground truth per image id (empty when `scene_gt.json` is absent).
    pub gt: BTreeMap<u32, Vec<GtInstance>>,
}

impl Scene {
    /// Reads a scene folder's JSON files.
    pub fn open(dir: &Path, scene_id: u32) -> Result<Self> {
        let cam_path = dir.join("scene_camera.json");
        let cameras = read_scene_camera(&cam_path)?;
        let gt_path = dir.join("scene_gt.json");
        let mut gt = if gt_path.is_file() {
            read_scene_gt(&gt_path)?
        } else {
            BTreeMap::new()
        };
        let info_path = dir.join("scene_gt_info.json");
        if info_path.is_file() {
            let infos = read_scene_gt_info(&info_path)?;
            for (im_id, instances) in gt.iter_mut() {
                let Some(list) = infos.get(im_id) else {
                    continue;
                };
                if list.len() != instances.len() {
                    return Err(Error::invalid(
                        format!("{}[{im_id}]", info_path.display()),
                        format!(
                            "{} entries but scene_gt has {}",
                            list.len(),
                            instances.len()
                        ),
                    ));
                }
                for (inst, info) in instances.iter_mut().zip(list) {
                    inst.info = Some(*info);
                }
            }
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            scene_id,
            cameras,
            gt,
        })
    }

    /// Image ids with a camera, sorted.
    pub fn image_ids(&self) -> Vec<u32> {
        self.cameras.keys().copied().collect()
    }

    /// Camera of one image.
    pub fn camera(&self, im_id: u32) -> Result<&SceneCamera> {
        self.cameras
            .get(&im_id)
            .ok_or_else(|| Error::NotFound(format!("image {im_id} in {}", self.dir.display())))
    }

    /// Ground truth of one image (empty if none).
    pub fn gt_of(&self, im_id: u32) -> &[GtInstance] {
        self.gt.get(&im_id).map(Vec::as_slice).unwrap_or(&[])
    }

    /// Loads colour and depth of an image as a validated frame.
    pub fn load_frame(&self, im_id: u32) -> Result<RgbdFrame> {
        let cam = self.camera(im_id)?;
        let rgb_path = ["png", "jpg", "jpeg"]
            .iter()
            .map(|ext| self.dir.join(format!("rgb/{im_id:06}.{ext}")))
            .find(|p| p.is_file())
            .ok_or_else(|| {
                Error::NotFound(format!("rgb/{im_id:06}.png|jpg in {}", self.dir.display()))
            })?;
        let rgb = open_image(&rgb_path)?.into_rgb8();
        let depth_path = self.dir.join(format!("depth/{im_id:06}.png"));
        let depth = open_image(&depth_path)?.into_luma16();
        let depth_mm = DepthMm::from_raw_u16(
            depth.width(),
            depth.height(),
            depth.as_raw(),
            cam.depth_scale_mm,
        )?;
        RgbdFrame::new(rgb, depth_mm, cam.intrinsics)
    }

    /// Loads an image with its ground truth.
    pub fn load_view(&self, im_id: u32) -> Result<View> {
        Ok(View {
            scene_id: self.scene_id,
            im_id,
            frame: self.load_frame(im_id)?,
            gt: self.gt_of(im_id).to_vec(),
        })
    }

    /// Visible-part mask of instance `k` (`mask_visib/<im>_<k>.png`, non-zero = inside), if present.
    pub fn load_mask_visib(&self, im_id: u32, k: usize) -> Result<Option<image::GrayImage>> {
        self.load_mask("mask_visib", im_id, k)
    }

    /// Full-silhouette mask of instance `k` (`mask/<im>_<k>.png`), if present.
    pub fn load_mask_full(&self, im_id: u32, k: usize) -> Result<Option<image::GrayImage>> {
        self.load_mask("mask", im_id, k)
    }

    fn load_mask(&self, folder: &str, im_id: u32, k: usize) -> Result<Option<image::GrayImage>> {
        let path = self.dir.join(format!("{folder}/{im_id:06}_{k:06}.png"));
        if !path.is_file() {
            return Ok(None);
        }
        Ok(Some(open_image(&path)?.into_luma8()))
    }
}

fn open_image(path: &Path) -> Result<image::DynamicImage> {
    image::open(path).map_err(|e| match e {
        image::ImageError::IoError(io) => Error::NotFound(format!("{}: {io}", path.display())),
        other => Error::invalid(path.display().to_string(), other.to_string()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::ycbv_real_dev;

    #[test]
    fn reads_ycbv_real_dev() {
        let Some(root) = ycbv_real_dev() else { return };
        let ds = Dataset::open(&root).unwrap();
        assert!(ds.models().len() >= 10);
        let can = ds.model_info(1).unwrap();
        assert!((can.diameter_mm - 171.69).abs() < 0.1);
        assert!(!can.is_symmetric());
        assert!(ds.model_info(16).unwrap().is_symmetric());
        let scenes = ds.scene_ids("test").unwrap();
        assert_eq!(scenes, vec![0, 1, 2]);
        let scene = ds.scene("test", 0).unwrap();
        let ids = scene.image_ids();
        assert_eq!(ids.len(), 20);
        let view = scene.load_view(ids[0]).unwrap();
        assert_eq!((view.frame.width(), view.frame.height()), (640, 480));
        assert_eq!(
            view.gt.iter().map(|g| g.obj_id).collect::<Vec<_>>(),
            vec![8, 14, 21]
        );
        // No px_count_all in this set: visib_fract stays unknown.
        let info = view.gt[0].info.unwrap();
        assert_eq!(info.px_count_visib, Some(18265));
        assert_eq!(info.visib_fract, None);
        // The object centre projects inside its visible mask's box and has depth near t.z.
        let mask = scene.load_mask_visib(ids[0], 0).unwrap().unwrap();
        let t = view.gt[0].camera_from_object.translation.vector;
        let (u, v) = view.frame.intrinsics.project(&t.into()).unwrap();
        let [x, y, w, h] = info.bbox_visib.unwrap();
        assert!(u >= x as f64 && u <= (x + w) as f64 && v >= y as f64 && v <= (y + h) as f64);
        let inside = mask.pixels().filter(|p| p.0[0] > 0).count() as u64;
        assert!(inside.abs_diff(18265) < 200, "mask has {inside} pixels");
        let d = view.frame.depth_mm.at(u as u32, v as u32);
        assert!(
            d > 0.0 && (d - t.z).abs() < 150.0,
            "depth {d} vs t.z {}",
            t.z
        );
        let mesh = ds.load_model(8).unwrap();
        assert!(mesh.vertices_mm.len() > 1000 && !mesh.faces.is_empty());
        let (lo, hi) = mesh.bounds_mm().unwrap();
        // Longest box side <= diameter <= box diagonal.
        let (side, diagonal) = ((hi - lo).max() as f64, (hi - lo).norm() as f64);
        let d8 = ds.model_info(8).unwrap().diameter_mm;
        assert!(
            side <= d8 + 0.5 && d8 <= diagonal + 0.5,
            "{side} {diagonal} vs {d8}"
        );
    }
}
