use super::*;
use crate::geometry::synthetic::random_camera_from_object;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

const CENTRE: [f32; 3] = [0.02, 0.0, 0.05];
const RADIUS: f32 = 0.05;

fn k() -> Intrinsics {
    Intrinsics {
        fx: 150.0,
        fy: 150.0,
        cx: 80.0,
        cy: 60.0,
    }
}

/// Ray-casts a sphere in front of a wall at 1 m: (depth image, sphere points in camera).
fn render(camera_from_object: &Iso3) -> (DepthMm, Vec<Point3>) {
    let c = camera_from_object * Point3::from(CENTRE);
    let (w, h) = (160u32, 120u32);
    let mut data = vec![1000f32; (w * h) as usize];
    let mut pts = Vec::new();
    for v in 0..h {
        for u in 0..w {
            let d = Vec3::new(
                ((u as f64 - k().cx) / k().fx) as f32,
                ((v as f64 - k().cy) / k().fy) as f32,
                1.0,
            );
            // |t d - c|² = r²  →  t² d·d − 2 t d·c + c·c − r² = 0
            let (a, b, cc) = (
                d.dot(&d),
                -2.0 * d.dot(&c.coords),
                c.coords.dot(&c.coords) - RADIUS * RADIUS,
            );
            let disc = b * b - 4.0 * a * cc;
            if disc >= 0.0 {
                let t = (-b - disc.sqrt()) / (2.0 * a);
                let p = Point3::from(d * t);
                data[(v * w + u) as usize] = p.z * 1000.0;
                pts.push(p);
            }
        }
    }
    (
        DepthMm {
            width: w,
            height: h,
            data,
        },
        pts,
    )
}

#[test]
fn fuses_views_drops_contradicted_points_and_measures_diameter() {
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let poses: Vec<Iso3> = (0..5)
        .map(|_| random_camera_from_object(&mut rng))
        .collect();
    let rendered: Vec<(DepthMm, Vec<Point3>)> = poses.iter().map(render).collect();
    // View 0 also "segments" a floating blob 7 cm above the sphere's top.
    let mut pts0 = rendered[0].1.clone();
    let blob_centre = Point3::new(CENTRE[0], CENTRE[1], CENTRE[2] + RADIUS + 0.07);
    for i in 0..12 {
        let p_obj = blob_centre + Vec3::new((i % 4) as f32 * 0.003, (i / 4) as f32 * 0.003, 0.0);
        pts0.push(poses[0] * p_obj);
    }
    let views: Vec<PosedView> = (0..poses.len())
        .map(|i| PosedView {
            points_in_camera: if i == 0 { &pts0 } else { &rendered[i].1 },
            colors: None,
            object_from_camera: poses[i].inverse(),
            depth_mm: &rendered[i].0,
            intrinsics: k(),
            mask: None,
        })
        .collect();
    let fused = fuse_views(&views, &FusionParams::default()).unwrap();
    let blob_left = fused
        .cloud
        .points
        .iter()
        .filter(|p| (*p - blob_centre).norm() < 0.02)
        .count();
    assert_eq!(blob_left, 0, "the floating blob must be dropped");
    assert!(fused.dropped >= 1);
    let worst = fused
        .cloud
        .points
        .iter()
        .map(|p| ((p - Point3::from(CENTRE)).norm() - RADIUS).abs())
        .fold(0f32, f32::max);
    assert!(worst < 0.003, "surface error {worst}");
    // Normals face outward (toward the cameras that saw them).
    let normals = fused.cloud.normals.as_ref().unwrap();
    let outward = fused
        .cloud
        .points
        .iter()
        .zip(normals)
        .filter(|(p, n)| (*p - Point3::from(CENTRE)).normalize().dot(n) > 0.8)
        .count();
    assert!(outward as f64 > 0.95 * fused.cloud.len() as f64);
    assert!(fused.support.iter().any(|&s| s >= 2));
    let d = fused.diameter_m;
    assert!(d > 0.09 && d < 0.102, "diameter {d}");
}

#[test]
fn diameter_ignores_a_few_outliers() {
    let mut pts: Vec<Point3> = (0..2000)
        .map(|i| {
            let t = i as f32 * 2.399_963;
            let z = 1.0 - 2.0 * (i as f32 + 0.5) / 2000.0;
            let r = (1.0 - z * z).sqrt();
            Point3::new(r * t.cos() * 0.05, r * t.sin() * 0.05, z * 0.05)
        })
        .collect();
    let clean = robust_diameter(&pts).unwrap();
    pts.push(Point3::new(0.5, 0.0, 0.0));
    pts.push(Point3::new(0.0, -0.4, 0.0));
    let noisy = robust_diameter(&pts).unwrap();
    assert!((clean - 0.1).abs() < 0.004, "{clean}");
    assert!((noisy - clean).abs() < 0.002, "{noisy} vs {clean}");
    assert!(robust_diameter(&[]).is_err());
}

#[test]
fn bad_views_are_errors() {
    assert!(fuse_views(&[], &FusionParams::default()).is_err());
    let depth = DepthMm {
        width: 2,
        height: 2,
        data: vec![0.0; 3],
    };
    let pts = [Point3::new(0.0, 0.0, 0.5); 3];
    let v = PosedView {
        points_in_camera: &pts,
        colors: None,
        object_from_camera: Iso3::identity(),
        depth_mm: &depth,
        intrinsics: k(),
        mask: None,
    };
    let e = fuse_views(&[v], &FusionParams::default()).unwrap_err();
    assert!(e.to_string().contains("depth_mm"), "{e}");
}

#[test]
fn masked_views_do_not_support_what_they_left_out_of_their_target() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let poses: Vec<Iso3> = (0..10)
        .map(|_| random_camera_from_object(&mut rng))
        .collect();
    let rendered: Vec<(DepthMm, Vec<Point3>)> = poses.iter().map(render).collect();
    // The sphere's top cap stands for a neighbour: only views 0 and 1 put it in their target
    // segment; every view's depth still sees it.
    let in_cap = |p_obj: &Point3| p_obj.z > CENTRE[2] + 0.6 * RADIUS;
    let mut points: Vec<Vec<Point3>> = Vec::new();
    let mut masks: Vec<Vec<bool>> = Vec::new();
    for (i, (depth, pts)) in rendered.iter().enumerate() {
        let object_from_camera = poses[i].inverse();
        let mut mask = vec![false; depth.data.len()];
        let kept: Vec<Point3> = pts
            .iter()
            .copied()
            .filter(|p| i < 2 || !in_cap(&(object_from_camera * p)))
            .collect();
        for p in &kept {
            let (u, v) = k().project(p).unwrap();
            mask[v.round() as usize * depth.width as usize + u.round() as usize] = true;
        }
        points.push(kept);
        masks.push(mask);
    }
    let views = |with_masks: bool| -> Vec<PosedView<'_>> {
        (0..poses.len())
            .map(|i| PosedView {
                points_in_camera: &points[i],
                colors: None,
                object_from_camera: poses[i].inverse(),
                depth_mm: &rendered[i].0,
                intrinsics: k(),
                mask: with_masks.then_some(masks[i].as_slice()),
            })
            .collect()
    };
    let params = FusionParams::default();
    // Mean support of the points in (or outside) the cap.
    let support = |c: &CanonicalCloud, cap: bool| {
        let s: Vec<f64> = c
            .cloud
            .points
            .iter()
            .zip(&c.support)
            .filter(|(p, _)| in_cap(p) == cap)
            .map(|(_, &s)| s as f64)
            .collect();
        s.iter().sum::<f64>() / s.len().max(1) as f64
    };
    let without = fuse_views(&views(false), &params).unwrap();
    let with = fuse_views(&views(true), &params).unwrap();
    assert!(
        support(&with, true) < 0.5 * support(&without, true),
        "cap support {:.1} with masks, {:.1} without",
        support(&with, true),
        support(&without, true)
    );
    // The rest of the sphere keeps its support.
    assert!(support(&with, false) > 0.95 * support(&without, false));
    // A mask of the wrong size is an error naming it.
    let short = vec![true; 3];
    let mut bad = views(true);
    bad[3].mask = Some(&short);
    let e = fuse_views(&bad, &params).unwrap_err();
    assert!(e.to_string().contains("views[3].mask"), "{e}");
}

#[test]
fn views_much_larger_than_the_median_are_inconsistent() {
    // Five views see a 5 cm ball around the origin; two also take in a 30 cm plate.
    let ball: Vec<Point3> = (0..200)
        .map(|i| {
            let t = i as f32 * 2.399_963;
            let z = 1.0 - 2.0 * (i as f32 + 0.5) / 200.0;
            let r = (1.0 - z * z).sqrt();
            Point3::new(r * t.cos() * 0.05, r * t.sin() * 0.05, z * 0.05)
        })
        .collect();
    let mut merged = ball.clone();
    merged.extend((0..400).map(|i| {
        let a = i as f32 * 0.05;
        Point3::new(0.15 * a.cos(), 0.15 * a.sin(), -0.05)
    }));
    let views: Vec<Option<&[Point3]>> = vec![
        Some(&ball),
        Some(&merged),
        Some(&ball[..150]),
        None,
        Some(&ball),
        Some(&merged),
        Some(&ball[50..]),
    ];
    let ok = extent_consistent_views(&views).unwrap();
    assert_eq!(ok, vec![true, false, true, false, true, false, true]);
    // Too few targets to vote: all kept.
    assert_eq!(
        extent_consistent_views(&[Some(&merged), Some(&ball)]).unwrap(),
        vec![true, true]
    );
    let bad = [Point3::new(f32::NAN, 0.0, 0.0)];
    assert!(extent_consistent_views(&[Some(&bad)]).is_err());
}
