//! Measurements, not checks: `cargo test -p sa6d-tests --test it bench -- --ignored --nocapture`.
//! Registers 100 objects of 20 references each (on the test double), then times a restart and
//! reads the process's resident memory.

use std::time::Instant;

use sa6d_tests::engine::CentroidTestEngine;
use sa6d_tests::fixtures;
use sa6d_tests::harness::{boot, client, config};

fn rss_kib() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmRSS:"))
                .and_then(|l| l.split_whitespace().nth(1).and_then(|v| v.parse().ok()))
        })
        .unwrap_or(0)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "measurement; run with --ignored --nocapture"]
async fn bench_restart_with_100_objects() {
    let dir = tempfile::tempdir().unwrap();
    let references = fixtures::references(20, 7, true);
    let rss_start = rss_kib();
    let h = boot(config(dir.path()), CentroidTestEngine::default()).await;
    let mut c = client(&h, None).await;
    let t0 = Instant::now();
    for i in 0..100 {
        let id = format!("obj{i:03}");
        c.create_object(&id, "").await.unwrap();
        c.add_references(&id, references.clone()).await.unwrap();
        c.register(&id).await.unwrap();
    }
    let register_s = t0.elapsed().as_secs_f64();
    let rss_loaded = rss_kib();
    h.shutdown().await.unwrap();
    let bytes: u64 = std::fs::read_dir(dir.path().join("objects"))
        .unwrap()
        .flatten()
        .map(|e| e.metadata().unwrap().len())
        .sum();
    let t1 = Instant::now();
    let h = boot(config(dir.path()), CentroidTestEngine::default()).await;
    let restart_ms = t1.elapsed().as_secs_f64() * 1000.0;
    let mut c = client(&h, None).await;
    assert_eq!(c.list_objects().await.unwrap().len(), 100);
    println!(
        "100 objects x 20 refs ({}x{}): create+add+register {register_s:.1} s, store {:.1} MiB, restart {restart_ms:.0} ms, \
         RSS {:.1} MiB before, {:.1} MiB with 100 objects loaded (test-double models)",
        fixtures::WIDTH,
        fixtures::HEIGHT,
        bytes as f64 / 1048576.0,
        rss_start as f64 / 1024.0,
        rss_loaded as f64 / 1024.0
    );
    h.shutdown().await.unwrap();
}
