//! The triangle rasterizer: near-plane clipping, a z-buffer with deterministic ties, and
//! perspective-correct barycentrics so that shading (and UVs) can be deferred to one pass per pixel.
//!
//! Pixel (x, y) samples the image point (x + 0.5, y + 0.5); a triangle covers it when the
//! point is inside or on an edge. Depth is the camera-frame z of the surface at that point,
//! exact for planar triangles (1/z is affine in screen space).

use crate::math::{Intrinsics, Vec3};

/// Depth of "nothing drawn".
pub const FAR: f32 = f32::INFINITY;

/// Closest camera-frame z drawn (mm); geometry in front is clipped.
pub const NEAR_MM: f32 = 10.0;

/// Per-pixel result of the visibility pass: what is in front and where on its triangle.
#[derive(Debug, Clone)]
pub struct GBuffer {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Camera-frame z in mm, `FAR` where nothing was drawn.
    pub depth_mm: Vec<f32>,
    /// Drawable index + 1 (0 = nothing).
    pub id: Vec<u16>,
    /// Triangle index within the drawable.
    pub tri: Vec<u32>,
    /// Perspective-correct barycentrics (of vertices 1 and 2) on that triangle.
    pub bary: Vec<[f32; 2]>,
}

impl GBuffer {
    /// An empty buffer.
    pub fn new(width: u32, height: u32) -> Self {
        let n = width as usize * height as usize;
        Self {
            width,
            height,
            depth_mm: vec![FAR; n],
            id: vec![0; n],
            tri: vec![0; n],
            bary: vec![[0.0; 2]; n],
        }
    }
}

/// A vertex in the camera frame with its barycentric position on the source triangle.
#[derive(Debug, Clone, Copy)]
struct ClipVertex {
    p: Vec3,
    b: [f32; 2],
}

/// Clips a triangle against z = NEAR_MM; returns 0, 1 or 2 triangles.
fn clip_near(v: [ClipVertex; 3], out: &mut Vec<[ClipVertex; 3]>) {
    out.clear();
    let inside = v.map(|c| c.p.z >= NEAR_MM);
    match inside.iter().filter(|&&i| i).count() {
        3 => out.push(v),
        0 => {}
        _ => {
            let mut poly: Vec<ClipVertex> = Vec::with_capacity(4);
            for i in 0..3 {
                let (a, b) = (v[i], v[(i + 1) % 3]);
                let (ia, ib) = (inside[i], inside[(i + 1) % 3]);
                if ia {
                    poly.push(a);
                }
                if ia != ib {
                    let t = (NEAR_MM - a.p.z) / (b.p.z - a.p.z);
                    poly.push(ClipVertex {
                        p: a.p + (b.p - a.p) * t,
                        b: [
                            a.b[0] + (b.b[0] - a.b[0]) * t,
                            a.b[1] + (b.b[1] - a.b[1]) * t,
                        ],
                    });
                }
            }
            for k in 2..poly.len() {
                out.push([poly[0], poly[k - 1], poly[k]]);
            }
        }
    }
}

/// Draws triangles of one drawable into a buffer.
pub struct Rasterizer<'a> {
    /// Pinhole model of the image.
    pub k: Intrinsics,
    /// The buffer being drawn into.
    pub gb: &'a mut GBuffer,
    scratch: Vec<[ClipVertex; 3]>,
}

impl<'a> Rasterizer<'a> {
    /// A rasterizer drawing into `gb`.
    pub fn new(k: Intrinsics, gb: &'a mut GBuffer) -> Self {
        Self {
            k,
            gb,
            scratch: Vec::with_capacity(2),
        }
    }

    /// Draws triangle `tri` (camera-frame vertices, mm) of drawable `id` (≥ 1). With `cull`,
    /// triangles whose counter-clockwise front faces away from the camera are skipped.
    pub fn triangle(&mut self, p: [Vec3; 3], id: u16, tri: u32, cull: bool) {
        if cull {
            let n = (p[1] - p[0]).cross(&(p[2] - p[0]));
            if n.dot(&p[0]) >= 0.0 {
                return;
            }
        }
        let v = [
            ClipVertex {
                p: p[0],
                b: [0.0, 0.0],
            },
            ClipVertex {
                p: p[1],
                b: [1.0, 0.0],
            },
            ClipVertex {
                p: p[2],
                b: [0.0, 1.0],
            },
        ];
        let mut scratch = std::mem::take(&mut self.scratch);
        clip_near(v, &mut scratch);
        for t in &scratch {
            self.draw_clipped(t, id, tri);
        }
        self.scratch = scratch;
    }

    fn draw_clipped(&mut self, v: &[ClipVertex; 3], id: u16, tri: u32) {
        let k = self.k;
        let (w, h) = (self.gb.width as i64, self.gb.height as i64);
        let mut sx = [0f64; 3];
        let mut sy = [0f64; 3];
        let mut iz = [0f64; 3];
        for i in 0..3 {
            let z = v[i].p.z as f64;
            iz[i] = 1.0 / z;
            sx[i] = k.fx * v[i].p.x as f64 * iz[i] + k.cx;
            sy[i] = k.fy * v[i].p.y as f64 * iz[i] + k.cy;
        }
        let area = (sx[1] - sx[0]) * (sy[2] - sy[0]) - (sx[2] - sx[0]) * (sy[1] - sy[0]);
        if !area.is_finite() || area.abs() < 1e-12 {
            return;
        }
        let min_x = (sx.iter().cloned().fold(f64::INFINITY, f64::min) - 0.5)
            .ceil()
            .max(0.0) as i64;
        let max_x = (sx.iter().cloned().fold(f64::NEG_INFINITY, f64::max) - 0.5)
            .floor()
            .min((w - 1) as f64) as i64;
        let min_y = (sy.iter().cloned().fold(f64::INFINITY, f64::min) - 0.5)
            .ceil()
            .max(0.0) as i64;
        let max_y = (sy.iter().cloned().fold(f64::NEG_INFINITY, f64::max) - 0.5)
            .floor()
            .min((h - 1) as f64) as i64;
        if min_x > max_x || min_y > max_y {
            return;
        }
        let inv_area = 1.0 / area;
        // Edge function of vertex i: signed area of (other two vertices, pixel), normalised.
        let coef = |a: usize, b: usize| {
            let ex = (sy[a] - sy[b]) * inv_area;
            let ey = (sx[b] - sx[a]) * inv_area;
            let e0 = (sx[a] * sy[b] - sx[b] * sy[a]) * inv_area;
            (ex, ey, e0)
        };
        let e = [coef(1, 2), coef(2, 0), coef(0, 1)];
        let gb = &mut *self.gb;
        for y in min_y..=max_y {
            let py = y as f64 + 0.5;
            let row = (y * w) as usize;
            for x in min_x..=max_x {
                let px = x as f64 + 0.5;
                let l0 = e[0].0 * px + e[0].1 * py + e[0].2;
                let l1 = e[1].0 * px + e[1].1 * py + e[1].2;
                let l2 = 1.0 - l0 - l1;
                if l0 < 0.0 || l1 < 0.0 || l2 < 0.0 {
                    continue;
                }
                let inv_z = l0 * iz[0] + l1 * iz[1] + l2 * iz[2];
                let z = (1.0 / inv_z) as f32;
                let i = row + x as usize;
                if z >= gb.depth_mm[i] {
                    continue;
                }
                gb.depth_mm[i] = z;
                gb.id[i] = id;
                gb.tri[i] = tri;
                let (q0, q1, q2) = (l0 * iz[0], l1 * iz[1], l2 * iz[2]);
                let s = 1.0 / inv_z;
                let b1 =
                    (q0 * v[0].b[0] as f64 + q1 * v[1].b[0] as f64 + q2 * v[2].b[0] as f64) * s;
                let b2 =
                    (q0 * v[0].b[1] as f64 + q1 * v[1].b[1] as f64 + q2 * v[2].b[1] as f64) * s;
                gb.bary[i] = [b1 as f32, b2 as f32];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn k() -> Intrinsics {
        Intrinsics {
            fx: 500.0,
            fy: 500.0,
            cx: 32.0,
            cy: 24.0,
        }
    }

    #[test]
    fn plane_depth_is_exact_and_barycentrics_perspective_correct() {
        let mut gb = GBuffer::new(64, 48);
        // A tilted plane z = 1000 + 0.5 x covering the whole view, as two triangles.
        let plane = |x: f32, y: f32| Vec3::new(x, y, 1000.0 + 0.5 * x);
        let (a, b, c, d) = (
            plane(-200.0, -200.0),
            plane(200.0, -200.0),
            plane(200.0, 200.0),
            plane(-200.0, 200.0),
        );
        let mut r = Rasterizer::new(k(), &mut gb);
        r.triangle([a, b, c], 1, 0, false);
        r.triangle([a, c, d], 1, 1, false);
        for (i, &z) in gb.depth_mm.iter().enumerate() {
            let u = (i % 64) as f64 + 0.5;
            // Ray (u - cx)/fx * z = x; z = 1000 + 0.5 x → z = 1000 / (1 - 0.5 (u - cx)/fx).
            let expect = 1000.0 / (1.0 - 0.5 * (u - 32.0) / 500.0);
            assert!(
                (z as f64 - expect).abs() < 1e-2,
                "pixel {i}: {z} vs {expect}"
            );
            // The barycentric position reconstructs the 3D point on the triangle.
            let (t, bb) = (gb.tri[i], gb.bary[i]);
            let [p0, p1, p2] = if t == 0 { [a, b, c] } else { [a, c, d] };
            let p = p0 + (p1 - p0) * bb[0] + (p2 - p0) * bb[1];
            assert!((p.z - z).abs() < 0.05 && (p.x - (u - 32.0) as f32 / 500.0 * z).abs() < 0.05);
        }
    }

    #[test]
    fn near_plane_clipping_keeps_the_visible_part() {
        let mut gb = GBuffer::new(64, 48);
        // A floor triangle that passes behind the camera.
        let tri = [
            Vec3::new(-3000.0, 100.0, -500.0),
            Vec3::new(3000.0, 100.0, -500.0),
            Vec3::new(0.0, 100.0, 5000.0),
        ];
        Rasterizer::new(k(), &mut gb).triangle(tri, 1, 0, false);
        let drawn = gb.id.iter().filter(|&&i| i == 1).count();
        assert!(drawn > 0);
        assert!(gb.depth_mm.iter().all(|&z| z == FAR || z >= NEAR_MM));
        // Bottom rows see the floor, the top row (looking up) does not.
        assert_eq!(gb.id[47 * 64 + 32], 1);
        assert_eq!(gb.id[32], 0);
    }

    #[test]
    fn z_buffer_keeps_the_nearest_and_culling_skips_back_faces() {
        let mut gb = GBuffer::new(64, 48);
        let quad = |z: f32| {
            [
                Vec3::new(-500.0, -500.0, z),
                Vec3::new(0.0, 500.0, z),
                Vec3::new(500.0, -500.0, z),
            ]
        };
        let mut r = Rasterizer::new(k(), &mut gb);
        r.triangle(quad(2000.0), 1, 0, false);
        r.triangle(quad(1000.0), 2, 0, false);
        r.triangle(quad(3000.0), 3, 0, false);
        assert_eq!(gb.id[24 * 64 + 32], 2);
        assert!((gb.depth_mm[24 * 64 + 32] - 1000.0).abs() < 1e-3);
        // Clockwise as seen from the camera (normal away from it) → culled.
        let mut gb2 = GBuffer::new(64, 48);
        let [a, b, c] = quad(1000.0);
        let n = (b - a).cross(&(c - a));
        let (front, back) = if n.dot(&a) < 0.0 {
            ([a, b, c], [a, c, b])
        } else {
            ([a, c, b], [a, b, c])
        };
        Rasterizer::new(k(), &mut gb2).triangle(back, 1, 0, true);
        assert!(gb2.id.iter().all(|&i| i == 0));
        Rasterizer::new(k(), &mut gb2).triangle(front, 1, 0, true);
        assert!(gb2.id.iter().any(|&i| i == 1));
    }
}
