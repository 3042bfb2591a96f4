//! Enclosure joining: a segment seen through an opening of another (a mug's inside through
//! its rim) shares no depth-continuous border with it, so neither growing nor part joining
//! can join them; it is recognised by lying behind the front segment along most of its own
//! border, close behind it, in a similar colour.

use super::border::{for_each_border_pair, step_inside};
use super::grow::{HalfRes, UnionFind};
use super::merge::compact;
use super::SegmentorConfig;
use std::collections::HashMap;

/// How many pixels inside its segment a border pixel without depth looks for one with depth.
const INWARD_STEPS: usize = 3;

/// CIE76 colour difference.
pub(super) fn delta_e(a: [f32; 3], b: [f32; 3]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Mean Lab colour of each label `0..=n` (index = label).
pub(super) fn mean_lab(half: &HalfRes, labels: &[u32], n: usize) -> Vec<[f32; 3]> {
    let mut sum = vec![[0f64; 4]; n + 1];
    for (i, &l) in labels.iter().enumerate() {
        let (c, s) = (half.lab[i], &mut sum[l as usize]);
        *s = [
            s[0] + c[0] as f64,
            s[1] + c[1] as f64,
            s[2] + c[2] as f64,
            s[3] + 1.0,
        ];
    }
    sum.iter()
        .map(|s| {
            let k = s[3].max(1.0);
            [(s[0] / k) as f32, (s[1] / k) as f32, (s[2] / k) as f32]
        })
        .collect()
}

/// Joins each segment that lies behind one neighbour along at least `enclose_min_share` of
/// its perimeter (depth step away from the camera at those border pixels), whose mean colour
/// is within `enclose_max_colour_de` of that neighbour's and whose mean depth is less than
/// the neighbour's own extent behind it. An object merely occluded by another borders it
/// along part of its outline only. Labels stay dense `1..=n`.
pub(super) fn join_enclosed(half: &HalfRes, labels: &mut [u32], cfg: &SegmentorConfig) {
    if cfg.enclose_min_share <= 0.0 {
        return;
    }
    let (w, h) = (half.w, half.h);
    let n = compact(labels);
    if n < 2 {
        return;
    }
    let lab = mean_lab(half, labels, n);
    // Per label: depth sum and count, camera x/y bounds (mm) of its points.
    let mut z = vec![[0f64; 2]; n + 1];
    let mut bounds = vec![
        [
            f32::INFINITY,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NEG_INFINITY
        ];
        n + 1
    ];
    for (i, &l) in labels.iter().enumerate() {
        if l == 0 || half.z_smooth[i] <= 0.0 {
            continue;
        }
        let p = half.point(i);
        let (zs, b) = (&mut z[l as usize], &mut bounds[l as usize]);
        *zs = [zs[0] + p[2] as f64, zs[1] + 1.0];
        *b = [
            b[0].min(p[0]),
            b[1].min(p[1]),
            b[2].max(p[0]),
            b[3].max(p[1]),
        ];
    }
    let mut perimeter = vec![0u32; n + 1];
    // (behind, front) → border pixel pairs where `behind` lies a depth step behind `front`.
    let mut behind: HashMap<(u32, u32), u32> = HashMap::new();
    for_each_border_pair(labels, w, h, |i, j, a, b| {
        perimeter[a as usize] += 1;
        perimeter[b as usize] += 1;
        if a == 0 || b == 0 {
            return;
        }
        // A depth hole often runs along an occluding edge: judge each side a few pixels in.
        let valid = |k: usize| half.z[k] > 0.0;
        let (Some(ia), Some(jb)) = (
            step_inside(labels, w, i, j, INWARD_STEPS, valid),
            step_inside(labels, w, j, i, INWARD_STEPS, valid),
        ) else {
            return;
        };
        let (za, zb) = (half.z[ia], half.z[jb]);
        if (za - zb).abs() > cfg.depth_step_rel * za.min(zb) {
            let key = if za > zb { (a, b) } else { (b, a) };
            *behind.entry(key).or_insert(0) += 1;
        }
    });
    let mut pairs: Vec<((u32, u32), u32)> = behind
        .into_iter()
        .filter(|&((inner, outer), c)| {
            let (bi, bo) = (inner as usize, outer as usize);
            if z[bi][1] == 0.0 || z[bo][1] == 0.0 {
                return false;
            }
            let gap_mm = (z[bi][0] / z[bi][1] - z[bo][0] / z[bo][1]) as f32;
            let b = bounds[bo];
            let extent_mm = (b[2] - b[0]).max(b[3] - b[1]);
            tracing::trace!(
                inner,
                outer,
                border = c,
                perim_inner = perimeter[bi],
                gap_mm,
                extent_mm,
                colour_de = delta_e(lab[bi], lab[bo]),
                "enclosure candidate"
            );
            c as f32 >= cfg.enclose_min_share * perimeter[bi] as f32
                && gap_mm < extent_mm
                && delta_e(lab[bi], lab[bo]) <= cfg.enclose_max_colour_de
        })
        .collect();
    pairs.sort_by_key(|&((a, b), c)| (std::cmp::Reverse(c), a, b));
    let mut uf = UnionFind::new(n + 1);
    for ((inner, outer), c) in pairs {
        tracing::trace!(inner, outer, border = c, "enclosure join");
        uf.union(inner, outer);
    }
    for l in labels.iter_mut() {
        if *l != 0 {
            *l = uf.find(*l);
        }
    }
    compact(labels);
}
