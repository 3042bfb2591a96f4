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

/// Per label `0..=n`: how hollow the segment looks from the camera, the median over image rows
/// of (depth at the row's middle − mean depth at its two ends) / chord length, from the
/// segment's points two pixels in from each end of rows at least 9 pixels wide (NaN where no
/// row qualifies). The inside of a cup seen over its rim is hollow (> 0), an object's outside
/// is convex (< 0) or flat (≈ 0).
pub(super) fn hollowness(half: &HalfRes, labels: &[u32], n: usize) -> Vec<f32> {
    let w = half.w;
    let mut ratios: Vec<Vec<f32>> = vec![Vec::new(); n + 1];
    // Per label, first and last column of the current row (usize::MAX = not seen).
    let mut span = vec![(usize::MAX, 0usize); n + 1];
    for y in 0..half.h {
        let row = &labels[y * w..(y + 1) * w];
        for (x, &l) in row.iter().enumerate() {
            if l != 0 && half.z_smooth[y * w + x] > 0.0 {
                let s = &mut span[l as usize];
                if s.0 == usize::MAX {
                    s.0 = x;
                }
                s.1 = x;
            }
        }
        for (l, s) in span.iter_mut().enumerate() {
            let (first, last) = std::mem::replace(s, (usize::MAX, 0));
            if first == usize::MAX || last < first + 8 {
                continue;
            }
            let (a, b) = (y * w + first + 2, y * w + last - 2);
            let m = (a + b) / 2;
            let on = |i: usize| labels[i] as usize == l && half.z_smooth[i] > 0.0;
            if !(on(a) && on(b) && on(m)) {
                continue;
            }
            let (pa, pb, pm) = (half.point(a), half.point(b), half.point(m));
            let chord =
                ((pa[0] - pb[0]).powi(2) + (pa[1] - pb[1]).powi(2) + (pa[2] - pb[2]).powi(2))
                    .sqrt();
            if chord > 1e-3 {
                ratios[l].push((pm[2] - 0.5 * (pa[2] + pb[2])) / chord);
            }
        }
    }
    ratios
        .iter_mut()
        .map(|v| {
            if v.is_empty() {
                return f32::NAN;
            }
            let k = v.len() / 2;
            *v.select_nth_unstable_by(k, f32::total_cmp).1
        })
        .collect()
}

/// Joins each segment that lies behind one neighbour along at least `enclose_min_share` of
/// its perimeter (depth step away from the camera at those border pixels), whose mean colour
/// is within `enclose_max_colour_de` of that neighbour's and whose mean depth is less than
/// the neighbour's own extent behind it, and (with `enclose_min_hollow` > 0) that looks hollow
/// from the camera (see [`hollowness`]): an object merely occluded by another borders it along
/// part of its outline only, and shows its convex or flat outside. Labels stay dense `1..=n`.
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
    let hollow = hollowness(half, labels, n);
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
                hollow_inner = hollow[bi],
                hollow_outer = hollow[bo],
                "enclosure candidate"
            );
            // NaN (no wide row) never passes a positive limit.
            let hollow_ok = cfg.enclose_min_hollow <= 0.0 || hollow[bi] >= cfg.enclose_min_hollow;
            hollow_ok
                && c as f32 >= cfg.enclose_min_share * perimeter[bi] as f32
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
