//! `sa6d eval --baseline`: the geometry-only reference DESIGN.md asks to keep in view — FPFH +
//! RANSAC/FGR + ICP against the fused canonical cloud, scored by depth and silhouette alone —
//! run on the same references and queries as the main run, once with the ground-truth visible
//! masks and once with the engine's own segments, and printed beside it per object and per kind
//! (shape objects, which geometry can do, and printed ones, whose rotation only appearance fixes).

use std::collections::{BTreeMap, HashSet};

use sa6d::dataset::Dataset;
use sa6d::eval::report::{mean_add_01d, object_kinds, per_object, ObjectRow};
use sa6d::eval::{evaluate, EvalOptions, TargetResult};

use crate::cmd::eval_pipeline::{PipelineArgs, Target};

/// One reference run: its label and per-object rows.
pub struct BaselineRun {
    /// Column heading.
    pub label: &'static str,
    /// Per-object ADD figures on the main run's targets.
    pub rows: Vec<ObjectRow>,
}

/// Runs both geometry-only configurations with the main run's reference settings.
pub fn run(
    ds: &Dataset,
    split: &str,
    min_visib: f64,
    main: &PipelineArgs,
    opts: &EvalOptions,
) -> anyhow::Result<Vec<BaselineRun>> {
    let mut out = Vec::new();
    for (label, gt_masks) in [
        ("geometry-only, GT masks", true),
        ("geometry-only, own segments", false),
    ] {
        let mut args = main.clone();
        args.ablation = "geometry-only".into();
        args.gt_masks = gt_masks;
        args.baseline = false;
        let stem = main.results_csv.with_extension("");
        args.results_csv = stem.with_file_name(format!(
            "{}_geometry_only{}.csv",
            stem.file_name()
                .and_then(|s| s.to_str())
                .unwrap_or("sa6d_results"),
            if gt_masks { "_gt_masks" } else { "" }
        ));
        eprintln!("baseline: {label}");
        let (estimates, queried) = crate::cmd::eval_pipeline::run(ds, split, min_visib, &args)?;
        let results = scored_on(evaluate(ds, &estimates, opts)?, &queried);
        out.push(BaselineRun {
            label,
            rows: per_object(ds, &results),
        });
    }
    Ok(out)
}

/// Keeps the results of the targets a (possibly capped) run queried.
pub fn scored_on(mut results: Vec<TargetResult>, queried: &[Target]) -> Vec<TargetResult> {
    let queried: HashSet<Target> = queried.iter().copied().collect();
    results.retain(|r| queried.contains(&(r.scene_id, r.im_id, r.obj_id)));
    results
}

/// Prints ADD-0.1d per object for the main run and each reference run, then the means per
/// object kind (from `synth_info.json`, when the dataset has one) and overall.
pub fn print_table(ds: &Dataset, main: &[ObjectRow], baselines: &[BaselineRun]) {
    let kinds = object_kinds(ds.root());
    println!("## reference rows: ADD-0.1d of the full method beside geometry alone\n");
    let mut header = String::from("| object | kind | targets | full method |");
    let mut rule = String::from("|---|---|---:|---:|");
    for b in baselines {
        header.push_str(&format!(" {} |", b.label));
        rule.push_str("---:|");
    }
    println!("{header}\n{rule}");
    let value = |rows: &[ObjectRow], id: u32| {
        rows.iter()
            .find(|r| r.obj_id == id)
            .map(|r| format!("{:.3}", r.add_01d))
            .unwrap_or_else(|| "–".into())
    };
    for r in main {
        let mut line = format!(
            "| {} | {} | {} | {:.3} |",
            r.name,
            kinds.get(&r.obj_id).map(String::as_str).unwrap_or("–"),
            r.targets,
            r.add_01d
        );
        for b in baselines {
            line.push_str(&format!(" {} |", value(&b.rows, r.obj_id)));
        }
        println!("{line}");
    }
    let mut groups: BTreeMap<&str, Vec<u32>> = BTreeMap::new();
    for r in main {
        if let Some(k) = kinds.get(&r.obj_id) {
            groups.entry(k.as_str()).or_default().push(r.obj_id);
        }
    }
    let mean_of = |rows: &[ObjectRow], ids: &[u32]| {
        let picked: Vec<ObjectRow> = rows
            .iter()
            .filter(|r| ids.contains(&r.obj_id))
            .cloned()
            .collect();
        format!("{:.3}", mean_add_01d(&picked).0)
    };
    let all: Vec<u32> = main.iter().map(|r| r.obj_id).collect();
    for (kind, ids) in groups
        .iter()
        .map(|(k, v)| (*k, v.clone()))
        .chain([("all", all)])
    {
        let mut line = format!("| **mean, {kind}** | | | {} |", mean_of(main, &ids));
        for b in baselines {
            line.push_str(&format!(" {} |", mean_of(&b.rows, &ids)));
        }
        println!("{line}");
    }
    println!();
}
