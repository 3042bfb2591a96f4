//! Fast Point Feature Histograms (Rusu, Blodow, Beetz, ICRA 2009): 33-bin local shape descriptors
//! that make correspondences between two clouds without any initial pose.

use rayon::prelude::*;

use super::kdtree::KdTree;
use crate::error::{Error, Result};
use crate::math::{Point3, Vec3};

/// Bins per angular feature; three features make the 33-bin descriptor.
pub const BINS: usize = 11;
/// Descriptor length.
pub const FPFH_DIM: usize = 3 * BINS;
/// One descriptor.
pub type Fpfh = [f32; FPFH_DIM];

/// Neighbourhood of the descriptor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FpfhParams {
    /// Search radius in metres; default 0.025 (5 × a 5 mm voxel).
    pub radius_m: f32,
    /// Most neighbours used; default 100.
    pub max_nn: usize,
}

impl Default for FpfhParams {
    fn default() -> Self {
        Self {
            radius_m: 0.025,
            max_nn: 100,
        }
    }
}

/// The three Darboux-frame angles of a point pair (alpha = ⟨v, n_t⟩, phi = ⟨u, d⟩, theta); `None`
/// for coincident points or parallel normal/offset.
#[inline]
fn pair_features(p_a: &Point3, n_a: &Vec3, p_b: &Point3, n_b: &Vec3) -> Option<(f32, f32, f32)> {
    let mut d = p_b - p_a;
    let dist = d.norm();
    if dist <= 0.0 {
        return None;
    }
    d /= dist;
    // The source of the frame is the point whose normal makes the smaller angle with the line.
    let (ns, nt, d, phi) = {
        let ca = n_a.dot(&d);
        let cb = n_b.dot(&d);
        if ca.abs() >= cb.abs() {
            (n_a, n_b, d, ca)
        } else {
            (n_b, n_a, -d, -cb)
        }
    };
    let v = d.cross(ns);
    let vn = v.norm();
    if vn <= 1e-12 {
        return None;
    }
    let v = v / vn;
    let w = ns.cross(&v);
    let alpha = v.dot(nt);
    let theta = w.dot(nt).atan2(ns.dot(nt));
    Some((alpha, phi, theta))
}

#[inline]
fn bin(x: f32, lo: f32, hi: f32) -> usize {
    let b = ((x - lo) / (hi - lo) * BINS as f32) as isize;
    b.clamp(0, BINS as isize - 1) as usize
}

/// Neighbour lists in compressed rows: `idx[start[i]..start[i+1]]` are point i's neighbours (self excluded).
pub(crate) struct Neighbourhoods {
    start: Vec<u32>,
    idx: Vec<u32>,
    dist: Vec<f32>,
}

pub(crate) fn neighbourhoods(
    points: &[Point3],
    tree: &KdTree,
    radius: f32,
    max_nn: usize,
) -> Neighbourhoods {
    let per_point: Vec<Vec<(u32, f32)>> = points
        .par_iter()
        .enumerate()
        .map_init(
            || Vec::with_capacity(max_nn * 4),
            |buf, (i, p)| {
                tree.hybrid_into(p, radius, max_nn + 1, buf);
                buf.iter()
                    .filter(|&&(j, _)| j != i)
                    .take(max_nn)
                    .map(|&(j, d2)| (j as u32, d2.sqrt()))
                    .collect()
            },
        )
        .collect();
    let total: usize = per_point.iter().map(Vec::len).sum();
    let mut start = Vec::with_capacity(points.len() + 1);
    let mut idx = Vec::with_capacity(total);
    let mut dist = Vec::with_capacity(total);
    start.push(0);
    for list in per_point {
        for (j, d) in list {
            idx.push(j);
            dist.push(d);
        }
        start.push(idx.len() as u32);
    }
    Neighbourhoods { start, idx, dist }
}

/// Computes one FPFH per point from points, their normals and a kd-tree over the points.
pub fn compute_fpfh(
    points: &[Point3],
    normals: &[Vec3],
    tree: &KdTree,
    params: &FpfhParams,
) -> Result<Vec<Fpfh>> {
    if normals.len() != points.len() {
        return Err(Error::invalid(
            "normals",
            format!("{} normals for {} points", normals.len(), points.len()),
        ));
    }
    if tree.len() != points.len() {
        return Err(Error::invalid("tree", "was not built over these points"));
    }
    if !(params.radius_m.is_finite() && params.radius_m > 0.0) || params.max_nn == 0 {
        return Err(Error::invalid(
            "fpfh_params",
            "radius must be > 0 and max_nn >= 1",
        ));
    }
    let nb = neighbourhoods(points, tree, params.radius_m, params.max_nn);
    let pi = std::f32::consts::PI;
    // Simplified histograms: each of the three blocks sums to 100 when the point has neighbours.
    let spfh: Vec<Fpfh> = (0..points.len())
        .into_par_iter()
        .map(|i| {
            let mut h = [0f32; FPFH_DIM];
            let (s, e) = (nb.start[i] as usize, nb.start[i + 1] as usize);
            let mut count = 0u32;
            let mut bins = [0u16; 3 * 128];
            for &j in &nb.idx[s..e] {
                let j = j as usize;
                if let Some((a, f, t)) =
                    pair_features(&points[i], &normals[i], &points[j], &normals[j])
                {
                    let c = count as usize;
                    if c < 128 {
                        bins[3 * c] = bin(a, -1.0, 1.0) as u16;
                        bins[3 * c + 1] = bin(f, -1.0, 1.0) as u16;
                        bins[3 * c + 2] = bin(t, -pi, pi) as u16;
                    }
                    count += 1;
                }
            }
            let used = (count as usize).min(128);
            if used > 0 {
                let inc = 100.0 / used as f32;
                for c in 0..used {
                    h[bins[3 * c] as usize] += inc;
                    h[BINS + bins[3 * c + 1] as usize] += inc;
                    h[2 * BINS + bins[3 * c + 2] as usize] += inc;
                }
            }
            h
        })
        .collect();
    // FPFH = own SPFH + distance-weighted mean of the neighbours' SPFH, each block rescaled to 100.
    let out = (0..points.len())
        .into_par_iter()
        .map(|i| {
            let (s, e) = (nb.start[i] as usize, nb.start[i + 1] as usize);
            let mut acc = [0f32; FPFH_DIM];
            for (&j, &d) in nb.idx[s..e].iter().zip(&nb.dist[s..e]) {
                if d <= 0.0 {
                    continue;
                }
                let w = 1.0 / d;
                let sj = &spfh[j as usize];
                for k in 0..FPFH_DIM {
                    acc[k] += w * sj[k];
                }
            }
            for b in 0..3 {
                let block = &mut acc[b * BINS..(b + 1) * BINS];
                let sum: f32 = block.iter().sum();
                if sum > 0.0 {
                    let scale = 100.0 / sum;
                    block.iter_mut().for_each(|v| *v *= scale);
                }
            }
            for k in 0..FPFH_DIM {
                acc[k] += spfh[i][k];
            }
            acc
        })
        .collect();
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::normals::{estimate_normals, NormalParams, Orientation};
    use crate::math::Iso3;

    fn bumpy_patch() -> Vec<Point3> {
        (0..2500)
            .map(|i| {
                let (x, y) = ((i % 50) as f32 * 0.002, (i / 50) as f32 * 0.002);
                Point3::new(x, y, 0.01 * (x * 60.0).sin() * (y * 40.0).cos())
            })
            .collect()
    }

    #[test]
    fn fpfh_is_rigid_invariant() {
        let pts = bumpy_patch();
        let moved_from_pts = Iso3::new(Vec3::new(0.1, -0.2, 0.3), Vec3::new(0.3, -0.5, 0.8));
        let moved: Vec<Point3> = pts.iter().map(|p| moved_from_pts * p).collect();
        let f = |pts: &[Point3], view: Point3| {
            let tree = KdTree::new(pts).unwrap();
            let n = estimate_normals(
                pts,
                &tree,
                &NormalParams::default(),
                Orientation::TowardViewpoint(view),
            )
            .unwrap();
            compute_fpfh(pts, &n, &tree, &FpfhParams::default()).unwrap()
        };
        let view = Point3::new(0.05, 0.05, 1.0);
        let a = f(&pts, view);
        let b = f(&moved, moved_from_pts * view);
        // Points on a grid sit on bin edges, so a few pairs may flip bins under f32 rounding:
        // compare the mean L1 difference relative to the descriptor mass (600 per descriptor).
        let l1: f32 = a
            .iter()
            .zip(&b)
            .map(|(x, y)| x.iter().zip(y).map(|(u, v)| (u - v).abs()).sum::<f32>())
            .sum::<f32>()
            / a.len() as f32;
        assert!(l1 < 6.0, "mean L1 diff {l1} of 600");
        // Blocks sum to 100 (neighbours) + 100 (own) for interior points.
        let s: f32 = a[1275][..BINS].iter().sum();
        assert!((s - 200.0).abs() < 0.1, "block sum {s}");
    }

    #[test]
    fn mismatched_normals_are_rejected() {
        let pts = bumpy_patch();
        let tree = KdTree::new(&pts).unwrap();
        assert!(compute_fpfh(&pts, &[], &tree, &FpfhParams::default()).is_err());
    }
}
