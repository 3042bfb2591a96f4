//! Deterministic test scenes for the engine's unit tests: the geometry module's drill-like object
//! rendered into a 320×240 RGB-D frame in front of a wall, with its exact mask.

use image::{Rgb, RgbImage};

use crate::engine::model::CanonicalCloud;
use crate::engine::score::render_depth;
use crate::frame::{DepthMm, RgbdFrame};
use crate::geometry::pipeline::{downsample_with_normals, with_features, NormalHint};
use crate::geometry::synthetic::object_model;
use crate::math::{Intrinsics, Iso3, Vec3};

/// Intrinsics of the test frames.
pub fn intrinsics() -> Intrinsics {
    Intrinsics {
        fx: 300.0,
        fy: 300.0,
        cx: 159.5,
        cy: 119.5,
    }
}

/// A frame of the object at `camera_from_object` (metres) before a wall at 0.9 m; the object's
/// colour varies with the object-frame height so that it has some appearance. Returns the frame
/// and the object's visible mask.
pub fn scene(camera_from_object: &Iso3) -> (RgbdFrame, Vec<bool>) {
    let model = object_model(120_000, 5);
    let k = intrinsics();
    let r = render_depth(
        &model.points,
        model.normals.as_deref(),
        camera_from_object,
        &k,
        (320, 240),
        1,
        0.002,
    );
    let mask: Vec<bool> = r.depth_m.iter().map(|&d| d > 0.0 && d < 0.9).collect();
    let data: Vec<f32> = r
        .depth_m
        .iter()
        .zip(&mask)
        .map(|(&d, &m)| if m { d * 1e3 } else { 900.0 })
        .collect();
    let rgb = RgbImage::from_fn(320, 240, |u, v| {
        if mask[(v * 320 + u) as usize] {
            Rgb([200, ((u * 7) % 255) as u8, ((v * 5) % 255) as u8])
        } else {
            Rgb([40, 60, 40])
        }
    });
    let depth = DepthMm {
        width: 320,
        height: 240,
        data,
    };
    (RgbdFrame::new(rgb, depth, k).unwrap(), mask)
}

/// The canonical cloud of the test object at `voxel_m`, with FPFH for that voxel.
pub fn canonical(voxel_m: f32) -> CanonicalCloud {
    let params = crate::engine::rpm::registration_params(0.15, 0);
    assert!(
        (params.voxel_m - voxel_m).abs() < 1e-6,
        "use the registration voxel"
    );
    let model = object_model(40_000, 9);
    let (down, tree) =
        downsample_with_normals(&model, NormalHint::Existing, &params, "model").unwrap();
    let prepared = with_features(down, tree, &params).unwrap();
    let n = prepared.cloud.points.len();
    CanonicalCloud {
        points_in_object: prepared.cloud.points.clone(),
        normals_in_object: prepared.cloud.normals.clone().unwrap(),
        colors: vec![[128, 128, 128]; n],
        fpfh: prepared.features.iter().flatten().copied().collect(),
        voxel_m,
    }
}

/// A viewpoint of the test object, 0.5 m away.
pub fn pose(rx: f32, ry: f32, rz: f32) -> Iso3 {
    Iso3::new(Vec3::new(0.01, -0.01, 0.5), Vec3::new(rx, ry, rz))
}

/// A three-point placeholder canonical cloud, for model fixtures whose tests never look at
/// the geometry (retrieval, selection).
pub fn placeholder_canonical() -> CanonicalCloud {
    CanonicalCloud {
        points_in_object: vec![crate::math::Point3::origin(); 3],
        normals_in_object: vec![Vec3::z(); 3],
        colors: vec![[0; 3]; 3],
        fpfh: vec![],
        voxel_m: 0.005,
    }
}

/// A small but real (frozen) adapted state, for tests that need a model but no identification.
pub fn frozen_state() -> crate::vision::AdaptedState {
    use crate::vision::features::{FeatureGrid, SegmentCells};
    let grid = FeatureGrid::new(2, 1, 8, 2, vec![1.0, 0.0, 0.0, 1.0]).unwrap();
    let segments = vec![
        SegmentCells {
            segment_id: 1,
            cells: vec![(0, 1.0)],
            area_mm2: 0.0,
        },
        SegmentCells {
            segment_id: 2,
            cells: vec![(1, 1.0)],
            area_mm2: 0.0,
        },
    ];
    let r = crate::vision::Reference {
        features: grid,
        segments,
        positive: Some(0),
        centre_gap_mm: None,
    };
    crate::vision::adapt::frozen(&[r.clone(), r]).unwrap()
}
