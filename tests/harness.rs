//! Boots the real server (both listeners on 127.0.0.1:0) over a temporary data directory, and
//! builds the clients that talk to it.

use std::path::{Path, PathBuf};

use sa6d::api::run::{start, ServerHandle};
use sa6d::config::Config;
use sa6d::engine::contract::PoseEngine;
use sa6d_client::{Client, ConnectOptions};

/// A config for a server on free loopback ports over `data_dir`.
pub fn config(data_dir: &Path) -> Config {
    Config::for_loopback(data_dir.to_path_buf())
}

/// Starts a server; panics with the reason if it cannot.
pub async fn boot<E: PoseEngine>(config: Config, engine: E) -> ServerHandle<E> {
    start(config, engine).await.expect("server starts")
}

/// gRPC URL of a running server.
pub fn grpc_url<E: PoseEngine>(h: &ServerHandle<E>) -> String {
    format!("http://{}", h.grpc_addr)
}

/// HTTP base URL of a running server.
pub fn http_url<E: PoseEngine>(h: &ServerHandle<E>) -> String {
    format!("http://{}", h.http_addr)
}

/// A typed gRPC client, with the key when given.
pub async fn client<E: PoseEngine>(h: &ServerHandle<E>, api_key: Option<&str>) -> Client {
    let mut o = ConnectOptions::new(grpc_url(h));
    o.api_key = api_key.map(str::to_owned);
    Client::connect(o).await.expect("client connects")
}

/// Every file under the data directory with its bytes, to show that nothing changed.
pub fn snapshot(data_dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    let dir = data_dir.join("objects");
    if let Ok(entries) = std::fs::read_dir(&dir) {
        for e in entries.flatten() {
            out.push((e.path(), std::fs::read(e.path()).unwrap_or_default()));
        }
    }
    out.sort();
    out
}
