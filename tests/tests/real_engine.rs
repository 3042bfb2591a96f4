//! The real SA6D engine behind the server, over real sockets: registering one generated object
//! over gRPC and the same references over HTTP/JSON, then estimating one generated test frame
//! through both edges, gives the same pose.
//!
//! Skips with a message when the set-up cache (ONNX Runtime, converted models) is absent;
//! with `SA6D_REQUIRE_MODELS=1` a missing cache fails instead.

use std::path::PathBuf;
use std::sync::{Arc, OnceLock};

use sa6d::dataset::Dataset;
use sa6d::engine::{EngineConfig, Sa6dEngine};
use sa6d::infer::{self, InferConfig, Inference};
use sa6d::synth::{generate, SynthConfig};
use sa6d_client::pb;
use sa6d_tests::generated::{frame_of, references};
use sa6d_tests::harness::{boot, client, config, http_url};

/// References per object: few, to keep the test short in the dev profile.
const REFS: usize = 6;

fn models_present(config: &InferConfig) -> bool {
    let needed: Vec<PathBuf> = vec![
        config.onnxruntime_library(),
        config.xfeat_model(),
        config.efficientnet_model(),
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

/// One inference thread for the whole test binary (ONNX Runtime allows one environment per
/// process); `None` when the models are absent (the message was printed).
fn inference() -> Option<Inference> {
    static SHARED: OnceLock<Option<Inference>> = OnceLock::new();
    SHARED
        .get_or_init(|| {
            let config = InferConfig {
                intra_threads: 2,
                ..InferConfig::default()
            };
            models_present(&config).then(|| Inference::start(&config).expect("inference starts"))
        })
        .clone()
}

/// A generated dataset of one target: `REFS` reference frames and one test frame.
fn generated() -> tempfile::TempDir {
    let data = tempfile::tempdir().unwrap();
    let synth = SynthConfig {
        seed: 4,
        objects: 1,
        refs: REFS,
        tests: 1,
        distractors: 2,
        ..SynthConfig::default()
    };
    generate(&synth, data.path(), &|_, _| {}).expect("generate");
    data
}

async fn post(url: &str, body: &serde_json::Value) -> (u16, serde_json::Value) {
    let r = reqwest::Client::new()
        .post(url)
        .json(body)
        .send()
        .await
        .expect("http request");
    let status = r.status().as_u16();
    let text = r.text().await.expect("body");
    (
        status,
        serde_json::from_str(&text).unwrap_or(serde_json::Value::String(text)),
    )
}

fn flat(p: &pb::Pose) -> Vec<f64> {
    p.rotation
        .iter()
        .chain(&p.translation_mm)
        .copied()
        .collect()
}

/// Equal up to the last bits proto3 JSON's f64 printing may move.
fn assert_same_pose(a: &pb::Pose, b: &pb::Pose, what: &str) {
    let (x, y) = (flat(a), flat(b));
    assert_eq!(x.len(), 12, "{what}: {a:?}");
    for (u, v) in x.iter().zip(&y) {
        assert!(
            (u - v).abs() <= 1e-9 * u.abs().max(1.0),
            "{what}: poses differ: {a:?} vs {b:?}"
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn real_engine_gives_the_same_pose_over_grpc_and_http() {
    let Some(nets) = inference() else { return };
    let data = generated();
    let refs = references(data.path());
    assert_eq!(refs.len(), REFS);
    let ds = Dataset::open(data.path()).unwrap();
    let test_scene = ds.scene("test", 1).unwrap();
    let query = frame_of(&test_scene, 0);
    let truth = test_scene.gt_of(0)[0].camera_from_object;

    let engine = Sa6dEngine::new(Arc::new(nets), EngineConfig::default());
    let store = tempfile::tempdir().unwrap();
    let h = boot(config(store.path()), engine).await;
    let mut c = client(&h, None).await;
    let base = http_url(&h);

    // gRPC: create → stream references → register.
    c.create_object("over_grpc", "generated object 1")
        .await
        .unwrap();
    c.add_references("over_grpc", refs.clone()).await.unwrap();
    let obj = c.register("over_grpc").await.expect("register over gRPC");
    assert_eq!(obj.state, pb::ObjectState::Registered as i32);
    let report = obj.report.expect("report");
    assert!(report.canonical_points > 100, "{report:?}");
    assert!(obj.model_size_bytes > 0);

    // HTTP/JSON: the same references in proto3 JSON.
    let (s, body) = post(
        &format!("{base}/v1/objects"),
        &serde_json::json!({"objectId": "over_http"}),
    )
    .await;
    assert_eq!(s, 201, "{body}");
    let (s, body) = post(
        &format!("{base}/v1/objects/over_http/references"),
        &serde_json::json!({ "references": refs }),
    )
    .await;
    assert_eq!(s, 200, "{body}");
    let (s, body) = post(
        &format!("{base}/v1/objects/over_http/register"),
        &serde_json::json!({}),
    )
    .await;
    assert_eq!(s, 200, "{body}");
    let http_obj: pb::Object = serde_json::from_value(body["object"].clone()).unwrap();
    assert_eq!(
        http_obj.report.map(|r| r.canonical_points),
        Some(report.canonical_points),
        "the same references register to the same model"
    );

    // One frame, both objects, both edges; the object is known to be present.
    let grpc = c
        .estimate_with(pb::EstimateRequest {
            object_ids: vec!["over_grpc".into(), "over_http".into()],
            frame: Some(query.clone()),
            min_confidence: Some(-1.0),
            ..Default::default()
        })
        .await
        .expect("estimate over gRPC");
    let req = serde_json::json!({
        "objectIds": ["over_grpc", "over_http"],
        "frame": query,
        "minConfidence": -1.0,
    });
    let (s, body) = post(&format!("{base}/v1/estimate"), &req).await;
    assert_eq!(s, 200, "{body}");
    let http: pb::EstimateResponse = serde_json::from_value(body).unwrap();
    assert_eq!(grpc.estimates.len(), 2);
    assert_eq!(http.estimates.len(), 2);
    for (g, w) in grpc.estimates.iter().zip(&http.estimates) {
        assert_eq!(g.object_id, w.object_id);
        assert_eq!(g.status, pb::Presence::Found as i32, "{g:?}");
        assert_eq!(w.status, g.status);
        let (gp, wp) = (
            g.camera_from_object.as_ref().unwrap(),
            w.camera_from_object.as_ref().unwrap(),
        );
        assert_same_pose(gp, wp, &format!("{} over gRPC vs HTTP", g.object_id));
        assert_eq!(g.mask, w.mask);
        assert!(g.roi.is_some());
        let stages: Vec<&str> = g.stage_timings.iter().map(|s| s.stage.as_str()).collect();
        assert!(stages.contains(&"segment"), "{stages:?}");
    }
    // Two objects of one request may not claim the same pixels: the two registrations of one
    // object cannot both be answered by the same segment.
    let shared = |m: &pb::Mask| -> Vec<bool> {
        let mut out = Vec::new();
        for (i, &r) in m.runs.iter().enumerate() {
            out.extend(std::iter::repeat_n(i % 2 == 1, r as usize));
        }
        out
    };
    let masks: Vec<Vec<bool>> = grpc
        .estimates
        .iter()
        .filter_map(|e| e.mask.as_ref().map(shared))
        .collect();
    if let [a, b] = &masks[..] {
        let both = a.iter().zip(b).filter(|(x, y)| **x && **y).count();
        let smaller = a
            .iter()
            .filter(|&&x| x)
            .count()
            .min(b.iter().filter(|&&x| x).count());
        assert!(
            2 * both <= smaller,
            "{both} of {smaller} pixels claimed twice"
        );
    }
    // References sent as PNG over gRPC and as JSON over HTTP made the same model: asked alone,
    // each finds the same pose.
    let mut alone = Vec::new();
    for id in ["over_grpc", "over_http"] {
        let r = c
            .estimate_with(pb::EstimateRequest {
                object_ids: vec![id.into()],
                frame: Some(query.clone()),
                min_confidence: Some(-1.0),
                ..Default::default()
            })
            .await
            .expect("estimate of one object");
        alone.push(r.estimates[0].camera_from_object.clone().unwrap());
    }
    assert_same_pose(
        &alone[0],
        &alone[1],
        "object registered over gRPC vs over HTTP",
    );
    // A sanity bound, not an accuracy goal: the estimate lies near the object.
    let t = &alone[0].translation_mm;
    let err = ((t[0] - truth.translation.x as f64).powi(2)
        + (t[1] - truth.translation.y as f64).powi(2)
        + (t[2] - truth.translation.z as f64).powi(2))
    .sqrt();
    assert!(
        err < report.diameter_mm as f64,
        "translation error {err:.1} mm ≥ estimated diameter {:.1} mm",
        report.diameter_mm
    );

    // The memory figure of a registered object is visible through GetObject on both edges.
    let got = c.get_object("over_http").await.unwrap();
    assert!(got.model_size_bytes > 0);
    let got_http: serde_json::Value = reqwest::get(format!("{base}/v1/objects/over_grpc"))
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(
        got_http["modelSizeBytes"].as_str(),
        Some(obj.model_size_bytes.to_string().as_str()),
        "{got_http}"
    );
    h.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn real_engine_model_survives_a_restart() {
    let Some(nets) = inference() else { return };
    let data = generated();
    let refs = references(data.path());
    let ds = Dataset::open(data.path()).unwrap();
    let query = frame_of(&ds.scene("test", 1).unwrap(), 0);
    let store = tempfile::tempdir().unwrap();
    let estimate = |c: &mut sa6d_client::Client| {
        let mut c = c.clone();
        let query = query.clone();
        async move {
            c.estimate_with(pb::EstimateRequest {
                object_ids: vec!["kept".into()],
                frame: Some(query),
                min_confidence: Some(-1.0),
                ..Default::default()
            })
            .await
            .expect("estimate")
        }
    };
    let engine = Sa6dEngine::new(Arc::new(nets.clone()), EngineConfig::default());
    let h = boot(config(store.path()), engine).await;
    let mut c = client(&h, None).await;
    c.create_object("kept", "").await.unwrap();
    c.add_references("kept", refs).await.unwrap();
    let before_obj = c.register("kept").await.expect("register");
    let before = estimate(&mut c).await;
    h.shutdown().await.unwrap();

    let engine = Sa6dEngine::new(Arc::new(nets), EngineConfig::default());
    let h = boot(config(store.path()), engine).await;
    let mut c = client(&h, None).await;
    let after_obj = c.get_object("kept").await.unwrap();
    assert_eq!(
        after_obj.state,
        pb::ObjectState::Registered as i32,
        "the model was not reloaded: {after_obj:?}"
    );
    assert_eq!(after_obj.model_size_bytes, before_obj.model_size_bytes);
    let after = estimate(&mut c).await;
    assert_eq!(
        before.estimates[0].camera_from_object, after.estimates[0].camera_from_object,
        "the reloaded model answers differently"
    );
    h.shutdown().await.unwrap();
}
