//! The throwaway PostgreSQL clusters themselves (`sa6d_tests::postgres`): two at once, reachable
//! with tokio-postgres, extra databases, and nothing left behind after drop, a panic, or the
//! test process being killed.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use sa6d_tests::postgres::{fresh_database, require_postgres, TempPostgres};
use tokio_postgres::NoTls;

/// Set in the child processes of the tests that start this binary again.
const HOLDER_ENV: &str = "SA6D_PG_HARNESS_HOLDER";

/// Whether a process is still there (a zombie nobody reaps counts as gone).
fn alive(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Ok(stat) => !stat
            .rsplit_once(')')
            .is_some_and(|(_, rest)| rest.trim_start().starts_with('Z')),
        Err(_) => false,
    }
}

/// Waits (bounded) for a process to go.
fn gone_within(pid: u32, limit: Duration) -> bool {
    let deadline = Instant::now() + limit;
    while Instant::now() < deadline {
        if !alive(pid) {
            return true;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    !alive(pid)
}

async fn select_one(url: &str) -> (i32, String) {
    let (client, conn) = tokio_postgres::connect(url, NoTls)
        .await
        .unwrap_or_else(|e| panic!("connect {url}: {e}"));
    tokio::spawn(conn);
    let row = client
        .query_one("SELECT 1, current_database()::text", &[])
        .await
        .expect("SELECT 1");
    (row.get(0), row.get(1))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_clusters_at_once_serve_queries_and_vanish_on_drop() {
    let starts: Vec<_> = (0..2)
        .map(|_| std::thread::spawn(require_postgres))
        .collect();
    let clusters: Vec<TempPostgres> = starts
        .into_iter()
        .filter_map(|t| t.join().expect("start thread"))
        .collect();
    if clusters.len() < 2 {
        return; // skipped: PostgreSQL is not installed
    }
    assert_ne!(clusters[0].port(), clusters[1].port());

    for pg in &clusters {
        assert_eq!(select_one(&pg.url()).await, (1, "sa6d".to_owned()));
    }
    let second = clusters[0].database("second_db").expect("second database");
    assert!(second.ends_with("/second_db"), "{second}");
    assert_eq!(select_one(&second).await, (1, "second_db".to_owned()));
    assert!(clusters[0].database("second_db").is_err(), "exists already");
    assert!(clusters[0].database("Bad-Name").is_err(), "name checked");

    let left: Vec<(u32, PathBuf)> = clusters
        .iter()
        .map(|pg| (pg.pid(), pg.dir().to_path_buf()))
        .collect();
    for (pid, dir) in &left {
        assert!(alive(*pid) && dir.join("data").is_dir());
    }
    drop(clusters);
    for (pid, dir) in &left {
        assert!(!alive(*pid), "server {pid} outlived drop");
        assert!(!dir.exists(), "{} outlived drop", dir.display());
    }
}

#[test]
fn a_panicking_test_leaves_nothing_behind() {
    let seen = std::sync::Mutex::new(None::<(u32, PathBuf)>);
    let result = std::panic::catch_unwind(|| {
        let Some(pg) = require_postgres() else {
            return;
        };
        *seen.lock().unwrap() = Some((pg.pid(), pg.dir().to_path_buf()));
        panic!("a test failing while it holds a cluster");
    });
    let Some((pid, dir)) = seen.into_inner().unwrap() else {
        return; // skipped: PostgreSQL is not installed
    };
    assert!(result.is_err());
    assert!(!alive(pid), "server {pid} outlived the panic");
    assert!(!dir.exists(), "{} outlived the panic", dir.display());
}

/// Not a test of its own: the cluster holder that the next test starts and kills.
#[test]
#[ignore = "run by no_server_outlives_a_killed_test_process"]
fn holder_of_a_cluster_until_killed() {
    if std::env::var_os(HOLDER_ENV).is_none() {
        return;
    }
    let pg = TempPostgres::start().expect("cluster");
    println!("HOLDING {} {}", pg.pid(), pg.dir().display());
    std::thread::sleep(Duration::from_secs(120));
}

#[test]
fn no_server_outlives_a_killed_test_process() {
    if sa6d_tests::postgres::find_bindir().is_none() {
        let _ = require_postgres(); // prints the skip, or fails under CI
        return;
    }
    let mut holder = Command::new(std::env::current_exe().expect("test binary"))
        .args(["--ignored", "--exact", "holder_of_a_cluster_until_killed"])
        .arg("--nocapture")
        .env(HOLDER_ENV, "1")
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("start the holder");
    let stdout = holder.stdout.take().expect("stdout");
    let line = BufReader::new(stdout)
        .lines()
        .map_while(Result::ok)
        .find(|l| l.starts_with("HOLDING "))
        .expect("the holder reports its cluster");
    let mut parts = line.split_whitespace().skip(1);
    let pid: u32 = parts.next().unwrap().parse().unwrap();
    let dir = Path::new(parts.next().unwrap()).to_path_buf();
    assert!(alive(pid));

    let holder_pid = holder.id();
    holder.kill().expect("SIGKILL the holder");
    holder.wait().expect("reap the holder");
    let gone = gone_within(pid, Duration::from_secs(15));
    // A killed process runs no destructors: its cluster and template are this test's to remove.
    let _ = std::fs::remove_dir_all(&dir);
    let template = format!("sa6d-pg-template-{holder_pid}-");
    for e in std::fs::read_dir(dir.parent().unwrap()).unwrap().flatten() {
        if e.file_name().to_string_lossy().starts_with(&template) {
            let _ = std::fs::remove_dir_all(e.path());
        }
    }
    assert!(gone, "server {pid} outlived its killed test process");
}

/// Not a test of its own: uses the shared cluster and exits normally, for the next test.
#[tokio::test]
#[ignore = "run by shared_cluster_is_removed_when_the_process_exits"]
async fn holder_of_the_shared_cluster() {
    if std::env::var_os(HOLDER_ENV).is_none() {
        return;
    }
    let a = fresh_database().expect("shared cluster");
    let b = fresh_database().expect("shared cluster");
    assert_ne!(a, b);
    let (client, conn) = tokio_postgres::connect(&b, NoTls).await.expect("connect");
    tokio::spawn(conn);
    let row = client
        .query_one("SELECT current_setting('data_directory')", &[])
        .await
        .expect("data directory");
    let data = PathBuf::from(row.get::<_, String>(0));
    let pid = std::fs::read_to_string(data.join("postmaster.pid")).expect("postmaster.pid");
    let pid = pid.lines().next().unwrap();
    println!("HOLDING {pid} {}", data.parent().unwrap().display());
}

#[test]
fn shared_cluster_is_removed_when_the_process_exits() {
    if sa6d_tests::postgres::find_bindir().is_none() {
        let _ = require_postgres(); // prints the skip, or fails under CI
        return;
    }
    let holder = Command::new(std::env::current_exe().expect("test binary"))
        .args(["--ignored", "--exact", "holder_of_the_shared_cluster"])
        .arg("--nocapture")
        .env(HOLDER_ENV, "1")
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("start the holder");
    let holder_pid = holder.id();
    let out = holder.wait_with_output().expect("run the holder");
    assert!(out.status.success(), "holder failed: {}", out.status);
    let stdout = String::from_utf8_lossy(&out.stdout);
    let line = stdout
        .lines()
        .find(|l| l.starts_with("HOLDING "))
        .unwrap_or_else(|| panic!("no report from the holder: {stdout}"));
    let mut parts = line.split_whitespace().skip(1);
    let pid: u32 = parts.next().unwrap().parse().unwrap();
    let dir = Path::new(parts.next().unwrap());
    assert!(!alive(pid), "shared server {pid} outlived its process");
    assert!(!dir.exists(), "{} outlived its process", dir.display());
    let template = format!("sa6d-pg-template-{holder_pid}-");
    let left: Vec<_> = std::fs::read_dir(dir.parent().unwrap())
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with(&template))
        .map(|e| e.path())
        .collect();
    assert!(left.is_empty(), "template outlived its process: {left:?}");
}
