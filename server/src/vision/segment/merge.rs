//! After growing: small and flying segments merged into a depth-compatible neighbour or dropped,
//! crease and hole pixels given to a neighbouring segment, parts of compound objects joined,
//! labels upsampled to full resolution.

use super::border::{for_each_border_pair, neighbours};
use super::grow::{HalfRes, Role, UnionFind};
use super::{Plane, SegmentorConfig};
use crate::frame::RgbdFrame;
use rayon::prelude::*;
use std::collections::HashMap;

/// Renumbers labels densely `1..=n` (0 stays 0); returns n.
pub(super) fn compact(labels: &mut [u32]) -> usize {
    let mut map: HashMap<u32, u32> = HashMap::new();
    for l in labels.iter_mut() {
        if *l != 0 {
            let next = map.len() as u32 + 1;
            *l = *map.entry(*l).or_insert(next);
        }
    }
    map.len()
}

/// Merges segments below `min_segment_px` into the neighbour they share the longest
/// depth-continuous border with; drops those that stay small. Labels end dense `1..=n`.
pub(super) fn merge_small(half: &HalfRes, labels: &mut [u32], cfg: &SegmentorConfig) {
    let (w, h) = (half.w, half.h);
    let n = compact(labels);
    if n == 0 {
        return;
    }
    let mut size = vec![0u32; n + 1];
    for &l in labels.iter() {
        size[l as usize] += 1;
    }
    let mut adjacency: Vec<HashMap<u32, u32>> = vec![HashMap::new(); n + 1];
    let near = |i: usize, j: usize| {
        let (a, b) = (half.z[i], half.z[j]);
        (a - b).abs() < 2.0 * cfg.depth_step_rel * a.min(b)
    };
    for_each_border_pair(labels, w, h, |i, j, a, b| {
        if a != 0 && b != 0 && near(i, j) {
            *adjacency[a as usize].entry(b).or_insert(0) += 1;
            *adjacency[b as usize].entry(a).or_insert(0) += 1;
        }
    });
    let min_half = (cfg.min_segment_px / 4).max(1);
    let mut order: Vec<u32> = (1..=n as u32)
        .filter(|&s| size[s as usize] < min_half)
        .collect();
    order.sort_by_key(|&s| (size[s as usize], s));
    let mut uf = UnionFind::new(n + 1);
    let mut comp_size = size.clone();
    for s in order {
        let root = uf.find(s);
        if comp_size[root as usize] >= min_half {
            continue;
        }
        let mut nbs: Vec<(u32, u32)> = adjacency[s as usize]
            .iter()
            .map(|(&b, &c)| (b, c))
            .collect();
        nbs.sort_by_key(|&(b, c)| (std::cmp::Reverse(c), b));
        if let Some(&(b, _)) = nbs.iter().find(|&&(b, _)| uf.find(b) != root) {
            let rb = uf.find(b);
            let total = comp_size[root as usize] + comp_size[rb as usize];
            let r = uf.union(root, rb);
            comp_size[r as usize] = total;
        }
    }
    for l in labels.iter_mut() {
        if *l != 0 {
            let r = uf.find(*l);
            *l = if comp_size[r as usize] >= min_half {
                r
            } else {
                0
            };
        }
    }
    compact(labels);
}

/// Gives crease pixels to the depth-closest neighbouring segment and hole pixels to the
/// colour-closest one, a few rings deep.
pub(super) fn fill_holes(half: &HalfRes, labels: &mut [u32], role: &[Role], cfg: &SegmentorConfig) {
    let (w, h) = (half.w, half.h);
    let de = |a: [f32; 3], b: [f32; 3]| {
        ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
    };
    for _ in 0..6 {
        let prev = labels.to_vec();
        let mut changed = 0usize;
        labels.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
            for (x, slot) in row.iter_mut().enumerate() {
                let i = y * w + x;
                if prev[i] != 0 || !matches!(role[i], Role::Crease | Role::Hole) {
                    continue;
                }
                let mut best: Option<(f32, u32)> = None;
                for j in neighbours(i, w, h) {
                    if prev[j] == 0 {
                        continue;
                    }
                    let cost = if role[i] == Role::Crease {
                        let (zi, zj) = (half.z[i], half.z[j]);
                        if zj <= 0.0 || (zi - zj).abs() > 2.0 * cfg.depth_step_rel * zi {
                            continue;
                        }
                        (zi - zj).abs()
                    } else {
                        let d = de(half.lab[i], half.lab[j]);
                        if d > 25.0 {
                            continue;
                        }
                        d
                    };
                    if best.is_none_or(|(c, _)| cost < c) {
                        best = Some((cost, prev[j]));
                    }
                }
                if let Some((_, l)) = best {
                    *slot = l;
                }
            }
        });
        for (a, b) in labels.iter().zip(&prev) {
            changed += (a != b) as usize;
        }
        if changed == 0 {
            break;
        }
    }
}

/// Full-resolution labels: each pixel takes, among the four nearest half-resolution pixels, the
/// label of the one whose depth is closest to its own (nearest one where its depth is missing).
/// It takes that pixel's band flag too (`band_half`, one per half-resolution pixel, or empty for
/// none): the second vector is empty when `band_half` is.
pub(super) fn upsample(
    frame: &RgbdFrame,
    half: &HalfRes,
    labels_half: &[u32],
    band_half: &[bool],
) -> (Vec<u32>, Vec<bool>) {
    let (fw, fh) = (half.full_w, half.full_h);
    let (w, h) = (half.w, half.h);
    let depth = &frame.depth_mm.data;
    let mut source = vec![0u32; fw * fh];
    source.par_chunks_mut(fw).enumerate().for_each(|(v, row)| {
        let hy = v / 2;
        let oy = if v % 2 == 0 {
            hy.checked_sub(1)
        } else {
            (hy + 1 < h).then_some(hy + 1)
        };
        for (u, slot) in row.iter_mut().enumerate() {
            let hx = u / 2;
            let i0 = hy * w + hx;
            let z = depth[v * fw + u];
            if z <= 0.0 {
                *slot = i0 as u32;
                continue;
            }
            let ox = if u % 2 == 0 {
                hx.checked_sub(1)
            } else {
                (hx + 1 < w).then_some(hx + 1)
            };
            let mut best = (f32::INFINITY, i0);
            for yy in [Some(hy), oy].into_iter().flatten() {
                for xx in [Some(hx), ox].into_iter().flatten() {
                    let j = yy * w + xx;
                    let zj = half.z[j];
                    if zj > 0.0 {
                        let d = (zj - z).abs();
                        if d < best.0 {
                            best = (d, j);
                        }
                    }
                }
            }
            *slot = best.1 as u32;
        }
    });
    let labels = source.iter().map(|&j| labels_half[j as usize]).collect();
    let band = if band_half.is_empty() {
        Vec::new()
    } else {
        source.iter().map(|&j| band_half[j as usize]).collect()
    };
    (labels, band)
}

/// Joins the parts of compound objects: a segment whose lowest points (2nd percentile of height
/// above the support plane) lie at least `attach_drop_mm` above those of a neighbour it meets
/// without a depth step, along at least `attach_min_share` of the shorter of their perimeters,
/// rests on that neighbour and is merged into it (a drill's barrel on its handle, a handle on its
/// base, an animal's body on its legs). Objects standing side by side on the table both reach
/// it, so they are never joined this way; a segment split from its neighbour by a depth step
/// (occlusion) is not either. Labels stay dense `1..=n`.
pub(super) fn merge_attached(
    half: &HalfRes,
    labels: &mut [u32],
    plane: &Plane,
    cfg: &SegmentorConfig,
) {
    let (w, h) = (half.w, half.h);
    let n = compact(labels);
    if n < 2 || cfg.attach_min_share <= 0.0 {
        return;
    }
    let mut heights: Vec<Vec<f32>> = vec![Vec::new(); n + 1];
    // Centroids (half resolution) only name the segments in trace logs.
    let mut centre = vec![[0f32; 3]; n + 1];
    for (i, &l) in labels.iter().enumerate() {
        if l != 0 && half.z_smooth[i] > 0.0 {
            heights[l as usize].push(plane.signed_distance_mm(half.point(i)));
            let c = &mut centre[l as usize];
            *c = [c[0] + (i % w) as f32, c[1] + (i / w) as f32, c[2] + 1.0];
        }
    }
    let at = |l: u32| {
        let c = centre[l as usize];
        [c[0] / c[2].max(1.0), c[1] / c[2].max(1.0)].map(|v| (2.0 * v) as u32)
    };
    let low: Vec<f32> = heights
        .iter_mut()
        .map(|v| {
            if v.is_empty() {
                return f32::NAN;
            }
            let k = (v.len() as f32 * 0.02) as usize;
            *v.select_nth_unstable_by(k, f32::total_cmp).1
        })
        .collect();
    let mut perimeter = vec![0u32; n + 1];
    // Per unordered pair: continuous border length.
    let mut border: HashMap<(u32, u32), u32> = HashMap::new();
    let near = |i: usize, j: usize| {
        let (a, b) = (half.z[i], half.z[j]);
        a > 0.0 && b > 0.0 && (a - b).abs() < 2.0 * cfg.depth_step_rel * a.min(b)
    };
    for_each_border_pair(labels, w, h, |i, j, a, b| {
        perimeter[a as usize] += 1;
        perimeter[b as usize] += 1;
        if a != 0 && b != 0 && near(i, j) {
            *border.entry((a.min(b), a.max(b))).or_insert(0) += 1;
        }
    });
    let mut pairs: Vec<((u32, u32), u32)> = border
        .into_iter()
        .filter(|&((a, b), c)| {
            let (la, lb) = (low[a as usize], low[b as usize]);
            let short = perimeter[a as usize].min(perimeter[b as usize]) as f32;
            tracing::trace!(
                a,
                b,
                at_a = ?at(a),
                at_b = ?at(b),
                border = c,
                perim_a = perimeter[a as usize],
                perim_b = perimeter[b as usize],
                low_a = la,
                low_b = lb,
                "part joining candidate"
            );
            c >= 3
                && c as f32 >= cfg.attach_min_share * short
                && (la - lb).abs() >= cfg.attach_drop_mm
        })
        .collect();
    pairs.sort_by_key(|&((a, b), c)| (std::cmp::Reverse(c), a, b));
    let mut uf = UnionFind::new(n + 1);
    for ((a, b), _) in pairs {
        uf.union(a, b);
    }
    for l in labels.iter_mut() {
        if *l != 0 {
            *l = uf.find(*l);
        }
    }
    compact(labels);
}
