//! `sa6d eval --server URL`: the evaluation plan (`sa6d::eval::protocol::plan`, the one the
//! in-process runner executes) run through the wire. Per planned object: CreateObject →
//! AddReferences (the dataset's image files as they are) → Register → one Estimate per query, in
//! the plan's order. The estimates feed the same report, so both modes print the same table and
//! last line; only the latencies differ (here they are round trips).
//!
//! Engine settings belong to the server; the plan sets what the protocol owns: references, seed,
//! adaptation cap, queries, presence mode.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use sa6d::dataset::{Dataset, PoseEstimate, Scene};
use sa6d::engine::contract::SymmetryKind;
use sa6d::eval::protocol::{ObjectPlan, ObjectRun, Plan, ProtocolRun, View};
use sa6d_cli::wire;
use sa6d_client::{pb, Client, ConnectOptions};

use crate::cmd::eval_pipeline::print_figures;

/// Server-side object ids are `<ID_PREFIX><obj_id, 6 digits>`; existing ones are replaced and
/// every evaluated object is deleted at the end.
const ID_PREFIX: &str = "eval_";

/// Deadline of each call (registration included).
const CALL_TIMEOUT: Duration = Duration::from_secs(300);

/// Where and how to connect: the server's URL from `--server`, the API key and CA certificate
/// from `SA6D_API_KEY` and `SA6D_CA_CERT` (as for the other service commands).
fn connect_options(url: &str) -> ConnectOptions {
    ConnectOptions {
        url: url.to_string(),
        api_key: std::env::var("SA6D_API_KEY").ok().filter(|k| !k.is_empty()),
        ca_cert: std::env::var_os("SA6D_CA_CERT").map(PathBuf::from),
        timeout: Some(CALL_TIMEOUT),
    }
}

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

/// Registers one planned object and runs its queries; appends to `run`.
async fn run_object(
    ds: &Dataset,
    plan: &Plan,
    p: &ObjectPlan,
    client: &mut Client,
    run: &mut ProtocolRun,
) -> anyhow::Result<ObjectRun> {
    let id = format!("{ID_PREFIX}{:06}", p.obj_id);
    delete_if_present(client, &id).await?;
    client
        .create_object(&id, &format!("eval object {}", p.obj_id))
        .await
        .with_context(|| format!("creating {id}"))?;
    let refs = reference_frames(ds, &p.ref_split, p.obj_id, &p.references)?;
    client
        .add_references(&id, refs)
        .await
        .with_context(|| format!("adding references to {id}"))?;
    let t0 = Instant::now();
    let object = client
        .register_with(pb::RegisterRequest {
            object_id: id.clone(),
            max_adaptation_iterations: Some(plan.register.max_adaptation_iterations),
            seed: Some(plan.register.seed),
            loss_stop: Some(plan.register.loss_stop),
        })
        .await
        .with_context(|| format!("registering {id}"))?;
    let register_ms = t0.elapsed().as_secs_f64() * 1e3;
    let mut obj = ObjectRun {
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
    };
    let min_confidence = plan.estimate.min_confidence;
    for q in &p.queries {
        let (s, im) = (q.scene_id, q.im_id);
        let frame = frame_of(&ds.scene(&plan.test_split, s)?, im)?;
        let req = pb::EstimateRequest {
            object_ids: vec![id.clone()],
            frame: Some(frame),
            min_confidence,
            ..Default::default()
        };
        let t = Instant::now();
        let resp = client
            .estimate_with(req)
            .await
            .with_context(|| format!("estimating {id} in scene {s} image {im}"))?;
        let ms = t.elapsed().as_secs_f64() * 1e3;
        let est = resp.estimates.first().context("server sent no estimate")?;
        run.latencies_ms.push(ms);
        run.queried.push((s, im, p.obj_id));
        for st in &est.stage_timings {
            run.stage_ms
                .entry(stage_key(&st.stage))
                .or_default()
                .push(st.ms);
        }
        obj.queries += 1;
        let pose = (est.status == pb::Presence::Found as i32)
            .then(|| est.camera_from_object.as_ref().and_then(wire::pose_from_pb))
            .flatten();
        match pose {
            Some(pose) => run.estimates.push(PoseEstimate {
                scene_id: s,
                im_id: im,
                obj_id: p.obj_id,
                score: est.confidence as f64,
                camera_from_object: pose,
                time_s: ms / 1e3,
            }),
            None => obj.not_present += 1,
        }
    }
    delete_if_present(client, &id).await?;
    Ok(obj)
}

/// Runs `plan` through the server at `url`, prints the same figures as the in-process runner
/// and returns the run.
pub fn run(ds: &Dataset, plan: &Plan, url: &str) -> anyhow::Result<ProtocolRun> {
    if plan.gt_masks {
        bail!("--gt-masks runs in process only: the wire has no way to hand over a mask");
    }
    if plan.detect_presence {
        bail!("--detect-presence runs in process only");
    }
    println!("## pipeline through {url}\n");
    let mut run = ProtocolRun::default();
    sa6d_cli::runtime()?.block_on(async {
        let mut client = Client::connect(connect_options(url)).await?;
        for p in &plan.objects {
            let o = run_object(ds, plan, p, &mut client, &mut run).await?;
            eprintln!("{}", o.summary());
            run.objects.push(o);
        }
        anyhow::Ok(())
    })?;
    print_figures(&run);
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
