//! `POST /v1/estimate/stream`, the NDJSON counterpart of gRPC `EstimateStream`: the same frames
//! give the same answers through both edges, and a bad frame ends the stream with a problem line.

use sa6d_client::pb;
use sa6d_tests::engine::CentroidTestEngine;
use sa6d_tests::fixtures;
use sa6d_tests::harness::{boot, client, config, http_url};

use super::{distance, register_sphere, translation};

/// Three frames of a moving sphere; the first names the object and carries a prior rotation.
fn requests(centres: &[[f64; 3]]) -> Vec<pb::EstimateRequest> {
    let quarter_turn = vec![0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0];
    centres
        .iter()
        .enumerate()
        .map(|(i, t)| pb::EstimateRequest {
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
        .collect()
}

/// Posts NDJSON lines and returns the status, content type and the answer's lines as JSON.
async fn post_ndjson(url: &str, lines: &[String]) -> (u16, String, Vec<serde_json::Value>) {
    let body = lines.join("\n") + "\n";
    let r = reqwest::Client::new()
        .post(url)
        .header("content-type", "application/x-ndjson")
        .body(body)
        .send()
        .await
        .expect("http request");
    let status = r.status().as_u16();
    let kind = r
        .headers()
        .get("content-type")
        .map(|v| v.to_str().unwrap_or("").to_string())
        .unwrap_or_default();
    let text = r.text().await.expect("body");
    let answers = text
        .lines()
        .map(|l| serde_json::from_str(l).expect("each answer line is JSON"))
        .collect();
    (status, kind, answers)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ndjson_stream_matches_the_grpc_stream() {
    let dir = tempfile::tempdir().unwrap();
    let h = boot(config(dir.path()), CentroidTestEngine::default()).await;
    let mut c = client(&h, None).await;
    register_sphere(&mut c, "sphere", 6, 2).await;
    let centres = [[0.0, 0.0, 600.0], [10.0, 5.0, 610.0], [20.0, 10.0, 620.0]];
    let grpc = c.estimate_stream(requests(&centres)).await.unwrap();

    let url = format!("{}/v1/estimate/stream", http_url(&h));
    let lines: Vec<String> = requests(&centres)
        .iter()
        .map(|r| serde_json::to_string(r).unwrap())
        .collect();
    let (status, kind, answers) = post_ndjson(&url, &lines).await;
    assert_eq!(status, 200);
    assert_eq!(kind, "application/x-ndjson");
    assert_eq!(answers.len(), 3, "{answers:?}");
    for ((g, w), t) in grpc.iter().zip(&answers).zip(centres) {
        let w: pb::EstimateResponse = serde_json::from_value(w.clone()).unwrap();
        assert_eq!(g.frame_index, w.frame_index);
        let (ge, we) = (&g.estimates[0], &w.estimates[0]);
        assert!(distance(translation(ge), translation(we)) < 1e-6);
        assert!(distance(translation(we), t) < 5.0);
        // The prior travelled from frame to frame on both edges (the test engine keeps its
        // prior's rotation).
        let (gr, wr) = (
            &ge.camera_from_object.as_ref().unwrap().rotation,
            &we.camera_from_object.as_ref().unwrap().rotation,
        );
        assert!(gr.iter().zip(wr).all(|(a, b)| (a - b).abs() < 1e-9));
        assert!(
            (wr[1] + 1.0).abs() < 1e-5,
            "frame {} lost the prior",
            w.frame_index
        );
    }

    // A bad second frame: the first is answered, then one problem line names the field.
    let mut bad = requests(&centres[..2]);
    bad[1]
        .frame
        .as_mut()
        .unwrap()
        .depth
        .as_mut()
        .unwrap()
        .depth_scale_mm = 0.0;
    let mut lines: Vec<String> = bad
        .iter()
        .map(|r| serde_json::to_string(r).unwrap())
        .collect();
    lines.push(serde_json::to_string(&requests(&centres[..1])[0]).unwrap());
    let (status, _, answers) = post_ndjson(&url, &lines).await;
    assert_eq!(status, 200);
    assert_eq!(
        answers.len(),
        2,
        "the stream ends at the bad frame: {answers:?}"
    );
    assert_eq!(answers[0]["frameIndex"].as_str().unwrap_or("0"), "0");
    assert_eq!(answers[1]["code"], "INVALID_ARGUMENT", "{}", answers[1]);
    assert_eq!(answers[1]["field"], "frame.depth.depth_scale_mm");

    // Not JSON at all.
    let (_, _, answers) = post_ndjson(&url, &["{not json".to_string()]).await;
    assert_eq!(answers.len(), 1);
    assert_eq!(answers[0]["field"], "body");

    h.shutdown().await.unwrap();
}
