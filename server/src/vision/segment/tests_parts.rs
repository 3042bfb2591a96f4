//! Part joining on ray-cast box scenes: a compound object (an arm fixed to the front of a post)
//! becomes one segment, while a box set on the flat top of another stays separate.

use super::*;
use crate::frame::DepthMm;
use crate::math::Intrinsics;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const W: u32 = 240;
const H: u32 = 180;
const F: f64 = 260.0;

/// A box in table coordinates (mm): x along the image rows, y away from the camera, z up.
struct Cuboid {
    min: [f32; 3],
    max: [f32; 3],
    colour: [u8; 3],
}

/// Table frame in camera coordinates: origin 600 mm ahead, tilted 45° (an oblique view).
fn table_axes() -> ([f32; 3], [[f32; 3]; 3]) {
    let s = std::f32::consts::FRAC_1_SQRT_2;
    let origin = [0.0, 60.0, 600.0];
    // x right; y away from the camera along the table; z up (towards the camera's side).
    (origin, [[1.0, 0.0, 0.0], [0.0, -s, s], [0.0, -s, -s]])
}

fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// Ray-casts the table (grey) and the boxes; returns the frame and each box's visible mask.
fn render(boxes: &[Cuboid]) -> (RgbdFrame, Vec<Vec<bool>>) {
    let (o, axes) = table_axes();
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut depth = vec![0f32; (W * H) as usize];
    let mut rgb = image::RgbImage::new(W, H);
    let mut masks = vec![vec![false; (W * H) as usize]; boxes.len()];
    for v in 0..H {
        for u in 0..W {
            let d = [
                (u as f32 - W as f32 / 2.0) / F as f32,
                (v as f32 - H as f32 / 2.0) / F as f32,
                1.0,
            ];
            // Ray origin (camera centre) and direction in table coordinates.
            let ro = axes.map(|a| -dot(a, o));
            let rd = axes.map(|a| dot(a, d));
            let mut best = (f32::INFINITY, [150u8, 150, 150], None);
            if rd[2] < 0.0 {
                best.0 = -ro[2] / rd[2];
            }
            for (k, b) in boxes.iter().enumerate() {
                let (mut t0, mut t1) = (0f32, f32::INFINITY);
                for a in 0..3 {
                    let (p, q) = ((b.min[a] - ro[a]) / rd[a], (b.max[a] - ro[a]) / rd[a]);
                    t0 = t0.max(p.min(q));
                    t1 = t1.min(p.max(q));
                }
                if t0 <= t1 && t0 < best.0 {
                    best = (t0, b.colour, Some(k));
                }
            }
            let i = (v * W + u) as usize;
            if best.0.is_finite() {
                depth[i] = best.0 + rng.gen_range(-0.5..0.5);
            }
            if let Some(k) = best.2 {
                masks[k][i] = true;
            }
            rgb.put_pixel(u, v, image::Rgb(best.1));
        }
    }
    let k = Intrinsics {
        fx: F,
        fy: F,
        cx: W as f64 / 2.0,
        cy: H as f64 / 2.0,
    };
    let depth = DepthMm {
        width: W,
        height: H,
        data: depth,
    };
    (RgbdFrame::new(rgb, depth, k).unwrap(), masks)
}

fn union(a: &[bool], b: &[bool]) -> Vec<bool> {
    a.iter().zip(b).map(|(x, y)| *x || *y).collect()
}

#[test]
fn joins_an_arm_fixed_to_the_front_of_a_post() {
    let (frame, masks) = render(&[
        Cuboid {
            min: [-40.0, -25.0, 0.0],
            max: [40.0, 25.0, 220.0],
            colour: [30, 30, 30],
        },
        // Sticks out of the post's front face towards the camera: a concave crease between its
        // top and the post above it.
        Cuboid {
            min: [-12.0, -110.0, 120.0],
            max: [12.0, -25.0, 150.0],
            colour: [40, 160, 60],
        },
    ]);
    let whole = union(&masks[0], &masks[1]);
    let seg = GeometricSegmentor::default().segment(&frame).unwrap();
    let joined = seg.best_iou(&whole).unwrap().1;
    assert!(joined > 0.8, "post + arm best IoU {joined:.3}");
    let (post, arm) = (
        seg.best_iou(&masks[0]).unwrap().0,
        seg.best_iou(&masks[1]).unwrap().0,
    );
    assert_eq!(post, arm, "post and arm in one segment");

    let off = SegmentorConfig {
        attach_min_share: 0.0,
        ..SegmentorConfig::default()
    };
    let seg = GeometricSegmentor::new(off).segment(&frame).unwrap();
    let (post, arm) = (
        seg.best_iou(&masks[0]).unwrap().0,
        seg.best_iou(&masks[1]).unwrap().0,
    );
    assert_ne!(
        post, arm,
        "without joining the crease keeps the parts apart"
    );
}

#[test]
fn the_support_band_gives_an_objects_lowest_centimetre_back() {
    // A low box lying on the table, seen with a thick plane band (15 mm, as for a noisier
    // sensor): its front face's lowest 15 mm go with the table unless the band is re-claimed.
    let (frame, masks) = render(&[Cuboid {
        min: [-70.0, -30.0, 0.0],
        max: [70.0, 30.0, 40.0],
        colour: [60, 90, 200],
    }]);
    let run = |cos: f32| {
        let cfg = SegmentorConfig {
            plane_min_dist_mm: 15.0,
            band_reclaim_cos: cos,
            ..SegmentorConfig::default()
        };
        let seg = GeometricSegmentor::new(cfg).segment(&frame).unwrap();
        let (id, iou) = seg.best_iou(&masks[0]).unwrap();
        let px = seg.segments[id as usize - 1].pixel_count as f64;
        (iou, px / masks[0].iter().filter(|&&m| m).count() as f64)
    };
    let (off, off_ratio) = run(0.0);
    let (on, ratio) = run(0.7);
    assert!(on > off + 0.03, "band re-claimed: IoU {off:.3} -> {on:.3}");
    // The table itself faces along the plane normal: it is not taken wholesale.
    assert!(
        ratio < 1.1 && ratio > off_ratio,
        "segment / mask pixels {off_ratio:.3} -> {ratio:.3}"
    );
}

#[test]
fn band_pixels_count_for_the_mask_but_not_for_the_cloud() {
    // The same low box: with re-claim on, the segment's mask reaches down to the table, while
    // its geometry mask (what clouds are built from) keeps only points above the band.
    let (frame, masks) = render(&[Cuboid {
        min: [-70.0, -30.0, 0.0],
        max: [70.0, 30.0, 40.0],
        colour: [60, 90, 200],
    }]);
    let segment = |cos: f32| {
        let cfg = SegmentorConfig {
            plane_min_dist_mm: 15.0,
            band_reclaim_cos: cos,
            ..SegmentorConfig::default()
        };
        GeometricSegmentor::new(cfg).segment(&frame).unwrap()
    };
    let (off, on) = (segment(0.0), segment(0.7));
    assert!(off.band_px.is_empty(), "re-claim off flags no pixel");
    let id = on.best_iou(&masks[0]).unwrap().0;
    let (full, geometry) = (on.mask(id), on.geometry_mask(id));
    let count = |m: &[bool]| m.iter().filter(|&&b| b).count();
    let flagged = (0..full.len())
        .filter(|&i| full[i] && on.is_band_px(i))
        .count();
    assert!(flagged > 100, "only {flagged} band pixels in the segment");
    assert_eq!(count(&geometry), count(&full) - flagged);
    // Heights above the true table (mm) of the points each mask lifts.
    let (o, axes) = table_axes();
    let heights = |m: &[bool]| -> Vec<f32> {
        let cloud = crate::geometry::cloud::from_rgbd(&frame, Some(m)).unwrap();
        cloud
            .points
            .iter()
            .map(|p| {
                let p = [p.x, p.y, p.z].map(|c| c * 1000.0);
                dot([p[0] - o[0], p[1] - o[1], p[2] - o[2]], axes[2])
            })
            .collect()
    };
    let low = |hs: &[f32]| hs.iter().filter(|&&h| h < 8.0).count();
    let (h_full, h_geometry) = (heights(&full), heights(&geometry));
    assert!(
        low(&h_full) > 50,
        "the mask reaches the band: {}",
        low(&h_full)
    );
    assert!(
        low(&h_geometry) * 20 < low(&h_full),
        "band points left in the cloud: {} of {}",
        low(&h_geometry),
        low(&h_full)
    );
    // Without the band, the geometry is what re-claim off segments (to a few boundary pixels).
    let id_off = off.best_iou(&masks[0]).unwrap().0;
    let (n_off, n_geo) = (count(&off.mask(id_off)) as f64, count(&geometry) as f64);
    assert!(
        (n_geo / n_off - 1.0).abs() < 0.05,
        "geometry mask {n_geo} px vs re-claim off {n_off} px"
    );
}

#[test]
fn band_flags_must_match_the_labels() {
    let seg = Segmentation::from_labels(4, 2, vec![1, 1, 0, 0, 1, 1, 0, 0], None, None).unwrap();
    let err = seg.clone().with_band_px(vec![true; 3]).unwrap_err();
    assert!(err.to_string().contains("band_px"), "{err}");
    let mut band = vec![false; 8];
    band[4] = true;
    let seg = seg.with_band_px(band).unwrap();
    assert_eq!(seg.mask(1).iter().filter(|&&b| b).count(), 4);
    assert_eq!(
        seg.geometry_mask(1),
        vec![true, true, false, false, false, true, false, false]
    );
    // A mask of another size is not this segmentation's: it passes unchanged.
    assert_eq!(seg.without_band(&[true; 3]), vec![true; 3]);
    // Serialised without flags (an older file), a segmentation has none.
    let mut json = serde_json::to_value(&seg).unwrap();
    json.as_object_mut().unwrap().remove("band_px");
    let old: Segmentation = serde_json::from_value(json).unwrap();
    assert!(old.band_px.is_empty() && !old.is_band_px(4));
}
