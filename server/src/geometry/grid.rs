//! A dilated occupancy bitmap of a cloud: "is there a point within ~d of here?" in a few
//! nanoseconds, so RANSAC can score every hypothesis by whole-cloud fitness (as Open3D does)
//! without a kd-tree query per point.

use super::cloud::check_points;
use crate::error::{Error, Result};
use crate::math::Point3;

/// Cells whose centre lies within `max_distance_m` of some point are set.
pub struct OccupancyGrid {
    origin: Point3,
    inv_cell: f32,
    dims: [usize; 3],
    bits: Vec<u64>,
}

/// Upper bound on cells (64 M cells = 8 MB of bits); coarser cells beyond it.
const MAX_CELLS: f64 = 64e6;

impl OccupancyGrid {
    /// Builds the grid with cells of half the distance (coarser if the cloud is very large).
    pub fn new(points: &[Point3], max_distance_m: f32) -> Result<Self> {
        check_points(points, "points")?;
        if !(max_distance_m.is_finite() && max_distance_m > 0.0) {
            return Err(Error::invalid("max_distance_m", "must be > 0"));
        }
        let mut lo = points[0];
        let mut hi = points[0];
        for p in points {
            lo = lo.inf(p);
            hi = hi.sup(p);
        }
        let pad = max_distance_m * 1.01;
        lo -= nalgebra::Vector3::repeat(pad);
        hi += nalgebra::Vector3::repeat(pad);
        let ext = hi - lo;
        let mut cell = max_distance_m * 0.5;
        let volume = ext.x as f64 * ext.y as f64 * ext.z as f64;
        if volume / (cell as f64).powi(3) > MAX_CELLS {
            cell = ((volume / MAX_CELLS).cbrt()) as f32;
        }
        let dims = [
            (ext.x / cell).ceil() as usize + 1,
            (ext.y / cell).ceil() as usize + 1,
            (ext.z / cell).ceil() as usize + 1,
        ];
        let total = dims[0] * dims[1] * dims[2];
        let mut bits = vec![0u64; total.div_ceil(64)];
        let r = (max_distance_m / cell).ceil() as isize;
        let d2 = max_distance_m * max_distance_m;
        for p in points {
            let c = [
                ((p.x - lo.x) / cell) as isize,
                ((p.y - lo.y) / cell) as isize,
                ((p.z - lo.z) / cell) as isize,
            ];
            for dx in -r..=r {
                for dy in -r..=r {
                    for dz in -r..=r {
                        let (x, y, z) = (c[0] + dx, c[1] + dy, c[2] + dz);
                        if x < 0 || y < 0 || z < 0 {
                            continue;
                        }
                        let (x, y, z) = (x as usize, y as usize, z as usize);
                        if x >= dims[0] || y >= dims[1] || z >= dims[2] {
                            continue;
                        }
                        let centre = Point3::new(
                            lo.x + (x as f32 + 0.5) * cell,
                            lo.y + (y as f32 + 0.5) * cell,
                            lo.z + (z as f32 + 0.5) * cell,
                        );
                        if (centre - p).norm_squared() <= d2 {
                            let i = (z * dims[1] + y) * dims[0] + x;
                            bits[i / 64] |= 1 << (i % 64);
                        }
                    }
                }
            }
        }
        Ok(Self {
            origin: lo,
            inv_cell: 1.0 / cell,
            dims,
            bits,
        })
    }

    /// True when `p` falls in a set cell (a point lies within about the grid's distance).
    #[inline]
    pub fn near(&self, p: &Point3) -> bool {
        let fx = (p.x - self.origin.x) * self.inv_cell;
        let fy = (p.y - self.origin.y) * self.inv_cell;
        let fz = (p.z - self.origin.z) * self.inv_cell;
        if !(fx >= 0.0 && fy >= 0.0 && fz >= 0.0) {
            return false;
        }
        let (x, y, z) = (fx as usize, fy as usize, fz as usize);
        if x >= self.dims[0] || y >= self.dims[1] || z >= self.dims[2] {
            return false;
        }
        let i = (z * self.dims[1] + y) * self.dims[0] + x;
        self.bits[i / 64] >> (i % 64) & 1 == 1
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn near_matches_distance_up_to_a_cell() {
        let pts: Vec<Point3> = (0..50)
            .map(|i| Point3::new(i as f32 * 0.01, 0.0, 0.3))
            .collect();
        let g = OccupancyGrid::new(&pts, 0.004).unwrap();
        assert!(g.near(&Point3::new(0.102, 0.0, 0.3)));
        assert!(!g.near(&Point3::new(0.105, 0.0, 0.3)));
        assert!(g.near(&Point3::new(0.2, 0.002, 0.3)));
        assert!(!g.near(&Point3::new(0.2, 0.009, 0.3)));
        assert!(!g.near(&Point3::new(5.0, 0.0, 0.3)));
        assert!(!g.near(&Point3::new(f32::NAN, 0.0, 0.3)));
        assert!(OccupancyGrid::new(&pts, 0.0).is_err());
    }
}
