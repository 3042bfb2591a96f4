//! Half-resolution working images (depth, points, normals, Lab colour, crease measure) and region
//! growing by union-find over 4-neighbour edges.

use super::plane::SupportPlane;
use super::SegmentorConfig;
use crate::frame::RgbdFrame;
use crate::vision::features::{linear_rgb_to_lab, srgb_to_linear};
use rayon::prelude::*;

/// What the segmentor knows per half-resolution pixel. Flat arrays, allocated once per frame.
pub(super) struct HalfRes {
    pub w: usize,
    pub h: usize,
    /// Full-resolution size.
    pub full_w: usize,
    pub full_h: usize,
    /// Depth, mm (median of the valid values of the 2×2 block; 0 when none).
    pub z: Vec<f32>,
    /// Edge-preserving smoothed depth, mm (0 where `z` is 0).
    pub z_smooth: Vec<f32>,
    /// Unit normal towards the camera; all zero where unknown.
    pub normal: Vec<[f32; 3]>,
    /// CIE Lab colour.
    pub lab: Vec<[f32; 3]>,
    /// Crease depth over chord length (> 0 concave); 0 where unknown.
    pub concavity: Vec<f32>,
    /// Colour-edge strength: max ΔE between opposite neighbours.
    pub colour_edge: Vec<f32>,
    /// Half-resolution intrinsics.
    pub fx: f32,
    pub fy: f32,
    cx: f32,
    cy: f32,
}

impl HalfRes {
    /// Point of half pixel `i` from smoothed depth, camera frame, mm.
    #[inline]
    pub fn point(&self, i: usize) -> [f32; 3] {
        let z = self.z_smooth[i];
        let (x, y) = ((i % self.w) as f32, (i / self.w) as f32);
        [(x - self.cx) * z / self.fx, (y - self.cy) * z / self.fy, z]
    }

    pub fn from_frame(frame: &RgbdFrame) -> Self {
        let (fw, fh) = (frame.width() as usize, frame.height() as usize);
        let (w, h) = (fw.div_ceil(2), fh.div_ceil(2));
        let n = w * h;
        let depth = &frame.depth_mm.data;
        let rgb = frame.rgb.as_raw();
        let mut z = vec![0f32; n];
        let mut lab = vec![[0f32; 3]; n];
        z.par_chunks_mut(w)
            .zip(lab.par_chunks_mut(w))
            .enumerate()
            .for_each(|(y, (zrow, labrow))| {
                for x in 0..w {
                    let mut vals = [0f32; 4];
                    let mut nv = 0;
                    let mut col = [0f32; 3];
                    let mut nc = 0;
                    for dy in 0..2 {
                        for dx in 0..2 {
                            let (u, v) = (2 * x + dx, 2 * y + dy);
                            if u >= fw || v >= fh {
                                continue;
                            }
                            let j = v * fw + u;
                            let d = depth[j];
                            if d > 0.0 {
                                vals[nv] = d;
                                nv += 1;
                            }
                            for k in 0..3 {
                                col[k] += srgb_to_linear(rgb[3 * j + k]);
                            }
                            nc += 1;
                        }
                    }
                    if nv > 0 {
                        vals[..nv].sort_unstable_by(f32::total_cmp);
                        zrow[x] = vals[(nv - 1) / 2];
                    }
                    // Averaged in linear light (as a lower-resolution camera would).
                    let c = col.map(|v| v / nc as f32);
                    labrow[x] = linear_rgb_to_lab(c);
                }
            });
        let k = frame.intrinsics;
        let mut half = HalfRes {
            w,
            h,
            full_w: fw,
            full_h: fh,
            z_smooth: vec![0.0; n],
            normal: vec![[0.0; 3]; n],
            concavity: vec![0.0; n],
            colour_edge: vec![0.0; n],
            z,
            lab,
            fx: (k.fx / 2.0) as f32,
            fy: (k.fy / 2.0) as f32,
            cx: ((k.cx - 0.5) / 2.0) as f32,
            cy: ((k.cy - 0.5) / 2.0) as f32,
        };
        half.smooth_depth();
        half.estimate_normals();
        half.measure_creases();
        half.measure_colour_edges();
        half
    }

    /// Mean of the depths in a 5×5 window that are within 3 % of the centre: noise down, steps kept.
    fn smooth_depth(&mut self) {
        let (w, h) = (self.w, self.h);
        let z = &self.z;
        self.z_smooth
            .par_chunks_mut(w)
            .enumerate()
            .for_each(|(y, row)| {
                for x in 0..w {
                    let zc = z[y * w + x];
                    if zc <= 0.0 {
                        continue;
                    }
                    let tol = 0.03 * zc;
                    let (mut s, mut c) = (0f32, 0f32);
                    for yy in y.saturating_sub(2)..(y + 3).min(h) {
                        for xx in x.saturating_sub(2)..(x + 3).min(w) {
                            let zq = z[yy * w + xx];
                            if zq > 0.0 && (zq - zc).abs() < tol {
                                s += zq;
                                c += 1.0;
                            }
                        }
                    }
                    row[x] = s / c;
                }
            });
    }

    /// Continuous neighbour of `i` at offset (dx, dy), if valid and without a depth step.
    #[inline]
    fn neighbour(&self, x: usize, y: usize, dx: isize, dy: isize, rel: f32) -> Option<usize> {
        let (xx, yy) = (x as isize + dx, y as isize + dy);
        if xx < 0 || yy < 0 || xx >= self.w as isize || yy >= self.h as isize {
            return None;
        }
        let (i, j) = (y * self.w + x, yy as usize * self.w + xx as usize);
        let (zi, zj) = (self.z_smooth[i], self.z_smooth[j]);
        let steps = dx.unsigned_abs().max(dy.unsigned_abs()) as f32;
        (zj > 0.0 && (zi - zj).abs() < rel * zi * steps).then_some(j)
    }

    fn estimate_normals(&mut self) {
        let w = self.w;
        let r = 2isize;
        let normals: Vec<[f32; 3]> = (0..self.w * self.h)
            .into_par_iter()
            .map(|i| {
                let (x, y) = (i % w, i / w);
                if self.z_smooth[i] <= 0.0 {
                    return [0.0; 3];
                }
                let diff = |a: Option<usize>, b: Option<usize>| -> Option<[f32; 3]> {
                    let pa = self.point(a.unwrap_or(i));
                    let pb = self.point(b.unwrap_or(i));
                    if a.is_none() && b.is_none() {
                        return None;
                    }
                    Some([pb[0] - pa[0], pb[1] - pa[1], pb[2] - pa[2]])
                };
                let rel = 0.01;
                let Some(du) = diff(
                    self.neighbour(x, y, -r, 0, rel),
                    self.neighbour(x, y, r, 0, rel),
                ) else {
                    return [0.0; 3];
                };
                let Some(dv) = diff(
                    self.neighbour(x, y, 0, -r, rel),
                    self.neighbour(x, y, 0, r, rel),
                ) else {
                    return [0.0; 3];
                };
                let n = [
                    du[1] * dv[2] - du[2] * dv[1],
                    du[2] * dv[0] - du[0] * dv[2],
                    du[0] * dv[1] - du[1] * dv[0],
                ];
                let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
                if len < 1e-9 {
                    return [0.0; 3];
                }
                let p = self.point(i);
                let s = if n[0] * p[0] + n[1] * p[1] + n[2] * p[2] > 0.0 {
                    -1.0 / len
                } else {
                    1.0 / len
                };
                [n[0] * s, n[1] * s, n[2] * s]
            })
            .collect();
        self.normal = normals;
    }

    /// Concavity over four directions at radius 3: how far the pixel lies behind the chord of its
    /// two neighbours, along its normal, relative to the chord length.
    fn measure_creases(&mut self) {
        let w = self.w;
        let k = 3isize;
        let out: Vec<f32> = (0..self.w * self.h)
            .into_par_iter()
            .map(|i| {
                let n = self.normal[i];
                if n == [0.0; 3] {
                    return 0.0;
                }
                let (x, y) = (i % w, i / w);
                let p = self.point(i);
                let mut best = 0f32;
                for (dx, dy) in [(1, 0), (0, 1), (1, 1), (1, -1)] {
                    let (Some(a), Some(b)) = (
                        self.neighbour(x, y, -dx * k, -dy * k, 0.02),
                        self.neighbour(x, y, dx * k, dy * k, 0.02),
                    ) else {
                        continue;
                    };
                    let (pa, pb) = (self.point(a), self.point(b));
                    let mid = [
                        0.5 * (pa[0] + pb[0]) - p[0],
                        0.5 * (pa[1] + pb[1]) - p[1],
                        0.5 * (pa[2] + pb[2]) - p[2],
                    ];
                    let chord = ((pa[0] - pb[0]).powi(2)
                        + (pa[1] - pb[1]).powi(2)
                        + (pa[2] - pb[2]).powi(2))
                    .sqrt();
                    if chord < 1e-6 {
                        continue;
                    }
                    let c = (mid[0] * n[0] + mid[1] * n[1] + mid[2] * n[2]) / chord;
                    best = best.max(c);
                }
                best
            })
            .collect();
        self.concavity = out;
    }

    fn measure_colour_edges(&mut self) {
        let (w, h) = (self.w, self.h);
        let lab = &self.lab;
        let de = |a: [f32; 3], b: [f32; 3]| {
            ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
        };
        self.colour_edge
            .par_chunks_mut(w)
            .enumerate()
            .for_each(|(y, row)| {
                for x in 0..w {
                    let mut e = 0f32;
                    if x > 0 && x + 1 < w {
                        e = e.max(de(lab[y * w + x - 1], lab[y * w + x + 1]));
                    }
                    if y > 0 && y + 1 < h {
                        e = e.max(de(lab[(y - 1) * w + x], lab[(y + 1) * w + x]));
                    }
                    row[x] = e;
                }
            });
    }
}

/// Per-pixel role after plane removal.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
pub(super) enum Role {
    /// No depth: filled from neighbours later.
    Hole,
    /// On the support plane or behind it: never part of a segment.
    Support,
    /// On a concave crease: joins a neighbouring segment after growing.
    Crease,
    /// Candidate object pixel.
    Free,
}

/// Union-find with path halving; sizes kept for union by size.
pub(super) struct UnionFind {
    parent: Vec<u32>,
    size: Vec<u32>,
}

impl UnionFind {
    pub fn new(n: usize) -> Self {
        Self {
            parent: (0..n as u32).collect(),
            size: vec![1; n],
        }
    }
    pub fn find(&mut self, mut a: u32) -> u32 {
        while self.parent[a as usize] != a {
            let p = self.parent[self.parent[a as usize] as usize];
            self.parent[a as usize] = p;
            a = p;
        }
        a
    }
    pub fn union(&mut self, a: u32, b: u32) -> u32 {
        let (ra, rb) = (self.find(a), self.find(b));
        if ra == rb {
            return ra;
        }
        let (big, small) = if self.size[ra as usize] >= self.size[rb as usize] {
            (ra, rb)
        } else {
            (rb, ra)
        };
        self.parent[small as usize] = big;
        self.size[big as usize] += self.size[small as usize];
        big
    }
}

/// Role of every half pixel given the support plane.
pub(super) fn roles(half: &HalfRes, plane: Option<&SupportPlane>, concavity: f32) -> Vec<Role> {
    (0..half.w * half.h)
        .map(|i| {
            if half.z[i] <= 0.0 {
                return Role::Hole;
            }
            if let Some(sp) = plane {
                let p = half.point(i);
                if sp.plane.signed_distance_mm(p) < sp.threshold_mm(p[2]) {
                    return Role::Support;
                }
            }
            if half.concavity[i] > concavity {
                return Role::Crease;
            }
            Role::Free
        })
        .collect()
}

/// Grows regions over free pixels; returns half-resolution labels (0 = none, else root + 1).
pub(super) fn grow_regions(
    half: &HalfRes,
    plane: Option<&SupportPlane>,
    cfg: &SegmentorConfig,
) -> (Vec<u32>, Vec<Role>) {
    let (w, h) = (half.w, half.h);
    let role = roles(half, plane, cfg.concavity);
    let crease = |i: usize, f: f32| half.concavity[i] > cfg.concavity * f;
    // Whether growth may cross from i to j: both free, no depth step and no crease between
    // them (both thresholds lowered across appearance edges).
    let continuous = |i: usize, j: usize| -> bool {
        if role[i] != Role::Free || role[j] != Role::Free {
            return false;
        }
        let appearance = half.colour_edge[i].max(half.colour_edge[j]) > cfg.colour_edge_delta_e;
        let f = if appearance {
            cfg.appearance_factor
        } else {
            1.0
        };
        let (zi, zj) = (half.z[i], half.z[j]);
        if (zi - zj).abs() > cfg.depth_step_rel * f * zi.min(zj) {
            return false;
        }
        !(crease(i, f) || crease(j, f))
    };
    let mut uf = UnionFind::new(w * h);
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            for j in [(x + 1 < w).then(|| i + 1), (y + 1 < h).then(|| i + w)]
                .into_iter()
                .flatten()
            {
                if continuous(i, j) {
                    uf.union(i as u32, j as u32);
                }
            }
        }
    }
    let labels: Vec<u32> = (0..w * h)
        .map(|i| {
            if role[i] == Role::Free {
                uf.find(i as u32) + 1
            } else {
                0
            }
        })
        .collect();
    (labels, role)
}
