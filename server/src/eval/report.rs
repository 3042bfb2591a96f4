//! Markdown reports: per-object accuracy (ADD(-S)-0.1d, -0.3d, rotation and translation error)
//! with a mean row (mean over objects, as in the paper's tables), family means for generated
//! datasets, and accuracy against the number of references.

use std::collections::BTreeMap;
use std::path::Path;

use crate::dataset::Dataset;
use crate::eval::score::TargetResult;

/// Aggregates of one object (or a group of objects).
#[derive(Debug, Clone)]
pub struct ObjectRow {
    /// Model id (0 for group rows).
    pub obj_id: u32,
    /// Label printed in the first column.
    pub name: String,
    /// Counted targets.
    pub targets: usize,
    /// Share with error < 0.1 d.
    pub add_01d: f64,
    /// Share with error < 0.3 d.
    pub add_03d: f64,
    /// Median rotation error over targets with an estimate, degrees.
    pub rot_median_deg: f64,
    /// Median translation error over targets with an estimate, mm.
    pub trans_median_mm: f64,
    /// Share of targets that got an estimate.
    pub answered: f64,
    /// "ADD" or "ADD-S".
    pub metric: &'static str,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.retain(|x| x.is_finite());
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn row(obj_id: u32, name: String, rs: &[&TargetResult]) -> ObjectRow {
    let n = rs.len().max(1) as f64;
    ObjectRow {
        obj_id,
        name,
        targets: rs.len(),
        add_01d: rs.iter().filter(|r| r.correct(0.1)).count() as f64 / n,
        add_03d: rs.iter().filter(|r| r.correct(0.3)).count() as f64 / n,
        rot_median_deg: median(rs.iter().map(|r| r.rot_err_deg).collect()),
        trans_median_mm: median(rs.iter().map(|r| r.trans_err_mm).collect()),
        answered: rs.iter().filter(|r| r.score.is_some()).count() as f64 / n,
        metric: if rs.iter().any(|r| r.symmetric) {
            "ADD-S"
        } else {
            "ADD"
        },
    }
}

/// One row per object, in id order.
pub fn per_object(ds: &Dataset, results: &[TargetResult]) -> Vec<ObjectRow> {
    let mut by_obj: BTreeMap<u32, Vec<&TargetResult>> = BTreeMap::new();
    for r in results {
        by_obj.entry(r.obj_id).or_default().push(r);
    }
    by_obj
        .into_iter()
        .map(|(id, rs)| {
            let name = ds
                .models()
                .get(&id)
                .and_then(|m| m.name.clone())
                .unwrap_or_else(|| format!("obj_{id:06}"));
            row(id, name, &rs)
        })
        .collect()
}

/// Mean ADD-0.1d over objects (each object weighs the same), and the number of targets.
pub fn mean_add_01d(rows: &[ObjectRow]) -> (f64, usize) {
    if rows.is_empty() {
        return (0.0, 0);
    }
    let mean = rows.iter().map(|r| r.add_01d).sum::<f64>() / rows.len() as f64;
    (mean, rows.iter().map(|r| r.targets).sum())
}

/// The closing line every evaluation prints: `mean ADD-0.1d = <x> (<n> targets)`.
pub fn mean_line(rows: &[ObjectRow]) -> String {
    let (m, n) = mean_add_01d(rows);
    format!("mean ADD-0.1d = {m:.3} ({n} targets)")
}

/// Object kinds ("shape", "appearance", "external") from a generated dataset's
/// `synth_info.json`; empty for other datasets.
pub fn object_kinds(root: &Path) -> BTreeMap<u32, String> {
    let Ok(text) = std::fs::read_to_string(root.join("synth_info.json")) else {
        return BTreeMap::new();
    };
    let Ok(v) = serde_json::from_str::<serde_json::Value>(&text) else {
        return BTreeMap::new();
    };
    v["objects"]
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|o| {
                    Some((
                        o["obj_id"].as_u64()? as u32,
                        o["kind"].as_str()?.to_string(),
                    ))
                })
                .collect()
        })
        .unwrap_or_default()
}

fn fmt(x: f64, digits: usize) -> String {
    if x.is_finite() {
        format!("{x:.digits$}")
    } else {
        "–".into()
    }
}

/// The per-object markdown table with a mean row and (when kinds are known) family means.
pub fn markdown_table(rows: &[ObjectRow], kinds: &BTreeMap<u32, String>) -> String {
    let mut s = String::from(
        "| object | metric | targets | ADD-0.1d | ADD-0.3d | rot. err. median (°) | trans. err. median (mm) | answered |\n\
         |---|---|---:|---:|---:|---:|---:|---:|\n",
    );
    let line = |r: &ObjectRow| {
        format!(
            "| {} | {} | {} | {:.3} | {:.3} | {} | {} | {:.2} |\n",
            r.name,
            r.metric,
            r.targets,
            r.add_01d,
            r.add_03d,
            fmt(r.rot_median_deg, 1),
            fmt(r.trans_median_mm, 1),
            r.answered
        )
    };
    for r in rows {
        s.push_str(&line(r));
    }
    let mean_of = |sel: &[&ObjectRow], label: &str| {
        let n = sel.len().max(1) as f64;
        let avg = |f: &dyn Fn(&ObjectRow) -> f64| {
            let v: Vec<f64> = sel.iter().map(|r| f(r)).filter(|x| x.is_finite()).collect();
            if v.is_empty() {
                f64::NAN
            } else {
                v.iter().sum::<f64>() / v.len() as f64
            }
        };
        format!(
            "| **{label}** | | {} | **{:.3}** | {:.3} | {} | {} | {:.2} |\n",
            sel.iter().map(|r| r.targets).sum::<usize>(),
            sel.iter().map(|r| r.add_01d).sum::<f64>() / n,
            sel.iter().map(|r| r.add_03d).sum::<f64>() / n,
            fmt(avg(&|r| r.rot_median_deg), 1),
            fmt(avg(&|r| r.trans_median_mm), 1),
            sel.iter().map(|r| r.answered).sum::<f64>() / n,
        )
    };
    let all: Vec<&ObjectRow> = rows.iter().collect();
    if !kinds.is_empty() {
        for kind in ["shape", "appearance", "external"] {
            let sel: Vec<&ObjectRow> = rows
                .iter()
                .filter(|r| kinds.get(&r.obj_id).map(String::as_str) == Some(kind))
                .collect();
            if !sel.is_empty() {
                s.push_str(&mean_of(&sel, &format!("mean ({kind})")));
            }
        }
    }
    s.push_str(&mean_of(&all, "mean"));
    s
}

/// Markdown table of accuracy against the number of references.
pub fn accuracy_vs_refs_table(points: &[(usize, f64)]) -> String {
    let mut s = String::from("| references | ADD-0.1d |\n|---:|---:|\n");
    for (n, a) in points {
        s.push_str(&format!("| {n} | {a:.3} |\n"));
    }
    s
}
