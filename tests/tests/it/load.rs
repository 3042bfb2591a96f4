//! The `sa6d load` driver against a server on loopback: streams answer frame after frame, and
//! refusals under overload are waited on as the server asks instead of retried at once.

use std::sync::Arc;
use std::time::Duration;

use sa6d_cli::load::{self, Plan, Progress, Report};
use sa6d_client::Client;
use sa6d_tests::engine::CentroidTestEngine;
use sa6d_tests::fixtures;
use sa6d_tests::harness::{boot, client, config};

use super::register_sphere;

/// Runs `concurrency` clients on the query frame for `seconds`.
async fn load(c: &Client, concurrency: usize, seconds: f64, stream: bool) -> Report {
    let plan = Plan {
        objects: vec!["obj".into()],
        frames: Arc::new(vec![fixtures::query_frame()]),
        concurrency,
        duration: Duration::from_secs_f64(seconds),
        stream,
    };
    load::run(c, plan, Arc::new(Progress::default()))
        .await
        .expect("load runs")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn load_stream_answers_frames_on_every_stream() {
    let dir = tempfile::tempdir().unwrap();
    let h = boot(
        config(dir.path()),
        CentroidTestEngine::with_delay(Duration::from_millis(20)),
    )
    .await;
    let mut c = client(&h, None).await;
    register_sphere(&mut c, "obj", 3, 1).await;

    let r = load(&c, 2, 1.5, true).await;
    let lines = r.lines().join("\n");
    assert!(r.served() >= 10, "{lines}");
    assert!(r.served_per_client.iter().all(|&n| n > 0), "{lines}");
    assert_eq!((r.refused, r.error_count()), (0, 0), "{lines}");
    // Each stream's first answer had no prior; the test double never tracks, so every later
    // one is labelled a re-detection.
    assert_eq!(r.answers.get("FOUND"), Some(&2), "{lines}");
    assert_eq!(
        r.answers.get("FOUND/REDETECTED"),
        Some(&(r.served() - 2)),
        "{lines}"
    );
    assert!(r.summary_line().starts_with("fps="), "{lines}");
    // Every frame went through EstimateStream, none through unary Estimate.
    let metrics = h.service.metrics().encode();
    let answered = format!("method=\"EstimateStream\",code=\"OK\"}} {}", r.served());
    assert!(metrics.contains(&answered), "{lines}\n{metrics}");
    assert!(!metrics.contains("method=\"Estimate\","), "{metrics}");
    h.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn overload_refusals_are_waited_on_not_retried_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = config(dir.path());
    cfg.max_concurrent_estimates = 1;
    cfg.max_queued_estimates = 0;
    let h = boot(
        cfg,
        CentroidTestEngine::with_delay(Duration::from_millis(300)),
    )
    .await;
    let mut c = client(&h, None).await;
    register_sphere(&mut c, "obj", 3, 1).await;

    for stream in [false, true] {
        let r = load(&c, 4, 2.0, stream).await;
        let lines = r.lines().join("\n");
        assert!(r.served() >= 3, "{lines}");
        assert!(
            r.refused >= 1,
            "4 clients on 1 slot were never refused:\n{lines}"
        );
        assert_eq!(r.error_count(), 0, "{lines}");
        // The hint is at least 100 ms here, so 3 waiting clients retry at most ~60 times in 2 s;
        // a tight loop sends thousands, and a fixed 10 ms pause about 600.
        assert!(r.refused <= 100, "refusals retried too fast:\n{lines}");
        assert!(
            r.refused_wait >= Duration::from_millis(100) * r.refused as u32 / 2,
            "{lines}"
        );
        assert!(r.summary_line().contains(" refused=0."), "{lines}");
    }
    h.shutdown().await.unwrap();
}
