//! Measurements, not checks: a catalogue of 10,000 objects in PostgreSQL behind one replica of
//! the real server with `--model-cache-mb 1024`.
//!
//! ```text
//! cargo build --release --workspace
//! cargo test --release --workspace --test catalogue_bench -- --ignored --nocapture
//! ```
//!
//! One object is registered for real (the SA6D engine, 20 generated references); the other 9,999
//! are rows that copy its model under new ids (no references), written by one SQL statement —
//! the bulk path, so that the figure does not take 10,000 registrations. Prints: time from
//! process start to `/ready`, resident memory after start and after estimates on 1,000 distinct
//! objects, warm and cold estimate latency (p50/p99 of the same frame), the cold-load time from
//! `/metrics`, the cache hit rate, and the time to list every object in pages of 500.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use sa6d::dataset::Dataset;
use sa6d::synth::{generate, SynthConfig};
use sa6d_client::{pb, Client, ConnectOptions};
use sa6d_tests::generated::{frame_of, references};
use sa6d_tests::postgres::TempPostgres;

const OBJECTS: usize = 10_000;
const REFS: usize = 20;
const CACHE_MB: usize = 1024;
const TIMED: usize = 30;
const SPREAD: usize = 1000;

/// `target/<profile>/sa6d-server`, next to this test's `deps/` directory.
fn server_binary() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let bin = exe.parent().unwrap().parent().unwrap().join("sa6d-server");
    assert!(
        bin.is_file(),
        "{} missing: cargo build --release --workspace",
        bin.display()
    );
    bin
}

/// One generated target with `REFS` references, one test frame and three distractors.
fn generated_object() -> tempfile::TempDir {
    let data = tempfile::tempdir().unwrap();
    let synth = SynthConfig {
        seed: 3,
        objects: 1,
        refs: REFS,
        tests: 1,
        distractors: 3,
        ..SynthConfig::default()
    };
    generate(&synth, data.path(), &|_, _| {}).expect("generate");
    data
}

fn query(root: &Path) -> pb::Frame {
    let ds = Dataset::open(root).expect("dataset");
    let scene = ds.scene("test", 1).expect("test scene");
    frame_of(&scene, scene.image_ids()[0])
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

struct Server {
    child: Child,
    grpc: String,
    http: String,
    ready_after: Duration,
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

async fn start(url: &str, data_dir: &Path) -> Server {
    let (g, h) = (free_port(), free_port());
    let t0 = Instant::now();
    let child = Command::new(server_binary())
        .args(["--store", url, "--model-cache-mb", &CACHE_MB.to_string()])
        .arg("--data-dir")
        .arg(data_dir)
        .args(["--grpc-addr", &format!("127.0.0.1:{g}")])
        .args(["--http-addr", &format!("127.0.0.1:{h}")])
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let http = format!("http://127.0.0.1:{h}");
    loop {
        let ok = reqwest::get(format!("{http}/ready")).await;
        if ok.is_ok_and(|r| r.status().is_success()) {
            break;
        }
        assert!(t0.elapsed() < Duration::from_secs(120), "not ready");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    Server {
        child,
        grpc: format!("http://127.0.0.1:{g}"),
        http,
        ready_after: t0.elapsed(),
    }
}

fn rss_mb(pid: u32) -> f64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let kib: f64 = s
        .lines()
        .find(|l| l.starts_with("VmRSS:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse().ok())
        .unwrap();
    kib / 1024.0
}

fn percentile(ms: &mut [f64], p: f64) -> f64 {
    ms.sort_by(f64::total_cmp);
    ms[((ms.len() - 1) as f64 * p).round() as usize]
}

async fn metric(http: &str, name: &str) -> f64 {
    let text = reqwest::get(format!("{http}/metrics"))
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    text.lines()
        .find(|l| l.starts_with(name) && l[name.len()..].starts_with(' '))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(f64::NAN)
}

async fn timed_estimate(c: &mut Client, id: &str, frame: &pb::Frame) -> f64 {
    let t = Instant::now();
    let r = c.estimate(&[id], frame.clone()).await.expect("estimate");
    assert_eq!(r.estimates.len(), 1);
    t.elapsed().as_secs_f64() * 1000.0
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "measurement; run with --release --ignored --nocapture"]
async fn bench_ten_thousand_objects_in_postgres() {
    let pg = TempPostgres::start().expect("PostgreSQL cluster");
    let url = pg.url();
    let data = generated_object();
    let frame = query(data.path());
    let scratch = tempfile::tempdir().unwrap();

    let server = start(&url, scratch.path()).await;
    let mut c = Client::connect(ConnectOptions::new(server.grpc.clone()))
        .await
        .unwrap();
    c.create_object("seed", "the registered object")
        .await
        .unwrap();
    c.add_references("seed", references(data.path()))
        .await
        .unwrap();
    let seed = c.register("seed").await.unwrap();
    println!(
        "seed registered: {} references, model {:.2} MB",
        seed.reference_count,
        seed.model_size_bytes as f64 / 1e6
    );
    drop(c);
    drop(server);

    let t = Instant::now();
    let (db, conn) = tokio_postgres::connect(&url, tokio_postgres::NoTls)
        .await
        .unwrap();
    tokio::spawn(conn);
    db.execute(
        "INSERT INTO sa6d_objects (object_id, display_name, labels, created_unix_ms, \
         reference_count, model_version, engine_model_version, report, model, model_bytes) \
         SELECT 'bulk-' || lpad(i::text, 5, '0'), 'copy of seed', labels, created_unix_ms, 0, \
         model_version, engine_model_version, report, model, model_bytes \
         FROM sa6d_objects, generate_series(1, $1::integer) AS i WHERE object_id = 'seed'",
        &[&((OBJECTS - 1) as i32)],
    )
    .await
    .unwrap();
    let size: i64 = db
        .query_one("SELECT pg_database_size(current_database())", &[])
        .await
        .unwrap()
        .get(0);
    println!(
        "bulk copy of {} rows: {:.1} s, database {:.1} GB",
        OBJECTS - 1,
        t.elapsed().as_secs_f64(),
        size as f64 / 1e9
    );

    let server = start(&url, scratch.path()).await;
    let pid = server.child.id();
    println!(
        "start to /ready with {OBJECTS} objects: {} ms, RSS {:.0} MB",
        server.ready_after.as_millis(),
        rss_mb(pid)
    );
    let mut c = Client::connect(ConnectOptions::new(server.grpc.clone()))
        .await
        .unwrap();

    let t = Instant::now();
    let (mut listed, mut token, mut pages) = (0, String::new(), 0);
    loop {
        let page = c
            .list_page(pb::ListObjectsRequest {
                page_size: 500,
                page_token: token,
                state: 0,
            })
            .await
            .unwrap();
        listed += page.objects.len();
        pages += 1;
        token = page.next_page_token;
        if token.is_empty() {
            break;
        }
    }
    println!(
        "list of {listed} objects in {pages} pages of 500: {:.0} ms",
        t.elapsed().as_secs_f64() * 1000.0
    );

    // Warm: the same object again and again (its first, cold call excluded).
    timed_estimate(&mut c, "seed", &frame).await;
    let mut warm: Vec<f64> = Vec::new();
    let mut cold: Vec<f64> = Vec::new();
    // Alternate warm and cold calls so that a noisy machine hurts both alike.
    for i in 0..TIMED {
        warm.push(timed_estimate(&mut c, "seed", &frame).await);
        cold.push(timed_estimate(&mut c, &format!("bulk-{:05}", i + 1), &frame).await);
    }
    let (w50, w99) = (percentile(&mut warm, 0.5), percentile(&mut warm, 0.99));
    let (c50, c99) = (percentile(&mut cold, 0.5), percentile(&mut cold, 0.99));
    let loads = metric(&server.http, "sa6d_model_cold_load_duration_seconds_count").await;
    let load_s = metric(&server.http, "sa6d_model_cold_load_duration_seconds_sum").await;
    println!(
        "estimate latency over {TIMED} pairs: warm p50 {w50:.1} ms p99 {w99:.1} ms; \
         cold p50 {c50:.1} ms p99 {c99:.1} ms; overhead p50 {:.1} ms p99 {:.1} ms; \
         mean cold load {:.1} ms",
        c50 - w50,
        c99 - w99,
        1000.0 * load_s / loads
    );

    // Spread over many objects: the cache fills to its budget and stays there.
    let t = Instant::now();
    for i in 0..SPREAD {
        let id = format!("bulk-{:05}", 1 + (i * 7919) % (OBJECTS - 1));
        c.estimate(&[&id], frame.clone()).await.unwrap();
        if (i + 1) % 250 == 0 {
            println!(
                "  {} estimates on distinct objects: RSS {:.0} MB, {} models cached ({:.0} MB)",
                i + 1,
                rss_mb(pid),
                metric(&server.http, "sa6d_models_cached").await,
                metric(&server.http, "sa6d_model_bytes").await / 1e6
            );
        }
    }
    let hits = metric(&server.http, "sa6d_model_cache_hits_total").await;
    let misses = metric(&server.http, "sa6d_model_cache_misses_total").await;
    println!(
        "{SPREAD} estimates spread over the catalogue in {:.0} s: RSS {:.0} MB \
         (budget {CACHE_MB} MB), hit rate {:.3} ({hits} hits, {misses} misses), {} evictions",
        t.elapsed().as_secs_f64(),
        rss_mb(pid),
        hits / (hits + misses),
        metric(&server.http, "sa6d_model_cache_evictions_total").await
    );
}

/// `target/<profile>/sa6d`, the bundled client.
fn cli_binary() -> PathBuf {
    server_binary().with_file_name("sa6d")
}

/// Runs `sa6d load` against one replica for `seconds`, returning its report.
fn load(grpc: &str, data: &Path, concurrency: usize, seconds: u32) -> std::process::Child {
    Command::new(cli_binary())
        .args(["load", "--server", grpc, "--object", "load_obj", "--quiet"])
        .args(["--concurrency", &concurrency.to_string()])
        .args(["--duration", &seconds.to_string()])
        .arg("--dataset")
        .arg(data)
        .args(["--split", "test", "--frames", "1"])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("sa6d load starts")
}

fn report(child: std::process::Child) -> String {
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "sa6d load failed");
    String::from_utf8_lossy(&out.stdout)
        .trim()
        .replace('\n', "\n    ")
}

/// The bundled load client against one replica, then against two replicas at once (one client
/// process each) on one database: correctness under load (errors by code), not scaling — both
/// replicas share this machine's cores.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "measurement; run with --release --ignored --nocapture"]
async fn bench_load_on_one_and_two_replicas() {
    let pg = TempPostgres::start().expect("PostgreSQL cluster");
    let url = pg.url();
    let data = generated_object();
    let scratch = tempfile::tempdir().unwrap();
    let a = start(&url, scratch.path()).await;
    let b = start(&url, scratch.path()).await;
    let mut c = Client::connect(ConnectOptions::new(a.grpc.clone()))
        .await
        .unwrap();
    c.create_object("load_obj", "").await.unwrap();
    c.add_references("load_obj", references(data.path()))
        .await
        .unwrap();
    c.register("load_obj").await.unwrap();
    let seconds = 20;
    println!(
        "one replica, 2 clients, {seconds} s:\n    {}",
        report(load(&a.grpc, data.path(), 2, seconds))
    );
    let (on_a, on_b) = (
        load(&a.grpc, data.path(), 1, seconds),
        load(&b.grpc, data.path(), 1, seconds),
    );
    println!(
        "two replicas, 1 client each, {seconds} s:\n  replica A:\n    {}\n  replica B:\n    {}",
        report(on_a),
        report(on_b)
    );
}
