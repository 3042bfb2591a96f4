//! Both edges over one core: the same pose through gRPC and HTTP, streams, health and docs.

use sa6d_client::pb;
use sa6d_tests::engine::CentroidTestEngine;
use sa6d_tests::fixtures::{self, QUERY_CENTRE_MM};
use sa6d_tests::harness::{boot, client, config, http_url};

use super::{distance, post_json, register_sphere, translation};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn register_and_estimate_over_grpc_and_http_give_the_same_pose() {
    let dir = tempfile::tempdir().unwrap();
    let h = boot(config(dir.path()), CentroidTestEngine::default()).await;
    let mut c = client(&h, None).await;
    let base = http_url(&h);

    // gRPC registration from PNG-encoded references.
    let obj = register_sphere(&mut c, "sphere", 8, 1).await;
    assert_eq!(obj.state, pb::ObjectState::Registered as i32);
    assert_eq!(obj.reference_count, 8);
    let report = obj.report.unwrap();
    assert!(
        (report.diameter_mm - 80.0).abs() < 6.0,
        "diameter {}",
        report.diameter_mm
    );

    // HTTP registration of the same views, sent as raw buffers.
    let (s, body) = post_json(
        &format!("{base}/v1/objects"),
        &serde_json::json!({"objectId": "sphere_http"}),
        None,
    )
    .await;
    assert_eq!(s, 201, "{body}");
    let refs = serde_json::to_value(fixtures::references(8, 1, false)).unwrap();
    let (s, body) = post_json(
        &format!("{base}/v1/objects/sphere_http/references"),
        &serde_json::json!({"references": refs}),
        None,
    )
    .await;
    assert_eq!(
        (s, body["referenceCount"].as_u64()),
        (200, Some(8)),
        "{body}"
    );
    let (s, body) = post_json(
        &format!("{base}/v1/objects/sphere_http/register"),
        &serde_json::json!({}),
        None,
    )
    .await;
    assert_eq!(s, 200, "{body}");
    assert_eq!(body["object"]["state"], "OBJECT_STATE_REGISTERED");

    // The same frame through both edges and both models.
    let grpc = c
        .estimate(&["sphere", "sphere_http"], fixtures::query_frame())
        .await
        .unwrap();
    let req = serde_json::json!({"objectIds": ["sphere", "sphere_http"], "frame": fixtures::query_frame()});
    let (s, body) = post_json(&format!("{base}/v1/estimate"), &req, None).await;
    assert_eq!(s, 200, "{body}");
    let http: pb::EstimateResponse = serde_json::from_value(body).unwrap();
    assert_eq!(grpc.estimates.len(), 2);
    for (g, w) in grpc.estimates.iter().zip(&http.estimates) {
        assert_eq!(g.object_id, w.object_id);
        // Same numbers; proto3 JSON's float printing may move the last bit of an f64.
        let (gp, wp) = (
            g.camera_from_object.as_ref().unwrap(),
            w.camera_from_object.as_ref().unwrap(),
        );
        let flat = |p: &pb::Pose| {
            p.rotation
                .iter()
                .chain(&p.translation_mm)
                .copied()
                .collect::<Vec<f64>>()
        };
        let (a, b) = (flat(gp), flat(wp));
        assert_eq!(a.len(), 12);
        for (x, y) in a.iter().zip(&b) {
            assert!(
                (x - y).abs() <= 1e-9 * x.abs().max(1.0),
                "gRPC and HTTP poses differ: {gp:?} vs {wp:?}"
            );
        }
        assert_eq!(g.mask, w.mask);
        let err = distance(translation(g), QUERY_CENTRE_MM);
        assert!(err < 5.0, "translation error {err:.2} mm");
        assert!(g.mask.as_ref().unwrap().runs.len() > 2);
        let roi = g.roi.unwrap();
        let k = fixtures::intrinsics();
        let u = k.fx * QUERY_CENTRE_MM[0] / QUERY_CENTRE_MM[2] + k.cx;
        assert!((roi.center_u_px as f64 - u).abs() < 2.0);
        assert_eq!(g.stage_timings.len(), 2);
    }
    // PNG and raw encodings of the same views decode to the same frames, hence the same model.
    assert_eq!(
        grpc.estimates[0].camera_from_object,
        grpc.estimates[1].camera_from_object
    );

    // A frame without the object is a normal answer, not an error.
    let empty = fixtures::raw_frame(&fixtures::render(QUERY_CENTRE_MM, false));
    let r = c.estimate(&["sphere"], empty).await.unwrap();
    assert_eq!(r.estimates[0].status, pb::Presence::NotPresent as i32);
    assert!(r.estimates[0].camera_from_object.is_none());

    // List / get agree across edges.
    let list = c.list_objects().await.unwrap();
    assert_eq!(
        list.iter()
            .map(|o| o.object_id.as_str())
            .collect::<Vec<_>>(),
        ["sphere", "sphere_http"]
    );
    let got: pb::Object = reqwest::get(format!("{base}/v1/objects/sphere"))
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(got, c.get_object("sphere").await.unwrap());
    h.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn estimate_stream_follows_a_moving_object_with_priors() {
    let dir = tempfile::tempdir().unwrap();
    let h = boot(config(dir.path()), CentroidTestEngine::default()).await;
    let mut c = client(&h, None).await;
    register_sphere(&mut c, "sphere", 6, 2).await;
    let centres = [[0.0, 0.0, 600.0], [10.0, 5.0, 610.0], [20.0, 10.0, 620.0]];
    // Frame 0 carries an explicit prior (a quarter turn about z); later frames carry none, so
    // the server must feed each frame's pose forward as the next prior.
    let quarter_turn = vec![0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0];
    let requests = centres
        .iter()
        .enumerate()
        .map(|(i, t)| pb::EstimateRequest {
            // Later messages leave the ids empty: "the same as before".
            object_ids: if i == 0 {
                vec!["sphere".into()]
            } else {
                vec![]
            },
            frame: Some(fixtures::raw_frame(&fixtures::render(*t, true))),
            priors: if i == 0 {
                [(
                    "sphere".to_string(),
                    pb::Pose {
                        rotation: quarter_turn.clone(),
                        translation_mm: t.to_vec(),
                    },
                )]
                .into()
            } else {
                Default::default()
            },
            ..Default::default()
        })
        .collect();
    let out = c.estimate_stream(requests).await.unwrap();
    assert_eq!(
        out.iter().map(|r| r.frame_index).collect::<Vec<_>>(),
        [0, 1, 2]
    );
    for (r, t) in out.iter().zip(centres) {
        let err = distance(translation(&r.estimates[0]), t);
        assert!(err < 5.0, "frame {} error {err:.2} mm", r.frame_index);
        // The test engine answers with its prior's rotation: every frame keeps the quarter turn.
        let rotation = &r.estimates[0].camera_from_object.as_ref().unwrap().rotation;
        let off = rotation
            .iter()
            .zip(&quarter_turn)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(off < 1e-5, "frame {} rotation {rotation:?}", r.frame_index);
    }
    // Without the stream's memory, a unary call falls back to the model's rotation.
    let unary = c
        .estimate(
            &["sphere"],
            fixtures::raw_frame(&fixtures::render(centres[1], true)),
        )
        .await
        .unwrap();
    let rotation = &unary.estimates[0]
        .camera_from_object
        .as_ref()
        .unwrap()
        .rotation;
    assert!(rotation
        .iter()
        .zip(&quarter_turn)
        .any(|(a, b)| (a - b).abs() > 1e-3));
    h.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_ready_metrics_docs_and_reflection_answer() {
    let dir = tempfile::tempdir().unwrap();
    let h = boot(config(dir.path()), CentroidTestEngine::default()).await;
    let base = http_url(&h);
    for path in ["/health", "/ready", "/docs", "/docs/openapi.json"] {
        let r = reqwest::get(format!("{base}{path}")).await.unwrap();
        assert_eq!(r.status(), 200, "{path}");
    }
    let page = reqwest::get(format!("{base}/docs")).await.unwrap();
    assert!(page.headers()["content-type"]
        .to_str()
        .unwrap()
        .starts_with("text/html"));
    assert!(page.text().await.unwrap().contains("/v1/estimate"));
    let doc: serde_json::Value = reqwest::get(format!("{base}/docs/openapi.json"))
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert!(doc["paths"]["/v1/estimate"].is_object());
    let mut c = client(&h, None).await;
    c.list_objects().await.unwrap();
    let metrics = reqwest::get(format!("{base}/metrics"))
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(
        metrics.contains(
            "sa6d_requests_total{protocol=\"grpc\",method=\"ListObjects\",code=\"OK\"} 1"
        ),
        "{metrics}"
    );
    assert!(metrics.contains("sa6d_ready 1"));
    let channel = tonic::transport::Endpoint::from_shared(format!("http://{}", h.grpc_addr))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    let r = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: "sa6d.v1.PoseService".into(),
        })
        .await
        .unwrap();
    assert_eq!(
        r.into_inner().status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );
    h.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reflection_answers_v1_and_v1alpha() {
    use tonic_reflection::pb::{v1, v1alpha};
    let dir = tempfile::tempdir().unwrap();
    let h = boot(config(dir.path()), CentroidTestEngine::default()).await;
    let channel = tonic::transport::Endpoint::from_shared(format!("http://{}", h.grpc_addr))
        .unwrap()
        .connect()
        .await
        .unwrap();

    let list = v1::ServerReflectionRequest {
        host: String::new(),
        message_request: Some(v1::server_reflection_request::MessageRequest::ListServices(
            String::new(),
        )),
    };
    let mut client = v1::server_reflection_client::ServerReflectionClient::new(channel.clone());
    let mut answers = client
        .server_reflection_info(tokio_stream::iter([list]))
        .await
        .unwrap()
        .into_inner();
    let answer = answers.message().await.unwrap().unwrap();
    let Some(v1::server_reflection_response::MessageResponse::ListServicesResponse(services)) =
        answer.message_response
    else {
        panic!("v1: no service list: {answer:?}");
    };
    assert!(services
        .service
        .iter()
        .any(|s| s.name == "sa6d.v1.PoseService"));

    let list = v1alpha::ServerReflectionRequest {
        host: String::new(),
        message_request: Some(
            v1alpha::server_reflection_request::MessageRequest::ListServices(String::new()),
        ),
    };
    let mut client = v1alpha::server_reflection_client::ServerReflectionClient::new(channel);
    let mut answers = client
        .server_reflection_info(tokio_stream::iter([list]))
        .await
        .unwrap()
        .into_inner();
    let answer = answers.message().await.unwrap().unwrap();
    let Some(v1alpha::server_reflection_response::MessageResponse::ListServicesResponse(services)) =
        answer.message_response
    else {
        panic!("v1alpha: no service list: {answer:?}");
    };
    assert!(services
        .service
        .iter()
        .any(|s| s.name == "sa6d.v1.PoseService"));
    h.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ready_and_grpc_health_follow_the_engine() {
    use tonic_health::pb::health_check_response::ServingStatus;
    let dir = tempfile::tempdir().unwrap();
    let engine = CentroidTestEngine::default();
    let broken = engine.broken.clone();
    let h = boot(config(dir.path()), engine).await;
    let base = http_url(&h);
    let channel = tonic::transport::Endpoint::from_shared(format!("http://{}", h.grpc_addr))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let health = tonic_health::pb::health_client::HealthClient::new(channel);
    let status = |mut health: tonic_health::pb::health_client::HealthClient<_>| async move {
        health
            .check(tonic_health::pb::HealthCheckRequest {
                service: "sa6d.v1.PoseService".into(),
            })
            .await
            .unwrap()
            .into_inner()
            .status
    };
    assert_eq!(
        reqwest::get(format!("{base}/ready"))
            .await
            .unwrap()
            .status(),
        200
    );
    assert_eq!(status(health.clone()).await, ServingStatus::Serving as i32);

    broken.store(true, std::sync::atomic::Ordering::SeqCst);
    assert_eq!(
        reqwest::get(format!("{base}/ready"))
            .await
            .unwrap()
            .status(),
        503
    );
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(5);
    while status(health.clone()).await != ServingStatus::NotServing as i32 {
        assert!(
            std::time::Instant::now() < deadline,
            "gRPC health still SERVING"
        );
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }

    broken.store(false, std::sync::atomic::Ordering::SeqCst);
    assert_eq!(
        reqwest::get(format!("{base}/ready"))
            .await
            .unwrap()
            .status(),
        200
    );
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(5);
    while status(health.clone()).await != ServingStatus::Serving as i32 {
        assert!(
            std::time::Instant::now() < deadline,
            "gRPC health not back to SERVING"
        );
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
    h.shutdown().await.unwrap();
}
