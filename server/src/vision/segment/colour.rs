//! Colour splits in region growing: strong colour edges are never crossed directly while
//! growing; the pixels on them join the colour-closest neighbouring region, and two regions
//! split this way rejoin only where their border is geometrically smooth along a good part of
//! it. A box printed in several colours comes back whole; a box resting on a differently
//! coloured block, which noisy depth bridges at a few pixels of the contact crease, stays apart.

use super::border::{for_each_border_pair, neighbours};
use super::grow::{HalfRes, Role, UnionFind};
use super::merge::compact;
use rayon::prelude::*;
use std::cmp::Reverse;
use std::collections::{BinaryHeap, HashMap};

/// Rings of edge pixels handed to a neighbouring region before the rest group by themselves.
const BAND_ROUNDS: usize = 8;

/// Smallest number of smooth border pixel pairs for two split regions to rejoin.
const MIN_SMOOTH_BORDER: u32 = 3;

/// Gives each unlabelled free pixel (those on strong colour edges) the label of the
/// continuous neighbour closest in colour, ring by ring; pixels no region reaches within
/// [`BAND_ROUNDS`] rings (wide busy texture) form regions of their own over continuous edges.
/// Each pixel takes exactly one neighbour's label, so no chain of edge pixels can bridge two
/// regions.
pub(super) fn attach_band<F>(half: &HalfRes, role: &[Role], labels: &mut [u32], continuous: &F)
where
    F: Fn(usize, usize) -> bool + Sync,
{
    let (w, h) = (half.w, half.h);
    let de2 = |a: [f32; 3], b: [f32; 3]| {
        (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)
    };
    for _ in 0..BAND_ROUNDS {
        let prev = labels.to_vec();
        labels.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
            for (x, slot) in row.iter_mut().enumerate() {
                let i = y * w + x;
                if prev[i] != 0 || role[i] != Role::Free {
                    continue;
                }
                let mut best: Option<(f32, u32)> = None;
                for j in neighbours(i, w, h) {
                    if prev[j] == 0 || !continuous(i, j) {
                        continue;
                    }
                    let d = de2(half.lab[i], half.lab[j]);
                    if best.is_none_or(|(c, _)| d < c) {
                        best = Some((d, prev[j]));
                    }
                }
                if let Some((_, l)) = best {
                    *slot = l;
                }
            }
        });
        if *labels == prev[..] {
            break;
        }
    }
    let pending = |labels: &[u32], i: usize| labels[i] == 0 && role[i] == Role::Free;
    let mut uf = UnionFind::new(w * h);
    for i in 0..w * h {
        if !pending(labels, i) {
            continue;
        }
        for j in neighbours(i, w, h) {
            if j > i && pending(labels, j) && continuous(i, j) {
                uf.union(i as u32, j as u32);
            }
        }
    }
    // Roots here are edge pixels, never the root of a grown region: labels stay distinct.
    for i in 0..w * h {
        if pending(labels, i) {
            labels[i] = uf.find(i as u32) + 1;
        }
    }
}

/// Border bookkeeping of two neighbouring regions.
#[derive(Clone, Copy, Default)]
struct Border {
    /// Pixel pairs that growth could cross (no depth step, no crease).
    smooth: u32,
    /// All pixel pairs between the two.
    total: u32,
}

/// Joins neighbouring regions, most smoothly bordered pair first, while the continuous border
/// (pixel pairs that growth could cross: no depth step, no crease) of a pair is at least
/// `share` of the shorter perimeter; perimeters and borders are updated after each join, so
/// the pieces of one printed face come together before their sum is weighed against a
/// neighbour it merely touches. Labels end dense.
pub(super) fn rejoin<F>(half: &HalfRes, labels: &mut [u32], continuous: &F, share: f32)
where
    F: Fn(usize, usize) -> bool + Sync,
{
    let (w, h) = (half.w, half.h);
    let n = compact(labels);
    if n < 2 {
        return;
    }
    let mut perimeter = vec![0u32; n + 1];
    let mut adj: Vec<HashMap<u32, Border>> = vec![HashMap::new(); n + 1];
    for_each_border_pair(labels, w, h, |i, j, a, b| {
        perimeter[a as usize] += 1;
        perimeter[b as usize] += 1;
        if a != 0 && b != 0 {
            let s = continuous(i, j) as u32;
            for (x, y) in [(a, b), (b, a)] {
                let e = adj[x as usize].entry(y).or_default();
                e.smooth += s;
                e.total += 1;
            }
        }
    });
    // Non-negative shares order like their bit patterns; ties go to the lower ids.
    let key = |perimeter: &[u32], a: u32, b: u32, e: Border| -> Option<u32> {
        let short = perimeter[a as usize].min(perimeter[b as usize]).max(1) as f32;
        let r = e.smooth as f32 / short;
        (e.smooth >= MIN_SMOOTH_BORDER && r >= share).then(|| r.to_bits())
    };
    let mut stamp = vec![0u32; n + 1];
    let mut heap = BinaryHeap::new();
    for a in 1..=n as u32 {
        for (&b, &e) in &adj[a as usize] {
            if a < b {
                if let Some(k) = key(&perimeter, a, b, e) {
                    heap.push((k, Reverse(a), Reverse(b), 0u32, 0u32));
                }
            }
        }
    }
    let mut uf = UnionFind::new(n + 1);
    while let Some((_, Reverse(a), Reverse(b), sa, sb)) = heap.pop() {
        if stamp[a as usize] != sa || stamp[b as usize] != sb {
            continue;
        }
        // b goes into a.
        let eb = std::mem::take(&mut adj[b as usize]);
        let between = eb.get(&a).copied().unwrap_or_default();
        perimeter[a as usize] =
            (perimeter[a as usize] + perimeter[b as usize]).saturating_sub(2 * between.total);
        adj[a as usize].remove(&b);
        for (c, e) in eb {
            if c == a {
                continue;
            }
            let into_a = adj[a as usize].entry(c).or_default();
            into_a.smooth += e.smooth;
            into_a.total += e.total;
            let merged = *into_a;
            let at_c = &mut adj[c as usize];
            at_c.remove(&b);
            at_c.insert(a, merged);
        }
        uf.union_into(b, a);
        stamp[a as usize] += 1;
        stamp[b as usize] = u32::MAX;
        for (&c, &e) in &adj[a as usize] {
            if let Some(k) = key(&perimeter, a, c, e) {
                let (x, y) = (a.min(c), a.max(c));
                heap.push((
                    k,
                    Reverse(x),
                    Reverse(y),
                    stamp[x as usize],
                    stamp[y as usize],
                ));
            }
        }
    }
    for l in labels.iter_mut() {
        if *l != 0 {
            *l = uf.find(*l);
        }
    }
}
