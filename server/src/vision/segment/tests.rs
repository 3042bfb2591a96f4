//! Segmentor tests on generated depth scenes, plus a floor on the real ycbv-real-dev frames.

use super::*;
use crate::frame::DepthMm;
use crate::math::Intrinsics;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const W: u32 = 192;
const H: u32 = 144;

fn intrinsics() -> Intrinsics {
    Intrinsics {
        fx: 240.0,
        fy: 240.0,
        cx: W as f64 / 2.0,
        cy: H as f64 / 2.0,
    }
}

/// Builds a frame from per-pixel depth (mm) and colour closures, with seeded depth noise.
pub(super) fn frame_from(
    depth: impl Fn(u32, u32) -> f32,
    colour: impl Fn(u32, u32) -> [u8; 3],
    noise_mm: f32,
    seed: u64,
) -> RgbdFrame {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut d = Vec::with_capacity((W * H) as usize);
    let mut rgb = image::RgbImage::new(W, H);
    for v in 0..H {
        for u in 0..W {
            let z = depth(u, v);
            let n: f32 = rng.gen_range(-1.0..1.0) * noise_mm;
            d.push(if z > 0.0 { z + n } else { 0.0 });
            rgb.put_pixel(u, v, image::Rgb(colour(u, v)));
        }
    }
    let depth = DepthMm {
        width: W,
        height: H,
        data: d,
    };
    RgbdFrame::new(rgb, depth, intrinsics()).unwrap()
}

/// Depth of a table plane tilted away from the camera (the far edge at the top of the image).
pub(super) fn table_z(_u: u32, v: u32) -> f32 {
    // Rays through row v meet the plane 0.4·y + z = 1000 mm: z = 1000 / (1 + 0.4 (v − cy) / fy).
    1000.0 / (1.0 + 0.4 * (v as f32 - H as f32 / 2.0) / 240.0)
}

fn iou(seg: &Segmentation, truth: &[bool]) -> f64 {
    seg.best_iou(truth).unwrap().1
}

pub(super) fn region(x0: u32, x1: u32, y0: u32, y1: u32) -> Vec<bool> {
    (0..H)
        .flat_map(|v| (0..W).map(move |u| u >= x0 && u < x1 && v >= y0 && v < y1))
        .collect()
}

#[test]
fn removes_a_noisy_support_plane() {
    let f = frame_from(table_z, |_, _| [200, 200, 200], 1.5, 1);
    let seg = GeometricSegmentor::default().segment(&f).unwrap();
    let plane = seg.support_plane.expect("plane found");
    assert!(plane.offset_mm > 0.0, "normal faces the camera");
    let labelled = seg.labels.iter().filter(|&&l| l != NO_SEGMENT).count();
    assert!(
        labelled < (W * H) as usize / 50,
        "{labelled} pixels left on a bare table"
    );
}

#[test]
fn a_large_face_near_the_camera_is_not_taken_for_the_table() {
    // The bottom two thirds of the frame: a box top parallel to the table, 250 mm nearer the
    // camera; it has more pixels than the visible table. On the table beyond it, a block.
    let depth = |u: u32, v: u32| {
        if v >= 50 {
            750.0 / (1.0 + 0.4 * (v as f32 - H as f32 / 2.0) / 240.0)
        } else if (80..120).contains(&u) && (10..40).contains(&v) {
            950.0
        } else {
            table_z(u, v)
        }
    };
    let f = frame_from(depth, |_, _| [180, 170, 160], 1.0, 7);
    let block = region(80, 120, 10, 40);
    let seg = GeometricSegmentor::default().segment(&f).unwrap();
    let plane = seg.support_plane.expect("plane found");
    assert!(
        (plane.offset_mm - 1000.0 / 1.08).abs() < 30.0,
        "support plane {plane:?} is not the table"
    );
    assert!(
        iou(&seg, &block) > 0.8,
        "block IoU {:.3}",
        iou(&seg, &block)
    );
    // Counting inliers alone takes the box top, and everything behind it is gone.
    let inliers_only = GeometricSegmentor::new(SegmentorConfig {
        plane_behind_weight: 0.0,
        ..SegmentorConfig::default()
    });
    let seg = inliers_only.segment(&f).unwrap();
    assert!(iou(&seg, &block) < 0.1, "{:.3}", iou(&seg, &block));
}

#[test]
fn splits_two_touching_boxes_at_a_depth_step() {
    // Same colour, touching in the image: only the 60 mm depth step separates them.
    let depth = |u: u32, v: u32| {
        if (40..96).contains(&u) && (30..110).contains(&v) {
            800.0
        } else if (96..150).contains(&u) && (30..110).contains(&v) {
            860.0
        } else {
            table_z(u, v)
        }
    };
    let f = frame_from(depth, |_, _| [150, 120, 90], 1.0, 2);
    let seg = GeometricSegmentor::default().segment(&f).unwrap();
    let a = iou(&seg, &region(40, 96, 30, 110));
    let b = iou(&seg, &region(96, 150, 30, 110));
    assert!(a > 0.9 && b > 0.9, "IoUs {a:.3} {b:.3}");
    assert_ne!(
        seg.best_iou(&region(40, 96, 30, 110)).unwrap().0,
        seg.best_iou(&region(96, 150, 30, 110)).unwrap().0
    );
}

/// Two slanted faces meeting in a vertical crease, standing in front of the table.
fn wedge(concave: bool) -> impl Fn(u32, u32) -> f32 {
    move |u: u32, v: u32| {
        if (40..152).contains(&u) && (24..116).contains(&v) {
            let dx = (u as f32 - 96.0).abs();
            if concave {
                800.0 - dx * 4.0
            } else {
                650.0 + dx * 2.0
            }
        } else {
            table_z(u, v)
        }
    }
}

#[test]
fn splits_at_a_concave_crease_but_not_at_a_convex_edge() {
    let f = frame_from(wedge(true), |_, _| [90, 140, 90], 0.5, 3);
    let seg = GeometricSegmentor::default().segment(&f).unwrap();
    let left = iou(&seg, &region(40, 96, 24, 116));
    let right = iou(&seg, &region(96, 152, 24, 116));
    assert!(
        left > 0.8 && right > 0.8,
        "concave: IoUs {left:.3} {right:.3}"
    );

    let f = frame_from(wedge(false), |_, _| [90, 140, 90], 0.5, 3);
    let seg = GeometricSegmentor::default().segment(&f).unwrap();
    let whole = iou(&seg, &region(40, 152, 24, 116));
    assert!(whole > 0.85, "convex: IoU of the whole wedge {whole:.3}");
}

#[test]
fn fills_depth_holes_and_drops_flying_pixels() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let holes: Vec<bool> = (0..W * H).map(|_| rng.gen_bool(0.1)).collect();
    let depth = |u: u32, v: u32| {
        let i = (v * W + u) as usize;
        if (50..140).contains(&u) && (30..110).contains(&v) {
            if holes[i] {
                0.0
            } else {
                820.0
            }
        } else if (u * 7 + v * 13).is_multiple_of(97) {
            400.0 // isolated flying pixel far in front of everything
        } else {
            table_z(u, v)
        }
    };
    let f = frame_from(depth, |_, _| [60, 60, 200], 1.0, 5);
    let seg = GeometricSegmentor::default().segment(&f).unwrap();
    let box_iou = iou(&seg, &region(50, 140, 30, 110));
    assert!(box_iou > 0.93, "IoU with holes {box_iou:.3}");
    assert!(
        seg.segments.iter().all(|s| s.pixel_count >= 100),
        "flying pixels became segments: {:?}",
        seg.segments
            .iter()
            .map(|s| s.pixel_count)
            .collect::<Vec<_>>()
    );
}

#[test]
fn colour_edge_helps_split_flush_objects_with_a_small_step() {
    // A 12 mm step (below the 2 % geometric threshold at 820 mm) but a strong colour edge.
    let depth = |u: u32, v: u32| {
        if (40..96).contains(&u) && (30..110).contains(&v) {
            820.0
        } else if (96..150).contains(&u) && (30..110).contains(&v) {
            832.0
        } else {
            table_z(u, v)
        }
    };
    let colour = |u: u32, _v: u32| if u < 96 { [220, 30, 30] } else { [30, 30, 220] };
    let f = frame_from(depth, colour, 0.5, 6);
    // The two faces float 170 mm above the table at slightly different heights, which part
    // joining would read as one resting on the other; this test is about region growing.
    let cfg = SegmentorConfig {
        attach_min_share: 0.0,
        ..SegmentorConfig::default()
    };
    let seg = GeometricSegmentor::new(cfg).segment(&f).unwrap();
    let a = iou(&seg, &region(40, 96, 30, 110));
    let b = iou(&seg, &region(96, 150, 30, 110));
    assert!(a > 0.85 && b > 0.85, "IoUs {a:.3} {b:.3}");
}

#[test]
fn bad_inputs_are_errors() {
    let small = RgbdFrame::new(
        image::RgbImage::new(4, 4),
        DepthMm {
            width: 4,
            height: 4,
            data: vec![0.0; 16],
        },
        intrinsics(),
    )
    .unwrap();
    assert!(matches!(
        GeometricSegmentor::default().segment(&small),
        Err(Error::InvalidInput { .. })
    ));
    assert!(Segmentation::from_labels(4, 4, vec![0; 15], None, None).is_err());
    let seg = Segmentation::from_labels(4, 4, vec![0; 16], None, None).unwrap();
    assert!(seg.best_iou(&[true; 3]).is_err());
}

#[test]
fn a_blank_frame_has_no_segments() {
    let f = frame_from(|_, _| 0.0, |_, _| [0, 0, 0], 0.0, 8);
    let seg = GeometricSegmentor::default().segment(&f).unwrap();
    assert!(seg.segments.is_empty());
    assert!(seg.support_plane.is_none());
}

/// Reads frames of ycbv-real-dev directly (PNG + JSON); a stand-in until the dataset reader lands.
fn load_ycbv(dir: &std::path::Path, scene: &str, im: u32) -> (RgbdFrame, Vec<Vec<bool>>) {
    let s = dir.join("test").join(scene);
    let cams: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(s.join("scene_camera.json")).unwrap())
            .unwrap();
    let cam = &cams[im.to_string()];
    let k: Vec<f64> = cam["cam_K"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    let scale = cam["depth_scale"].as_f64().unwrap();
    let rgb = image::open(s.join(format!("rgb/{im:06}.png")))
        .unwrap()
        .to_rgb8();
    let d = image::open(s.join(format!("depth/{im:06}.png")))
        .unwrap()
        .to_luma16();
    let depth = DepthMm::from_raw_u16(d.width(), d.height(), d.as_raw(), scale).unwrap();
    let k9: [f64; 9] = k.try_into().unwrap();
    let frame = RgbdFrame::new(rgb, depth, Intrinsics::from_cam_k(&k9)).unwrap();
    let mut masks = Vec::new();
    for i in 0.. {
        let p = s.join(format!("mask_visib/{im:06}_{i:06}.png"));
        if !p.is_file() {
            break;
        }
        let m = image::open(p).unwrap().to_luma8();
        masks.push(m.as_raw().iter().map(|&v| v > 127).collect());
    }
    (frame, masks)
}

#[test]
fn real_frames_mean_best_iou_floor() {
    let Some(dir) = crate::dataset::ycbv_real_dev() else {
        return;
    };
    let seg = GeometricSegmentor::default();
    let mut ious = Vec::new();
    for scene in ["000000", "000001", "000002"] {
        for im in [1, 11] {
            let (f, masks) = load_ycbv(&dir, scene, im);
            let s = seg.segment(&f).unwrap();
            for m in &masks {
                ious.push(s.best_iou(m).unwrap().1);
            }
        }
    }
    let mean = ious.iter().sum::<f64>() / ious.len() as f64;
    // Measured 0.75 on these six frames; the floor leaves room for threshold changes.
    assert!(
        mean > 0.70,
        "mean best IoU {mean:.3} over {} objects",
        ious.len()
    );
}

#[test]
fn metric_area_does_not_depend_on_distance() {
    // The same 10×10 px square at 500 mm and a 5×5 px one at 1000 mm cover the same surface.
    let (w, h) = (32u32, 16u32);
    let labels: Vec<u32> = (0..w * h)
        .map(|i| {
            let (u, v) = (i % w, i / w);
            if u < 10 && v < 10 {
                1
            } else if (20..25).contains(&u) && v < 5 {
                2
            } else {
                0
            }
        })
        .collect();
    let depth: Vec<f32> = (0..w * h)
        .map(|i| if i % w < 16 { 500.0 } else { 1000.0 })
        .collect();
    let mut seg = Segmentation::from_labels(w, h, labels, Some(&depth), None).unwrap();
    assert_eq!(
        seg.segments[0].area_mm2, 0.0,
        "unknown before the camera is given"
    );
    let k =
        crate::math::Intrinsics::from_cam_k(&[500.0, 0.0, 16.0, 0.0, 500.0, 8.0, 0.0, 0.0, 1.0]);
    seg.set_metric_areas(&k);
    assert!(
        (seg.segments[0].area_mm2 - 100.0).abs() < 1e-3,
        "{:?}",
        seg.segments[0]
    );
    assert!(
        (seg.segments[1].area_mm2 - 100.0).abs() < 1e-3,
        "{:?}",
        seg.segments[1]
    );
}

#[test]
fn hollowness_tells_a_hollow_from_a_convex_and_a_flat_surface() {
    // Three bands side by side at 800 mm: the middle of the first lies 40 mm further away than
    // its ends (the inside of a cup), of the second 40 mm nearer (a can's outside), the third
    // is flat.
    let bands = [(10u32, 60u32, 40.0f32), (70, 120, -40.0), (130, 180, 0.0)];
    let band_of = |u: u32, v: u32| {
        (40..100).contains(&v).then_some(())?;
        bands.iter().position(|&(a, b, _)| (a..b).contains(&u))
    };
    let depth = |u: u32, v: u32| match band_of(u, v) {
        Some(k) => {
            let (a, b, sag) = bands[k];
            let t = 2.0 * (u as f32 - a as f32) / (b - a - 1) as f32 - 1.0;
            800.0 + sag * (1.0 - t * t)
        }
        None => table_z(u, v),
    };
    let f = frame_from(depth, |_, _| [150, 150, 150], 0.5, 11);
    let half = grow::HalfRes::from_frame(&f);
    let labels: Vec<u32> = (0..half.w * half.h)
        .map(|i| {
            let (x, y) = ((2 * (i % half.w)) as u32, (2 * (i / half.w)) as u32);
            band_of(x, y).map_or(0, |k| k as u32 + 1)
        })
        .collect();
    let h = join::hollowness(&half, &labels, 3);
    assert!(h[0].is_nan(), "label 0 has no rows: {}", h[0]);
    assert!(h[1] > 0.15, "hollow band {:.3}", h[1]);
    assert!(h[2] < -0.15, "convex band {:.3}", h[2]);
    assert!(h[3].abs() < 0.03, "flat band {:.3}", h[3]);
}

#[test]
fn real_mug_inside_joins_its_outside_only_with_enclosure_joining() {
    let Some(dir) = crate::dataset::ycbv_real_dev() else {
        return;
    };
    // Scene 000000 holds objects 8, 14 (the mug) and 21 (a red brick in front of the mug).
    let (f, masks) = load_ycbv(&dir, "000000", 1);
    let on = GeometricSegmentor::default().segment(&f).unwrap();
    let off = GeometricSegmentor::new(SegmentorConfig {
        enclose_min_share: 0.0,
        ..SegmentorConfig::default()
    })
    .segment(&f)
    .unwrap();
    let (mug_on, mug_off) = (iou(&on, &masks[1]), iou(&off, &masks[1]));
    assert!(
        mug_off < 0.6,
        "mug already whole without the rule: {mug_off:.3}"
    );
    assert!(mug_on > 0.8, "mug inside not joined: {mug_on:.3}");
    // The mug's outside must not be joined to the brick in front of it.
    assert!(
        iou(&on, &masks[2]) > 0.8,
        "brick {:.3}",
        iou(&on, &masks[2])
    );
}
