//! `sa6d eval --server URL`: the evaluation plan (`sa6d::eval::protocol::plan`, the one the
//! in-process runner executes) run through the wire. Per planned object: CreateObject →
//! AddReferences (the dataset's image files as they are) → Register → one Estimate per query, in
//! the plan's order, or with `--stream` one `EstimateStream` per scene of the object's sequence.
//! The answers feed the same report, so both modes print the same table and last line; only the
//! latencies differ (here they are client-side round trips).
//!
//! Engine settings belong to the server; the plan sets what the protocol owns: references, seed,
//! adaptation cap, queries, presence mode.

use std::collections::BTreeMap;
use std::time::Instant;

use anyhow::{bail, Context};
use sa6d::dataset::{Dataset, PoseEstimate, Scene};
use sa6d::engine::contract::SymmetryKind;
use sa6d::eval::protocol::{
    ObjectPlan, ObjectRun, Plan, ProtocolRun, SequenceFrame, StreamAnswer, View,
};
use sa6d_client::{pb, Client};
use tokio_stream::wrappers::ReceiverStream;

use crate::wire;

/// Server-side object ids are `<ID_PREFIX><obj_id, 6 digits>`; existing ones are replaced and
/// every evaluated object is deleted at the end.
const ID_PREFIX: &str = "eval_";

/// A dataset image as a wire frame: the files' bytes, not re-encoded.
fn frame_of(scene: &Scene, im_id: u32) -> anyhow::Result<pb::Frame> {
    let cam = scene.camera(im_id)?;
    let rgb = ["png", "jpg", "jpeg"]
        .iter()
        .map(|e| scene.dir.join(format!("rgb/{im_id:06}.{e}")))
        .find(|p| p.is_file())
        .with_context(|| format!("no rgb/{im_id:06}.png|jpg in {}", scene.dir.display()))?;
    wire::frame_from_files(
        &rgb,
        &scene.dir.join(format!("depth/{im_id:06}.png")),
        cam.depth_scale_mm,
        &cam.intrinsics,
    )
}

/// A scene's `scene_gt.json` as it is.
fn read_scene_gt(scene: &Scene) -> anyhow::Result<serde_json::Value> {
    let path = scene.dir.join("scene_gt.json");
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
}

/// The first annotated pose of `obj_id` in image `im_id` with BOP's own values (row-major
/// `cam_R_m2c`, `cam_t_m2c` in mm), so the server rebuilds exactly the pose the in-process mode
/// loads; `None` if the file does not hold it in that shape.
fn bop_pose(scene_gt: &serde_json::Value, im_id: u32, obj_id: u32) -> Option<pb::Pose> {
    let instance = scene_gt
        .get(im_id.to_string())?
        .as_array()?
        .iter()
        .find(|g| g.get("obj_id").and_then(|v| v.as_u64()) == Some(obj_id as u64))?;
    let values = |key: &str| -> Option<Vec<f64>> {
        instance
            .get(key)?
            .as_array()?
            .iter()
            .map(|v| v.as_f64())
            .collect()
    };
    let r: [f64; 9] = values("cam_R_m2c")?.try_into().ok()?;
    let t: [f64; 3] = values("cam_t_m2c")?.try_into().ok()?;
    Some(wire::pose_from_bop(&r, &t))
}

/// Stage names as the report's static keys (the server's set is small and fixed).
fn stage_key(name: &str) -> &'static str {
    match name {
        "segment" => "segment",
        "rpm" => "rpm",
        "initial_pose" => "initial_pose",
        "refine" => "refine",
        "polish" => "polish",
        other => Box::leak(other.to_owned().into_boxed_str()),
    }
}

/// Deletes `id` if it exists.
async fn delete_if_present(client: &mut Client, id: &str) -> anyhow::Result<()> {
    match client.delete_object(id).await {
        Ok(()) => Ok(()),
        Err(s) if s.code() == tonic::Code::NotFound => Ok(()),
        Err(s) => Err(s).with_context(|| format!("deleting {id}")),
    }
}

/// The wire references of planned views: each frame as the dataset's files and each pose with
/// BOP's own values, so the server rebuilds exactly the pose the in-process runner loads.
pub fn reference_frames(
    ds: &Dataset,
    split: &str,
    obj_id: u32,
    views: &[View],
) -> anyhow::Result<Vec<pb::ReferenceFrame>> {
    let mut refs = Vec::with_capacity(views.len());
    let mut gt_files: BTreeMap<u32, serde_json::Value> = BTreeMap::new();
    for v in views {
        let scene = ds.scene(split, v.scene_id)?;
        let gt = match gt_files.entry(v.scene_id) {
            std::collections::btree_map::Entry::Occupied(e) => e.into_mut(),
            std::collections::btree_map::Entry::Vacant(e) => e.insert(read_scene_gt(&scene)?),
        };
        let camera_from_object =
            bop_pose(gt, v.im_id, obj_id).unwrap_or_else(|| wire::pose(&v.camera_from_object));
        refs.push(pb::ReferenceFrame {
            frame: Some(frame_of(&scene, v.im_id)?),
            camera_from_object: Some(camera_from_object),
        });
    }
    Ok(refs)
}

/// Creates, fills and registers one planned object as `id`: its figures before any query.
async fn register_object(
    ds: &Dataset,
    plan: &Plan,
    p: &ObjectPlan,
    id: &str,
    client: &mut Client,
) -> anyhow::Result<ObjectRun> {
    delete_if_present(client, id).await?;
    client
        .create_object(id, &format!("eval object {}", p.obj_id))
        .await
        .with_context(|| format!("creating {id}"))?;
    let refs = reference_frames(ds, &p.ref_split, p.obj_id, &p.references)?;
    client
        .add_references(id, refs)
        .await
        .with_context(|| format!("adding references to {id}"))?;
    let t0 = Instant::now();
    let object = client
        .register_with(pb::RegisterRequest {
            object_id: id.to_string(),
            max_adaptation_iterations: Some(plan.register.max_adaptation_iterations),
            seed: Some(plan.register.seed),
            loss_stop: Some(plan.register.loss_stop),
        })
        .await
        .with_context(|| format!("registering {id}"))?;
    let register_ms = t0.elapsed().as_secs_f64() * 1e3;
    Ok(ObjectRun {
        obj_id: p.obj_id,
        references: p.references.iter().map(|r| (r.scene_id, r.im_id)).collect(),
        register_ms,
        model_bytes: object.model_size_bytes as usize,
        diameter_mm: object.report.map_or(0.0, |r| r.diameter_mm),
        fusion: None,
        queries: 0,
        not_present: 0,
        symmetry: object
            .report
            .as_ref()
            .and_then(|r| r.symmetry.as_ref())
            .map_or(SymmetryKind::Unknown, |s| match s.kind() {
                pb::SymmetryKind::Unspecified => SymmetryKind::Unknown,
                pb::SymmetryKind::None => SymmetryKind::None,
                pb::SymmetryKind::TextureFixed => SymmetryKind::TextureFixed,
                pb::SymmetryKind::Continuous => SymmetryKind::Continuous,
                pb::SymmetryKind::Discrete => SymmetryKind::Discrete,
            }),
        symmetric_in_dataset: ds.model_info(p.obj_id).is_ok_and(|i| i.is_symmetric()),
    })
}

/// The request for `id` in image `im` of scene `s`, with the plan's presence threshold and no
/// prior (a stream's server carries the previous answer's pose).
fn request(
    ds: &Dataset,
    plan: &Plan,
    id: &str,
    s: u32,
    im: u32,
) -> anyhow::Result<pb::EstimateRequest> {
    Ok(pb::EstimateRequest {
        object_ids: vec![id.to_string()],
        frame: Some(frame_of(&ds.scene(&plan.test_split, s)?, im)?),
        min_confidence: plan.estimate.min_confidence,
        ..Default::default()
    })
}

/// Records the answer to a query (a frame that shows the object) that took `ms`: latency,
/// stage times and a result row when it was found, as the in-process runner does.
fn record_query(
    run: &mut ProtocolRun,
    obj: &mut ObjectRun,
    (s, im): (u32, u32),
    est: &pb::ObjectEstimate,
    ms: f64,
) {
    run.latencies_ms.push(ms);
    run.queried.push((s, im, obj.obj_id));
    for st in &est.stage_timings {
        run.stage_ms
            .entry(stage_key(&st.stage))
            .or_default()
            .push(st.ms);
    }
    obj.queries += 1;
    match found_pose(est) {
        Some(pose) => run.estimates.push(PoseEstimate {
            scene_id: s,
            im_id: im,
            obj_id: obj.obj_id,
            score: est.confidence as f64,
            camera_from_object: pose,
            time_s: ms / 1e3,
        }),
        None => obj.not_present += 1,
    }
}

/// The pose of a FOUND answer.
fn found_pose(est: &pb::ObjectEstimate) -> Option<sa6d::math::Iso3> {
    (est.status == pb::Presence::Found as i32)
        .then(|| est.camera_from_object.as_ref().and_then(wire::pose_from_pb))
        .flatten()
}

/// One unary Estimate per planned query.
async fn query_unary(
    ds: &Dataset,
    plan: &Plan,
    p: &ObjectPlan,
    id: &str,
    client: &mut Client,
    run: &mut ProtocolRun,
    obj: &mut ObjectRun,
) -> anyhow::Result<()> {
    for q in &p.queries {
        let (s, im) = (q.scene_id, q.im_id);
        let req = request(ds, plan, id, s, im)?;
        let t = Instant::now();
        let resp = client
            .estimate_with(req)
            .await
            .with_context(|| format!("estimating {id} in scene {s} image {im}"))?;
        let ms = t.elapsed().as_secs_f64() * 1e3;
        let est = resp.estimates.first().context("server sent no estimate")?;
        record_query(run, obj, (s, im), est, ms);
    }
    Ok(())
}

/// Plays the object's sequence through the server: one `EstimateStream` per scene (so the
/// prior starts afresh in each, as in process), each frame sent when the previous answer has
/// come, the server carrying the prior. Every answer becomes a [`StreamAnswer`] whose `ms` is
/// the client-side round trip; frames that show the object are also recorded as queries.
async fn query_stream(
    ds: &Dataset,
    plan: &Plan,
    p: &ObjectPlan,
    id: &str,
    client: &mut Client,
    run: &mut ProtocolRun,
    obj: &mut ObjectRun,
) -> anyhow::Result<()> {
    for scene in p.sequence.chunk_by(|a, b| a.scene_id == b.scene_id) {
        let s = scene[0].scene_id;
        let (tx, rx) = tokio::sync::mpsc::channel(1);
        let mut answers = client
            .raw()
            .estimate_stream(ReceiverStream::new(rx))
            .await
            .with_context(|| format!("opening a stream for {id} in scene {s}"))?
            .into_inner();
        for f in scene {
            let req = request(ds, plan, id, f.scene_id, f.im_id)?;
            let t = Instant::now();
            tx.send(req)
                .await
                .context("the request stream closed early")?;
            let resp = answers
                .message()
                .await
                .with_context(|| format!("streaming {id}: scene {s} image {}", f.im_id))?
                .with_context(|| format!("the server ended the stream of {id} in scene {s}"))?;
            let ms = t.elapsed().as_secs_f64() * 1e3;
            let est = resp.estimates.first().context("server sent no estimate")?;
            record_stream_answer(run, obj, *f, est, ms);
        }
        // Closing the request side ends the stream; the server then closes its side.
        drop(tx);
        while answers.message().await?.is_some() {}
    }
    Ok(())
}

/// Records one streamed answer that took `ms`.
fn record_stream_answer(
    run: &mut ProtocolRun,
    obj: &mut ObjectRun,
    frame: SequenceFrame,
    est: &pb::ObjectEstimate,
    ms: f64,
) {
    let found = est.status == pb::Presence::Found as i32;
    let track = wire::track_from_pb(est.track);
    tracing::debug!(
        obj_id = obj.obj_id,
        scene_id = frame.scene_id,
        im_id = frame.im_id,
        present = frame.present,
        found,
        ?track,
        ms,
        "stream answer"
    );
    run.stream.push(StreamAnswer {
        frame,
        obj_id: obj.obj_id,
        found,
        track,
        ms,
        unstreamed: None,
    });
    if frame.present {
        record_query(run, obj, (frame.scene_id, frame.im_id), est, ms);
    }
}

/// Registers one planned object, asks its queries (or plays its sequence) and deletes it;
/// appends the answers to `run`.
async fn run_object(
    ds: &Dataset,
    plan: &Plan,
    p: &ObjectPlan,
    client: &mut Client,
    run: &mut ProtocolRun,
) -> anyhow::Result<ObjectRun> {
    let id = format!("{ID_PREFIX}{:06}", p.obj_id);
    let mut obj = register_object(ds, plan, p, &id, client).await?;
    if plan.stream {
        query_stream(ds, plan, p, &id, client, run, &mut obj).await?;
    } else {
        query_unary(ds, plan, p, &id, client, run, &mut obj).await?;
    }
    delete_if_present(client, &id).await?;
    Ok(obj)
}

/// Runs `plan` through the server behind `client`; `progress` hears about each object as it
/// finishes. Plans the wire cannot carry (ground-truth masks, absent-object queries) are refused.
pub async fn run_plan(
    client: &mut Client,
    ds: &Dataset,
    plan: &Plan,
    progress: &mut dyn FnMut(&ObjectRun),
) -> anyhow::Result<ProtocolRun> {
    if plan.gt_masks {
        bail!("--gt-masks runs in process only: the wire has no way to hand over a mask");
    }
    if plan.detect_presence {
        bail!("--detect-presence runs in process only");
    }
    let mut run = ProtocolRun::default();
    for p in &plan.objects {
        let o = run_object(ds, plan, p, client, &mut run).await?;
        progress(&o);
        run.objects.push(o);
    }
    Ok(run)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bop_pose_takes_the_files_own_values() {
        let gt = serde_json::json!({
            "3": [
                {"obj_id": 2, "cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": [1, 2, 3]},
                {"obj_id": 5, "cam_R_m2c": [0, -1, 0, 1, 0, 0, 0, 0, 1], "cam_t_m2c": [4, 5, 600.25]}
            ]
        });
        let p = bop_pose(&gt, 3, 5).unwrap();
        assert_eq!(p.rotation, [0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        assert_eq!(p.translation_mm, [4.0, 5.0, 600.25]);
        assert!(bop_pose(&gt, 3, 7).is_none());
        assert!(bop_pose(&gt, 4, 5).is_none());
        let short =
            serde_json::json!({"0": [{"obj_id": 1, "cam_R_m2c": [1, 0], "cam_t_m2c": [0, 0, 1]}]});
        assert!(bop_pose(&short, 0, 1).is_none());
    }
}
