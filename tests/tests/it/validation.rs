//! Every bad input is refused at the edge with the right code and the field, over both
//! protocols, and nothing stored changes.

use sa6d_client::{bad_request_fields, pb};
use sa6d_tests::engine::CentroidTestEngine;
use sa6d_tests::fixtures::{self, QUERY_CENTRE_MM};
use sa6d_tests::harness::{boot, client, config, http_url, snapshot};
use tonic::Code;

use super::{post_json, register_sphere};

fn raw_rgb(f: &mut pb::Frame) -> &mut pb::RawRgb {
    match f.rgb.as_mut().unwrap().data.as_mut().unwrap() {
        pb::color_image::Data::Raw(r) => r,
        pb::color_image::Data::Encoded(_) => panic!("raw fixture expected"),
    }
}

fn raw_depth(f: &mut pb::Frame) -> &mut pb::RawDepth {
    match f.depth.as_mut().unwrap().data.as_mut().unwrap() {
        pb::depth_image::Data::Raw(r) => r,
        pb::depth_image::Data::Png16(_) => panic!("raw fixture expected"),
    }
}

/// Frames that must be refused, with the field the error must name.
fn bad_frames() -> Vec<(&'static str, pb::Frame)> {
    let good = fixtures::query_frame;
    let mut cases = Vec::new();
    let mut f = good();
    raw_rgb(&mut f).rgb8.truncate(100);
    cases.push(("frame.rgb.raw.rgb8", f));
    let mut f = good();
    raw_depth(&mut f).u16_le.push(0);
    cases.push(("frame.depth.raw.u16_le", f));
    for scale in [0.0, -1.0, f64::NAN] {
        let mut f = good();
        f.depth.as_mut().unwrap().depth_scale_mm = scale;
        cases.push(("frame.depth.depth_scale_mm", f));
    }
    let mut f = good();
    f.intrinsics.as_mut().unwrap().fx = f64::NAN;
    cases.push(("frame.intrinsics.fx", f));
    let mut f = good();
    f.intrinsics.as_mut().unwrap().fy = -5.0;
    cases.push(("frame.intrinsics.fy", f));
    // PNG colour 128×96 with PNG depth of another size: caught when decoding.
    let mut f = fixtures::png_frame(&fixtures::render(QUERY_CENTRE_MM, true));
    let small =
        image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(64, 48, vec![5000; 64 * 48])
            .unwrap();
    let mut png = Vec::new();
    small
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .unwrap();
    f.depth.as_mut().unwrap().data = Some(pb::depth_image::Data::Png16(png));
    cases.push(("frame.depth", f));
    // 8-bit depth PNG.
    let mut f = fixtures::png_frame(&fixtures::render(QUERY_CENTRE_MM, true));
    let grey = image::GrayImage::new(fixtures::WIDTH, fixtures::HEIGHT);
    let mut png = Vec::new();
    grey.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .unwrap();
    f.depth.as_mut().unwrap().data = Some(pb::depth_image::Data::Png16(png));
    cases.push(("frame.depth.png16", f));
    let mut f = good();
    f.rgb = Some(pb::ColorImage {
        data: Some(pb::color_image::Data::Encoded(b"not an image".to_vec())),
    });
    cases.push(("frame.rgb.encoded", f));
    let mut f = good();
    f.intrinsics = None;
    cases.push(("frame.intrinsics", f));
    cases
}

/// References that must be refused (as the second of two, so "all or nothing" is shown too).
fn bad_references() -> Vec<(&'static str, pb::ReferenceFrame)> {
    let good = || fixtures::references(1, 5, false).remove(0);
    let mut cases = Vec::new();
    let mut r = good();
    r.camera_from_object.as_mut().unwrap().rotation =
        vec![2.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
    cases.push(("references[1].camera_from_object.rotation", r));
    let mut r = good();
    r.camera_from_object.as_mut().unwrap().rotation =
        vec![-1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
    cases.push(("references[1].camera_from_object.rotation", r));
    let mut r = good();
    r.camera_from_object.as_mut().unwrap().rotation[4] = f64::NAN;
    cases.push(("references[1].camera_from_object.rotation", r));
    let mut r = good();
    r.camera_from_object.as_mut().unwrap().translation_mm[0] = f64::INFINITY;
    cases.push(("references[1].camera_from_object.translation_mm", r));
    let mut r = good();
    r.camera_from_object.as_mut().unwrap().translation_mm[2] = -100.0;
    cases.push(("references[1].camera_from_object.translation_mm", r));
    let mut r = good();
    r.camera_from_object = None;
    cases.push(("references[1].camera_from_object", r));
    let mut r = good();
    r.frame
        .as_mut()
        .unwrap()
        .depth
        .as_mut()
        .unwrap()
        .depth_scale_mm = 0.0;
    cases.push(("references[1].frame.depth.depth_scale_mm", r));
    cases
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn each_bad_input_gets_the_right_code_and_field_and_changes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let h = boot(config(dir.path()), CentroidTestEngine::default()).await;
    let mut c = client(&h, None).await;
    let base = http_url(&h);
    register_sphere(&mut c, "obj", 3, 3).await;
    c.create_object("fresh", "").await.unwrap();
    let stored = snapshot(dir.path());
    let objects = c.list_objects().await.unwrap();

    for (field, frame) in bad_frames() {
        let s = c.estimate(&["obj"], frame.clone()).await.unwrap_err();
        assert_eq!(s.code(), Code::InvalidArgument, "{field}: {s:?}");
        assert_eq!(
            bad_request_fields(&s).first().map(|f| f.0.as_str()),
            Some(field),
            "{s:?}"
        );
        let k = frame.intrinsics.unwrap_or_default();
        if frame
            .depth
            .as_ref()
            .is_some_and(|d| d.depth_scale_mm.is_nan())
            || k.fx.is_nan()
        {
            continue; // JSON has no NaN (serde_json writes null); covered over gRPC.
        }
        let req = serde_json::json!({"objectIds": ["obj"], "frame": frame});
        let (status, body) = post_json(&format!("{base}/v1/estimate"), &req, None).await;
        assert_eq!(status, 400, "{field}: {body}");
        assert_eq!(body["field"], field, "{body}");
        assert_eq!(body["code"], "INVALID_ARGUMENT");
    }

    for (field, bad) in bad_references() {
        let refs = vec![fixtures::references(1, 4, false).remove(0), bad];
        let s = c.add_references("fresh", refs.clone()).await.unwrap_err();
        assert_eq!(s.code(), Code::InvalidArgument, "{field}: {s:?}");
        assert_eq!(
            bad_request_fields(&s).first().map(|f| f.0.as_str()),
            Some(field),
            "{s:?}"
        );
        let (status, body) = post_json(
            &format!("{base}/v1/objects/fresh/references"),
            &serde_json::json!({"references": refs}),
            None,
        )
        .await;
        let pose = refs[1].camera_from_object.clone().unwrap_or_default();
        let finite = pose
            .rotation
            .iter()
            .chain(&pose.translation_mm)
            .all(|v| v.is_finite());
        // JSON cannot carry NaN or infinity (serde_json writes null): then the body is refused.
        let expected = if finite { field } else { "body" };
        assert_eq!(
            (status, body["field"].as_str()),
            (400, Some(expected)),
            "{body}"
        );
    }

    // Unknown objects, wrong states, bad ids.
    let s = c
        .estimate(&["nobody"], fixtures::query_frame())
        .await
        .unwrap_err();
    assert_eq!(s.code(), Code::NotFound);
    let (status, _) = post_json(
        &format!("{base}/v1/estimate"),
        &serde_json::json!({"objectIds": ["nobody"], "frame": fixtures::query_frame()}),
        None,
    )
    .await;
    assert_eq!(status, 404);
    let s = c
        .estimate(&["fresh"], fixtures::query_frame())
        .await
        .unwrap_err();
    assert_eq!(s.code(), Code::FailedPrecondition);
    assert_eq!(
        c.register("fresh").await.unwrap_err().code(),
        Code::FailedPrecondition
    );
    assert_eq!(
        c.add_references("nobody", fixtures::references(1, 1, false))
            .await
            .unwrap_err()
            .code(),
        Code::NotFound
    );
    assert_eq!(
        c.create_object("obj", "").await.unwrap_err().code(),
        Code::AlreadyExists
    );
    let s = c.create_object("../escape", "").await.unwrap_err();
    assert_eq!(
        bad_request_fields(&s).first().map(|f| f.0.as_str()),
        Some("object_id")
    );
    let (status, body) = post_json(
        &format!("{base}/v1/objects"),
        &serde_json::json!({"objectId": "a b"}),
        None,
    )
    .await;
    assert_eq!((status, body["field"].as_str()), (400, Some("object_id")));
    let (status, body) = post_json(
        &format!("{base}/v1/objects"),
        &serde_json::json!({"objectId": "obj"}),
        None,
    )
    .await;
    assert_eq!(
        (status, body["code"].as_str()),
        (409, Some("ALREADY_EXISTS"))
    );
    let r = reqwest::Client::new()
        .post(format!("{base}/v1/estimate"))
        .body("{not json")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 400);
    assert_eq!(r.headers()["content-type"], "application/problem+json");
    let body: serde_json::Value = r.json().await.unwrap();
    assert_eq!(body["field"], "body");
    let mut dup = pb::EstimateRequest {
        object_ids: vec!["obj".into(), "obj".into()],
        frame: Some(fixtures::query_frame()),
        ..Default::default()
    };
    let s = c.estimate_with(dup.clone()).await.unwrap_err();
    assert_eq!(
        bad_request_fields(&s).first().map(|f| f.0.as_str()),
        Some("object_ids[1]")
    );
    dup.object_ids.pop();
    for bad in [f32::NAN, 7.0, -1.5] {
        dup.min_confidence = Some(bad);
        let s = c.estimate_with(dup.clone()).await.unwrap_err();
        assert_eq!(
            bad_request_fields(&s).first().map(|f| f.0.as_str()),
            Some("min_confidence"),
            "min_confidence {bad}"
        );
    }

    assert_eq!(
        snapshot(dir.path()),
        stored,
        "a refused request changed the store"
    );
    assert_eq!(c.list_objects().await.unwrap(), objects);
    h.shutdown().await.unwrap();
}
