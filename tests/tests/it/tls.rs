//! TLS on both listeners with a self-signed certificate made in the test: a client that trusts
//! it gets answers over gRPC and HTTPS, a client that does not is refused, plain text is refused.

use sa6d_client::{Client, ConnectOptions};
use sa6d_tests::engine::CentroidTestEngine;
use sa6d_tests::harness::{boot, config};

use super::register_sphere;

/// A self-signed certificate for 127.0.0.1, written as PEM files: (cert, key).
fn self_signed(dir: &std::path::Path) -> (std::path::PathBuf, std::path::PathBuf, Vec<u8>) {
    let certified =
        rcgen::generate_simple_self_signed(vec!["127.0.0.1".to_string(), "localhost".to_string()])
            .expect("certificate");
    let cert_pem = certified.cert.pem();
    let key_pem = certified.key_pair.serialize_pem();
    let (cert, key) = (dir.join("cert.pem"), dir.join("key.pem"));
    std::fs::write(&cert, &cert_pem).unwrap();
    std::fs::write(&key, key_pem).unwrap();
    (cert, key, cert_pem.into_bytes())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_serves_trusting_clients_and_refuses_others() {
    let dir = tempfile::tempdir().unwrap();
    let pki = tempfile::tempdir().unwrap();
    let (cert, key, cert_pem) = self_signed(pki.path());
    let mut cfg = config(dir.path());
    cfg.tls_cert = Some(cert.clone());
    cfg.tls_key = Some(key);
    let h = boot(cfg, CentroidTestEngine::default()).await;

    // gRPC over TLS, trusting the certificate: the whole flow works.
    let mut opts = ConnectOptions::new(format!("https://{}", h.grpc_addr));
    opts.ca_cert = Some(cert.clone());
    let mut c = Client::connect(opts).await.expect("TLS client connects");
    let obj = register_sphere(&mut c, "tls_sphere", 4, 3).await;
    assert_eq!(obj.reference_count, 4);
    assert_eq!(c.list_objects().await.unwrap().len(), 1);

    // Without the certificate among its roots, the handshake fails.
    let untrusting = Client::connect(ConnectOptions::new(format!("https://{}", h.grpc_addr))).await;
    let refused = match untrusting {
        Err(_) => true,
        Ok(mut c) => c.list_objects().await.is_err(),
    };
    assert!(
        refused,
        "a client that does not trust the certificate got through"
    );

    // Plain-text gRPC to the TLS port gets nothing.
    let plain = Client::connect(ConnectOptions::new(format!("http://{}", h.grpc_addr))).await;
    let refused = match plain {
        Err(_) => true,
        Ok(mut c) => c.list_objects().await.is_err(),
    };
    assert!(refused, "plain text was served on the TLS port");

    // HTTPS with the certificate as the only root.
    let https = reqwest::Client::builder()
        .tls_built_in_root_certs(false)
        .add_root_certificate(reqwest::Certificate::from_pem(&cert_pem).unwrap())
        .build()
        .unwrap();
    let base = format!("https://{}", h.http_addr);
    let r = https.get(format!("{base}/health")).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 200);
    let listed: serde_json::Value = https
        .get(format!("{base}/v1/objects"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(listed["objects"][0]["objectId"], "tls_sphere", "{listed}");
    // Plain HTTP to the TLS port fails.
    let plain_http = reqwest::get(format!("http://{}/health", h.http_addr)).await;
    assert!(
        plain_http.map_or(true, |r| !r.status().is_success()),
        "plain HTTP was served on the TLS port"
    );
    h.shutdown().await.unwrap();
}
