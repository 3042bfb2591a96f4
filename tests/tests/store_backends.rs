//! The catalogue's contract, run against both backends: files in a temporary directory and a
//! database on a throwaway PostgreSQL cluster (started by the test; skipped with a message when
//! PostgreSQL is not installed, unless `CI` or `SA6D_REQUIRE_POSTGRES` is set).

use std::sync::Arc;
use std::time::Duration;

use sa6d::engine::contract::{RegisterReport, SymmetryKind, SymmetryReport};
use sa6d::error::Error;
use sa6d::math::Intrinsics;
use sa6d::store::{
    self, Change, Labels, ListFilter, ObjectMeta, ObjectStore, ReferenceRecord, StoreSpec,
};
use sa6d_tests::postgres::fresh_database;

fn meta(id: &str) -> ObjectMeta {
    ObjectMeta {
        object_id: id.into(),
        display_name: format!("object {id}"),
        labels: Labels::from([("sku".into(), format!("S-{id}"))]),
        created_unix_ms: 5,
    }
}

fn reference(fill: u8) -> ReferenceRecord {
    ReferenceRecord {
        rgb_encoded: vec![fill; 300],
        depth_png16: vec![fill; 200],
        depth_scale_mm: 0.5,
        intrinsics: Intrinsics {
            fx: 500.0,
            fy: 501.0,
            cx: 320.0,
            cy: 240.0,
        },
        rotation_ijkw: [0.0, 0.0, 0.0, 1.0],
        translation_mm: [1.0, 2.0, 600.0 + fill as f32],
    }
}

fn report(loss: f32) -> RegisterReport {
    RegisterReport {
        loss,
        iterations: 3,
        canonical_points: 100,
        diameter_mm: 80.0,
        time_ms: 12.0,
        symmetry: SymmetryReport {
            kind: SymmetryKind::TextureFixed,
            axis_in_object: [0.0, 0.0, 1.0],
            axis_point_mm: [1.5, -2.0, 40.0],
        },
    }
}

/// A change announced within 2 s (PostgreSQL delivers through LISTEN on its own connection).
async fn next_change(rx: &mut tokio::sync::broadcast::Receiver<Change>) -> Change {
    loop {
        let c = tokio::time::timeout(Duration::from_secs(2), rx.recv())
            .await
            .expect("a change within 2 s")
            .expect("channel open");
        // A (re)connected listener first says "everything"; the test waits for the real one.
        if c != Change::Everything {
            return c;
        }
    }
}

/// Everything but leases and reopening, on one store.
async fn contract(s: Arc<dyn ObjectStore>) {
    let mut changes = s.subscribe();
    s.create(meta("b"), 3).await.unwrap();
    s.create(meta("a"), 3).await.unwrap();
    assert!(matches!(
        s.create(meta("a"), 3).await,
        Err(Error::AlreadyExists(_))
    ));
    s.create(meta("c"), 3).await.unwrap();
    let full = s.create(meta("d"), 3).await.unwrap_err();
    assert!(matches!(full, Error::FailedPrecondition(_)), "{full}");
    assert_eq!(s.count().await.unwrap(), 3);

    let got = s.get("a").await.unwrap();
    assert_eq!(got.meta, meta("a"));
    assert_eq!((got.reference_count, got.model), (0, None));
    assert!(matches!(s.get("zz").await, Err(Error::NotFound(_))));

    let ids =
        |v: Vec<store::ObjectRecord>| v.into_iter().map(|r| r.meta.object_id).collect::<Vec<_>>();
    assert_eq!(
        ids(s.list(None, 10, ListFilter::All).await.unwrap()),
        ["a", "b", "c"]
    );
    assert_eq!(
        ids(s.list(Some("a"), 1, ListFilter::All).await.unwrap()),
        ["b"]
    );
    assert!(s
        .list(Some("c"), 10, ListFilter::All)
        .await
        .unwrap()
        .is_empty());

    let updated = s
        .update(
            "b",
            Some("renamed".into()),
            Some(Labels::from([("bin".into(), "7".into())])),
        )
        .await
        .unwrap();
    assert_eq!(updated.meta.display_name, "renamed");
    assert_eq!(
        updated.meta.labels,
        Labels::from([("bin".into(), "7".into())])
    );
    let name_only = s.update("b", Some("again".into()), None).await.unwrap();
    assert_eq!(
        name_only.meta.labels.len(),
        1,
        "labels untouched when not given"
    );
    assert!(matches!(
        s.update("zz", None, None).await,
        Err(Error::NotFound(_))
    ));

    assert_eq!(
        s.add_references("a", vec![reference(1), reference(2)], 3)
            .await
            .unwrap(),
        2
    );
    let over = s
        .add_references("a", vec![reference(3), reference(4)], 3)
        .await
        .unwrap_err();
    assert!(over.to_string().contains("references"), "{over}");
    assert_eq!(
        s.references("a").await.unwrap(),
        vec![reference(1), reference(2)],
        "all or none"
    );
    assert!(s.references("c").await.unwrap().is_empty());
    assert!(matches!(s.references("zz").await, Err(Error::NotFound(_))));

    assert!(s.load_model("a").await.unwrap().is_none());
    assert_eq!(
        s.save_model("a", 9, report(0.5), vec![1, 2, 3])
            .await
            .unwrap(),
        1
    );
    assert_eq!(
        next_change(&mut changes).await,
        Change::Model {
            object_id: "a".into(),
            model_version: 1
        }
    );
    // References added to a registered object leave its model in place.
    assert_eq!(
        s.add_references("a", vec![reference(3)], 3).await.unwrap(),
        3
    );
    assert_eq!(
        s.save_model("a", 9, report(0.25), vec![4; 5000])
            .await
            .unwrap(),
        2
    );
    let model = s.load_model("a").await.unwrap().unwrap();
    assert_eq!((model.model_version, model.engine_model_version), (2, 9));
    assert_eq!((model.report, model.bytes), (report(0.25), vec![4; 5000]));
    let summary = s.get("a").await.unwrap().model.unwrap();
    assert_eq!((summary.model_version, summary.stored_bytes), (2, 5000));
    assert_eq!(s.get("a").await.unwrap().reference_count, 3);
    assert!(matches!(
        s.save_model("zz", 9, report(0.1), vec![1]).await,
        Err(Error::NotFound(_))
    ));

    let registered = ListFilter::Registered {
        engine_model_version: 9,
    };
    let collecting = ListFilter::Collecting {
        engine_model_version: 9,
    };
    assert_eq!(ids(s.list(None, 10, registered).await.unwrap()), ["a"]);
    assert_eq!(ids(s.list(None, 10, collecting).await.unwrap()), ["b", "c"]);
    let other_engine = ListFilter::Registered {
        engine_model_version: 10,
    };
    assert!(s.list(None, 10, other_engine).await.unwrap().is_empty());

    s.delete("a").await.unwrap();
    loop {
        if let Change::Deleted(id) = next_change(&mut changes).await {
            assert_eq!(id, "a");
            break;
        }
    }
    assert!(matches!(s.get("a").await, Err(Error::NotFound(_))));
    assert!(matches!(s.load_model("a").await, Err(Error::NotFound(_))));
    assert!(matches!(s.references("a").await, Err(Error::NotFound(_))));
    assert!(matches!(s.delete("a").await, Err(Error::NotFound(_))));
    // The id is free again, with nothing of the old object.
    s.create(meta("a"), 3).await.unwrap();
    assert!(s.references("a").await.unwrap().is_empty());
    assert_eq!(s.get("a").await.unwrap().model, None);

    let lease = s.lease_registration("b").await.unwrap();
    let again = s
        .lease_registration("b")
        .await
        .err()
        .expect("second lease refused");
    assert!(matches!(again, Error::Aborted(_)), "{again}");
    let other = s.lease_registration("c").await.unwrap();
    drop(lease);
    drop(s.lease_registration("b").await.unwrap());
    drop(other);
    s.health().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn file_store_keeps_the_contract_and_survives_reopening() {
    let dir = tempfile::tempdir().unwrap();
    let spec = StoreSpec::Files(dir.path().to_path_buf());
    contract(store::open(&spec).await.unwrap()).await;
    let reopened = store::open(&spec).await.unwrap();
    assert_eq!(reopened.count().await.unwrap(), 3);
    assert_eq!(reopened.get("b").await.unwrap().meta.display_name, "again");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn postgres_store_keeps_the_contract_and_survives_reconnecting() {
    let Some(url) = fresh_database() else { return };
    let spec = StoreSpec::Postgres(url);
    contract(store::open(&spec).await.unwrap()).await;
    let reopened = store::open(&spec).await.unwrap();
    assert_eq!(reopened.count().await.unwrap(), 3);
    assert_eq!(reopened.get("b").await.unwrap().meta.display_name, "again");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn postgres_replicas_share_changes_and_leases() {
    let Some(url) = fresh_database() else { return };
    let spec = StoreSpec::Postgres(url);
    // Two replicas connecting at once migrate the schema once between them.
    let (a, b) = tokio::join!(store::open(&spec), store::open(&spec));
    let (a, b) = (a.unwrap(), b.unwrap());
    let mut heard_by_b = b.subscribe();
    a.create(meta("x"), 10).await.unwrap();
    assert_eq!(b.get("x").await.unwrap().meta, meta("x"));
    a.save_model("x", 1, report(0.1), vec![7; 10])
        .await
        .unwrap();
    assert_eq!(
        next_change(&mut heard_by_b).await,
        Change::Model {
            object_id: "x".into(),
            model_version: 1
        }
    );
    let lease = a.lease_registration("x").await.unwrap();
    let refused = b
        .lease_registration("x")
        .await
        .err()
        .expect("held on the other replica");
    assert!(matches!(refused, Error::Aborted(_)), "{refused}");
    drop(lease);
    let deadline = tokio::time::Instant::now() + Duration::from_secs(5);
    loop {
        match b.lease_registration("x").await {
            Ok(_) => break,
            Err(e) if tokio::time::Instant::now() < deadline => {
                assert!(matches!(e, Error::Aborted(_)), "{e}");
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
            Err(e) => panic!("lease not released within 5 s: {e}"),
        }
    }
    let mut heard_by_a = a.subscribe();
    b.delete("x").await.unwrap();
    b.create(meta("y"), 10).await.unwrap();
    b.delete("y").await.unwrap();
    // In commit order, on the other replica.
    assert_eq!(
        next_change(&mut heard_by_a).await,
        Change::Deleted("x".into())
    );
    assert_eq!(
        next_change(&mut heard_by_a).await,
        Change::Deleted("y".into())
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bad_store_url_names_the_field() {
    let spec = StoreSpec::Postgres("postgres://sa6d@127.0.0.1:notaport/db".into());
    let e = store::open(&spec).await.err().expect("refused");
    assert!(e.to_string().contains("store"), "{e}");
}
