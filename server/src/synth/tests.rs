//! End-to-end checks of the generator ("Done when" of the scene-generator issue): projected
//! ground truth lands in the rendered masks, rendered depth equals ray-cast depth of the posed
//! models, output bytes do not depend on the thread count, and the evaluation scores ground
//! truth 1.0 and known perturbations as computed by hand.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::dataset::csv::{read_results, write_results};
use crate::dataset::{Dataset, PoseEstimate};
use crate::eval::report::{mean_add_01d, per_object};
use crate::eval::{evaluate, EvalOptions};
use crate::math::{Iso3, Vec3};
use crate::synth::camera::{HEIGHT, WIDTH};
use crate::synth::render::ray_cast_depth;
use crate::synth::{generate, SynthConfig, World};

fn small_config(seed: u64, objects: usize) -> SynthConfig {
    SynthConfig {
        seed,
        objects, // drill, textured box, animal, can, ...
        refs: 2,
        tests: 2,
        distractors: 2,
        ..Default::default()
    }
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("sa6d-synth-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn gt_projects_into_full_masks_and_depth_matches_the_posed_models() {
    let cfg = small_config(11, 4);
    let world = World::build(&cfg).unwrap();
    let k = world.intrinsics;
    let (mut inside, mut total) = (0usize, 0usize);
    let (mut c_inside, mut c_total, mut depth_checked, mut worst) = (0usize, 0usize, 0usize, 0f32);
    for t in 0..world.targets {
        let (layout, cam) = world.test_frame(cfg.seed, t, 0);
        let view = world.render(&layout, &cam);
        for (pi, p) in layout.placements.iter().enumerate() {
            let camera_from_object = cam * p.world_from_object;
            let inst = &view.instances[pi];
            let full = |x: i64, y: i64| {
                x >= 0
                    && y >= 0
                    && x < WIDTH as i64
                    && y < HEIGHT as i64
                    && inst.mask_full.get_pixel(x as u32, y as u32).0[0] > 0
            };
            let model = &world.models[p.model];
            for part in &model.parts {
                // Vertices: many lie exactly on the silhouette, so a vertex counts as inside
                // when one of the 4 pixels whose centres surround it is in the mask.
                for v in &part.positions {
                    let Some((u, vv)) = k.project(&(camera_from_object * v)) else {
                        continue;
                    };
                    if u < 1.0 || vv < 1.0 || u >= WIDTH as f64 - 1.0 || vv >= HEIGHT as f64 - 1.0 {
                        continue;
                    }
                    total += 1;
                    let (x0, y0) = ((u - 0.5).floor() as i64, (vv - 0.5).floor() as i64);
                    if full(x0, y0) || full(x0 + 1, y0) || full(x0, y0 + 1) || full(x0 + 1, y0 + 1)
                    {
                        inside += 1;
                    }
                }
                // Triangle centroids: strictly the pixel that contains them; where the instance is
                // visible there, rendered depth = the ray-cast front surface of its posed parts.
                for f in part.faces.iter().step_by(3) {
                    let c = (part.positions[f[0] as usize].coords
                        + part.positions[f[1] as usize].coords
                        + part.positions[f[2] as usize].coords)
                        / 3.0;
                    let Some((u, vv)) =
                        k.project(&(camera_from_object * crate::math::Point3::from(c)))
                    else {
                        continue;
                    };
                    if u < 0.0 || vv < 0.0 || u >= WIDTH as f64 || vv >= HEIGHT as f64 {
                        continue;
                    }
                    c_total += 1;
                    let (x, y) = (u as u32, vv as u32);
                    if full(x as i64, y as i64) {
                        c_inside += 1;
                    }
                    if inst.mask_visib.get_pixel(x, y).0[0] == 0 || depth_checked > 1500 {
                        continue;
                    }
                    let z_ray = model
                        .parts
                        .iter()
                        .filter_map(|m| {
                            ray_cast_depth(
                                m,
                                &camera_from_object,
                                &k,
                                x as f64 + 0.5,
                                y as f64 + 0.5,
                            )
                        })
                        .fold(f32::INFINITY, f32::min);
                    let z = view.depth_mm[(y * WIDTH + x) as usize];
                    if z_ray.is_finite() {
                        worst = worst.max((z - z_ray).abs());
                        depth_checked += 1;
                    }
                }
            }
        }
    }
    let share = inside as f64 / total as f64;
    let c_share = c_inside as f64 / c_total as f64;
    assert!(
        total > 500 && c_total > 500,
        "{total} vertices, {c_total} centroids in view"
    );
    assert!(
        share > 0.95,
        "only {:.1} % of projected vertices inside the full masks",
        share * 100.0
    );
    assert!(
        c_share > 0.95,
        "only {:.1} % of projected centroids inside the full masks",
        c_share * 100.0
    );
    assert!(depth_checked > 300, "{depth_checked} depth checks");
    assert!(
        worst < 1.0,
        "rendered depth differs from the ray-cast model by {worst} mm"
    );
    eprintln!("vertices inside: {:.2} %, centroids inside: {:.2} %, worst depth error {worst:.4} mm over {depth_checked} pixels", share * 100.0, c_share * 100.0);
}

fn read_tree(root: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.insert(
                    p.strip_prefix(root).unwrap().to_path_buf(),
                    std::fs::read(&p).unwrap(),
                );
            }
        }
    }
    out
}

fn gt_estimates(ds: &Dataset, shift: impl Fn(f64) -> Vec3) -> Vec<PoseEstimate> {
    let mut out = Vec::new();
    for scene_id in ds.scene_ids("test").unwrap() {
        let scene = ds.scene("test", scene_id).unwrap();
        for (&im_id, gts) in &scene.gt {
            for g in gts {
                let d = ds.model_info(g.obj_id).unwrap().diameter_mm;
                let mut pose = g.camera_from_object;
                pose.translation.vector += shift(d);
                out.push(PoseEstimate {
                    scene_id,
                    im_id,
                    obj_id: g.obj_id,
                    score: 1.0,
                    camera_from_object: pose,
                    time_s: -1.0,
                });
            }
        }
    }
    out
}

#[test]
fn same_seed_same_bytes_whatever_the_thread_count_and_eval_scores_gt_as_one() {
    let cfg = small_config(5, 2);
    let (a, b) = (tmp("a"), tmp("b"));
    let run = |dir: &Path, threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| generate(&cfg, dir, &|_, _| {})).unwrap()
    };
    let summary = run(&a, 1);
    run(&b, 2);
    assert_eq!(summary.frames, 2 * (2 + 2));
    let (ta, tb) = (read_tree(&a), read_tree(&b));
    assert_eq!(ta.keys().collect::<Vec<_>>(), tb.keys().collect::<Vec<_>>());
    for (k, v) in &ta {
        assert!(
            v == &tb[k],
            "{} differs between 1 and 2 threads",
            k.display()
        );
    }
    assert!(ta
        .keys()
        .any(|k| k.ends_with("test/000001/mask/000000_000000.png")));

    // The written dataset reads back through the BOP reader with consistent statistics.
    let ds = Dataset::open(&a).unwrap();
    assert_eq!(ds.models().len(), 4);
    let scene = ds.scene("test", 1).unwrap();
    let view = scene.load_view(0).unwrap();
    let info = view.gt[0].info.unwrap();
    let mask = scene.load_mask_visib(0, 0).unwrap().unwrap();
    let count = mask.pixels().filter(|p| p.0[0] > 0).count() as u64;
    assert_eq!(Some(count), info.px_count_visib);
    let vf = info.visib_fract.unwrap();
    assert!((vf - summary.test_target_visib[0]).abs() < 1e-9);

    // Ground truth as the prediction scores 1.0, through a CSV round trip.
    let csv = a.join("gt.csv");
    write_results(&csv, &gt_estimates(&ds, |_| Vec3::zeros())).unwrap();
    let est = read_results(&csv).unwrap();
    let opts = EvalOptions::default();
    let res = evaluate(&ds, &est, &opts).unwrap();
    let targets = summary
        .test_target_visib
        .iter()
        .filter(|&&v| v >= 0.1)
        .count();
    assert_eq!(
        res.len(),
        targets,
        "one target per test frame with visib ≥ 0.1"
    );
    let (mean, n) = mean_add_01d(&per_object(&ds, &res));
    assert_eq!((mean, n), (1.0, targets));
    // A shift of 0.08 d: ADD = 0.08 d exactly → right at 0.1 d; 0.2 d → wrong at 0.1 d, right at 0.3 d.
    for (f, ok01, ok03) in [(0.08, true, true), (0.2, false, true), (0.35, false, false)] {
        let est = gt_estimates(&ds, |d| Vec3::new((f * d) as f32, 0.0, 0.0));
        for r in evaluate(&ds, &est, &opts).unwrap() {
            assert!(
                (r.error_mm / r.diameter_mm - f).abs() < 1e-3 || r.symmetric,
                "{}",
                r.error_mm
            );
            assert_eq!((r.correct(0.1), r.correct(0.3)), (ok01, ok03));
            assert!((r.trans_err_mm - f * r.diameter_mm).abs() < 1e-2);
        }
    }
    // No prediction at all: every target counts as wrong.
    let res = evaluate(&ds, &[], &opts).unwrap();
    assert_eq!(res.len(), targets);
    assert!(res.iter().all(|r| !r.correct(0.3)));
    // A rotation of 90° about the camera z through the object: ADD from the mesh by hand.
    let est: Vec<PoseEstimate> = gt_estimates(&ds, |_| Vec3::zeros())
        .into_iter()
        .map(|mut e| {
            let r = nalgebra::UnitQuaternion::from_axis_angle(
                &Vec3::z_axis(),
                std::f32::consts::FRAC_PI_2,
            );
            e.camera_from_object = Iso3::from_parts(
                e.camera_from_object.translation,
                r * e.camera_from_object.rotation,
            );
            e
        })
        .collect();
    let res = evaluate(&ds, &est, &opts).unwrap();
    for r in &res {
        assert!((r.rot_err_deg - 90.0).abs() < 1e-2);
        let mesh = ds.load_model(r.obj_id).unwrap();
        let gt = scene_gt(&ds, r.scene_id, r.im_id, r.gt_index);
        let rot =
            nalgebra::UnitQuaternion::from_axis_angle(&Vec3::z_axis(), std::f32::consts::FRAC_PI_2);
        // |R_z(90°) q − q| = √2 · (distance of q from the camera z axis through t).
        let by_hand: f64 = mesh
            .vertices_mm
            .iter()
            .map(|v| {
                let q = gt.rotation * v.coords;
                ((rot * q) - q).norm() as f64
            })
            .sum::<f64>()
            / mesh.vertices_mm.len() as f64;
        if !r.symmetric {
            assert!(
                (r.error_mm - by_hand).abs() < 1e-2 * by_hand,
                "{} vs {by_hand}",
                r.error_mm
            );
        }
    }
    std::fs::remove_dir_all(&a).ok();
    std::fs::remove_dir_all(&b).ok();
}

fn scene_gt(ds: &Dataset, scene_id: u32, im_id: u32, k: usize) -> Iso3 {
    ds.scene("test", scene_id).unwrap().gt_of(im_id)[k].camera_from_object
}

#[test]
fn ground_truth_scores_one_on_real_ycbv() {
    let Some(root) = crate::dataset::ycbv_real_dev() else {
        return;
    };
    let ds = Dataset::open(&root).unwrap();
    let est = gt_estimates(&ds, |_| Vec3::zeros());
    let opts = EvalOptions {
        max_model_points: 1000,
        ..Default::default()
    };
    let res = evaluate(&ds, &est, &opts).unwrap();
    assert_eq!(res.len(), est.len()); // no visib_fract in this set: every instance counts
    let (mean, _) = mean_add_01d(&per_object(&ds, &res));
    assert_eq!(mean, 1.0);
}
