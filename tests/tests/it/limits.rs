//! Backpressure, deadlines, cancellation, API keys and graceful shutdown.

use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use sa6d_client::{pb, Client, ConnectOptions};
use sa6d_tests::engine::CentroidTestEngine;
use sa6d_tests::fixtures;
use sa6d_tests::harness::{boot, client, config, grpc_url, http_url};
use tonic::Code;
use tonic_types::StatusExt;

use super::{post_json, register_sphere};

/// Polls `f` for up to two seconds.
async fn eventually(mut f: impl FnMut() -> bool) -> bool {
    for _ in 0..200 {
        if f() {
            return true;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    false
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn overload_answers_resource_exhausted_and_429_and_the_server_stays_up() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(dir.path());
    cfg.max_concurrent_estimates = 1;
    cfg.max_queued_estimates = 0;
    let engine = CentroidTestEngine::with_delay(Duration::from_millis(600));
    let h = boot(cfg, engine.clone()).await;
    let mut c = client(&h, None).await;
    register_sphere(&mut c, "obj", 3, 1).await;

    let mut busy = c.clone();
    let first = tokio::spawn(async move { busy.estimate(&["obj"], fixtures::query_frame()).await });
    let m = h.service.metrics().estimates_in_flight.clone();
    assert!(
        eventually(|| m.get() == 1).await,
        "first estimate never started"
    );

    let s = c
        .estimate(&["obj"], fixtures::query_frame())
        .await
        .unwrap_err();
    assert_eq!(s.code(), Code::ResourceExhausted, "{s:?}");
    assert!(s
        .get_error_details()
        .retry_info()
        .and_then(|r| r.retry_delay)
        .is_some());
    let req = serde_json::json!({"objectIds": ["obj"], "frame": fixtures::query_frame()});
    let r = reqwest::Client::new()
        .post(format!("{}/v1/estimate", http_url(&h)))
        .json(&req)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 429);
    assert!(
        r.headers()["retry-after"]
            .to_str()
            .unwrap()
            .parse::<u64>()
            .unwrap()
            >= 1
    );

    assert_eq!(first.await.unwrap().unwrap().estimates.len(), 1);
    // Still up: health answers and the next estimate goes through.
    assert_eq!(
        reqwest::get(format!("{}/health", http_url(&h)))
            .await
            .unwrap()
            .status(),
        200
    );
    c.estimate(&["obj"], fixtures::query_frame()).await.unwrap();
    let metrics = h.service.metrics().encode();
    assert!(
        metrics.contains("method=\"Estimate\",code=\"RESOURCE_EXHAUSTED\"} 1"),
        "{metrics}"
    );
    h.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn deadline_and_client_cancellation_stop_the_engine() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(dir.path());
    cfg.request_timeout_ms = 200;
    let engine = CentroidTestEngine::with_delay(Duration::from_secs(3));
    let h = boot(cfg, engine.clone()).await;
    let mut c = client(&h, None).await;
    register_sphere(&mut c, "obj", 3, 1).await;

    let t0 = Instant::now();
    let s = c
        .estimate(&["obj"], fixtures::query_frame())
        .await
        .unwrap_err();
    assert_eq!(s.code(), Code::DeadlineExceeded, "{s:?}");
    assert!(t0.elapsed() < Duration::from_secs(2));
    let cancelled = engine.cancelled.clone();
    assert!(
        eventually(|| cancelled.load(Ordering::SeqCst) == 1).await,
        "engine kept working after the deadline"
    );

    // A client that gives up (its own 150 ms deadline) also stops the work.
    let mut o = ConnectOptions::new(grpc_url(&h));
    o.timeout = Some(Duration::from_millis(150));
    let mut impatient = Client::connect(o).await.unwrap();
    assert!(impatient
        .estimate(&["obj"], fixtures::query_frame())
        .await
        .is_err());
    assert!(
        eventually(|| cancelled.load(Ordering::SeqCst) == 2).await,
        "engine kept working after the client left"
    );
    assert_eq!(engine.completed.load(Ordering::SeqCst), 0);
    h.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn api_key_is_required_when_configured_and_health_stays_open() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(dir.path());
    cfg.api_key = Some("k3y-for-tests".into());
    let h = boot(cfg, CentroidTestEngine::default()).await;
    let base = http_url(&h);

    let mut anonymous = client(&h, None).await;
    assert_eq!(
        anonymous.list_objects().await.unwrap_err().code(),
        Code::Unauthenticated
    );
    let mut wrong = client(&h, Some("k3y-for-test")).await;
    assert_eq!(
        wrong.create_object("x", "").await.unwrap_err().code(),
        Code::Unauthenticated
    );
    let mut good = client(&h, Some("k3y-for-tests")).await;
    good.create_object("x", "").await.unwrap();

    let (status, body) = post_json(
        &format!("{base}/v1/objects"),
        &serde_json::json!({"objectId": "y"}),
        None,
    )
    .await;
    assert_eq!(
        (status, body["code"].as_str()),
        (401, Some("UNAUTHENTICATED"))
    );
    let (status, _) = post_json(
        &format!("{base}/v1/objects"),
        &serde_json::json!({"objectId": "y"}),
        Some("nope"),
    )
    .await;
    assert_eq!(status, 401);
    let (status, _) = post_json(
        &format!("{base}/v1/objects"),
        &serde_json::json!({"objectId": "y"}),
        Some("k3y-for-tests"),
    )
    .await;
    assert_eq!(status, 201);
    assert_eq!(
        reqwest::get(format!("{base}/v1/objects"))
            .await
            .unwrap()
            .status(),
        401
    );
    for open in ["/health", "/ready", "/metrics", "/docs"] {
        assert_eq!(
            reqwest::get(format!("{base}{open}"))
                .await
                .unwrap()
                .status(),
            200,
            "{open}"
        );
    }
    let channel = tonic::transport::Endpoint::from_shared(grpc_url(&h))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    health
        .check(tonic_health::pb::HealthCheckRequest {
            service: String::new(),
        })
        .await
        .unwrap();
    // The key never shows up in metrics or responses.
    assert!(!reqwest::get(format!("{base}/metrics"))
        .await
        .unwrap()
        .text()
        .await
        .unwrap()
        .contains("k3y"));
    h.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_drains_in_flight_estimates_and_refuses_new_work() {
    let dir = tempfile::tempdir().unwrap();
    let engine = CentroidTestEngine::with_delay(Duration::from_millis(500));
    let h = boot(config(dir.path()), engine.clone()).await;
    let mut c = client(&h, None).await;
    register_sphere(&mut c, "obj", 3, 1).await;
    let mut busy = c.clone();
    let in_flight =
        tokio::spawn(async move { busy.estimate(&["obj"], fixtures::query_frame()).await });
    let m = h.service.metrics().estimates_in_flight.clone();
    assert!(eventually(|| m.get() == 1).await);
    let service = h.service.clone();
    let stopping = tokio::spawn(h.shutdown());
    assert!(
        eventually(|| service.readiness().is_err()).await,
        "readiness stayed on"
    );
    let r: pb::EstimateResponse = in_flight
        .await
        .unwrap()
        .expect("in-flight estimate drained");
    assert_eq!(r.estimates[0].status, pb::Presence::Found as i32);
    stopping.await.unwrap().unwrap();
    assert_eq!(engine.completed.load(Ordering::SeqCst), 1);
}
