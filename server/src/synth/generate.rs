//! The dataset generator: builds the objects, lays out one reference scene per target (a static
//! table the camera circles) and cluttered test frames (each its own layout, with occluders put
//! between camera and target) or, with [`SynthConfig::sequence`], one static cluttered scene
//! per target seen by a slowly moving camera; renders all frames in parallel and writes BOP.
//!
//! Every random choice comes from an RNG seeded by (seed, what, ids), so the output is the same
//! whatever the thread count or the order frames are rendered in.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde_json::json;

use crate::error::{Error, Result};
use crate::math::{Intrinsics, Iso3};
use crate::synth::camera::{random_viewpoint, sample_intrinsics, spread_viewpoints, HEIGHT, WIDTH};
use crate::synth::external::load_mesh_object;
use crate::synth::mesh::{Material, Mesh, ObjectKind, ObjectModel};
use crate::synth::noise::{noisy_depth, noisy_rgb, quantise, SensorNoise};
use crate::synth::objects::{build, Family, DISTRACTOR_CYCLE, TARGET_CYCLE};
use crate::synth::render::{render_clean, table_mesh, CleanView};
use crate::synth::scene::{
    aim_point, random_light, rest_infos, ring_point, try_place, try_stack, Layout, RestInfo,
};
use crate::synth::sequence::Sequence;
use crate::synth::textures;
use crate::synth::writer::{
    mask_bbox, write_depth, write_json, write_mask, write_models, write_rgb, write_scene_json,
    FrameRecord, InstanceRecord,
};

/// What to generate.
#[derive(Debug, Clone)]
pub struct SynthConfig {
    /// Seed of everything.
    pub seed: u64,
    /// Procedural target objects (shape and appearance families alternate).
    pub objects: usize,
    /// Reference images per target.
    pub refs: usize,
    /// Test images per target.
    pub tests: usize,
    /// Clutter-only objects.
    pub distractors: usize,
    /// External meshes (OBJ/PLY) added as targets.
    pub meshes: Vec<PathBuf>,
    /// File units → mm for `meshes`.
    pub mesh_scale: f32,
    /// raw depth × this = mm.
    pub depth_scale_mm: f64,
    /// Apply sensor noise (off: depth and colour exactly as rendered).
    pub noise: bool,
    /// Test frames of each target as one sequence (`None`: each frame its own layout).
    pub sequence: Option<Sequence>,
    /// Share of the clutter objects (not targets' occluders) put on top of a flat-topped
    /// object instead of the table (0: none, and the same bytes as before stacking existed).
    pub stack_share: f64,
}

impl Default for SynthConfig {
    fn default() -> Self {
        Self {
            seed: 0,
            objects: 8,
            refs: 20,
            tests: 30,
            distractors: 6,
            meshes: Vec::new(),
            mesh_scale: 1.0,
            depth_scale_mm: 0.1,
            noise: true,
            sequence: None,
            stack_share: 0.0,
        }
    }
}

/// What was generated.
#[derive(Debug, Clone)]
pub struct SynthSummary {
    /// Frames written.
    pub frames: usize,
    /// Target objects (ids 1..=targets).
    pub targets: usize,
    /// All objects written to models/.
    pub models: usize,
    /// visib_fract of the target in every test frame.
    pub test_target_visib: Vec<f64>,
    /// visib_fract of the target in every reference frame.
    pub ref_target_visib: Vec<f64>,
}

/// Mixes ids into a seed (splitmix64 steps), so each frame has its own reproducible stream.
pub fn sub_seed(seed: u64, parts: &[u64]) -> u64 {
    let mut z = seed ^ 0x9E37_79B9_7F4A_7C15;
    for &p in parts {
        z = z
            .wrapping_add(p.wrapping_mul(0xBF58_476D_1CE4_E5B9))
            .wrapping_add(0x9E37_79B9_7F4A_7C15);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
    }
    z
}

pub(crate) fn rng_for(seed: u64, parts: &[u64]) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(sub_seed(seed, parts))
}

const TAG_MODEL: u64 = 1;
const TAG_REF: u64 = 2;
const TAG_TEST: u64 = 3;
const TAG_NOISE: u64 = 4;
const TAG_TABLE: u64 = 5;
const TAG_CAMERA: u64 = 6;
pub(crate) const TAG_SEQUENCE: u64 = 7;

/// Everything the frames share: models, their rests, tables, intrinsics.
pub struct World {
    /// All objects; `models[i]` has obj_id i + 1; targets first.
    pub models: Vec<ObjectModel>,
    /// Stable rests per model.
    pub rests: Vec<Vec<RestInfo>>,
    /// Number of targets (ids 1..=targets).
    pub targets: usize,
    /// Table tops.
    pub tables: Vec<Mesh>,
    /// Camera intrinsics of the dataset.
    pub intrinsics: Intrinsics,
    /// [`SynthConfig::stack_share`].
    pub stack_share: f64,
}

fn family_kind(f: Family) -> ObjectKind {
    match f {
        Family::Drill | Family::Animal | Family::Puncher | Family::Mug => ObjectKind::Shape,
        _ => ObjectKind::Appearance,
    }
}

impl World {
    /// Builds the objects and tables of a configuration.
    pub fn build(cfg: &SynthConfig) -> Result<Self> {
        let mut specs: Vec<(Family, ObjectKind, String)> = Vec::new();
        for i in 0..cfg.objects {
            let f = TARGET_CYCLE[i % TARGET_CYCLE.len()];
            specs.push((
                f,
                family_kind(f),
                format!("{}_{}", format!("{f:?}").to_lowercase(), i + 1),
            ));
        }
        let mut models: Vec<ObjectModel> = specs
            .par_iter()
            .enumerate()
            .map(|(i, (f, k, name))| {
                build(
                    *f,
                    &mut rng_for(cfg.seed, &[TAG_MODEL, i as u64]),
                    name.clone(),
                    *k,
                )
            })
            .collect();
        for (j, path) in cfg.meshes.iter().enumerate() {
            let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or("mesh");
            models.push(load_mesh_object(
                path,
                cfg.mesh_scale,
                format!("{stem}_{}", cfg.objects + j + 1),
            )?);
        }
        let targets = models.len();
        let distractors: Vec<ObjectModel> = (0..cfg.distractors)
            .into_par_iter()
            .map(|i| {
                let f = DISTRACTOR_CYCLE[i % DISTRACTOR_CYCLE.len()];
                let name = format!(
                    "distractor_{}_{}",
                    format!("{f:?}").to_lowercase(),
                    targets + i + 1
                );
                build(
                    f,
                    &mut rng_for(cfg.seed, &[TAG_MODEL, 1000 + i as u64]),
                    name,
                    ObjectKind::Distractor,
                )
            })
            .collect();
        models.extend(distractors);
        if models.len() > u16::MAX as usize / 8 {
            return Err(Error::invalid("objects", "too many objects"));
        }
        let rests = models.iter().map(rest_infos).collect();
        let tables = (0..4u64)
            .map(|i| {
                let mut rng = rng_for(cfg.seed, &[TAG_TABLE, i]);
                let t = match i {
                    0 | 2 => textures::wood(&mut rng, 256),
                    1 => textures::tiles(&mut rng, 256),
                    _ => textures::noise(&mut rng, 256),
                };
                table_mesh(Material::textured(Arc::new(t), 0.08))
            })
            .collect();
        let intrinsics = sample_intrinsics(&mut rng_for(cfg.seed, &[TAG_CAMERA]));
        Ok(Self {
            models,
            rests,
            targets,
            tables,
            intrinsics,
            stack_share: cfg.stack_share,
        })
    }

    /// Whether the next clutter object goes on top of another; draws nothing when stacking is
    /// off, so that such datasets keep their bytes.
    fn stacks(&self, rng: &mut ChaCha8Rng) -> bool {
        self.stack_share > 0.0 && rng.gen_bool(self.stack_share.min(1.0))
    }

    pub(crate) fn height_of(&self, p: &crate::synth::scene::Placement) -> f32 {
        // Height of the object above the table: twice the lift of its centre.
        2.0 * p.world_from_object.translation.vector.z
    }

    /// Reference layout of target `t` (0-based): the target at the origin, 3–6 others around it.
    pub fn ref_layout(&self, seed: u64, t: usize) -> Layout {
        let mut rng = rng_for(seed, &[TAG_REF, t as u64]);
        let mut placed = Vec::new();
        try_place(&mut rng, t, &self.rests[t], 0.75, &mut placed, 1, |_, _| {
            [0.0, 0.0]
        });
        let mut pool: Vec<usize> = (0..self.models.len()).filter(|&m| m != t).collect();
        pool.shuffle(&mut rng);
        let n_others = rng.gen_range(3..=6).min(pool.len());
        for &m in &pool[..n_others] {
            if self.stacks(&mut rng) && try_stack(&mut rng, m, &self.rests[m], &mut placed, 20) {
                continue;
            }
            try_place(&mut rng, m, &self.rests[m], 0.6, &mut placed, 60, |r, _| {
                ring_point(r, (100.0, 260.0))
            });
        }
        Layout {
            placements: placed,
            table: rng.gen_range(0..self.tables.len()),
            light: random_light(&mut rng),
        }
    }

    /// Test frame `im` of target `t`: own layout and camera; 1–3 occluders between camera and
    /// target, 2–6 more objects around. The frame draws a wanted visible share of its target
    /// (mostly 0.2–0.7, i.e. 30–80 % hidden) and keeps the first of up to 10 candidate layouts
    /// whose quarter-resolution preview lands in it (else the closest one).
    pub fn test_frame(&self, seed: u64, t: usize, im: usize) -> (Layout, Iso3) {
        let mut rng = rng_for(seed, &[TAG_TEST, t as u64, im as u64]);
        let band = match rng.gen_range(0..10) {
            0 => (0.1, 0.25),
            1 | 2 => (0.7, 1.0),
            _ => (0.2, 0.7),
        };
        let mut best: Option<(f64, Layout, Iso3)> = None;
        for attempt in 0..10u64 {
            let (layout, cam) = self.test_candidate(seed, t, im, attempt);
            let v = self.preview_visib(&layout, &cam);
            let miss = if v < band.0 {
                band.0 - v
            } else if v > band.1 {
                v - band.1
            } else {
                0.0
            };
            if best.as_ref().is_none_or(|b| miss < b.0) {
                best = Some((miss, layout, cam));
            }
            if miss == 0.0 {
                break;
            }
        }
        let (_, layout, cam) = best.expect("at least one attempt");
        (layout, cam)
    }

    /// Target visib_fract of a layout rendered at quarter resolution.
    fn preview_visib(&self, layout: &Layout, cam: &Iso3) -> f64 {
        let k = &self.intrinsics;
        let small = Intrinsics {
            fx: k.fx / 4.0,
            fy: k.fy / 4.0,
            cx: k.cx / 4.0,
            cy: k.cy / 4.0,
        };
        let view = render_clean(
            &self.models,
            &self.tables[layout.table],
            layout,
            cam,
            &small,
            WIDTH / 4,
            HEIGHT / 4,
        );
        let i = &view.instances[0];
        if i.px_count_all == 0 {
            0.0
        } else {
            i.px_count_visib as f64 / i.px_count_all as f64
        }
    }

    fn test_candidate(&self, seed: u64, t: usize, im: usize, attempt: u64) -> (Layout, Iso3) {
        let mut rng = rng_for(seed, &[TAG_TEST, t as u64, im as u64, attempt + 1]);
        let mut vp = random_viewpoint(&mut rng);
        // Low views hide more: bias elevation towards 20°.
        let u: f32 = rng.gen_range(0.0..1.0);
        vp.elevation = (20.0 + 50.0 * u.powf(1.6)).to_radians();
        vp.distance_mm = vp.distance_mm.clamp(450.0, 1100.0);
        let mut placed = Vec::new();
        try_place(&mut rng, t, &self.rests[t], 0.6, &mut placed, 1, |_, _| {
            [0.0, 0.0]
        });
        let r_t = placed[0].footprint.radius();
        let (dx, dy) = (vp.azimuth.cos(), vp.azimuth.sin());
        let mut pool: Vec<usize> = (0..self.models.len()).filter(|&m| m != t).collect();
        pool.shuffle(&mut rng);
        // Prefer tall occluders: of each pair of candidates, the taller goes first.
        let tall = |m: usize| -self.rests[m][0].min_z;
        for k in 0..pool.len() / 2 {
            if tall(pool[2 * k + 1]) > tall(pool[2 * k]) {
                pool.swap(2 * k, 2 * k + 1);
            }
        }
        let n_occ = rng.gen_range(1..=3).min(pool.len());
        let n_more = rng.gen_range(2..=6).min(pool.len() - n_occ);
        for &m in &pool[..n_occ] {
            try_place(
                &mut rng,
                m,
                &self.rests[m],
                0.7,
                &mut placed,
                40,
                |r, rest| {
                    let r_o = (rest.half[0].powi(2) + rest.half[1].powi(2)).sqrt();
                    let along = r.gen_range(0.55..1.0) * (r_t + r_o) + r.gen_range(0.0..40.0);
                    let side = r.gen_range(-0.6f32..0.6) * (r_t + r_o) * 0.7;
                    [dx * along - dy * side, dy * along + dx * side]
                },
            );
        }
        for &m in &pool[n_occ..n_occ + n_more] {
            if self.stacks(&mut rng) && try_stack(&mut rng, m, &self.rests[m], &mut placed, 20) {
                continue;
            }
            try_place(&mut rng, m, &self.rests[m], 0.6, &mut placed, 40, |r, _| {
                ring_point(r, (100.0, 380.0))
            });
        }
        let aim = aim_point(&placed[0], self.height_of(&placed[0]));
        let jitter =
            crate::math::Vec3::new(rng.gen_range(-30.0..30.0), rng.gen_range(-30.0..30.0), 0.0);
        let cam = vp.camera_from_world(aim + jitter);
        let layout = Layout {
            placements: placed,
            table: rng.gen_range(0..self.tables.len()),
            light: random_light(&mut rng),
        };
        (layout, cam)
    }

    /// Renders one view without sensor noise.
    pub fn render(&self, layout: &Layout, camera_from_world: &Iso3) -> CleanView {
        render_clean(
            &self.models,
            &self.tables[layout.table],
            layout,
            camera_from_world,
            &self.intrinsics,
            WIDTH,
            HEIGHT,
        )
    }
}

/// One frame to produce.
struct Job {
    split: &'static str,
    scene_id: u32,
    im_id: u32,
    target: usize,
    /// Shared static layout and camera (reference and sequence frames); other test frames
    /// make their own.
    fixed: Option<(Arc<Layout>, Iso3)>,
}

/// Generates a dataset into `out` (created). `progress(done, total)` is called after each frame.
pub fn generate(
    cfg: &SynthConfig,
    out: &Path,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<SynthSummary> {
    if cfg.objects + cfg.meshes.len() == 0 {
        return Err(Error::invalid("objects", "need at least one target object"));
    }
    if !cfg.depth_scale_mm.is_finite() || cfg.depth_scale_mm <= 0.0 {
        return Err(Error::invalid("depth_scale", "must be > 0"));
    }
    if cfg.sequence == Some(Sequence::Removed) && cfg.tests < 3 {
        return Err(Error::invalid(
            "tests",
            "a `removed` sequence needs at least 3 test frames",
        ));
    }
    let world = World::build(cfg)?;
    write_models(&out.join("models"), &world.models)?;
    let mut jobs = Vec::new();
    for t in 0..world.targets {
        let scene_id = t as u32 + 1;
        if cfg.refs > 0 {
            let layout = Arc::new(world.ref_layout(cfg.seed, t));
            let mut rng = rng_for(cfg.seed, &[TAG_REF, t as u64, 1]);
            let aim = aim_point(
                &layout.placements[0],
                world.height_of(&layout.placements[0]),
            );
            for (im, vp) in spread_viewpoints(&mut rng, cfg.refs, (450.0, 750.0))
                .into_iter()
                .enumerate()
            {
                jobs.push(Job {
                    split: "ref",
                    scene_id,
                    im_id: im as u32,
                    target: t,
                    fixed: Some((layout.clone(), vp.camera_from_world(aim))),
                });
            }
        }
        let fixed: Vec<Option<(Arc<Layout>, Iso3)>> = match cfg.sequence {
            None => vec![None; cfg.tests],
            Some(mode) => world
                .sequence(cfg.seed, t, cfg.tests, mode)
                .into_iter()
                .map(Some)
                .collect(),
        };
        for (im, fixed) in fixed.into_iter().enumerate() {
            jobs.push(Job {
                split: "test",
                scene_id,
                im_id: im as u32,
                target: t,
                fixed,
            });
        }
    }
    for split in ["ref", "test"] {
        for t in 0..world.targets {
            let d = out.join(split).join(format!("{:06}", t + 1));
            for sub in ["rgb", "depth", "mask", "mask_visib"] {
                std::fs::create_dir_all(d.join(sub))?;
            }
        }
    }
    let total = jobs.len();
    let done = std::sync::atomic::AtomicUsize::new(0);
    let records: Vec<(usize, FrameRecord)> = jobs
        .par_iter()
        .enumerate()
        .map(|(j, job)| {
            let r = render_job(cfg, &world, job, out);
            let n = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
            progress(n, total);
            r.map(|rec| (j, rec))
        })
        .collect::<Result<_>>()?;
    let mut summary = SynthSummary {
        frames: total,
        targets: world.targets,
        models: world.models.len(),
        test_target_visib: Vec::new(),
        ref_target_visib: Vec::new(),
    };
    let mut targets_json = Vec::new();
    for split in ["ref", "test"] {
        for t in 0..world.targets {
            let scene: Vec<FrameRecord> = records
                .iter()
                .filter(|(j, _)| jobs[*j].split == split && jobs[*j].target == t)
                .map(|(_, r)| r.clone())
                .collect();
            if scene.is_empty() {
                continue;
            }
            for f in &scene {
                // The target is listed first, unless a sequence took it away for this frame.
                let Some(target) = f.instances.first().filter(|i| i.obj_id as usize == t + 1)
                else {
                    continue;
                };
                let v = target.visib_fract();
                if split == "test" {
                    summary.test_target_visib.push(v);
                    targets_json.push(json!({"scene_id": t + 1, "im_id": f.im_id, "obj_id": t + 1, "inst_count": 1}));
                } else {
                    summary.ref_target_visib.push(v);
                }
            }
            write_scene_json(&out.join(split).join(format!("{:06}", t + 1)), &scene)?;
        }
    }
    write_json(
        &out.join("test_targets_bop19.json"),
        &serde_json::Value::Array(targets_json),
    )?;
    let objects: Vec<serde_json::Value> = world
        .models
        .iter()
        .enumerate()
        .map(|(i, m)| json!({"obj_id": i + 1, "name": m.name, "kind": m.kind, "target": i < world.targets}))
        .collect();
    let mut info = json!({
            "generator": "sa6d synth",
            "seed": cfg.seed, "refs": cfg.refs, "tests": cfg.tests, "noise": cfg.noise,
            "depth_scale": cfg.depth_scale_mm,
            "cam_K": world.intrinsics.to_cam_k(), "width": WIDTH, "height": HEIGHT,
            "layout": "ref/<obj_id>/ = static reference scene of target obj_id; test/<obj_id>/ = cluttered test frames whose target is obj_id",
            "objects": objects,
    });
    if let Some(mode) = cfg.sequence {
        let absent = mode.absent_frames(cfg.tests);
        info["sequence"] = json!({
            "mode": mode.name(),
            "frames": cfg.tests,
            "target_absent_im_ids": [absent.start, absent.end],
        });
    }
    write_json(&out.join("synth_info.json"), &info)?;
    Ok(summary)
}

fn render_job(cfg: &SynthConfig, world: &World, job: &Job, out: &Path) -> Result<FrameRecord> {
    let (layout, cam) = match &job.fixed {
        Some((l, c)) => (l.clone(), *c),
        None => {
            let (l, c) = world.test_frame(cfg.seed, job.target, job.im_id as usize);
            (Arc::new(l), c)
        }
    };
    let view = world.render(&layout, &cam);
    let split_tag = if job.split == "ref" { 0 } else { 1 };
    let mut rng = rng_for(
        cfg.seed,
        &[TAG_NOISE, split_tag, job.scene_id as u64, job.im_id as u64],
    );
    let mut rgb = view.rgb;
    let depth = if cfg.noise {
        let p = SensorNoise::default();
        noisy_rgb(&mut rgb, p.rgb_sigma, &mut rng);
        noisy_depth(&view.depth_mm, WIDTH, HEIGHT, &p, &mut rng)
    } else {
        view.depth_mm.clone()
    };
    let raw = quantise(&depth, cfg.depth_scale_mm);
    let dir = out.join(job.split).join(format!("{:06}", job.scene_id));
    let stem = format!("{:06}", job.im_id);
    write_rgb(&dir.join(format!("rgb/{stem}.png")), &rgb)?;
    let mut instances = Vec::with_capacity(layout.placements.len());
    for (k, (p, inst)) in layout.placements.iter().zip(&view.instances).enumerate() {
        write_mask(
            &dir.join(format!("mask/{stem}_{k:06}.png")),
            &inst.mask_full,
        )?;
        write_mask(
            &dir.join(format!("mask_visib/{stem}_{k:06}.png")),
            &inst.mask_visib,
        )?;
        let valid = inst
            .mask_visib
            .as_raw()
            .iter()
            .zip(&raw)
            .filter(|(m, d)| **m > 0 && **d > 0)
            .count() as u64;
        instances.push(InstanceRecord {
            obj_id: p.model as u32 + 1,
            camera_from_object: cam * p.world_from_object,
            bbox_obj: mask_bbox(&inst.mask_full),
            bbox_visib: mask_bbox(&inst.mask_visib),
            px_count_all: inst.px_count_all,
            px_count_valid: valid,
            px_count_visib: inst.px_count_visib,
        });
    }
    write_depth(&dir.join(format!("depth/{stem}.png")), WIDTH, HEIGHT, raw)?;
    tracing::trace!(
        split = job.split,
        scene = job.scene_id,
        im = job.im_id,
        "frame written"
    );
    Ok(FrameRecord {
        im_id: job.im_id,
        intrinsics: world.intrinsics,
        depth_scale_mm: cfg.depth_scale_mm,
        camera_from_world: cam,
        instances,
    })
}
