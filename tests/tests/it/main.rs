//! Black-box tests of sa6d over real sockets: the server boots on 127.0.0.1:0 with a temporary
//! data directory and is driven through the typed gRPC client and plain HTTP/JSON.

mod api;
mod bench;
mod catalogue;
mod eval_remote;
mod limits;
mod load;
mod ndjson;
mod persistence;
mod tls;
mod validation;

use sa6d_client::{pb, Client};
use sa6d_tests::fixtures;

/// Creates `id`, adds `n` seeded references and registers it over gRPC.
pub async fn register_sphere(c: &mut Client, id: &str, n: usize, seed: u64) -> pb::Object {
    c.create_object(id, "red sphere").await.expect("create");
    c.add_references(id, fixtures::references(n, seed, true))
        .await
        .expect("add references");
    c.register(id).await.expect("register")
}

/// The translation of a found estimate, mm.
pub fn translation(e: &pb::ObjectEstimate) -> [f64; 3] {
    assert_eq!(e.status, pb::Presence::Found as i32, "{e:?}");
    let t = &e.camera_from_object.as_ref().expect("pose").translation_mm;
    [t[0], t[1], t[2]]
}

/// Distance between two points, mm.
pub fn distance(a: [f64; 3], b: [f64; 3]) -> f64 {
    (0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>().sqrt()
}

/// POSTs proto3 JSON and returns the status and the parsed body.
pub async fn post_json(
    url: &str,
    body: &serde_json::Value,
    key: Option<&str>,
) -> (u16, serde_json::Value) {
    let mut req = reqwest::Client::new().post(url).json(body);
    if let Some(k) = key {
        req = req.bearer_auth(k);
    }
    let r = req.send().await.expect("http request");
    let status = r.status().as_u16();
    let text = r.text().await.expect("body");
    (
        status,
        serde_json::from_str(&text).unwrap_or(serde_json::Value::String(text)),
    )
}
