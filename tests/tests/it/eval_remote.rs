//! `sa6d eval --stream --server`: a generated `removed` sequence played through EstimateStream on
//! a loopback server (the centroid test double as engine), one stream per scene, the server
//! carrying the prior.

use sa6d::dataset::Dataset;
use sa6d::engine::contract::Track;
use sa6d::engine::RefSelect;
use sa6d::eval::protocol::{plan, ProtocolConfig, RefSource, ReferenceDraw};
use sa6d::eval::tracking::tracking_report;
use sa6d::synth::{generate, Sequence, SynthConfig};
use sa6d_cli::eval_remote::run_plan;
use sa6d_tests::engine::CentroidTestEngine;
use sa6d_tests::harness::{boot, client, config};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_streamed_plan_runs_through_estimate_stream_frame_by_frame() {
    let data = tempfile::tempdir().unwrap();
    let synth = SynthConfig {
        seed: 7,
        objects: 1,
        refs: 4,
        tests: 6,
        distractors: 0,
        sequence: Some(Sequence::Removed),
        ..SynthConfig::default()
    };
    generate(&synth, data.path(), &|_, _| {}).expect("generate");
    let ds = Dataset::open(data.path()).unwrap();
    let cfg = ProtocolConfig {
        draw: ReferenceDraw {
            refs_from: RefSource::Split("ref".into()),
            test_split: "test".into(),
            count: 4,
            select: RefSelect::Random,
            seed: 0,
        },
        objects: Vec::new(),
        max_queries_per_object: None,
        gt_masks: false,
        detect_presence: false,
        stream: true,
    };
    let plan = plan(&ds, &cfg).expect("plan");
    // Streams use the engine's own presence test, and the wire sends the plan's threshold.
    assert_eq!(plan.estimate.min_confidence, None);
    let sequence = &plan.objects[0].sequence;
    assert!(sequence.iter().any(|f| !f.present), "{sequence:?}");

    let store = tempfile::tempdir().unwrap();
    let h = boot(config(store.path()), CentroidTestEngine::default()).await;
    let mut c = client(&h, None).await;
    let run = run_plan(&mut c, &ds, &plan, &mut |_| {})
        .await
        .expect("remote stream run");

    // One answer per frame, in the sequence's order.
    let frames: Vec<_> = run.stream.iter().map(|a| a.frame).collect();
    assert_eq!(&frames, sequence);
    assert!(run
        .stream
        .iter()
        .all(|a| a.obj_id == plan.objects[0].obj_id));
    // The first answer had no prior; later ones say how the stream reached them (the test
    // double never tracks, so they are re-detections or losses).
    assert_eq!(run.stream[0].track, Track::Unspecified, "{:?}", run.stream);
    assert!(
        run.stream[1..]
            .iter()
            .any(|a| a.track != Track::Unspecified),
        "{:?}",
        run.stream
    );
    // Frames showing the object are the scored queries, as in process.
    let present = sequence.iter().filter(|f| f.present).count();
    assert_eq!(run.queried.len(), present);
    assert_eq!(run.objects[0].queries, present);
    assert_eq!(
        run.estimates.len() + run.objects[0].not_present,
        present,
        "{:?}",
        run.objects[0]
    );
    let report = tracking_report(&[], &[], &run.stream);
    assert!(
        report.starts_with(&format!("## stream: {} frames", sequence.len())),
        "{report}"
    );
    // Every frame went through EstimateStream (one stream, one scene), none through Estimate,
    // and the object was deleted afterwards.
    let metrics = h.service.metrics().encode();
    let answered = format!("method=\"EstimateStream\",code=\"OK\"}} {}", sequence.len());
    assert!(metrics.contains(&answered), "{metrics}");
    assert!(!metrics.contains("method=\"Estimate\","), "{metrics}");
    assert!(c.list_objects().await.unwrap().is_empty());
    h.shutdown().await.unwrap();
}
