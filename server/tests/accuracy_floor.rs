//! Accuracy regression guard: the whole pipeline (real ONNX models, the default engine settings)
//! on a tiny generated set must keep its mean ADD-0.1d above a floor, so that a change that
//! breaks segmentation, identification or pose cannot land with every unit test green.
//!
//! The set is generated here (seeded, deterministic renderer; the engine is deterministic too),
//! so the figure repeats exactly on any machine; the floor sits a few points under it.
//! Skips without the set-up cache; fails instead with `SA6D_REQUIRE_MODELS=1`.

use std::sync::Arc;

use sa6d::dataset::{Dataset, PoseEstimate};
use sa6d::engine::contract::{
    CancelFlag, EstimateOptions, PoseEngine, Presence, ReferenceFrame, RegisterOptions,
};
use sa6d::engine::{EngineConfig, Sa6dEngine};
use sa6d::eval::report::{mean_add_01d, mean_line, per_object};
use sa6d::eval::{evaluate, EvalOptions};
use sa6d::infer::{InferConfig, Inference, SETUP_COMMAND};
use sa6d::synth::{generate, SynthConfig};

/// Seed of the generated set (any fixed value; it is not used for tuning).
const SEED: u64 = 41;
/// Target objects, references and test frames per object: small enough for the dev profile.
const OBJECTS: usize = 4;
const REFS: usize = 20;
const TESTS: usize = 8;
/// Mean ADD-0.1d the set must keep: 0.750 today (24 of 32 targets), with two targets of slack.
const FLOOR: f64 = 0.68;

#[test]
fn mean_add_01d_stays_above_the_floor_on_a_tiny_generated_set() {
    let config = InferConfig::default();
    let needed = [
        config.onnxruntime_library(),
        config.xfeat_model(),
        config.efficientnet_model(),
    ];
    if let Some(missing) = needed.iter().find(|p| !p.is_file()) {
        let msg = format!(
            "skipping: {} missing; run `{SETUP_COMMAND}` or set SA6D_CACHE_DIR",
            missing.display()
        );
        if std::env::var_os("SA6D_REQUIRE_MODELS").is_some_and(|v| v == "1") {
            panic!("{msg}");
        }
        eprintln!("{msg}");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let synth = SynthConfig {
        seed: SEED,
        objects: OBJECTS,
        refs: REFS,
        tests: TESTS,
        ..SynthConfig::default()
    };
    generate(&synth, dir.path(), &|_, _| {}).unwrap();
    let ds = Dataset::open(dir.path()).unwrap();

    let nets = Inference::start(&config).expect("inference starts");
    let engine = Sa6dEngine::new(Arc::new(nets), EngineConfig::default());
    let cancel = CancelFlag::new();
    // The object is known to be in every test frame (as in the evaluation protocol): no
    // presence threshold, so a NOT_PRESENT answer cannot hide or add a failure.
    let known_present = EstimateOptions {
        min_confidence: Some(-1.0),
        ..EstimateOptions::default()
    };
    let mut estimates = Vec::new();
    for obj_id in 1..=OBJECTS as u32 {
        let refs = ds.scene("ref", obj_id).unwrap();
        let references: Vec<ReferenceFrame> = refs
            .image_ids()
            .into_iter()
            .map(|im| {
                let pose = pose_of(&refs, im, obj_id).expect("the target is annotated");
                ReferenceFrame::new(refs.load_frame(im).unwrap(), pose).unwrap()
            })
            .collect();
        let (model, _) = engine
            .register(&references, &RegisterOptions::default(), &cancel)
            .unwrap();
        let tests = ds.scene("test", obj_id).unwrap();
        for im in tests.image_ids() {
            let frame = tests.load_frame(im).unwrap();
            let est = engine
                .estimate(&model, &frame, &known_present, &cancel)
                .unwrap();
            if let (Presence::Found, Some(pose)) = (est.status, est.camera_from_object) {
                estimates.push(PoseEstimate {
                    scene_id: obj_id,
                    im_id: im,
                    obj_id,
                    score: est.confidence as f64,
                    camera_from_object: pose,
                    time_s: -1.0,
                });
            }
        }
    }
    let rows = per_object(
        &ds,
        &evaluate(&ds, &estimates, &EvalOptions::default()).unwrap(),
    );
    let (mean, targets) = mean_add_01d(&rows);
    for r in &rows {
        eprintln!(
            "obj {}: ADD-0.1d {:.3} over {} targets",
            r.obj_id, r.add_01d, r.targets
        );
    }
    eprintln!("{}", mean_line(&rows));
    assert!(targets >= OBJECTS * TESTS / 2, "only {targets} targets");
    assert!(
        mean >= FLOOR,
        "mean ADD-0.1d {mean:.3} fell below the floor {FLOOR} ({targets} targets)"
    );
}

/// The annotated camera-from-object pose (mm) of `obj_id` in image `im`.
fn pose_of(scene: &sa6d::dataset::Scene, im: u32, obj_id: u32) -> Option<sa6d::math::Iso3> {
    scene
        .gt_of(im)
        .iter()
        .find(|g| g.obj_id == obj_id)
        .map(|g| g.camera_from_object)
}
