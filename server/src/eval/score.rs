//! Scoring: which instances are targets (visib_fract ≥ 0.1, restricted by
//! `test_targets_bop19.json` when present), matching estimates to them, and per-target errors.
//! A target without an estimate counts as wrong.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::Path;

use serde::Deserialize;

use crate::dataset::{Dataset, PoseEstimate};
use crate::error::{Error, Result};
use crate::eval::metrics::{add_mm, rotation_error_deg, translation_error_mm, PosedModelTree};
use crate::math::Point3;

/// Options of an evaluation.
#[derive(Debug, Clone)]
pub struct EvalOptions {
    /// Split folder (e.g. "test").
    pub split: String,
    /// Smallest visible share of a counted target.
    pub min_visib_fract: f64,
    /// Use `<root>/test_targets_bop19.json` (when it exists) to pick the targets.
    pub use_targets_file: bool,
    /// Objects scored with ADD-S in addition to those symmetric in models_info.json.
    pub force_symmetric: BTreeSet<u32>,
    /// At most this many model points per object (evenly strided), to bound the cost.
    pub max_model_points: usize,
}

impl Default for EvalOptions {
    fn default() -> Self {
        Self {
            split: "test".into(),
            min_visib_fract: 0.1,
            use_targets_file: true,
            force_symmetric: BTreeSet::new(),
            max_model_points: 5000,
        }
    }
}

/// The outcome for one target instance.
#[derive(Debug, Clone)]
pub struct TargetResult {
    /// Scene id.
    pub scene_id: u32,
    /// Image id.
    pub im_id: u32,
    /// Model id.
    pub obj_id: u32,
    /// Index of the instance in scene_gt (mask index).
    pub gt_index: usize,
    /// Visible share, when known.
    pub visib_fract: Option<f64>,
    /// Model diameter, mm.
    pub diameter_mm: f64,
    /// Scored with ADD-S.
    pub symmetric: bool,
    /// The matched estimate's score; `None` = no estimate (counts as wrong).
    pub score: Option<f64>,
    /// ADD or ADD-S (per `symmetric`), mm; infinite when missing.
    pub error_mm: f64,
    /// Rotation error, degrees (NaN when missing).
    pub rot_err_deg: f64,
    /// Translation error, mm (NaN when missing).
    pub trans_err_mm: f64,
}

impl TargetResult {
    /// Whether the error is below `fraction` × diameter (ADD-0.1d with 0.1).
    pub fn correct(&self, fraction: f64) -> bool {
        self.error_mm < fraction * self.diameter_mm
    }
}

#[derive(Deserialize)]
struct RawTarget {
    scene_id: u32,
    im_id: u32,
    obj_id: u32,
    #[serde(default = "one")]
    inst_count: usize,
}

fn one() -> usize {
    1
}

/// Reads `test_targets_bop19.json`: (scene, image, object) → instance count.
pub fn read_targets(path: &Path) -> Result<HashMap<(u32, u32, u32), usize>> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| Error::NotFound(format!("{}: {e}", path.display())))?;
    let raw: Vec<RawTarget> = serde_json::from_str(&text)
        .map_err(|e| Error::invalid(path.display().to_string(), e.to_string()))?;
    Ok(raw
        .into_iter()
        .map(|t| ((t.scene_id, t.im_id, t.obj_id), t.inst_count))
        .collect())
}

fn subsample(points: Vec<Point3>, max: usize) -> Vec<Point3> {
    if points.len() <= max || max == 0 {
        return points;
    }
    let step = points.len() as f64 / max as f64;
    (0..max)
        .map(|i| points[(i as f64 * step) as usize])
        .collect()
}

/// Scores `estimates` against the ground truth of a split.
pub fn evaluate(
    ds: &Dataset,
    estimates: &[PoseEstimate],
    opts: &EvalOptions,
) -> Result<Vec<TargetResult>> {
    let targets_file = ds.root().join("test_targets_bop19.json");
    let wanted = if opts.use_targets_file && opts.split == "test" && targets_file.is_file() {
        Some(read_targets(&targets_file)?)
    } else {
        None
    };
    let mut by_image: HashMap<(u32, u32, u32), Vec<&PoseEstimate>> = HashMap::new();
    for e in estimates {
        by_image
            .entry((e.scene_id, e.im_id, e.obj_id))
            .or_default()
            .push(e);
    }
    let mut points: BTreeMap<u32, Vec<Point3>> = BTreeMap::new();
    let mut out = Vec::new();
    for scene_id in ds.scene_ids(&opts.split)? {
        let scene = ds.scene(&opts.split, scene_id)?;
        for (&im_id, gts) in &scene.gt {
            // Targets of this image, grouped by object.
            let mut per_obj: BTreeMap<u32, Vec<usize>> = BTreeMap::new();
            for (k, g) in gts.iter().enumerate() {
                if let Some(w) = &wanted {
                    if !w.contains_key(&(scene_id, im_id, g.obj_id)) {
                        continue;
                    }
                }
                let visib = g.info.and_then(|i| i.visib_fract);
                if visib.is_some_and(|v| v < opts.min_visib_fract) {
                    continue;
                }
                per_obj.entry(g.obj_id).or_default().push(k);
            }
            for (obj_id, mut ks) in per_obj {
                if let Some(w) = &wanted {
                    ks.truncate(w[&(scene_id, im_id, obj_id)]);
                }
                let info = ds.model_info(obj_id)?;
                let symmetric = info.is_symmetric() || opts.force_symmetric.contains(&obj_id);
                if let std::collections::btree_map::Entry::Vacant(slot) = points.entry(obj_id) {
                    let mesh = ds.load_model(obj_id)?;
                    slot.insert(subsample(mesh.vertices_mm, opts.max_model_points));
                }
                let pts = &points[&obj_id];
                let mut ests: Vec<&PoseEstimate> = by_image
                    .get(&(scene_id, im_id, obj_id))
                    .cloned()
                    .unwrap_or_default();
                ests.sort_by(|a, b| b.score.total_cmp(&a.score));
                ests.truncate(ks.len());
                let trees: Vec<Option<PosedModelTree>> = ks
                    .iter()
                    .map(|&k| {
                        symmetric
                            .then(|| PosedModelTree::new(pts, &gts[k].camera_from_object))
                            .flatten()
                    })
                    .collect();
                let mut results: Vec<Option<TargetResult>> = vec![None; ks.len()];
                // Highest score first takes the instance it fits best.
                for e in ests {
                    let mut best: Option<(usize, f64)> = None;
                    for (j, &k) in ks.iter().enumerate() {
                        if results[j].is_some() {
                            continue;
                        }
                        let gt = &gts[k].camera_from_object;
                        let err = match &trees[j] {
                            Some(t) => t.adds_mm(pts, &e.camera_from_object),
                            None => add_mm(pts, gt, &e.camera_from_object),
                        };
                        if best.is_none_or(|(_, b)| err < b) {
                            best = Some((j, err));
                        }
                    }
                    if let Some((j, err)) = best {
                        let gt = &gts[ks[j]].camera_from_object;
                        results[j] = Some(TargetResult {
                            scene_id,
                            im_id,
                            obj_id,
                            gt_index: ks[j],
                            visib_fract: gts[ks[j]].info.and_then(|i| i.visib_fract),
                            diameter_mm: info.diameter_mm,
                            symmetric,
                            score: Some(e.score),
                            error_mm: err,
                            rot_err_deg: rotation_error_deg(gt, &e.camera_from_object),
                            trans_err_mm: translation_error_mm(gt, &e.camera_from_object),
                        });
                    }
                }
                for (j, r) in results.into_iter().enumerate() {
                    out.push(r.unwrap_or_else(|| TargetResult {
                        scene_id,
                        im_id,
                        obj_id,
                        gt_index: ks[j],
                        visib_fract: gts[ks[j]].info.and_then(|i| i.visib_fract),
                        diameter_mm: info.diameter_mm,
                        symmetric,
                        score: None,
                        error_mm: f64::INFINITY,
                        rot_err_deg: f64::NAN,
                        trans_err_mm: f64::NAN,
                    }));
                }
            }
        }
    }
    tracing::debug!(
        targets = out.len(),
        estimates = estimates.len(),
        "evaluated"
    );
    Ok(out)
}
