//! `sa6d estimate`: sends one frame (files, or a BOP image) to a running server and prints each
//! object's answer, optionally against the BOP ground truth.

use std::path::PathBuf;

use anyhow::{bail, Context};
use sa6d::dataset::Dataset;
use sa6d::math::{Intrinsics, Iso3};
use sa6d_cli::{wire, ServerArgs};
use sa6d_client::pb;

/// Options of `sa6d estimate`.
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    server: ServerArgs,
    /// Object ids on the server to look for (repeat for several).
    #[arg(long = "object", required = true)]
    objects: Vec<String>,
    /// BOP dataset root to take the frame from (with `--scene` and `--image`).
    #[arg(long, requires_all = ["scene", "image"], conflicts_with_all = ["rgb", "depth"])]
    dataset: Option<PathBuf>,
    /// Split of `--dataset`.
    #[arg(long, default_value = "test")]
    split: String,
    /// Scene id in `--dataset`.
    #[arg(long)]
    scene: Option<u32>,
    /// Image id in the scene.
    #[arg(long)]
    image: Option<u32>,
    /// BOP object id to compare with the ground truth (needs `--dataset`).
    #[arg(long, requires = "dataset")]
    gt_obj: Option<u32>,
    /// Colour image file (PNG/JPEG), with `--depth`, `--depth-scale` and `--intrinsics`.
    #[arg(long, requires_all = ["depth", "intrinsics"])]
    rgb: Option<PathBuf>,
    /// 16-bit depth PNG.
    #[arg(long)]
    depth: Option<PathBuf>,
    /// mm per raw depth unit.
    #[arg(long, default_value_t = 1.0)]
    depth_scale: f64,
    /// `fx,fy,cx,cy` in pixels.
    #[arg(long, value_delimiter = ',')]
    intrinsics: Option<Vec<f64>>,
    /// Below this confidence the server answers NOT_PRESENT (default: the engine's).
    #[arg(long)]
    min_confidence: Option<f32>,
    /// Print the response as proto3 JSON.
    #[arg(long)]
    json: bool,
}

fn status(e: &pb::ObjectEstimate) -> &'static str {
    match pb::Presence::try_from(e.status) {
        Ok(pb::Presence::Found) => "FOUND",
        Ok(pb::Presence::NotPresent) => "NOT_PRESENT",
        Ok(pb::Presence::Unspecified) | Err(_) => "UNKNOWN",
    }
}

/// Runs the subcommand.
pub fn run(args: Args) -> anyhow::Result<()> {
    let mut gt: Option<Iso3> = None;
    let frame = match (&args.dataset, &args.rgb) {
        (Some(root), _) => {
            let (scene_id, im_id) = (
                args.scene.expect("clap requires it"),
                args.image.expect("clap requires it"),
            );
            let scene = Dataset::open(root)?.scene(&args.split, scene_id)?;
            let cam = scene.camera(im_id)?;
            if let Some(obj) = args.gt_obj {
                gt = scene
                    .gt_of(im_id)
                    .iter()
                    .find(|g| g.obj_id == obj)
                    .map(|g| g.camera_from_object);
            }
            let rgb = ["png", "jpg", "jpeg"]
                .iter()
                .map(|e| scene.dir.join(format!("rgb/{im_id:06}.{e}")))
                .find(|p| p.is_file())
                .with_context(|| format!("no rgb/{im_id:06}.png|jpg"))?;
            wire::frame_from_files(
                &rgb,
                &scene.dir.join(format!("depth/{im_id:06}.png")),
                cam.depth_scale_mm,
                &cam.intrinsics,
            )?
        }
        (None, Some(rgb)) => {
            let k = args.intrinsics.as_deref().expect("clap requires it");
            if k.len() != 4 {
                bail!(
                    "--intrinsics: give fx,fy,cx,cy (4 numbers), got {}",
                    k.len()
                );
            }
            let k = Intrinsics {
                fx: k[0],
                fy: k[1],
                cx: k[2],
                cy: k[3],
            };
            wire::frame_from_files(
                rgb,
                args.depth.as_deref().expect("clap requires it"),
                args.depth_scale,
                &k,
            )?
        }
        (None, None) => {
            bail!("give a frame: --dataset/--scene/--image or --rgb/--depth/--intrinsics")
        }
    };
    let req = pb::EstimateRequest {
        object_ids: args.objects.clone(),
        frame: Some(frame),
        min_confidence: args.min_confidence,
        ..Default::default()
    };
    let response = sa6d_cli::runtime()?.block_on(async {
        let mut client = args.server.connect().await?;
        client.estimate_with(req).await.context("estimate")
    })?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&response)?);
        return Ok(());
    }
    for e in &response.estimates {
        let timings: Vec<String> = e
            .stage_timings
            .iter()
            .map(|t| format!("{}={:.1}ms", t.stage, t.ms))
            .collect();
        println!(
            "{} {} confidence={:.3} conf_seg={:.3} {}",
            e.object_id,
            status(e),
            e.confidence,
            e.conf_seg,
            timings.join(" ")
        );
        if let Some(p) = e.camera_from_object.as_ref().and_then(wire::pose_from_pb) {
            let t = p.translation.vector;
            println!(
                "  t_mm=[{:.1}, {:.1}, {:.1}] R={:?}",
                t.x,
                t.y,
                t.z,
                e.camera_from_object.as_ref().map(|p| &p.rotation)
            );
            if let Some(g) = gt {
                let dt = (g.translation.vector - t).norm();
                let dr = g.rotation.angle_to(&p.rotation).to_degrees();
                println!(
                    "  vs ground truth: translation error {dt:.1} mm, rotation error {dr:.1}°"
                );
            }
        }
    }
    println!("total_ms={:.1}", response.total_ms);
    Ok(())
}
