//! End-to-end tests of [`Sa6dEngine`] on the deterministic test scenes, with a hand-made
//! stand-in for the networks (coarse colour layout as the embedding, no keypoints).

use std::sync::Arc;

use image::RgbImage;

use crate::engine::contract::{
    CancelFlag, EstimateOptions, PoseEngine, Presence, ReferenceFrame, RegisterOptions,
};
use crate::engine::nets::{CropKeypoint, Networks};
use crate::engine::query::QueryConfig;
use crate::engine::sa6d::{pose_m_to_mm, pose_mm_to_m, EngineConfig, Sa6dEngine};
use crate::engine::testutil::{pose, scene};
use crate::engine::ObjectModel;
use crate::geometry::kabsch::pose_error;
use crate::Result;

/// 4×4 grid of mean colours, centred and normalised: rotation-sensitive like a CNN embedding.
struct ColourLayout;

impl Networks for ColourLayout {
    fn embedding_dim(&self) -> usize {
        48
    }
    fn descriptor_dim(&self) -> usize {
        4
    }
    fn embed(&self, crops: &[RgbImage]) -> Result<Vec<Vec<f32>>> {
        Ok(crops
            .iter()
            .map(|c| {
                let (w, h) = (c.width(), c.height());
                let mut v = [0f32; 48];
                for (x, y, p) in c.enumerate_pixels() {
                    let cell = ((y * 4 / h) * 4 + x * 4 / w) as usize;
                    for k in 0..3 {
                        v[cell * 3 + k] += p.0[k] as f32 / 255.0 - 0.5;
                    }
                }
                let n = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-6);
                v.iter().map(|x| x / n).collect()
            })
            .collect())
    }
    fn keypoints(&self, _crop: &RgbImage, _max: usize) -> Result<Vec<CropKeypoint>> {
        Ok(Vec::new())
    }
}

fn engine() -> Sa6dEngine {
    Sa6dEngine::new(Arc::new(ColourLayout), EngineConfig::default())
}

fn references() -> Vec<ReferenceFrame> {
    let mut out = Vec::new();
    for i in 0..6 {
        let a = i as f32 * 1.05;
        let p = pose(0.6 * a.cos(), 0.6 * a.sin(), 0.3 * a);
        let (frame, _) = scene(&p);
        out.push(ReferenceFrame::new(frame, pose_m_to_mm(&p)).unwrap());
    }
    out
}

#[test]
fn registers_round_trips_and_estimates() {
    let engine = engine();
    let cancel = CancelFlag::new();
    let refs = references();
    let (model, report) = engine
        .register(&refs, &RegisterOptions::default(), &cancel)
        .unwrap();
    assert!(report.canonical_points > 100, "{report:?}");
    // The test object is about 13–16 cm across; the geometric segmentor splits this sharply
    // coloured stand-in into parts, so the fused positive may be only a part of it.
    assert!(
        report.diameter_mm > 30.0 && report.diameter_mm < 250.0,
        "{report:?}"
    );
    let size = model.size();
    assert!(
        size.total_bytes > 0 && size.total_bytes < 40_000_000,
        "{size:?}"
    );

    let json = serde_json::to_string(&model).unwrap();
    let back: ObjectModel = serde_json::from_str(&json).unwrap();
    // JSON re-reads floats to the nearest value; the second trip must be exact and stable.
    assert_eq!(serde_json::to_string(&back).unwrap(), json);
    back.validate().unwrap();
    // The store persists models with postcard (not self-describing): it must decode too.
    let bytes = postcard::to_stdvec(&model).unwrap();
    let back: ObjectModel = postcard::from_bytes(&bytes).expect("postcard round trip");
    assert_eq!(postcard::to_stdvec(&back).unwrap(), bytes);

    let truth = pose(0.5, 0.2, 0.4);
    let (frame, _) = scene(&truth);
    let est = engine
        .estimate(&model, &frame, &EstimateOptions::default(), &cancel)
        .unwrap();
    assert_eq!(est.status, Presence::Found, "{est:?}");
    // The answer lies on the object (accuracy is tested per stage in rpm and initial_pose).
    let found = pose_mm_to_m(&est.camera_from_object.unwrap());
    let (_, t_m) = pose_error(&found, &truth);
    assert!(t_m < 0.15, "{t_m} m");
    let stages: Vec<&str> = est.stage_timings.iter().map(|s| s.stage).collect();
    assert_eq!(
        stages,
        ["segment", "rpm", "initial_pose", "refine", "polish"]
    );
    assert!(est.mask.is_some() && est.roi.is_some());

    // A known mask replaces segmentation; a wrong-sized one is an error naming the field.
    let (frame, object_mask) = scene(&truth);
    let given = engine
        .estimate_with_mask(
            &model,
            &frame,
            &object_mask,
            &EstimateOptions::default(),
            &cancel,
        )
        .unwrap();
    assert_eq!(given.status, Presence::Found, "{given:?}");
    let (_, t_m) = pose_error(&pose_mm_to_m(&given.camera_from_object.unwrap()), &truth);
    assert!(t_m < 0.15, "{t_m} m");
    let empty = vec![false; object_mask.len()];
    let none = engine
        .estimate_with_mask(&model, &frame, &empty, &EstimateOptions::default(), &cancel)
        .unwrap();
    assert_eq!(none.status, Presence::NotPresent);
    let err = engine
        .estimate_with_mask(
            &model,
            &frame,
            &object_mask[1..],
            &EstimateOptions::default(),
            &cancel,
        )
        .unwrap_err();
    assert!(err.to_string().contains("target_mask"), "{err}");

    // The geometry-only reference answers from global registration alone.
    let geometry = Sa6dEngine::new(
        Arc::new(ColourLayout),
        EngineConfig {
            query: QueryConfig {
                ablation: "geometry-only".parse().unwrap(),
                ..Default::default()
            },
            ..Default::default()
        },
    );
    let est = geometry
        .estimate_with_mask(
            &model,
            &frame,
            &object_mask,
            &EstimateOptions::default(),
            &cancel,
        )
        .unwrap();
    assert_eq!(est.status, Presence::Found, "{est:?}");

    cancel.cancel();
    assert!(engine
        .estimate(&model, &frame, &EstimateOptions::default(), &cancel)
        .is_err());
}

#[test]
fn bad_models_are_errors_not_panics() {
    let engine = engine();
    let cancel = CancelFlag::new();
    let (model, _) = engine
        .register(&references()[..3], &RegisterOptions::default(), &cancel)
        .unwrap();
    let mut broken = model.clone();
    broken.canonical.fpfh.pop();
    let (frame, _) = scene(&pose(0.1, 0.1, 0.1));
    assert!(engine
        .estimate(&broken, &frame, &EstimateOptions::default(), &cancel)
        .is_err());
    let mut old = model;
    old.version += 1;
    assert!(old.validate().is_err());
    assert!(engine
        .register(&[], &RegisterOptions::default(), &cancel)
        .is_err());
}
