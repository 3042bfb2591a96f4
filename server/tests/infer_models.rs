//! The real ONNX models through the ONNX Runtime backend, checked against the committed golden
//! outputs (models/golden/*.json, torch reference values for a fixed formula input).
//!
//! These skip with a message when the set-up cache or models/ is absent (`make test` runs the
//! set-up first); with `SA6D_REQUIRE_MODELS=1` a missing cache fails instead.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use image::RgbImage;
use sa6d::infer::{self, InferConfig, Inference, Tensor};
use sa6d::Error;

/// Tolerances the models/ goldens recommend: per sampled value, and on mean/std.
const SAMPLE_ABS_TOL: f64 = 1e-4;
const STAT_ABS_TOL: f64 = 1e-5;

fn models_present(config: &InferConfig) -> bool {
    let needed = [
        config.onnxruntime_library(),
        config.xfeat_model(),
        config.efficientnet_model(),
        infer::models_dir().join("golden/xfeat.json"),
    ];
    let missing: Vec<_> = needed.iter().filter(|p| !p.is_file()).collect();
    if missing.is_empty() {
        return true;
    }
    let msg = format!(
        "skipping: model files missing ({missing:?}); run `{}` or set SA6D_CACHE_DIR",
        infer::SETUP_COMMAND
    );
    if std::env::var_os("SA6D_REQUIRE_MODELS").is_some_and(|v| v == "1") {
        panic!("{msg}");
    }
    eprintln!("{msg}");
    false
}

/// One backend for the whole test binary (ONNX Runtime allows one environment per process).
fn inference() -> Option<&'static Inference> {
    static SHARED: OnceLock<Option<Inference>> = OnceLock::new();
    SHARED
        .get_or_init(|| {
            let config = InferConfig {
                intra_threads: 2,
                ..InferConfig::default()
            };
            models_present(&config).then(|| Inference::start(&config).expect("backend starts"))
        })
        .as_ref()
}

/// The goldens' input pattern v = (7x + 13y + 29c) mod 256 as an image.
fn pattern(width: u32, height: u32) -> RgbImage {
    RgbImage::from_fn(width, height, |x, y| {
        image::Rgb(std::array::from_fn(|c| {
            ((7 * x + 13 * y + 29 * c as u32) % 256) as u8
        }))
    })
}

fn golden(model: &str) -> serde_json::Value {
    let path = infer::models_dir().join(format!("golden/{model}.json"));
    serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap()
}

/// Compares one output tensor to its golden summary; returns the worst sample difference.
fn check_output(name: &str, tensor: &Tensor, want: &serde_json::Value) -> f64 {
    let shape: Vec<usize> = serde_json::from_value(want["shape"].clone()).unwrap();
    assert_eq!(tensor.shape(), shape, "{name} shape");
    let data = tensor.data();
    let n = data.len() as f64;
    let mean = data.iter().map(|&v| v as f64).sum::<f64>() / n;
    let var = data.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n;
    let mean_err = (mean - want["mean"].as_f64().unwrap()).abs();
    let std_err = (var.sqrt() - want["std"].as_f64().unwrap()).abs();
    assert!(
        mean_err <= STAT_ABS_TOL,
        "{name}: mean off by {mean_err:.3e}"
    );
    assert!(std_err <= STAT_ABS_TOL, "{name}: std off by {std_err:.3e}");
    let samples = want["samples"].as_array().unwrap();
    assert!(!samples.is_empty());
    let worst = samples
        .iter()
        .map(|s| {
            let flat = s["flat"].as_u64().unwrap() as usize;
            (data[flat] as f64 - s["value"].as_f64().unwrap()).abs()
        })
        .fold(0.0, f64::max);
    assert!(
        worst <= SAMPLE_ABS_TOL,
        "{name}: a sample is off by {worst:.3e}"
    );
    eprintln!(
        "{name}: worst sample diff {worst:.2e}, mean diff {mean_err:.2e}, std diff {std_err:.2e}"
    );
    worst
}

#[test]
fn xfeat_matches_the_golden_outputs() {
    let Some(inference) = inference() else { return };
    let input = infer::xfeat_input(&pattern(640, 480)).unwrap();
    assert_eq!(input.tensor.shape(), [1, 3, 480, 640]);
    let out = inference.run_xfeat(input.tensor).unwrap();
    let want = &golden("xfeat")["outputs"];
    check_output("descriptors", &out.descriptors, &want["descriptors"]);
    check_output(
        "keypoint_logits",
        &out.keypoint_logits,
        &want["keypoint_logits"],
    );
    check_output("reliability", &out.reliability, &want["reliability"]);
}

#[test]
fn efficientnet_matches_the_golden_outputs_at_any_batch_size() {
    let Some(inference) = inference() else { return };
    let crop = pattern(224, 224);
    let input = infer::embed_input(std::slice::from_ref(&crop)).unwrap();
    let out = inference.run_embed(input).unwrap();
    check_output(
        "embedding",
        &out,
        &golden("efficientnet_lite0")["outputs"]["embedding"],
    );

    // The same crop at every place of a batch of 8 gives the same unit embedding.
    let single = inference.embed_crops(std::slice::from_ref(&crop)).unwrap();
    let batch = inference.embed_crops(&vec![crop; 8]).unwrap();
    for e in &batch {
        let worst =
            e.0.iter()
                .zip(&single[0].0)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f32::max);
        assert!(worst < 1e-5, "batch member differs by {worst}");
    }
}

#[test]
fn dense_features_post_process_the_real_heads() {
    let Some(inference) = inference() else { return };
    let img = pattern(640, 480);
    let map = inference.dense_features(&img).unwrap();
    assert_eq!((map.width8, map.height8), (80, 60));
    // Cell (x8, y8) equals the raw head normalised.
    let raw = inference
        .run_xfeat(infer::xfeat_input(&img).unwrap().tensor)
        .unwrap();
    let (x8, y8) = (37, 21);
    let cells = 80 * 60;
    let column: Vec<f32> = (0..64)
        .map(|c| raw.descriptors.data()[c * cells + y8 * 80 + x8])
        .collect();
    let norm = column.iter().map(|v| v * v).sum::<f32>().sqrt();
    for (a, b) in map.cell_descriptor(x8, y8).iter().zip(&column) {
        assert!((a - b / norm).abs() < 1e-5);
    }
    // Per cell the heatmap holds the softmax mass not taken by the dustbin.
    let logits = raw.keypoint_logits.data();
    let l: Vec<f32> = (0..65).map(|c| logits[c * cells + y8 * 80 + x8]).collect();
    let max = l.iter().copied().fold(f32::MIN, f32::max);
    let z: f32 = l.iter().map(|v| (v - max).exp()).sum();
    let mass = 1.0 - (l[64] - max).exp() / z;
    let got: f32 = (0..8)
        .flat_map(|dy| (0..8).map(move |dx| (dx, dy)))
        .map(|(dx, dy)| map.heatmap_at(x8 * 8 + dx, y8 * 8 + dy))
        .sum();
    assert!((got - mass).abs() < 1e-4, "{got} vs {mass}");

    let kps = infer::keypoints(&map, 500, 2);
    assert!(!kps.is_empty());
    assert!(kps.windows(2).all(|w| w[0].score >= w[1].score));
}

#[test]
fn odd_sizes_are_padded_and_cropped_with_real_models() {
    let Some(inference) = inference() else { return };
    let map = inference.dense_features(&pattern(333, 250)).unwrap();
    assert_eq!((map.width8, map.height8), (42, 32));
    assert_eq!(map.heatmap.len(), 333 * 250);
    assert!(map
        .heatmap
        .iter()
        .chain(&map.descriptors)
        .all(|v| v.is_finite()));
    let embeddings = inference
        .embed_crops(&[pattern(40, 90), pattern(300, 300)])
        .unwrap();
    assert_eq!(embeddings.len(), 2);
    assert!((embeddings[0].cosine(&embeddings[0]) - 1.0).abs() < 1e-4);
}

/// A cache in a temp dir: the library linked, the models copied, `alter` applied to them.
fn scratch_cache(config: &InferConfig, alter: impl Fn(&Path)) -> (tempfile::TempDir, InferConfig) {
    let dir = tempfile::tempdir().unwrap();
    let lib = dir.path().join("onnxruntime");
    std::fs::create_dir_all(&lib).unwrap();
    std::os::unix::fs::symlink(
        config.onnxruntime_library(),
        lib.join("libonnxruntime.so.1.31.1"),
    )
    .unwrap();
    let models = dir.path().join("models");
    std::fs::create_dir_all(&models).unwrap();
    for src in [config.xfeat_model(), config.efficientnet_model()] {
        std::fs::copy(&src, models.join(src.file_name().unwrap())).unwrap();
    }
    alter(&models);
    let scratch = InferConfig {
        cache_dir: PathBuf::from(dir.path()),
        ..config.clone()
    };
    (dir, scratch)
}

#[test]
fn an_altered_or_missing_model_is_refused_by_name() {
    let config = InferConfig::default();
    if !models_present(&config) {
        return;
    }
    let (_dir, flipped) = scratch_cache(&config, |models| {
        let path = models.join("xfeat.onnx");
        let mut bytes = std::fs::read(&path).unwrap();
        let mid = bytes.len() / 2;
        bytes[mid] ^= 0x01;
        std::fs::write(&path, bytes).unwrap();
    });
    let err = Inference::start(&flipped).expect_err("altered model refused");
    let Error::NotReady(msg) = &err else {
        panic!("expected NotReady, got {err}")
    };
    assert!(
        msg.contains("xfeat.onnx") && msg.contains("altered"),
        "{msg}"
    );
    assert!(msg.contains(infer::SETUP_COMMAND), "{msg}");

    let (_dir, missing) = scratch_cache(&config, |models| {
        std::fs::remove_file(models.join("efficientnet_lite0.onnx")).unwrap();
    });
    let err = Inference::start(&missing).expect_err("missing model refused");
    assert!(
        matches!(&err, Error::NotReady(m) if m.contains("efficientnet_lite0.onnx") && m.contains("missing")),
        "{err}"
    );
}

#[test]
fn real_frames_give_keypoints_and_stable_embeddings() {
    let Some(inference) = inference() else { return };
    let Some(dir) = sa6d::dataset::ycbv_real_dev() else {
        return;
    };
    let Some(rgb_path) = first_rgb(&dir) else {
        eprintln!("skipping: no rgb image under {}", dir.display());
        return;
    };
    let rgb = image::open(&rgb_path).unwrap().to_rgb8();
    let map = inference.dense_features(&rgb).unwrap();
    let kps = infer::keypoints(&map, 1000, 2);
    assert!(
        kps.len() >= 200,
        "only {} keypoints on a real frame",
        kps.len()
    );
    // A crop embeds like itself, and unlike a crop of another region more than like itself.
    let a = image::imageops::crop_imm(&rgb, 100, 100, 160, 160).to_image();
    let b = image::imageops::crop_imm(&rgb, 400, 250, 160, 160).to_image();
    let e = inference.embed_crops(&[a.clone(), b, a]).unwrap();
    assert!((e[0].cosine(&e[2]) - 1.0).abs() < 1e-5);
    assert!(e[0].cosine(&e[1]) < 0.99);
}

fn first_rgb(dir: &Path) -> Option<PathBuf> {
    let mut scenes: Vec<_> = std::fs::read_dir(dir.join("test"))
        .ok()?
        .flatten()
        .map(|e| e.path())
        .collect();
    scenes.sort();
    for scene in scenes {
        let Ok(entries) = std::fs::read_dir(scene.join("rgb")) else {
            continue;
        };
        let mut files: Vec<_> = entries.flatten().map(|e| e.path()).collect();
        files.sort();
        if let Some(f) = files.into_iter().next() {
            return Some(f);
        }
    }
    None
}

#[test]
fn segment_affinity_model_is_the_trained_one_and_matches_its_golden_rows() {
    let Some(inference) = inference() else { return };
    let record: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(infer::models_dir().join("segment_affinity.json")).unwrap(),
    )
    .unwrap();
    // The bytes built into the binary are the ones the training command recorded.
    use sha2::Digest;
    let sha = format!("{:x}", sha2::Sha256::digest(infer::SEGMENT_AFFINITY_ONNX));
    assert_eq!(sha, record["sha256"].as_str().unwrap());
    assert!(
        infer::SEGMENT_AFFINITY_ONNX.len() <= 5 << 20,
        "model over 5 MB"
    );
    let rows: Vec<Vec<f32>> = serde_json::from_value(record["golden"]["pairs"].clone()).unwrap();
    let want: Vec<f64> = serde_json::from_value(record["golden"]["same"].clone()).unwrap();
    assert!(rows.len() >= 4, "too few golden rows");
    let flat: Vec<f32> = rows.concat();
    let scorer = inference
        .pair_scorer()
        .expect("the ONNX backend carries the pair model");
    let got = scorer.same_object(&flat).unwrap();
    assert_eq!(got.len(), want.len());
    for (k, (g, w)) in got.iter().zip(&want).enumerate() {
        assert!((*g as f64 - w).abs() < 1e-4, "row {k}: {g} vs golden {w}");
    }
    // A ragged input is refused by name, not run.
    let err = scorer.same_object(&flat[..flat.len() - 1]).unwrap_err();
    assert!(err.to_string().contains("pairs"), "{err}");
}

#[test]
fn the_learned_segmentor_finds_generated_objects_as_well_as_the_rules() {
    use sa6d::dataset::Dataset;
    use sa6d::synth::{generate, SynthConfig};
    use sa6d::vision::segment::{GeometricSegmentor, LearnedSegmentor, Segmentor, SegmentorConfig};
    let Some(inference) = inference() else { return };
    let dir = tempfile::tempdir().unwrap();
    // A seed no training scene uses.
    let synth = SynthConfig {
        seed: 907,
        objects: 4,
        refs: 1,
        tests: 3,
        ..SynthConfig::default()
    };
    generate(&synth, dir.path(), &|_, _| {}).unwrap();
    let ds = Dataset::open(dir.path()).unwrap();
    let learned = LearnedSegmentor::new(
        inference.pair_scorer().expect("pair model"),
        SegmentorConfig::default(),
    );
    let rules = GeometricSegmentor::default();
    let (mut sum_learned, mut sum_rules, mut n) = (0.0, 0.0, 0usize);
    for scene_id in ds.scene_ids("test").unwrap() {
        let scene = ds.scene("test", scene_id).unwrap();
        for im in scene.image_ids() {
            let view = scene.load_view(im).unwrap();
            let (a, b) = (
                learned.segment(&view.frame).unwrap(),
                rules.segment(&view.frame).unwrap(),
            );
            for (k, g) in view.gt.iter().enumerate() {
                let visible = g.info.as_ref().and_then(|i| i.visib_fract).unwrap_or(1.0);
                let Some(mask) = scene.load_mask_visib(im, k).unwrap() else {
                    continue;
                };
                let mask: Vec<bool> = mask.as_raw().iter().map(|&v| v > 0).collect();
                if visible < 0.3 || !mask.iter().any(|&m| m) {
                    continue;
                }
                sum_learned += a.best_iou(&mask).unwrap().1;
                sum_rules += b.best_iou(&mask).unwrap().1;
                n += 1;
            }
        }
    }
    let (learned_mean, rules_mean) = (sum_learned / n as f64, sum_rules / n as f64);
    eprintln!("best-IoU over {n} instances: learned {learned_mean:.3}, rules {rules_mean:.3}");
    assert!(n >= 20, "only {n} instances scored");
    assert!(learned_mean > 0.8, "learned best-IoU {learned_mean:.3}");
    assert!(
        learned_mean > rules_mean - 0.02,
        "{learned_mean:.3} vs rules {rules_mean:.3}"
    );
}
