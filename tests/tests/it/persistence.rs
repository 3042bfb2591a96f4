//! Durability: a restart keeps every object (and its model), delete is durable, a damaged file
//! is reported and skipped.

use sa6d_client::pb;
use sa6d_tests::engine::CentroidTestEngine;
use sa6d_tests::fixtures;
use sa6d_tests::harness::{boot, client, config, http_url};

use super::register_sphere;

fn summary(objects: &[pb::Object]) -> Vec<(String, i32, u32, Option<pb::RegisterReport>)> {
    objects
        .iter()
        .map(|o| (o.object_id.clone(), o.state, o.reference_count, o.report))
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn restart_keeps_every_object_and_delete_is_durable() {
    let dir = tempfile::tempdir().unwrap();
    let h = boot(config(dir.path()), CentroidTestEngine::default()).await;
    let mut c = client(&h, None).await;
    register_sphere(&mut c, "a", 5, 10).await;
    register_sphere(&mut c, "b", 3, 11).await;
    c.create_object("collecting", "").await.unwrap();
    c.add_references("collecting", fixtures::references(2, 12, false))
        .await
        .unwrap();
    c.create_object("empty", "nothing yet").await.unwrap();
    let before = c.list_objects().await.unwrap();
    let pose_before = c
        .estimate(&["a"], fixtures::query_frame())
        .await
        .unwrap()
        .estimates[0]
        .camera_from_object
        .clone();
    h.shutdown().await.unwrap();

    // A damaged file next to the good ones must not stop the server.
    std::fs::write(
        dir.path().join("objects/broken.sa6dobj"),
        b"SA6DOBJ\0garbage",
    )
    .unwrap();
    let h = boot(config(dir.path()), CentroidTestEngine::default()).await;
    let mut c = client(&h, None).await;
    let after = c.list_objects().await.unwrap();
    assert_eq!(summary(&after), summary(&before));
    assert_eq!(
        after.iter().map(|o| o.created_unix_ms).collect::<Vec<_>>(),
        before.iter().map(|o| o.created_unix_ms).collect::<Vec<_>>()
    );
    let pose_after = c
        .estimate(&["a"], fixtures::query_frame())
        .await
        .unwrap()
        .estimates[0]
        .camera_from_object
        .clone();
    assert_eq!(
        pose_after, pose_before,
        "the reloaded model answers differently"
    );
    let metrics = reqwest::get(format!("{}/metrics", http_url(&h)))
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(
        metrics.contains("sa6d_store_corrupt_files_total 1"),
        "{metrics}"
    );
    // References collected before the restart still register.
    c.add_references("collecting", fixtures::references(2, 13, true))
        .await
        .unwrap();
    let reg = c.register("collecting").await.unwrap();
    assert_eq!(reg.reference_count, 4);
    c.delete_object("b").await.unwrap();
    assert_eq!(
        c.get_object("b").await.unwrap_err().code(),
        tonic::Code::NotFound
    );
    h.shutdown().await.unwrap();

    let h = boot(config(dir.path()), CentroidTestEngine::default()).await;
    let mut c = client(&h, None).await;
    let ids: Vec<String> = c
        .list_objects()
        .await
        .unwrap()
        .into_iter()
        .map(|o| o.object_id)
        .collect();
    assert_eq!(ids, ["a", "collecting", "empty"]);
    assert!(!dir.path().join("objects/b.sa6dobj").exists());
    assert_eq!(
        c.get_object("collecting").await.unwrap().state,
        pb::ObjectState::Registered as i32
    );
    h.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_interrupted_write_never_damages_a_stored_object() {
    let dir = tempfile::tempdir().unwrap();
    let h = boot(config(dir.path()), CentroidTestEngine::default()).await;
    let mut c = client(&h, None).await;
    register_sphere(&mut c, "kept", 4, 20).await;
    let before = c.get_object("kept").await.unwrap();
    h.shutdown().await.unwrap();
    // What a crash mid-save leaves behind: a partial temporary file beside the real one.
    let file = std::fs::read(dir.path().join("objects/kept.sa6dobj")).unwrap();
    std::fs::write(
        dir.path().join("objects/.tmp-kept-99-0"),
        &file[..file.len() / 3],
    )
    .unwrap();
    let h = boot(config(dir.path()), CentroidTestEngine::default()).await;
    let mut c = client(&h, None).await;
    assert_eq!(c.get_object("kept").await.unwrap(), before);
    assert!(
        !dir.path().join("objects/.tmp-kept-99-0").exists(),
        "leftover temp file not cleaned"
    );
    h.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_engine_upgrade_keeps_the_references_and_asks_to_register_again() {
    let dir = tempfile::tempdir().unwrap();
    let h = boot(config(dir.path()), CentroidTestEngine::default()).await;
    let mut c = client(&h, None).await;
    register_sphere(&mut c, "a", 4, 20).await;
    h.shutdown().await.unwrap();

    let upgraded = CentroidTestEngine {
        version_bump: 1,
        ..CentroidTestEngine::default()
    };
    let h = boot(config(dir.path()), upgraded.clone()).await;
    let mut c = client(&h, None).await;
    let a = c.get_object("a").await.unwrap();
    assert_eq!(a.reference_count, 4, "references lost in the upgrade");
    assert_eq!(a.state, pb::ObjectState::Collecting as i32, "{a:?}");
    let err = c
        .estimate(&["a"], fixtures::query_frame())
        .await
        .unwrap_err();
    assert_eq!(err.code(), tonic::Code::FailedPrecondition, "{err:?}");
    assert!(err.message().contains("regist"), "{}", err.message());
    // The kept references register under the new engine, and that survives the next restart.
    assert_eq!(c.register("a").await.unwrap().reference_count, 4);
    h.shutdown().await.unwrap();
    let h = boot(config(dir.path()), upgraded).await;
    let mut c = client(&h, None).await;
    assert_eq!(
        c.get_object("a").await.unwrap().state,
        pb::ObjectState::Registered as i32
    );
    c.estimate(&["a"], fixtures::query_frame()).await.unwrap();
    h.shutdown().await.unwrap();
}
