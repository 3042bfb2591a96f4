//! What the learned grouping model sees of two adjacent regions: one row of [`PAIR_FEATURES`]
//! numbers per pair, from the half-resolution images the segmentor already has (sizes, the
//! border's depth steps, creases, colour edges and normals, the two regions' colours, normals,
//! heights above the support plane and 3D extents). Units are fixed here once (mm, ΔE, cosines),
//! and the model's first layer carries the standardisation, so the rows stay readable.

use super::border::for_each_border_pair;
use super::grow::HalfRes;
use super::join::{delta_e, hollowness};
use super::Plane;
use std::collections::HashMap;

/// Numbers per pair row; the model's input width.
pub const PAIR_FEATURES: usize = 26;

/// Depth step (relative to z) below which a border pixel pair counts as continuous.
const CONTINUOUS_REL: f32 = 0.04;
/// Concavity above which a border pixel counts as a crease (the geometric segmentor's default).
const CREASE: f32 = 0.12;
/// Relative depth steps are clamped to this, so far backgrounds do not dominate a mean.
const MAX_REL_STEP: f32 = 0.2;
/// Share of a region's lowest points whose height above the plane is its "lowest" height.
const LOW_QUANTILE: f32 = 0.02;

/// Per-region sums of one pass over the labels.
#[derive(Clone)]
struct Region {
    pixels: u32,
    area_mm2: f64,
    sum_p: [f64; 3],
    min_p: [f32; 3],
    max_p: [f32; 3],
    with_depth: u32,
    sum_n: [f64; 3],
    sum_lab: [f64; 3],
    sum_lab2: f64,
    heights: Vec<f32>,
    /// Height of the lowest points above the plane ([`LOW_QUANTILE`]), mm; 0 without a plane.
    low_mm: f32,
}

impl Region {
    fn new() -> Self {
        Self {
            pixels: 0,
            area_mm2: 0.0,
            sum_p: [0.0; 3],
            min_p: [f32::INFINITY; 3],
            max_p: [f32::NEG_INFINITY; 3],
            with_depth: 0,
            sum_n: [0.0; 3],
            sum_lab: [0.0; 3],
            sum_lab2: 0.0,
            heights: Vec::new(),
            low_mm: 0.0,
        }
    }

    fn mean_lab(&self) -> [f32; 3] {
        let k = self.pixels.max(1) as f64;
        self.sum_lab.map(|s| (s / k) as f32)
    }

    fn lab_spread(&self) -> f32 {
        let k = self.pixels.max(1) as f64;
        let m = self.sum_lab.map(|s| s / k);
        let var = self.sum_lab2 / k - (m[0] * m[0] + m[1] * m[1] + m[2] * m[2]);
        var.max(0.0).sqrt() as f32
    }

    fn centroid(&self) -> [f32; 3] {
        let k = self.with_depth.max(1) as f64;
        self.sum_p.map(|s| (s / k) as f32)
    }

    fn mean_normal(&self) -> [f32; 3] {
        unit(self.sum_n.map(|s| s as f32))
    }

    fn extent_mm(&self) -> f32 {
        if self.with_depth == 0 {
            return 0.0;
        }
        norm(sub(self.max_p, self.min_p))
    }
}

/// Per-pair sums along the shared border.
#[derive(Clone, Default)]
struct Border {
    length: u32,
    continuous: u32,
    with_depth: u32,
    rel_step: f32,
    concavity: f32,
    creases: u32,
    colour_edge: f32,
    normal_dot: f32,
    with_normals: u32,
    /// Border pixel pairs where the lower label's pixel is nearer the camera.
    low_in_front: u32,
    lab_low: [f32; 3],
    lab_high: [f32; 3],
}

fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn norm(a: [f32; 3]) -> f32 {
    dot(a, a).sqrt()
}

fn unit(a: [f32; 3]) -> [f32; 3] {
    let n = norm(a);
    if n > 1e-9 {
        a.map(|v| v / n)
    } else {
        [0.0; 3]
    }
}

/// The adjacent pairs `(a, b)` (`a < b`, both labelled) of dense labels `1..=n`, in a fixed
/// order, and their feature rows (`pairs.len() × PAIR_FEATURES`, row-major).
pub(super) fn pair_features(
    half: &HalfRes,
    labels: &[u32],
    n: usize,
    plane: Option<&Plane>,
) -> (Vec<(u32, u32)>, Vec<f32>) {
    let regions = region_sums(half, labels, n, plane);
    let hollow: Vec<f32> = hollowness(half, labels, n)
        .into_iter()
        .map(|v| {
            if v.is_finite() {
                v.clamp(-1.0, 1.0)
            } else {
                0.0
            }
        })
        .collect();
    let mut borders: HashMap<(u32, u32), Border> = HashMap::new();
    let mut perimeter = vec![0u32; n + 1];
    for_each_border_pair(labels, half.w, half.h, |i, j, a, b| {
        perimeter[a as usize] += 1;
        perimeter[b as usize] += 1;
        if a == 0 || b == 0 {
            return;
        }
        let (lo_px, hi_px) = if a < b { (i, j) } else { (j, i) };
        let e = borders.entry((a.min(b), a.max(b))).or_default();
        e.length += 1;
        let (zl, zh) = (half.z[lo_px], half.z[hi_px]);
        if zl > 0.0 && zh > 0.0 {
            let rel = (zl - zh).abs() / zl.min(zh);
            e.with_depth += 1;
            e.continuous += (rel < CONTINUOUS_REL) as u32;
            e.rel_step += rel.min(MAX_REL_STEP);
            e.low_in_front += (zl < zh) as u32;
        }
        let c = half.concavity[lo_px].max(half.concavity[hi_px]);
        e.concavity += c.min(1.0);
        e.creases += (c > CREASE) as u32;
        e.colour_edge += half.colour_edge[lo_px].max(half.colour_edge[hi_px]);
        let (nl, nh) = (half.normal[lo_px], half.normal[hi_px]);
        if nl != [0.0; 3] && nh != [0.0; 3] {
            e.normal_dot += dot(nl, nh);
            e.with_normals += 1;
        }
        for k in 0..3 {
            e.lab_low[k] += half.lab[lo_px][k];
            e.lab_high[k] += half.lab[hi_px][k];
        }
    });
    let mut pairs: Vec<((u32, u32), Border)> = borders.into_iter().collect();
    pairs.sort_unstable_by_key(|p| p.0);
    let mut rows = Vec::with_capacity(pairs.len() * PAIR_FEATURES);
    let keys = pairs.iter().map(|p| p.0).collect();
    for ((a, b), e) in &pairs {
        let (ra, rb) = (&regions[*a as usize], &regions[*b as usize]);
        let (pa, pb) = (perimeter[*a as usize], perimeter[*b as usize]);
        let hollow = [hollow[*a as usize], hollow[*b as usize]];
        rows.extend_from_slice(&pair_row(ra, rb, pa, pb, e, hollow, plane.is_some()));
    }
    (keys, rows)
}

fn region_sums(half: &HalfRes, labels: &[u32], n: usize, plane: Option<&Plane>) -> Vec<Region> {
    let mut regions = vec![Region::new(); n + 1];
    let px_area = 1.0 / (half.fx as f64 * half.fy as f64);
    for (i, &l) in labels.iter().enumerate() {
        if l == 0 {
            continue;
        }
        let r = &mut regions[l as usize];
        r.pixels += 1;
        let lab = half.lab[i];
        for (sum, v) in r.sum_lab.iter_mut().zip(lab) {
            *sum += v as f64;
        }
        r.sum_lab2 += dot(lab, lab) as f64;
        if half.z_smooth[i] <= 0.0 {
            continue;
        }
        let p = half.point(i);
        r.area_mm2 += (p[2] as f64) * (p[2] as f64) * px_area;
        r.with_depth += 1;
        let normal = half.normal[i];
        for (k, &v) in p.iter().enumerate() {
            r.sum_p[k] += v as f64;
            r.min_p[k] = r.min_p[k].min(v);
            r.max_p[k] = r.max_p[k].max(v);
            r.sum_n[k] += normal[k] as f64;
        }
        if let Some(pl) = plane {
            r.heights.push(pl.signed_distance_mm(p));
        }
    }
    for r in &mut regions {
        if !r.heights.is_empty() {
            let k = (r.heights.len() as f32 * LOW_QUANTILE) as usize;
            r.low_mm = *r.heights.select_nth_unstable_by(k, f32::total_cmp).1;
            r.heights = Vec::new();
        }
    }
    regions
}

/// One pair's row; `hollow` is each region's hollowness (the inside of a cup seen over its rim
/// is hollow, an outside convex or flat).
fn pair_row(
    ra: &Region,
    rb: &Region,
    pa: u32,
    pb: u32,
    e: &Border,
    hollow: [f32; 2],
    has_plane: bool,
) -> [f32; PAIR_FEATURES] {
    let len = e.length.max(1) as f32;
    let with_depth = e.with_depth.max(1) as f32;
    let (area_a, area_b) = (ra.area_mm2 as f32, rb.area_mm2 as f32);
    let (lab_a, lab_b) = (ra.mean_lab(), rb.mean_lab());
    let local_a = e.lab_low.map(|v| v / len);
    let local_b = e.lab_high.map(|v| v / len);
    let (na, nb) = (ra.mean_normal(), rb.mean_normal());
    let (ca, cb) = (ra.centroid(), rb.centroid());
    let towards = unit(sub(ca, cb));
    let (low_a, low_b) = (ra.low_mm, rb.low_mm);
    let union_min = [0, 1, 2].map(|k| ra.min_p[k].min(rb.min_p[k]));
    let union_max = [0, 1, 2].map(|k| ra.max_p[k].max(rb.max_p[k]));
    let union_extent = if ra.with_depth > 0 && rb.with_depth > 0 {
        norm(sub(union_max, union_min))
    } else {
        ra.extent_mm().max(rb.extent_mm())
    };
    let front = e.low_in_front as f32 / with_depth;
    let (short, long) = (pa.min(pb).max(1) as f32, pa.max(pb).max(1) as f32);
    [
        (area_a.min(area_b) + 1.0).ln(),
        (area_a.max(area_b) + 1.0).ln(),
        e.length as f32 / short,
        e.length as f32 / long,
        e.continuous as f32 / with_depth,
        e.rel_step / with_depth,
        e.concavity / len,
        e.creases as f32 / len,
        e.colour_edge / len / 100.0,
        delta_e(lab_a, lab_b) / 100.0,
        (lab_a[0] - lab_b[0]).abs() / 100.0,
        ((lab_a[1] - lab_b[1]).powi(2) + (lab_a[2] - lab_b[2]).powi(2)).sqrt() / 100.0,
        delta_e(local_a, local_b) / 100.0,
        if e.with_normals > 0 {
            e.normal_dot / e.with_normals as f32
        } else {
            0.0
        },
        dot(na, nb),
        dot(sub(na, nb), towards),
        (2.0 * front - 1.0).abs(),
        low_a.min(low_b) / 100.0,
        (low_a - low_b).abs() / 100.0,
        union_extent / 100.0,
        ra.extent_mm().max(rb.extent_mm()) / union_extent.max(1.0),
        norm(sub(ca, cb)) / 100.0,
        0.5 * (ra.lab_spread() + rb.lab_spread()) / 100.0,
        hollow[0].max(hollow[1]),
        hollow[0].min(hollow[1]),
        has_plane as u8 as f32,
    ]
}
