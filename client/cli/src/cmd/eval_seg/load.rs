//! Frames for `eval-seg` through the `dataset` BOP reader, with visible masks decoded to booleans.

use anyhow::{bail, Context, Result};
use sa6d::dataset::{Dataset, Scene};
use sa6d::frame::RgbdFrame;
use sa6d::math::Iso3;
use std::collections::BTreeMap;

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

/// One split of a dataset with its scenes opened once.
pub struct Split {
    scenes: BTreeMap<u32, Scene>,
}

impl Split {
    /// Opens every scene of `split`.
    pub fn open(ds: &Dataset, split: &str) -> Result<Self> {
        let mut scenes = BTreeMap::new();
        for id in ds.scene_ids(split)? {
            scenes.insert(id, ds.scene(split, id)?);
        }
        Ok(Self { scenes })
    }

    /// `(scene_id, im_id)` of every frame, sorted.
    pub fn frames(&self) -> Vec<(u32, u32)> {
        self.scenes
            .iter()
            .flat_map(|(&s, sc)| sc.image_ids().into_iter().map(move |i| (s, i)))
            .collect()
    }

    /// Loads one frame with its GT and visible masks.
    pub fn load(&self, scene_id: u32, im_id: u32) -> Result<GtFrame> {
        let scene = self
            .scenes
            .get(&scene_id)
            .with_context(|| format!("no scene {scene_id}"))?;
        let view = scene.load_view(im_id)?;
        let (w, h) = (view.frame.width(), view.frame.height());
        let mut gt = Vec::new();
        for (k, g) in view.gt.iter().enumerate() {
            let Some(mask) = scene.load_mask_visib(im_id, k)? else {
                bail!("scene {scene_id} image {im_id}: no mask_visib for instance {k}");
            };
            if mask.dimensions() != (w, h) {
                bail!("scene {scene_id} image {im_id}: mask {k} has the wrong size");
            }
            gt.push(GtInstance {
                obj_id: g.obj_id,
                camera_from_object: g.camera_from_object,
                visib_fract: g.info.as_ref().and_then(|i| i.visib_fract),
                mask_visib: mask.as_raw().iter().map(|&v| v > 0).collect(),
            });
        }
        Ok(GtFrame {
            scene_id,
            im_id,
            frame: view.frame,
            gt,
        })
    }
}
