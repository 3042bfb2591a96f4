//! The catalogue at scale: pages over both edges, the state filter, labels and UpdateObject
//! (durable across a restart), and adding references to a registered object.

use std::collections::HashMap;

use sa6d_client::{bad_request_fields, pb, Client};
use sa6d_tests::engine::CentroidTestEngine;
use sa6d_tests::fixtures::{self, QUERY_CENTRE_MM};
use sa6d_tests::harness::{boot, client, config, http_url};
use serde_json::{json, Value};
use tonic::Code;

use super::{distance, post_json, register_sphere, translation};

/// Sends one HTTP request with an optional JSON body; returns the status and the parsed body.
async fn http(method: reqwest::Method, url: &str, body: Option<&Value>) -> (u16, Value) {
    let mut req = reqwest::Client::new().request(method, url);
    if let Some(b) = body {
        req = req.json(b);
    }
    let r = req.send().await.expect("http request");
    let status = r.status().as_u16();
    let text = r.text().await.expect("body");
    (
        status,
        serde_json::from_str(&text).unwrap_or(Value::String(text)),
    )
}

async fn get(url: &str) -> (u16, Value) {
    http(reqwest::Method::GET, url, None).await
}

/// The field of an `INVALID_ARGUMENT` status.
fn field_of(s: &tonic::Status) -> String {
    assert_eq!(s.code(), Code::InvalidArgument, "{s:?}");
    bad_request_fields(s)
        .first()
        .map(|f| f.0.clone())
        .unwrap_or_default()
}

fn labels(pairs: &[(&str, &str)]) -> HashMap<String, String> {
    pairs
        .iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect()
}

async fn create(c: &mut Client, id: &str, name: &str, l: &[(&str, &str)]) -> pb::Object {
    c.raw()
        .create_object(pb::CreateObjectRequest {
            object_id: id.into(),
            display_name: name.into(),
            labels: labels(l),
        })
        .await
        .map(|r| r.into_inner())
        .unwrap_or_else(|s| panic!("create {id}: {s:?}"))
}

/// The ids of one HTTP page and its token ("" when the field is left out, as on the last page).
fn http_page(body: &Value) -> (Vec<String>, String) {
    let ids = body["objects"]
        .as_array()
        .map(|a| {
            a.iter()
                .map(|o| o["objectId"].as_str().unwrap().to_owned())
                .collect()
        })
        .unwrap_or_default();
    let token = body["nextPageToken"].as_str().unwrap_or("").to_owned();
    (ids, token)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pages_of_100_cover_250_objects_in_order_over_grpc_and_http() {
    let dir = tempfile::tempdir().unwrap();
    let h = boot(config(dir.path()), CentroidTestEngine::default()).await;
    let mut c = client(&h, None).await;
    let base = http_url(&h);
    // Created out of order: the listing is ordered by id, not by creation.
    let mut expected: Vec<String> = (0..250).map(|i| format!("obj-{i:03}")).collect();
    for i in 0..250 {
        c.create_object(&expected[i * 7 % 250], "").await.unwrap();
    }
    expected.sort();

    let mut grpc_pages = Vec::new();
    let mut request = pb::ListObjectsRequest {
        page_size: 100,
        ..Default::default()
    };
    loop {
        let page = c.list_page(request.clone()).await.unwrap();
        let ids: Vec<String> = page.objects.into_iter().map(|o| o.object_id).collect();
        grpc_pages.push((ids, page.next_page_token.clone()));
        if page.next_page_token.is_empty() {
            break;
        }
        assert!(grpc_pages.len() < 5, "pages never end");
        request.page_token = page.next_page_token;
    }
    assert_eq!(
        grpc_pages.iter().map(|p| p.0.len()).collect::<Vec<_>>(),
        [100, 100, 50]
    );
    assert!(grpc_pages[..2].iter().all(|p| !p.1.is_empty()));
    let all: Vec<String> = grpc_pages.iter().flat_map(|p| p.0.clone()).collect();
    assert_eq!(all, expected, "gap, duplicate or out of order over gRPC");

    let mut http_pages = Vec::new();
    let mut token = String::new();
    loop {
        let mut url = format!("{base}/v1/objects?page_size=100");
        if !token.is_empty() {
            url.push_str(&format!("&page_token={token}"));
        }
        let (s, body) = get(&url).await;
        assert_eq!(s, 200, "{body}");
        let (ids, next) = http_page(&body);
        http_pages.push((ids, next.clone()));
        if next.is_empty() {
            break;
        }
        assert!(http_pages.len() < 5, "pages never end");
        token = next;
    }
    assert_eq!(http_pages, grpc_pages, "the edges page differently");

    // No page_size: 100; a page_size past the limit gets 1000, so here everything.
    let (s, body) = get(&format!("{base}/v1/objects")).await;
    assert_eq!(s, 200, "{body}");
    let (ids, next) = http_page(&body);
    assert_eq!((ids.len(), next.is_empty()), (100, false));
    let page = c
        .list_page(pb::ListObjectsRequest {
            page_size: 5000,
            ..Default::default()
        })
        .await
        .unwrap();
    assert_eq!(page.objects.len(), 250);
    assert!(page.next_page_token.is_empty());
    let every: Vec<String> = c
        .list_objects()
        .await
        .unwrap()
        .into_iter()
        .map(|o| o.object_id)
        .collect();
    assert_eq!(every, expected);
    h.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn state_filters_registered_from_collecting_objects_page_by_page() {
    let dir = tempfile::tempdir().unwrap();
    let h = boot(config(dir.path()), CentroidTestEngine::default()).await;
    let mut c = client(&h, None).await;
    let base = http_url(&h);
    register_sphere(&mut c, "b-reg", 3, 1).await;
    register_sphere(&mut c, "d-reg", 3, 2).await;
    c.create_object("a-col", "").await.unwrap();
    c.create_object("c-col", "").await.unwrap();
    c.add_references("c-col", fixtures::references(2, 3, false))
        .await
        .unwrap();
    c.create_object("e-col", "").await.unwrap();

    for (state, query, expected) in [
        (
            pb::ObjectState::Registered,
            "registered",
            &["b-reg", "d-reg"][..],
        ),
        (
            pb::ObjectState::Collecting,
            "collecting",
            &["a-col", "c-col", "e-col"][..],
        ),
        (
            pb::ObjectState::Unspecified,
            "",
            &["a-col", "b-reg", "c-col", "d-reg", "e-col"][..],
        ),
    ] {
        // Pages of one: the filter holds across tokens and the last match ends the listing.
        let mut seen = Vec::new();
        let mut request = pb::ListObjectsRequest {
            page_size: 1,
            state: state as i32,
            ..Default::default()
        };
        loop {
            let page = c.list_page(request.clone()).await.unwrap();
            assert!(page.objects.len() <= 1);
            for o in &page.objects {
                if state != pb::ObjectState::Unspecified {
                    assert_eq!(o.state, state as i32, "{o:?}");
                }
                seen.push(o.object_id.clone());
            }
            if page.next_page_token.is_empty() {
                break;
            }
            request.page_token = page.next_page_token;
        }
        assert_eq!(seen, expected, "{state:?} over gRPC");
        let (s, body) = get(&format!("{base}/v1/objects?state={query}")).await;
        assert_eq!(s, 200, "{body}");
        assert_eq!(http_page(&body), (seen, String::new()), "{query} over HTTP");
    }
    // The enum's own names work too, in any case.
    for query in ["OBJECT_STATE_REGISTERED", "Registered"] {
        let (s, body) = get(&format!("{base}/v1/objects?state={query}")).await;
        assert_eq!(s, 200, "{body}");
        assert_eq!(http_page(&body).0, ["b-reg", "d-reg"], "{query}");
    }
    h.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_list_requests_are_refused_naming_the_field() {
    let dir = tempfile::tempdir().unwrap();
    let h = boot(config(dir.path()), CentroidTestEngine::default()).await;
    let mut c = client(&h, None).await;
    let base = http_url(&h);
    c.create_object("a", "").await.unwrap();

    for (request, field) in [
        (
            pb::ListObjectsRequest {
                page_token: "garbage".into(),
                ..Default::default()
            },
            "page_token",
        ),
        (
            pb::ListObjectsRequest {
                page_token: "o1.zz".into(),
                ..Default::default()
            },
            "page_token",
        ),
        (
            pb::ListObjectsRequest {
                state: 7,
                ..Default::default()
            },
            "state",
        ),
    ] {
        let s = c.list_page(request.clone()).await.unwrap_err();
        assert_eq!(field_of(&s), field, "{request:?}");
    }
    for (query, field) in [
        ("page_token=garbage", "page_token"),
        ("page_size=abc", "page_size"),
        ("page_size=-1", "page_size"),
        ("state=done", "state"),
        ("state=3", "state"),
        ("colour=red", "query"),
    ] {
        let (s, body) = get(&format!("{base}/v1/objects?{query}")).await;
        assert_eq!((s, body["code"].as_str()), (400, Some("INVALID_ARGUMENT")));
        assert_eq!(body["field"], field, "{query}: {body}");
    }
    // The unknown parameter is named in the detail.
    let (_, body) = get(&format!("{base}/v1/objects?colour=red")).await;
    assert!(
        body["detail"].as_str().unwrap().contains("colour"),
        "{body}"
    );
    h.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn labels_and_names_change_through_update_and_survive_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    let h = boot(config(dir.path()), CentroidTestEngine::default()).await;
    let mut c = client(&h, None).await;
    let base = http_url(&h);

    let a = create(&mut c, "a", "Mug", &[("sku", "A-1"), ("bin/row", "3")]).await;
    assert_eq!(a.labels, labels(&[("sku", "A-1"), ("bin/row", "3")]));
    assert_eq!(a.model_version, 0);
    let (s, body) = post_json(
        &format!("{base}/v1/objects"),
        &json!({"objectId": "b", "displayName": "Bowl", "labels": {"sku": "B-2"}}),
        None,
    )
    .await;
    assert_eq!(s, 201, "{body}");
    assert_eq!(body["labels"], json!({"sku": "B-2"}));

    // Bad keys are named, on both edges, at create and at update.
    let s = c
        .raw()
        .create_object(pb::CreateObjectRequest {
            object_id: "c".into(),
            labels: labels(&[("-x", "1")]),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(field_of(&s), "labels[\"-x\"]");
    let (s, body) = post_json(
        &format!("{base}/v1/objects"),
        &json!({"objectId": "c", "labels": {"a b": "1"}}),
        None,
    )
    .await;
    assert_eq!((s, body["field"].as_str()), (400, Some("labels[\"a b\"]")));
    let update = |r: pb::UpdateObjectRequest| {
        let mut c = c.clone();
        async move { c.update_object(r).await }
    };
    let s = update(pb::UpdateObjectRequest {
        object_id: "a".into(),
        labels: labels(&[("ok", "1"), ("/bad", "2")]),
        ..Default::default()
    })
    .await
    .unwrap_err();
    assert_eq!(field_of(&s), "labels[\"/bad\"]");

    // No mask: only what is set changes.
    let o = update(pb::UpdateObjectRequest {
        object_id: "a".into(),
        display_name: "Red mug".into(),
        ..Default::default()
    })
    .await
    .unwrap();
    assert_eq!(o.display_name, "Red mug");
    assert_eq!(o.labels, a.labels, "labels changed without being named");
    let o = update(pb::UpdateObjectRequest {
        object_id: "a".into(),
        labels: labels(&[("sku", "A-2")]),
        ..Default::default()
    })
    .await
    .unwrap();
    assert_eq!(
        (o.display_name.as_str(), o.labels),
        ("Red mug", labels(&[("sku", "A-2")]))
    );
    // A mask changes exactly its fields, to empty values too.
    let o = update(pb::UpdateObjectRequest {
        object_id: "b".into(),
        display_name: "ignored".into(),
        update_mask: vec!["labels".into()],
        ..Default::default()
    })
    .await
    .unwrap();
    assert_eq!((o.display_name.as_str(), o.labels.len()), ("Bowl", 0));
    let o = update(pb::UpdateObjectRequest {
        object_id: "b".into(),
        labels: labels(&[("ignored", "1")]),
        update_mask: vec!["display_name".into()],
        ..Default::default()
    })
    .await
    .unwrap();
    assert_eq!((o.display_name.as_str(), o.labels.len()), ("", 0));

    for (request, field) in [
        (
            pb::UpdateObjectRequest {
                object_id: "a".into(),
                update_mask: vec!["colour".into()],
                ..Default::default()
            },
            "update_mask",
        ),
        (
            pb::UpdateObjectRequest {
                object_id: "a".into(),
                ..Default::default()
            },
            "update_mask",
        ),
        (
            pb::UpdateObjectRequest {
                object_id: "a/b".into(),
                display_name: "x".into(),
                ..Default::default()
            },
            "object_id",
        ),
    ] {
        let s = update(request.clone()).await.unwrap_err();
        assert_eq!(field_of(&s), field, "{request:?}");
    }
    let s = update(pb::UpdateObjectRequest {
        object_id: "nope".into(),
        display_name: "x".into(),
        ..Default::default()
    })
    .await
    .unwrap_err();
    assert_eq!(s.code(), Code::NotFound, "{s:?}");

    // PATCH: the same message as the body; the path names the object.
    let patch = |id: &str, body: Value| {
        let url = format!("{base}/v1/objects/{id}");
        async move { http(reqwest::Method::PATCH, &url, Some(&body)).await }
    };
    let (s, body) = patch(
        "b",
        json!({"labels": {"sku": "B-3", "bin": "7"}, "updateMask": ["labels"]}),
    )
    .await;
    assert_eq!(s, 200, "{body}");
    assert_eq!(body["labels"], json!({"sku": "B-3", "bin": "7"}));
    let (s, body) = patch("b", json!({"displayName": "Blue bowl"})).await;
    assert_eq!((s, body["displayName"].as_str()), (200, Some("Blue bowl")));
    assert_eq!(body["labels"], json!({"sku": "B-3", "bin": "7"}));
    for (id, request, field) in [
        (
            "b",
            json!({"objectId": "a", "displayName": "x"}),
            "object_id",
        ),
        ("b", json!({"update_mask": ["colour"]}), "update_mask"),
        ("b", json!({}), "update_mask"),
        ("b", json!({"labels": {"-x": "1"}}), "labels[\"-x\"]"),
        ("b", json!({"displayName": 5}), "body"),
    ] {
        let (s, body) = patch(id, request.clone()).await;
        assert_eq!(
            (s, body["field"].as_str()),
            (400, Some(field)),
            "{request}: {body}"
        );
    }
    let (s, body) = patch("nope", json!({"displayName": "x"})).await;
    assert_eq!(
        (s, body["code"].as_str()),
        (404, Some("NOT_FOUND")),
        "{body}"
    );
    let before = c.list_objects().await.unwrap();
    assert_eq!(before.len(), 2, "a refused create stored something");
    h.shutdown().await.unwrap();

    // The file store keeps names and labels across a restart.
    let h = boot(config(dir.path()), CentroidTestEngine::default()).await;
    let mut c = client(&h, None).await;
    let after = c.list_objects().await.unwrap();
    assert_eq!(after, before);
    assert_eq!(after[0].labels, labels(&[("sku", "A-2")]));
    assert_eq!(after[1].display_name, "Blue bowl");
    let (s, body) = get(&format!("{}/v1/objects/b", http_url(&h))).await;
    assert_eq!(
        (s, &body["labels"]),
        (200, &json!({"sku": "B-3", "bin": "7"}))
    );
    h.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn references_added_to_a_registered_object_count_at_the_next_registration() {
    let dir = tempfile::tempdir().unwrap();
    let h = boot(config(dir.path()), CentroidTestEngine::default()).await;
    let mut c = client(&h, None).await;
    let base = http_url(&h);
    let first = register_sphere(&mut c, "mug", 4, 1).await;
    assert_eq!(
        (first.state, first.model_version, first.reference_count),
        (pb::ObjectState::Registered as i32, 1, 4)
    );
    let pose = |r: pb::EstimateResponse| r.estimates[0].camera_from_object.clone();
    let before = c.estimate(&["mug"], fixtures::query_frame()).await.unwrap();
    assert!(distance(translation(&before.estimates[0]), QUERY_CENTRE_MM) < 5.0);

    // More views while registered: stored, and the current model keeps answering.
    let added = c
        .add_references("mug", fixtures::references(3, 2, false))
        .await
        .unwrap();
    assert_eq!((added.added, added.reference_count), (3, 7));
    let refs = serde_json::to_value(fixtures::references(1, 3, false)).unwrap();
    let (s, body) = post_json(
        &format!("{base}/v1/objects/mug/references"),
        &json!({"references": refs}),
        None,
    )
    .await;
    assert_eq!(
        (s, body["referenceCount"].as_u64()),
        (200, Some(8)),
        "{body}"
    );
    let o = c.get_object("mug").await.unwrap();
    assert_eq!(
        (o.state, o.model_version, o.reference_count, o.report),
        (pb::ObjectState::Registered as i32, 1, 8, first.report)
    );
    let during = c.estimate(&["mug"], fixtures::query_frame()).await.unwrap();
    assert_eq!(pose(during), pose(before.clone()), "the old model changed");

    // Registering again builds version 2 from every reference.
    let second = c.register("mug").await.unwrap();
    assert_eq!(
        (second.state, second.model_version, second.reference_count),
        (pb::ObjectState::Registered as i32, 2, 8)
    );
    let after = c.estimate(&["mug"], fixtures::query_frame()).await.unwrap();
    assert!(distance(translation(&after.estimates[0]), QUERY_CENTRE_MM) < 5.0);
    let (s, body) = get(&format!("{base}/v1/objects/mug")).await;
    assert_eq!(
        (s, body["modelVersion"].as_str()),
        (200, Some("2")),
        "{body}"
    );
    let (_, body) = get(&format!("{base}/v1/objects?state=registered")).await;
    assert_eq!(http_page(&body).0, ["mug"]);
    h.shutdown().await.unwrap();

    let h = boot(config(dir.path()), CentroidTestEngine::default()).await;
    let mut c = client(&h, None).await;
    let o = c.get_object("mug").await.unwrap();
    assert_eq!((o.model_version, o.reference_count), (2, 8));
    let restarted = c.estimate(&["mug"], fixtures::query_frame()).await.unwrap();
    assert_eq!(pose(restarted), pose(after));
    h.shutdown().await.unwrap();
}
