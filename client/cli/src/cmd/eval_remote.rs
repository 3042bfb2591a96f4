//! `sa6d eval --server URL`: the in-process evaluation protocol (`sa6d::engine::protocol`) run
//! through the wire. Per object: the same reference draw and the same queries as the in-process
//! mode, then CreateObject → AddReferences (the dataset's image files as they are) → Register →
//! one Estimate per query. The estimates feed the same report, so both modes print the same
//! table and last line; only the latencies differ (here they are round trips).
//!
//! Engine settings (ablation, rolls) belong to the server; the client sets what the protocol
//! owns: references, selection, seed, adaptation cap, queries, presence mode.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use sa6d::dataset::{csv::write_results, Dataset, PoseEstimate, Scene};
use sa6d::engine::protocol::{views_of, ObjectRun, ProtocolRun};
use sa6d::engine::select::select_references;
use sa6d::engine::RefSelect;
use sa6d::math::Iso3;
use sa6d_cli::wire;
use sa6d_client::{pb, Client, ConnectOptions};

use crate::cmd::eval_pipeline::{print_figures, PipelineArgs, Target};

/// The server-mode options of `sa6d eval` (with `--server`, the pipeline runs remotely).
#[derive(clap::Args, Debug, Clone)]
pub struct RemoteArgs {
    /// Run the protocol through this server's gRPC API (e.g. `http://127.0.0.1:50051`) instead
    /// of in process.
    #[arg(long)]
    pub server: Option<String>,
    /// API key for `--server`, sent as `authorization: Bearer <key>`.
    #[arg(long, env = "SA6D_API_KEY", hide_env_values = true)]
    pub api_key: Option<String>,
    /// PEM CA certificate to trust for an `https://` server.
    #[arg(long, env = "SA6D_CA_CERT")]
    pub ca_cert: Option<PathBuf>,
    /// Deadline of each call, ms (registration included).
    #[arg(long, default_value_t = 300_000)]
    pub timeout_ms: u64,
    /// Server-side object ids are `<prefix><obj_id, 6 digits>`; existing ones are replaced.
    #[arg(long, default_value = "eval_")]
    pub id_prefix: String,
    /// Leave the evaluated objects on the server (default: delete them at the end).
    #[arg(long)]
    pub keep_objects: bool,
}

/// One object's share of the protocol: references and queries, as (scene, image, pose).
struct ObjectPlan {
    obj_id: u32,
    ref_split: String,
    references: Vec<(u32, u32, Iso3)>,
    queries: Vec<(u32, u32)>,
}

/// The protocol's choices for every object, without running anything.
fn plan(
    ds: &Dataset,
    split: &str,
    min_visib: f64,
    args: &PipelineArgs,
) -> anyhow::Result<Vec<ObjectPlan>> {
    let ref_select: RefSelect = args.ref_select.parse()?;
    let ids: Vec<u32> = if args.objects.is_empty() {
        ds.models().keys().copied().collect()
    } else {
        args.objects.clone()
    };
    let targets_file = ds.root().join("test_targets_bop19.json");
    let wanted = if targets_file.is_file() {
        Some(sa6d::eval::protocol::read_targets(&targets_file)?)
    } else {
        None
    };
    let mut plans = Vec::new();
    for obj_id in ids {
        let tests = views_of(ds, split, obj_id, min_visib)?;
        let (ref_split, candidates, queries) = if args.ref_split == "none" {
            let Some(first) = tests.first().map(|t| t.0) else {
                continue;
            };
            let (same, other): (Vec<_>, Vec<_>) = tests.iter().copied().partition(|t| t.0 == first);
            if other.is_empty() {
                let half = same.len() / 2;
                (
                    split.to_string(),
                    same[..half].to_vec(),
                    same[half..].to_vec(),
                )
            } else {
                (split.to_string(), same, other)
            }
        } else {
            (
                args.ref_split.clone(),
                views_of(ds, &args.ref_split, obj_id, 0.0)?,
                tests,
            )
        };
        let queries: Vec<(u32, u32, Iso3)> = match &wanted {
            Some(w) => queries
                .into_iter()
                .filter(|q| w.contains_key(&(q.0, q.1, obj_id)))
                .collect(),
            None => queries,
        };
        if candidates.is_empty() || queries.is_empty() {
            tracing::info!(obj_id, "skipped: no reference or no query frames");
            continue;
        }
        let poses: Vec<Iso3> = candidates.iter().map(|c| c.2).collect();
        let picked = select_references(&poses, args.refs, ref_select, args.seed ^ obj_id as u64)?;
        let limit = args.max_queries.unwrap_or(usize::MAX).max(1);
        let step = (queries.len() as f64 / limit as f64).max(1.0);
        let chosen = (0..queries.len().min(limit))
            .map(|k| {
                let q = queries[(k as f64 * step) as usize];
                (q.0, q.1)
            })
            .collect();
        plans.push(ObjectPlan {
            obj_id,
            ref_split,
            references: picked.iter().map(|&i| candidates[i]).collect(),
            queries: chosen,
        });
    }
    if plans.is_empty() {
        bail!("no object had both reference and query frames");
    }
    Ok(plans)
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

/// Registers one planned object and runs its queries; appends to `run`.
async fn run_object(
    ds: &Dataset,
    split: &str,
    p: &ObjectPlan,
    pipeline: &PipelineArgs,
    remote: &RemoteArgs,
    client: &mut Client,
    run: &mut ProtocolRun,
) -> anyhow::Result<ObjectRun> {
    let id = format!("{}{:06}", remote.id_prefix, p.obj_id);
    delete_if_present(client, &id).await?;
    client
        .create_object(&id, &format!("eval object {}", p.obj_id))
        .await
        .with_context(|| format!("creating {id}"))?;
    let mut refs = Vec::with_capacity(p.references.len());
    let mut gt_files: BTreeMap<u32, serde_json::Value> = BTreeMap::new();
    for &(s, im, pose) in &p.references {
        let scene = ds.scene(&p.ref_split, s)?;
        let gt = match gt_files.entry(s) {
            std::collections::btree_map::Entry::Occupied(e) => e.into_mut(),
            std::collections::btree_map::Entry::Vacant(e) => e.insert(read_scene_gt(&scene)?),
        };
        let camera_from_object = bop_pose(gt, im, p.obj_id).unwrap_or_else(|| wire::pose(&pose));
        refs.push(pb::ReferenceFrame {
            frame: Some(frame_of(&scene, im)?),
            camera_from_object: Some(camera_from_object),
        });
    }
    client
        .add_references(&id, refs)
        .await
        .with_context(|| format!("adding references to {id}"))?;
    let t0 = Instant::now();
    let object = client
        .register_with(pb::RegisterRequest {
            object_id: id.clone(),
            max_adaptation_iterations: Some(pipeline.adapt_iterations),
            seed: Some(pipeline.seed),
            loss_stop: None,
        })
        .await
        .with_context(|| format!("registering {id}"))?;
    let register_ms = t0.elapsed().as_secs_f64() * 1e3;
    let mut obj = ObjectRun {
        obj_id: p.obj_id,
        references: p.references.iter().map(|r| (r.0, r.1)).collect(),
        register_ms,
        model_bytes: object.model_size_bytes as usize,
        diameter_mm: object.report.map_or(0.0, |r| r.diameter_mm),
        queries: 0,
        not_present: 0,
    };
    for &(s, im) in &p.queries {
        let frame = frame_of(&ds.scene(split, s)?, im)?;
        let req = pb::EstimateRequest {
            object_ids: vec![id.clone()],
            frame: Some(frame),
            min_confidence: (!pipeline.detect_presence).then_some(f32::MIN),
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
    if !remote.keep_objects {
        delete_if_present(client, &id).await?;
    }
    Ok(obj)
}

/// Runs the protocol through `remote.server`, prints the same figures as the in-process mode,
/// writes the CSV, and returns the estimates for the accuracy report with the targets queried.
pub fn run(
    ds: &Dataset,
    split: &str,
    min_visib: f64,
    pipeline: &PipelineArgs,
    remote: &RemoteArgs,
) -> anyhow::Result<(Vec<PoseEstimate>, Vec<Target>)> {
    let url = remote.server.clone().context("--server is required")?;
    if pipeline.ablation != "full" || pipeline.rolls != sa6d::engine::sa6d::DEFAULT_ROLL_STEPS {
        bail!(
            "--ablation and --rolls are the server's engine settings; they cannot be changed with --server"
        );
    }
    let plans = plan(ds, split, min_visib, pipeline)?;
    println!(
        "## pipeline through {url}: {} refs ({}), seed {}\n",
        pipeline.refs, pipeline.ref_select, pipeline.seed
    );
    let mut run = ProtocolRun {
        stage_ms: BTreeMap::new(),
        ..Default::default()
    };
    sa6d_cli::runtime()?.block_on(async {
        let mut client = Client::connect(ConnectOptions {
            url: url.clone(),
            api_key: remote.api_key.clone(),
            ca_cert: remote.ca_cert.clone(),
            timeout: Some(Duration::from_millis(remote.timeout_ms)),
        })
        .await?;
        for p in &plans {
            let o = run_object(ds, split, p, pipeline, remote, &mut client, &mut run).await?;
            eprintln!("{}", o.summary());
            run.objects.push(o);
        }
        anyhow::Ok(())
    })?;
    print_figures(&run);
    write_results(&pipeline.results_csv, &run.estimates)?;
    println!("results: {}\n", pipeline.results_csv.display());
    Ok((run.estimates, run.queried))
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
