//! The container's runtime layout starts: `sa6d-server` copied alone into an empty directory with
//! the runtime part of the set-up cache (`onnxruntime/`, `models/`), exactly what
//! `deploy/Dockerfile` puts in its final stage, and no source tree. The server must come up and
//! answer `/ready` with 200, then stop cleanly on SIGTERM.
//!
//! Skips (with a message) without the set-up cache; fails instead with `SA6D_REQUIRE_MODELS=1`.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use sa6d::infer::{InferConfig, SETUP_COMMAND};

/// The cache folders the image carries (see `deploy/Dockerfile`).
const RUNTIME_CACHE_DIRS: [&str; 2] = ["onnxruntime", "models"];

/// Start-up includes loading ONNX Runtime and a warm-up run of both models.
const READY_WITHIN: Duration = Duration::from_secs(120);

#[test]
fn server_starts_from_the_container_layout() {
    let cache = InferConfig::default().cache_dir;
    if !RUNTIME_CACHE_DIRS.iter().all(|d| cache.join(d).is_dir()) {
        let msg = format!(
            "skipping: no set-up cache at {}; run `{SETUP_COMMAND}` or set SA6D_CACHE_DIR",
            cache.display()
        );
        if std::env::var_os("SA6D_REQUIRE_MODELS").is_some_and(|v| v == "1") {
            panic!("{msg}");
        }
        eprintln!("{msg}");
        return;
    }
    let root = tempfile::tempdir().unwrap();
    let bin = root.path().join("bin/sa6d-server");
    std::fs::create_dir_all(bin.parent().unwrap()).unwrap();
    std::fs::copy(env!("CARGO_BIN_EXE_sa6d-server"), &bin).unwrap();
    for dir in RUNTIME_CACHE_DIRS {
        copy_dir(&cache.join(dir), &root.path().join("cache").join(dir));
    }

    let mut child = Command::new(&bin)
        .current_dir(root.path())
        .env_clear()
        .env("SA6D_CACHE_DIR", root.path().join("cache"))
        .env("SA6D_DATA_DIR", root.path().join("data"))
        .env("SA6D_MODELS_DIR", root.path().join("no-source-tree"))
        .env("SA6D_GRPC_ADDR", "127.0.0.1:0")
        .env("SA6D_HTTP_ADDR", "127.0.0.1:0")
        .env("SA6D_INFERENCE_THREADS", "1")
        .env("RUST_LOG", "info")
        .env("NO_COLOR", "1")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let (addr_tx, addr_rx) = std::sync::mpsc::channel();
    let stderr = child.stderr.take().unwrap();
    let log = std::thread::spawn(move || {
        let mut lines = Vec::new();
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            let line = strip_ansi(&line);
            if let Some(addr) = field(&line, "http_addr=") {
                let _ = addr_tx.send(addr);
            }
            lines.push(line);
        }
        lines
    });

    let started = Instant::now();
    let http = addr_rx.recv_timeout(READY_WITHIN);
    let ready = http.as_ref().ok().and_then(|addr| {
        while started.elapsed() < READY_WITHIN {
            if get_status(addr, "/ready") == Some(200) {
                return Some(started.elapsed());
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        None
    });
    let docs = http
        .as_ref()
        .ok()
        .and_then(|addr| get_status(addr, "/docs"));
    let _ = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status();
    let exit = wait_with_timeout(&mut child, Duration::from_secs(30));
    let lines = log.join().unwrap();
    let log_text = lines.join("\n");
    let took = ready.unwrap_or_else(|| panic!("never ready; server log:\n{log_text}"));
    eprintln!(
        "ready after {:.1} s from the staged layout",
        took.as_secs_f64()
    );
    assert_eq!(docs, Some(200), "/docs; server log:\n{log_text}");
    assert!(
        exit.is_some_and(|s| s.success()),
        "exit {exit:?} after SIGTERM; server log:\n{log_text}"
    );
}

/// The value after `key` in a log line, up to the next space.
fn field(line: &str, key: &str) -> Option<String> {
    let rest = &line[line.find(key)? + key.len()..];
    Some(rest.split_whitespace().next()?.to_string())
}

/// `line` without terminal colour codes.
fn strip_ansi(line: &str) -> String {
    let mut out = String::with_capacity(line.len());
    let mut chars = line.chars();
    while let Some(c) = chars.next() {
        if c == '\x1b' {
            for c in chars.by_ref() {
                if c.is_ascii_alphabetic() {
                    break;
                }
            }
        } else {
            out.push(c);
        }
    }
    out
}

/// The status code of `GET path`, or `None` when nothing answers.
fn get_status(addr: &str, path: &str) -> Option<u16> {
    let mut s = TcpStream::connect(addr).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(5))).ok()?;
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    )
    .ok()?;
    let mut head = [0u8; 12];
    s.read_exact(&mut head).ok()?;
    std::str::from_utf8(&head[9..12]).ok()?.parse().ok()
}

fn wait_with_timeout(
    child: &mut std::process::Child,
    timeout: Duration,
) -> Option<std::process::ExitStatus> {
    let deadline = Instant::now() + timeout;
    while Instant::now() < deadline {
        if let Some(status) = child.try_wait().unwrap() {
            return Some(status);
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let _ = child.kill();
    None
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_dir(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), &target).unwrap();
        }
    }
}
