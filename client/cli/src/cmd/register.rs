//! `sa6d register`: picks posed reference views of one object from a BOP dataset and registers
//! the object on a running server (create → add references → register).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use sa6d::dataset::{Dataset, Scene};
use sa6d::math::{Iso3, Vec3};
use sa6d_cli::{wire, ServerArgs};
use sa6d_client::pb;

/// How reference views are chosen.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum RefSelect {
    /// Seeded random sample.
    Random,
    /// Farthest point sampling of viewing directions (spread views).
    Fps,
}

/// Options of `sa6d register`.
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    server: ServerArgs,
    /// BOP dataset root (holds `models/` and the split folders).
    #[arg(long)]
    dataset: PathBuf,
    /// Split the references come from.
    #[arg(long, default_value = "test")]
    split: String,
    /// Only this scene (default: every scene of the split).
    #[arg(long)]
    scene: Option<u32>,
    /// BOP object id.
    #[arg(long)]
    object: u32,
    /// Number of reference views.
    #[arg(long, default_value_t = 20)]
    refs: usize,
    /// How views are chosen.
    #[arg(long, value_enum, default_value_t = RefSelect::Random)]
    ref_select: RefSelect,
    /// Seed of the random choice.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Smallest visible fraction for a view to qualify.
    #[arg(long, default_value_t = 0.1)]
    min_visib: f64,
    /// Object id on the server (default `obj_<object, 6 digits>`).
    #[arg(long)]
    id: Option<String>,
    /// Delete an existing object of that id first.
    #[arg(long)]
    replace: bool,
}

/// One candidate view.
struct Candidate {
    scene: usize,
    im_id: u32,
    camera_from_object: Iso3,
}

fn rgb_path(scene: &Scene, im_id: u32) -> anyhow::Result<PathBuf> {
    ["png", "jpg", "jpeg"]
        .iter()
        .map(|ext| scene.dir.join(format!("rgb/{im_id:06}.{ext}")))
        .find(|p| p.is_file())
        .with_context(|| format!("no rgb/{im_id:06}.png|jpg in {}", scene.dir.display()))
}

/// Unit direction from the object towards the camera, in object coordinates.
fn view_direction(camera_from_object: &Iso3) -> Vec3 {
    let camera_in_object = camera_from_object.inverse().translation.vector;
    camera_in_object.normalize()
}

/// Farthest point sampling over viewing directions, starting from the first candidate.
fn farthest_views(cands: &[Candidate], n: usize) -> Vec<usize> {
    let dirs: Vec<Vec3> = cands
        .iter()
        .map(|c| view_direction(&c.camera_from_object))
        .collect();
    let mut chosen = vec![0usize];
    let mut nearest: Vec<f32> = dirs.iter().map(|d| (d - dirs[0]).norm()).collect();
    while chosen.len() < n.min(cands.len()) {
        let (next, _) = nearest
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(b.1))
            .expect("candidates are not empty");
        chosen.push(next);
        for (i, d) in dirs.iter().enumerate() {
            nearest[i] = nearest[i].min((d - dirs[next]).norm());
        }
    }
    chosen
}

fn pick(args: &Args, cands: &[Candidate]) -> Vec<usize> {
    match args.ref_select {
        RefSelect::Random => {
            let mut idx: Vec<usize> = (0..cands.len()).collect();
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(args.seed);
            idx.shuffle(&mut rng);
            idx.truncate(args.refs);
            idx.sort_unstable();
            idx
        }
        RefSelect::Fps => farthest_views(cands, args.refs),
    }
}

fn collect(dataset: &Path, args: &Args) -> anyhow::Result<(Vec<Scene>, Vec<Candidate>)> {
    let ds = Dataset::open(dataset)?;
    let scene_ids = match args.scene {
        Some(s) => vec![s],
        None => ds.scene_ids(&args.split)?,
    };
    let mut scenes = Vec::new();
    let mut cands = Vec::new();
    for sid in scene_ids {
        let scene = ds.scene(&args.split, sid)?;
        for im_id in scene.image_ids() {
            for gt in scene.gt_of(im_id) {
                let visible = gt.info.and_then(|i| i.visib_fract).unwrap_or(1.0);
                if gt.obj_id == args.object && visible >= args.min_visib {
                    cands.push(Candidate {
                        scene: scenes.len(),
                        im_id,
                        camera_from_object: gt.camera_from_object,
                    });
                }
            }
        }
        scenes.push(scene);
    }
    Ok((scenes, cands))
}

/// Runs the subcommand.
pub fn run(args: Args) -> anyhow::Result<()> {
    let (scenes, cands) = collect(&args.dataset, &args)?;
    if cands.is_empty() {
        bail!(
            "object {} is not visible (≥ {}) in any view of {}",
            args.object,
            args.min_visib,
            args.dataset.display()
        );
    }
    let chosen = pick(&args, &cands);
    let mut references = Vec::with_capacity(chosen.len());
    for &i in &chosen {
        let c = &cands[i];
        let scene = &scenes[c.scene];
        let cam = scene.camera(c.im_id)?;
        let frame = wire::frame_from_files(
            &rgb_path(scene, c.im_id)?,
            &scene.dir.join(format!("depth/{:06}.png", c.im_id)),
            cam.depth_scale_mm,
            &cam.intrinsics,
        )?;
        references.push(pb::ReferenceFrame {
            frame: Some(frame),
            camera_from_object: Some(wire::pose(&c.camera_from_object)),
        });
    }
    let id = args
        .id
        .clone()
        .unwrap_or_else(|| format!("obj_{:06}", args.object));
    eprintln!(
        "{} of {} candidate views chosen ({:?})",
        references.len(),
        cands.len(),
        args.ref_select
    );
    sa6d_cli::runtime()?.block_on(async {
        let mut client = args.server.connect().await?;
        if args.replace {
            match client.delete_object(&id).await {
                Ok(()) => eprintln!("deleted existing {id}"),
                Err(s) if s.code() == tonic::Code::NotFound => {}
                Err(s) => return Err(s).context("delete"),
            }
        }
        client.create_object(&id, &format!("BOP object {}", args.object)).await.context("create")?;
        let added = client.add_references(&id, references).await.context("add references")?;
        eprintln!("{} references stored", added.reference_count);
        let started = std::time::Instant::now();
        let object = client.register(&id).await.context("register")?;
        let r = object.report.unwrap_or_default();
        println!(
            "registered {id}: loss={:.4} iterations={} canonical_points={} diameter_mm={:.1} time_ms={:.0} (round trip {:.0} ms)",
            r.loss,
            r.iterations,
            r.canonical_points,
            r.diameter_mm,
            r.time_ms,
            started.elapsed().as_secs_f64() * 1000.0
        );
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn farthest_views_spread_out() {
        let at = |x: f32, z: f32| Candidate {
            scene: 0,
            im_id: 0,
            camera_from_object: Iso3::translation(x, 0.0, z),
        };
        // Three near-duplicates in front and one from the side.
        let cands = vec![
            at(0.0, 500.0),
            at(1.0, 500.0),
            at(2.0, 500.0),
            at(500.0, 10.0),
        ];
        assert_eq!(farthest_views(&cands, 2), vec![0, 3]);
    }
}
