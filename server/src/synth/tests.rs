//! End-to-end checks of the generator ("Done when" of the scene-generator issue): projected
//! ground truth lands in the rendered masks, rendered depth equals ray-cast depth of the posed
//! models, output bytes do not depend on the thread count, and the evaluation scores ground
//! truth 1.0 and known perturbations as computed by hand; test sequences move their camera
//! smoothly over one static layout, and `removed` takes the target out of the middle third.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::dataset::csv::{read_results, write_results};
use crate::dataset::{Dataset, PoseEstimate};
use crate::eval::report::{mean_add_01d, per_object};
use crate::eval::{evaluate, EvalOptions};
use crate::math::{Iso3, Point3, Vec3};
use crate::synth::camera::{eye_in_world, HEIGHT, WIDTH};
use crate::synth::render::ray_cast_depth;
use crate::synth::scene::Layout;
use crate::synth::sequence::removed_frames;
use crate::synth::{generate, Sequence, SynthConfig, World};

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

/// A digest of every file under `root`: relative path, length and bytes, in path order.
fn tree_digest(root: &Path) -> String {
    use sha2::{Digest, Sha256};
    let mut h = Sha256::new();
    for (path, bytes) in read_tree(root) {
        h.update(path.to_string_lossy().as_bytes());
        h.update([0u8]);
        h.update((bytes.len() as u64).to_le_bytes());
        h.update(&bytes);
    }
    format!("{:x}", h.finalize())
}

/// The bytes of a dataset without `--sequence` are pinned (on the platform whose libm they were
/// taken on), so sequence work cannot change the default output.
#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
#[test]
fn output_without_sequence_is_unchanged() {
    let dir = tmp("pinned");
    generate(&small_config(5, 2), &dir, &|_, _| {}).unwrap();
    assert_eq!(tree_digest(&dir), PINNED_DIGEST);
    std::fs::remove_dir_all(&dir).ok();
}

const PINNED_DIGEST: &str = "f941092e00d921addc5094cc7bffe519d43a54b920c3ec2942cc106760608d7e";

#[test]
fn sequence_cameras_move_smoothly_around_a_target_in_view() {
    let cfg = small_config(7, 2);
    let world = World::build(&cfg).unwrap();
    let k = world.intrinsics;
    for t in 0..world.targets {
        let frames = world.sequence(cfg.seed, t, 30, Sequence::Static);
        assert_eq!(frames.len(), 30);
        let target_in_world = frames[0].0.placements[0].world_from_object * Point3::origin();
        for (i, pair) in frames.windows(2).enumerate() {
            let (a, b) = (&pair[0].1, &pair[1].1);
            let step_mm = (eye_in_world(a) - eye_in_world(b)).norm();
            let step_deg = a.rotation.angle_to(&b.rotation).to_degrees();
            assert!(
                (2.0..30.0).contains(&step_mm),
                "target {t} frame {i}: step {step_mm} mm"
            );
            assert!(step_deg < 5.0, "target {t} frame {i}: turn {step_deg}°");
        }
        for (i, (_, cam)) in frames.iter().enumerate() {
            let (u, v) = k.project(&(cam * target_in_world)).expect("in front");
            assert!(
                (0.0..WIDTH as f64).contains(&u) && (0.0..HEIGHT as f64).contains(&v),
                "target {t} frame {i} projects to ({u}, {v})"
            );
        }
    }
}

#[test]
fn a_sequence_keeps_one_layout_and_removed_takes_only_the_target_away() {
    let cfg = small_config(7, 2);
    let world = World::build(&cfg).unwrap();
    let poses = |l: &Layout| -> Vec<(usize, Iso3)> {
        l.placements
            .iter()
            .map(|p| (p.model, p.world_from_object))
            .collect()
    };
    for t in 0..world.targets {
        let drawn = poses(&world.test_frame(cfg.seed, t, 0).0);
        let still = world.sequence(cfg.seed, t, 12, Sequence::Static);
        assert!(still.iter().all(|(l, _)| poses(l) == drawn));
        let removed = world.sequence(cfg.seed, t, 12, Sequence::Removed);
        for (i, ((l, cam), (_, still_cam))) in removed.iter().zip(&still).enumerate() {
            assert_eq!(cam, still_cam, "frame {i}: same camera path");
            let expected = if (4..8).contains(&i) {
                &drawn[1..]
            } else {
                &drawn[..]
            };
            assert_eq!(poses(l), expected, "target {t} frame {i}");
        }
    }
    assert_eq!(removed_frames(30), 10..20);
    assert_eq!(removed_frames(31), 10..20);
    assert_eq!(removed_frames(3), 1..2);
}

#[test]
fn a_removed_sequence_drops_the_target_from_the_middle_third_of_the_ground_truth() {
    let cfg = SynthConfig {
        seed: 3,
        objects: 1,
        refs: 4,
        tests: 6,
        distractors: 3,
        sequence: Some(Sequence::Removed),
        ..Default::default()
    };
    let dir = tmp("removed");
    let summary = generate(&cfg, &dir, &|_, _| {}).unwrap();
    assert_eq!(summary.test_target_visib.len(), 4);
    let ds = Dataset::open(&dir).unwrap();
    let scene = ds.scene("test", 1).unwrap();
    assert_eq!(scene.image_ids(), (0..6).collect::<Vec<u32>>());
    let world_poses = |im: u32| -> Vec<(u32, Iso3)> {
        let world_from_camera = scene
            .camera(im)
            .unwrap()
            .camera_from_world
            .unwrap()
            .inverse();
        scene
            .gt_of(im)
            .iter()
            .map(|g| (g.obj_id, world_from_camera * g.camera_from_object))
            .collect()
    };
    let first = world_poses(0);
    assert_eq!(first[0].0, 1);
    for im in 0..6u32 {
        let gts = scene.gt_of(im);
        let absent = (2..4).contains(&im);
        assert_eq!(gts.iter().any(|g| g.obj_id == 1), !absent, "frame {im}");
        let expected = if absent { &first[1..] } else { &first[..] };
        let got = world_poses(im);
        assert_eq!(got.len(), expected.len(), "frame {im}");
        for ((id, pose), (want_id, want)) in got.iter().zip(expected) {
            assert_eq!(id, want_id);
            assert!((pose.translation.vector - want.translation.vector).norm() < 1e-2);
        }
        // One mask per listed instance, none beyond.
        let n = gts.len();
        assert!(scene.load_mask_visib(im, n - 1).unwrap().is_some());
        assert!(scene.load_mask_visib(im, n).unwrap().is_none());
    }
    let targets: Vec<serde_json::Value> = serde_json::from_str(
        &std::fs::read_to_string(dir.join("test_targets_bop19.json")).unwrap(),
    )
    .unwrap();
    let ims: Vec<u64> = targets
        .iter()
        .map(|v| v["im_id"].as_u64().unwrap())
        .collect();
    assert_eq!(ims, vec![0, 1, 4, 5]);

    // Evaluation: an answer in a frame without the target is ignored, the rest score as usual.
    let mut est = gt_estimates(&ds, |_| Vec3::zeros());
    let mut stray = est[0].clone();
    stray.im_id = 2;
    est.push(stray);
    let res = evaluate(&ds, &est, &EvalOptions::default()).unwrap();
    assert!(res.iter().all(|r| !(2..4).contains(&r.im_id)));
    let visible = summary
        .test_target_visib
        .iter()
        .filter(|&&v| v >= 0.1)
        .count();
    assert_eq!(res.len(), visible);
    assert!(res.iter().all(|r| r.correct(0.1)));
    std::fs::remove_dir_all(&dir).ok();
}
