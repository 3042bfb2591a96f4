//! `sa6d bench registration [--open3d]`: writes a seeded workload (a ~12 cm object model and
//! simulated partial, occluded, noisy views of it with table outliers) as PLY + ground truth,
//! registers each view with our pipeline and, side by side on the same files and thread count,
//! with Open3D in both directions; prints per-stage median/p90 ms and success rates.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use sa6d::geometry::cloud::PointCloud;
use sa6d::geometry::kabsch::pose_error;
use sa6d::geometry::pipeline::{register, NormalHint, PipelineParams, StageTimes};
use sa6d::geometry::ply::{write_ply, PlyFormat};
use sa6d::geometry::synthetic::{object_model, simulate_view, ViewParams};
use sa6d::math::{Iso3, Point3};

mod open3d_env;

use open3d_env::{ensure_open3d, Open3dPython};

const OPEN3D_SCRIPT: &str = include_str!("../../bench/open3d_registration.py");

/// Options of `sa6d bench registration`.
#[derive(clap::Args)]
pub struct Args {
    /// Trials (views) per scale.
    #[arg(long, default_value_t = 10)]
    trials: usize,
    /// Seed of the workload.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Threads for both sides (rayon pool here, OMP_NUM_THREADS for Open3D).
    #[arg(long, default_value_t = 2, env = "SA6D_BENCH_THREADS")]
    threads: usize,
    /// Also run Open3D (installed on first use into $SA6D_CACHE_DIR/open3d-venv).
    #[arg(long)]
    open3d: bool,
    /// Open3D directions to run: `both` (model -> query and query -> model, the best one is
    /// compared) or `model-to-query` (its better direction on this workload, half the time).
    #[arg(long, default_value = "both")]
    open3d_directions: String,
    /// Which workloads: `small` (20k-point model, 10k-point views, 5 mm voxels), `large`
    /// (50k / 50k, 2.5 mm voxels) or `both`.
    #[arg(long, default_value = "both")]
    scale: String,
    /// Where the PLY files and results go; default $SA6D_CACHE_DIR/bench-registration.
    #[arg(long)]
    out: Option<PathBuf>,
}

struct Scale {
    name: &'static str,
    model_points: usize,
    query_points: usize,
    voxel_m: f32,
}

const SCALES: [Scale; 2] = [
    Scale {
        name: "small",
        model_points: 20_000,
        query_points: 10_000,
        voxel_m: 0.005,
    },
    Scale {
        name: "large",
        model_points: 50_000,
        query_points: 50_000,
        voxel_m: 0.0025,
    },
];

/// The parameters: FPFH radius 25 mm, RANSAC 100k / 0.999, ICP 5 mm / 30 iterations at
/// both scales; normals at 2 voxels, global inlier distance 1.5 voxels.
fn params_for(scale: &Scale) -> PipelineParams {
    let mut p = PipelineParams::for_voxel(scale.voxel_m);
    p.fpfh.radius_m = 0.025;
    p.icp.max_correspondence_m = 0.005;
    p.icp.kernel = sa6d::geometry::icp::RobustKernel::Tukey(0.005);
    p.icp.max_iterations = 30;
    p.ransac.max_iterations = 100_000;
    p.ransac.confidence = 0.999;
    p
}

fn cache_dir() -> PathBuf {
    std::env::var_os("SA6D_CACHE_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../.cache"))
}

/// One registration's outcome in the common frame: `camera_from_object` estimated.
struct Outcome {
    times: StageTimes,
    rot_deg: f64,
    trans_mm: f64,
    add_m: f64,
}

impl Outcome {
    fn pose_ok(&self) -> bool {
        self.rot_deg < 5.0 && self.trans_mm < 5.0
    }
}

fn add_error(model: &[Point3], est: &Iso3, truth: &Iso3) -> f64 {
    model
        .iter()
        .map(|p| ((est * p) - (truth * p)).norm() as f64)
        .sum::<f64>()
        / model.len() as f64
}

fn exact_diameter(points: &[Point3]) -> f64 {
    let step = (points.len() / 4000).max(1);
    let sub: Vec<Point3> = points.iter().step_by(step).copied().collect();
    let mut d = 0f32;
    for (i, a) in sub.iter().enumerate() {
        for b in &sub[i + 1..] {
            d = d.max((a - b).norm_squared());
        }
    }
    (d as f64).sqrt()
}

fn outcome(model: &[Point3], est: &Iso3, truth: &Iso3, times: StageTimes) -> Outcome {
    let (rot_deg, trans_m) = pose_error(est, truth);
    Outcome {
        times,
        rot_deg,
        trans_mm: trans_m * 1e3,
        add_m: add_error(model, est, truth),
    }
}

fn percentile(v: &[f64], q: f64) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    if s.is_empty() {
        return f64::NAN;
    }
    let pos = q * (s.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    s[lo] + (s[hi] - s[lo]) * (pos - lo as f64)
}

struct Summary {
    label: String,
    outcomes: Vec<Outcome>,
}

impl Summary {
    fn median_total(&self) -> f64 {
        percentile(&self.col(|t| t.total_ms), 0.5)
    }
    fn col(&self, f: impl Fn(&StageTimes) -> f64) -> Vec<f64> {
        self.outcomes.iter().map(|o| f(&o.times)).collect()
    }
    fn successes(&self) -> usize {
        self.outcomes.iter().filter(|o| o.pose_ok()).count()
    }
}

fn print_table(rows: &[&Summary], diameter: f64) {
    type Getter = fn(&StageTimes) -> f64;
    let stages: [(&str, Getter); 6] = [
        ("downsample+normals", |t| t.downsample_normals_ms),
        ("fpfh", |t| t.fpfh_ms),
        ("ransac", |t| t.ransac_ms),
        ("fgr", |t| t.fgr_ms),
        ("icp", |t| t.icp_ms),
        ("whole", |t| t.total_ms),
    ];
    print!("{:<20}", "stage (ms)");
    for r in rows {
        print!(" | {:>30}", format!("{} median / p90", r.label));
    }
    println!();
    for (name, f) in stages {
        print!("{name:<20}");
        for r in rows {
            let v = r.col(f);
            print!(
                " | {:>30}",
                format!("{:.1} / {:.1}", percentile(&v, 0.5), percentile(&v, 0.9))
            );
        }
        println!();
    }
    for r in rows {
        let n = r.outcomes.len();
        let add_ok = r
            .outcomes
            .iter()
            .filter(|o| o.add_m < 0.1 * diameter)
            .count();
        let med_rot = percentile(
            &r.outcomes.iter().map(|o| o.rot_deg).collect::<Vec<_>>(),
            0.5,
        );
        let med_t = percentile(
            &r.outcomes.iter().map(|o| o.trans_mm).collect::<Vec<_>>(),
            0.5,
        );
        println!(
            "{:<34} success(rot<5deg & t<5mm) {}/{n}  ADD<0.1d {add_ok}/{n}  median err {med_rot:.2} deg {med_t:.2} mm",
            r.label,
            r.successes()
        );
    }
}

/// Runs the benchmark.
pub fn run(args: Args) -> anyhow::Result<()> {
    if args.trials == 0 || args.threads == 0 {
        bail!("--trials and --threads must be >= 1");
    }
    let directions = match args.open3d_directions.as_str() {
        "both" => "model_to_query,query_to_model",
        "model-to-query" => "model_to_query",
        other => bail!("--open3d-directions must be both or model-to-query, got {other}"),
    };
    let scales: Vec<&Scale> = match args.scale.as_str() {
        "both" => SCALES.iter().collect(),
        "small" => vec![&SCALES[0]],
        "large" => vec![&SCALES[1]],
        other => bail!("--scale must be small, large or both, got {other}"),
    };
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| cache_dir().join("bench-registration"));
    let python = if args.open3d {
        Some(ensure_open3d(&cache_dir())?)
    } else {
        None
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(args.threads)
        .build()?;
    let mut finals: Vec<(f64, usize, usize, usize)> = Vec::new();
    for scale in scales {
        let dir = out.join(scale.name);
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let model = object_model(scale.model_points, args.seed);
        write_ply(
            &dir.join("model.ply"),
            &model,
            PlyFormat::BinaryLittleEndian,
        )?;
        let diameter = exact_diameter(&model.points);
        let mut views = Vec::new();
        for i in 0..args.trials {
            let view = simulate_view(
                &ViewParams {
                    query_points: scale.query_points,
                    ..Default::default()
                },
                args.seed * 1_000_003 + i as u64,
            );
            write_ply(
                &dir.join(format!("query_{i:03}.ply")),
                &view.cloud_in_camera,
                PlyFormat::BinaryLittleEndian,
            )?;
            views.push(view);
        }
        let gt: Vec<Vec<Vec<f32>>> = views
            .iter()
            .map(|v| mat_rows(&v.camera_from_object))
            .collect();
        std::fs::write(
            dir.join("ground_truth.json"),
            serde_json::to_string(&serde_json::json!({
                "convention": "query_in_camera = camera_from_object * model_point; metres",
                "camera_from_object": gt,
                "model_diameter_m": diameter,
            }))?,
        )?;
        let params = params_for(scale);
        println!(
            "== scale {}: model {} pts, queries {} pts, voxel {} mm, {} trials, {} threads, object diameter {:.1} mm",
            scale.name,
            scale.model_points,
            scale.query_points,
            scale.voxel_m * 1e3,
            args.trials,
            args.threads,
            diameter * 1e3
        );
        // Ours: source = model, target = query (the query's normals face the camera at the origin).
        let mut ours = Summary {
            label: "sa6d model->query".into(),
            outcomes: Vec::new(),
        };
        for view in &views {
            let r = pool.install(|| {
                register(
                    &model,
                    NormalHint::Existing,
                    &view.cloud_in_camera,
                    NormalHint::Viewpoint(Point3::origin()),
                    &params,
                )
            })?;
            if std::env::var_os("SA6D_BENCH_DEBUG").is_some() {
                debug_trial(&model, view, &params)?;
                for (name, g) in [("ransac", &r.ransac), ("fgr", &r.fgr)] {
                    if let Some(g) = g {
                        let (d, m) = pose_error(&g.target_from_source, &view.camera_from_object);
                        eprintln!(
                            "  {name}: {d:.1} deg {:.1} mm inl {} fit {:.3} iterations {} candidates {}",
                            m * 1e3,
                            g.inlier_correspondences,
                            g.fitness.fitness,
                            g.iterations,
                            g.candidates.len()
                        );
                    }
                }
                let (d, m) = pose_error(&r.target_from_source, &view.camera_from_object);
                eprintln!(
                    "  final {}: {d:.1} deg {:.1} mm fit {:.3}",
                    r.global_method,
                    m * 1e3,
                    r.fitness
                );
            }
            ours.outcomes.push(outcome(
                &model.points,
                &r.target_from_source,
                &view.camera_from_object,
                r.times,
            ));
        }
        let mut rows = vec![ours];
        if let Some(py) = &python {
            let o3d: Vec<Summary> = run_open3d(py, &dir, &args, directions, scale, &model, &views)?
                .into_iter()
                .filter(|r| !r.outcomes.is_empty())
                .collect();
            if o3d.is_empty() {
                bail!("the Open3D script printed no results");
            }
            rows.extend(o3d);
        }
        let refs: Vec<&Summary> = rows.iter().collect();
        print_table(&refs, diameter);
        let ours = &rows[0];
        if rows.len() > 1 {
            // Open3D's best direction: more successes, then the faster median.
            let best = rows[1..]
                .iter()
                .max_by(|a, b| {
                    a.successes()
                        .cmp(&b.successes())
                        .then(b.median_total().total_cmp(&a.median_total()))
                })
                .expect("at least one Open3D row");
            let speedup = best.median_total() / ours.median_total();
            println!(
                "scale={} speedup_vs_open3d={speedup:.2}x (vs {}) success={}/{} open3d_success={}/{}",
                scale.name,
                best.label,
                ours.successes(),
                args.trials,
                best.successes(),
                args.trials
            );
            finals.push((speedup, ours.successes(), best.successes(), args.trials));
        } else {
            println!(
                "scale={} success={}/{} (run with --open3d for the comparison)",
                scale.name,
                ours.successes(),
                args.trials
            );
        }
    }
    if !finals.is_empty() {
        // Over all scales run: the smaller speedup, and successes summed.
        let speedup = finals.iter().map(|f| f.0).fold(f64::INFINITY, f64::min);
        let (k, ko, n) = finals
            .iter()
            .fold((0, 0, 0), |a, f| (a.0 + f.1, a.1 + f.2, a.2 + f.3));
        println!("speedup_vs_open3d={speedup:.2}x success={k}/{n} open3d_success={ko}/{n}");
    }
    Ok(())
}

fn mat_rows(t: &Iso3) -> Vec<Vec<f32>> {
    let m = t.to_homogeneous();
    (0..4)
        .map(|r| (0..4).map(|c| m[(r, c)]).collect())
        .collect()
}

fn iso_from_rows(rows: &[Vec<f64>]) -> anyhow::Result<Iso3> {
    if rows.len() != 4 || rows.iter().any(|r| r.len() != 4) {
        bail!("Open3D returned a transform that is not 4x4");
    }
    let m = nalgebra::Matrix3::from_fn(|r, c| rows[r][c] as f32);
    let rot = nalgebra::Rotation3::from_matrix(&m);
    Ok(Iso3::from_parts(
        nalgebra::Translation3::new(rows[0][3] as f32, rows[1][3] as f32, rows[2][3] as f32),
        nalgebra::UnitQuaternion::from_rotation_matrix(&rot),
    ))
}

fn run_open3d(
    py: &Open3dPython,
    dir: &Path,
    args: &Args,
    directions: &str,
    scale: &Scale,
    model: &PointCloud,
    views: &[sa6d::geometry::synthetic::SyntheticView],
) -> anyhow::Result<Vec<Summary>> {
    let script = dir.join("open3d_registration.py");
    std::fs::write(&script, OPEN3D_SCRIPT)?;
    let p = params_for(scale);
    let threads = args.threads.to_string();
    let o = py
        .command()
        .arg(&script)
        .args(["--dir".as_ref(), dir.as_os_str()])
        .args(["--trials", &args.trials.to_string()])
        .args(["--voxel", &p.voxel_m.to_string()])
        .args(["--normal-radius", &p.normals.radius_m.to_string()])
        .args(["--fpfh-radius", &p.fpfh.radius_m.to_string()])
        .args(["--ransac-iterations", &p.ransac.max_iterations.to_string()])
        .args(["--ransac-confidence", &p.ransac.confidence.to_string()])
        .args(["--icp-dist", &p.icp.max_correspondence_m.to_string()])
        .args(["--icp-iterations", &p.icp.max_iterations.to_string()])
        .args(["--seed", &args.seed.to_string()])
        .args(["--directions", directions])
        .env("OMP_NUM_THREADS", &threads)
        .env("OMP_WAIT_POLICY", "PASSIVE")
        .output()
        .context("running the Open3D script")?;
    if !o.status.success() {
        bail!(
            "Open3D script failed:\n{}",
            String::from_utf8_lossy(&o.stderr)
        );
    }
    let mut m2q = Summary {
        label: "open3d model->query".into(),
        outcomes: Vec::new(),
    };
    let mut q2m = Summary {
        label: "open3d query->model".into(),
        outcomes: Vec::new(),
    };
    // Open3D prints its warnings on stdout too; results are the JSON lines.
    for line in String::from_utf8_lossy(&o.stdout)
        .lines()
        .filter(|l| l.starts_with('{'))
    {
        let v: serde_json::Value = serde_json::from_str(line)
            .with_context(|| format!("Open3D output line is not JSON: {line}"))?;
        let trial = v["trial"].as_u64().context("trial")? as usize;
        let rows: Vec<Vec<f64>> = serde_json::from_value(v["target_from_source"].clone())?;
        let est = iso_from_rows(&rows)?;
        let f = |k: &str| v[k].as_f64().unwrap_or(f64::NAN);
        let times = StageTimes {
            downsample_normals_ms: f("downsample_normals_ms"),
            fpfh_ms: f("fpfh_ms"),
            ransac_ms: f("ransac_ms"),
            fgr_ms: f("fgr_ms"),
            icp_ms: f("icp_ms"),
            total_ms: f("total_ms"),
        };
        let truth = &views.get(trial).context("trial index")?.camera_from_object;
        match v["direction"].as_str() {
            Some("model_to_query") => m2q
                .outcomes
                .push(outcome(&model.points, &est, truth, times)),
            // query -> model estimates object_from_camera; compare its inverse.
            Some(_) => q2m
                .outcomes
                .push(outcome(&model.points, &est.inverse(), truth, times)),
            None => bail!("Open3D output without direction"),
        }
    }
    Ok(vec![m2q, q2m])
}

/// Diagnostics behind SA6D_BENCH_DEBUG: how many descriptor matches are right under the truth.
fn debug_trial(
    model: &PointCloud,
    view: &sa6d::geometry::synthetic::SyntheticView,
    p: &PipelineParams,
) -> anyhow::Result<()> {
    use sa6d::geometry::pipeline::prepare;
    let s = prepare(model, NormalHint::Existing, p, "s")?;
    let t = prepare(
        &view.cloud_in_camera,
        NormalHint::Viewpoint(Point3::origin()),
        p,
        "t",
    )
    .unwrap();
    let m = sa6d::geometry::matching::match_features(&s.features, &t.features)?;
    let gt = view.camera_from_object;
    let ok = |c: &[(u32, u32)]| {
        c.iter()
            .filter(|&&(i, j)| {
                (gt * s.cloud.points[i as usize] - t.cloud.points[j as usize]).norm() < 0.0075
            })
            .count()
    };
    let (mu, fw) = (m.mutual(), m.forward());
    let best = m.forward_by_ratio();
    let bw: Vec<(u32, u32)> = m
        .target_to_source
        .iter()
        .enumerate()
        .map(|(j, &i)| (i, j as u32))
        .collect();
    // How many target points have a true counterpart at all.
    let reachable = t
        .cloud
        .points
        .iter()
        .filter(|q| {
            let p = gt.inverse() * **q;
            s.tree.nearest(&p).1 < 0.0075 * 0.0075
        })
        .count();
    eprintln!(
        "trial: src {} tgt {} (with counterpart {reachable}) mutual {} ok {} forward {} ok {} backward ok {} top100 ok {} top300 ok {}",
        s.cloud.len(),
        t.cloud.len(),
        mu.len(),
        ok(&mu),
        fw.len(),
        ok(&fw),
        ok(&bw),
        ok(&best[..100]),
        ok(&best[..300])
    );
    Ok(())
}
