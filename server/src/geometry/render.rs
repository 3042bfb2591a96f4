//! Point-splat z-buffer rendering of a cloud under a pose, at a coarse resolution: what the
//! engine's render-and-compare scorer compares with an observed depth frame.
//!
//! The scorer renders hundreds of poses per query, so [`render_box`] renders only the box of
//! coarse pixels the cloud covers, into caller-owned [`RenderScratch`] buffers that are reused
//! from one call to the next; [`render_depth`] expands that box into a whole coarse image.

use crate::math::{Intrinsics, Iso3, Point3, Real, Vec3};

/// A depth image rendered from a cloud, at `1 / stride` of the frame's resolution.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderedDepth {
    /// Coarse width (`ceil(frame width / stride)`).
    pub width: u32,
    /// Coarse height.
    pub height: u32,
    /// Frame pixels per coarse pixel along each axis.
    pub stride: u32,
    /// Nearest rendered depth per coarse pixel, metres; 0 where nothing was rendered.
    pub depth_m: Vec<f32>,
    /// Index of the point that won each coarse pixel ([`NO_POINT`] where nothing was rendered):
    /// lets the scorer compare the point's colour with the observed one.
    pub point_index: Vec<u32>,
    /// Coarse pixels written, `[x0, y0, x1, y1)` (empty when `x0 >= x1`): everything outside is
    /// empty, so fill and scoring only visit this box.
    pub bounds: [u32; 4],
}

impl RenderedDepth {
    /// The whole image as a [`RenderView`].
    pub fn view(&self) -> RenderView<'_> {
        RenderView {
            width: self.width,
            height: self.height,
            stride: self.stride,
            bounds: self.bounds,
            row: self.width,
            origin: [0, 0],
            depth: &self.depth_m,
            index: &self.point_index,
        }
    }
}

/// `point_index` value of a pixel nothing was rendered into.
pub const NO_POINT: u32 = u32::MAX;

/// What a cloud is rendered from: points in the object frame, optional normals (back faces are
/// culled when given), and the splat size.
#[derive(Debug, Clone, Copy)]
pub struct RenderInput<'a> {
    /// Points, object frame, metres.
    pub points_in_object: &'a [Point3],
    /// One normal per point, object frame (or `None`: no culling).
    pub normals_in_object: Option<&'a [Vec3]>,
    /// Each point covers a disc this wide, metres.
    pub point_spacing_m: Real,
}

/// One point's footprint in coarse pixels, clipped to the image (inclusive ranges).
#[derive(Debug, Clone, Copy)]
struct Splat {
    x: [i32; 2],
    y: [i32; 2],
    z: f32,
    index: u32,
}

/// Reusable buffers of one rendering: the splats, the box-sized z-buffer and point indices, and
/// the copies the hole filling reads from (keep one per thread and pass it to every call).
#[derive(Debug, Default)]
pub struct RenderScratch {
    splats: Vec<Splat>,
    depth: Vec<f32>,
    index: Vec<u32>,
    fill_depth: Vec<f32>,
    fill_index: Vec<u32>,
}

/// A rendering seen through its written box: `depth`/`index` are row-major with `row` pixels
/// per row starting at coarse pixel `origin`; every pixel outside `bounds` is empty. Lets the
/// scorer read a box-only rendering and a whole [`RenderedDepth`] alike.
#[derive(Debug, Clone, Copy)]
pub struct RenderView<'a> {
    /// Coarse width (`ceil(frame width / stride)`).
    pub width: u32,
    /// Coarse height.
    pub height: u32,
    /// Frame pixels per coarse pixel along each axis.
    pub stride: u32,
    /// Coarse pixels written, `[x0, y0, x1, y1)` (empty when `x0 >= x1`).
    pub bounds: [u32; 4],
    /// Row length of `depth` and `index`.
    pub row: u32,
    /// Coarse coordinates of `depth[0]`.
    pub origin: [u32; 2],
    /// Nearest rendered depth, metres; 0 where nothing was rendered.
    pub depth: &'a [f32],
    /// Index of the winning point, [`NO_POINT`] where nothing was rendered.
    pub index: &'a [u32],
}

impl RenderView<'_> {
    /// Depth (0: nothing) and point index at coarse pixel (x, y).
    #[inline]
    pub fn at(&self, x: u32, y: u32) -> (f32, u32) {
        let [x0, y0, x1, y1] = self.bounds;
        if x < x0 || x >= x1 || y < y0 || y >= y1 {
            return (0.0, NO_POINT);
        }
        let k = ((y - self.origin[1]) * self.row + (x - self.origin[0])) as usize;
        (self.depth[k], self.index[k])
    }
}

/// Renders `input` seen under `camera_from_object` into `scratch`'s box-sized buffers, at the
/// frame's size divided by `stride`; the same pixels as [`render_depth`], without touching the
/// rest of the image.
pub fn render_box<'s>(
    input: &RenderInput<'_>,
    camera_from_object: &Iso3,
    intrinsics: &Intrinsics,
    frame_size: (u32, u32),
    stride: u32,
    scratch: &'s mut RenderScratch,
) -> RenderView<'s> {
    let stride = stride.max(1);
    let (w, h) = (frame_size.0.div_ceil(stride), frame_size.1.div_ceil(stride));
    let s = stride as f64;
    // The rotation as a matrix: a third of the quaternion's work per point.
    let rot = camera_from_object.rotation.to_rotation_matrix();
    let t = camera_from_object.translation.vector;
    let splats = &mut scratch.splats;
    splats.clear();
    let mut bounds = [w as i32, h as i32, 0i32, 0i32];
    for (i, p) in input.points_in_object.iter().enumerate() {
        let pc = Point3::from(rot * p.coords + t);
        // A non-finite depth never wins a pixel.
        if pc.z <= 1e-4 || !pc.z.is_finite() {
            continue;
        }
        if let Some(n) = input.normals_in_object {
            if (rot * n[i]).dot(&pc.coords) > 0.0 {
                continue;
            }
        }
        let Some((u, v)) = intrinsics.project(&pc) else {
            continue;
        };
        let (cu, cv) = ((u + 0.5) / s - 0.5, (v + 0.5) / s - 0.5);
        let radius = 0.5 * input.point_spacing_m as f64 * intrinsics.fx / (pc.z as f64 * s);
        let r = radius.floor().clamp(0.0, 8.0) as i64;
        let (iu, iv) = (cu.round() as i64, cv.round() as i64);
        let x = [(iu - r).max(0), (iu + r).min(w as i64 - 1)];
        let y = [(iv - r).max(0), (iv + r).min(h as i64 - 1)];
        if x[0] > x[1] || y[0] > y[1] {
            continue;
        }
        let (x, y) = ([x[0] as i32, x[1] as i32], [y[0] as i32, y[1] as i32]);
        bounds = [
            bounds[0].min(x[0]),
            bounds[1].min(y[0]),
            bounds[2].max(x[1] + 1),
            bounds[3].max(y[1] + 1),
        ];
        splats.push(Splat {
            x,
            y,
            z: pc.z,
            index: i as u32,
        });
    }
    let bounds = bounds.map(|b| b as u32);
    let empty = |bounds| RenderView {
        width: w,
        height: h,
        stride,
        bounds,
        row: 0,
        origin: [0, 0],
        depth: &[],
        index: &[],
    };
    if splats.is_empty() {
        return empty([w, h, 0, 0]);
    }
    let [x0, y0, x1, y1] = bounds;
    let bw = (x1 - x0) as usize;
    let n = bw * (y1 - y0) as usize;
    let (depth, index) = (&mut scratch.depth, &mut scratch.index);
    depth.clear();
    depth.resize(n, f32::INFINITY);
    index.clear();
    index.resize(n, NO_POINT);
    for sp in splats.iter() {
        for y in sp.y[0]..=sp.y[1] {
            let row = (y as u32 - y0) as usize * bw;
            for x in sp.x[0]..=sp.x[1] {
                let k = row + (x as u32 - x0) as usize;
                if sp.z < depth[k] {
                    depth[k] = sp.z;
                    index[k] = sp.index;
                }
            }
        }
    }
    for d in depth.iter_mut() {
        if !d.is_finite() {
            *d = 0.0;
        }
    }
    fill_holes(
        depth,
        index,
        bw,
        (y1 - y0) as usize,
        &mut scratch.fill_depth,
        &mut scratch.fill_index,
    );
    RenderView {
        row: x1 - x0,
        origin: [x0, y0],
        depth: &scratch.depth,
        index: &scratch.index,
        ..empty(bounds)
    }
}

/// Splats `points_in_object` seen under `camera_from_object` (metres) into a z-buffer of the
/// frame's size divided by `stride`. Points whose normal faces away from the camera are skipped
/// when normals are given; each point covers a disc of `point_spacing_m` across.
pub fn render_depth(
    points_in_object: &[Point3],
    normals_in_object: Option<&[Vec3]>,
    camera_from_object: &Iso3,
    intrinsics: &Intrinsics,
    frame_size: (u32, u32),
    stride: u32,
    point_spacing_m: Real,
) -> RenderedDepth {
    let input = RenderInput {
        points_in_object,
        normals_in_object,
        point_spacing_m,
    };
    let mut scratch = RenderScratch::default();
    let view = render_box(
        &input,
        camera_from_object,
        intrinsics,
        frame_size,
        stride,
        &mut scratch,
    );
    let (w, h, bounds) = (view.width, view.height, view.bounds);
    let mut depth = vec![0f32; w as usize * h as usize];
    let mut index = vec![NO_POINT; w as usize * h as usize];
    let [x0, y0, x1, y1] = bounds.map(|b| b as usize);
    if x0 < x1 {
        let bw = x1 - x0;
        for y in y0..y1 {
            let src = (y - y0) * bw..(y - y0 + 1) * bw;
            depth[y * w as usize + x0..y * w as usize + x1]
                .copy_from_slice(&view.depth[src.clone()]);
            index[y * w as usize + x0..y * w as usize + x1].copy_from_slice(&view.index[src]);
        }
    }
    RenderedDepth {
        width: w,
        height: h,
        stride: view.stride,
        depth_m: depth,
        point_index: index,
        bounds,
    }
}

/// Fills empty pixels that are mostly surrounded by rendered ones (gaps between sparse splats)
/// with the nearest neighbouring depth, without growing the silhouette at its edges. Works on
/// the written box (`bw` × `bh`): a pixel outside it has at most three written neighbours.
/// `src_depth`/`src_index` are scratch copies (the filling reads the unfilled image).
fn fill_holes(
    depth: &mut [f32],
    index: &mut [u32],
    bw: usize,
    bh: usize,
    src: &mut Vec<f32>,
    src_index: &mut Vec<u32>,
) {
    if bw < 3 || bh < 3 {
        return;
    }
    src.clear();
    src.extend_from_slice(depth);
    src_index.clear();
    src_index.extend_from_slice(index);
    for by in 1..bh - 1 {
        for bx in 1..bw - 1 {
            if src[by * bw + bx] > 0.0 {
                continue;
            }
            let mut filled = 0;
            let mut nearest = f32::INFINITY;
            let mut nearest_index = NO_POINT;
            for (dx, dy) in [
                (-1, -1),
                (0, -1),
                (1, -1),
                (-1, 0),
                (1, 0),
                (-1, 1),
                (0, 1),
                (1, 1),
            ] {
                let k = (by as i64 + dy) as usize * bw + (bx as i64 + dx) as usize;
                let d = src[k];
                if d > 0.0 {
                    filled += 1;
                    if d < nearest {
                        nearest = d;
                        nearest_index = src_index[k];
                    }
                }
            }
            if filled >= 5 {
                let k = by * bw + bx;
                depth[k] = nearest;
                index[k] = nearest_index;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn intrinsics() -> Intrinsics {
        Intrinsics {
            fx: 500.0,
            fy: 500.0,
            cx: 159.5,
            cy: 119.5,
        }
    }

    /// Points on a sphere of radius 5 cm with outward normals, seeded.
    fn sphere(n: usize) -> (Vec<Point3>, Vec<Vec3>) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        (0..n)
            .map(|_| {
                let d = Vec3::new(
                    rng.gen_range(-1.0..1.0),
                    rng.gen_range(-1.0..1.0),
                    rng.gen_range(-1.0..1.0),
                )
                .normalize();
                (Point3::from(d * 0.05), d)
            })
            .unzip()
    }

    /// The straightforward whole-image splatting (no boxes, no scratch) that [`render_box`] must
    /// reproduce pixel for pixel, before hole filling.
    fn reference(pts: &[Point3], nrm: &[Vec3], pose: &Iso3, stride: u32, spacing: f32) -> Vec<f32> {
        let k = intrinsics();
        let (w, h) = (
            320u32.div_ceil(stride) as i64,
            240u32.div_ceil(stride) as i64,
        );
        let mut depth = vec![0f32; (w * h) as usize];
        for (p, n) in pts.iter().zip(nrm) {
            let pc = pose * p;
            if pc.z <= 1e-4 || (pose.rotation * n).dot(&pc.coords) > 0.0 {
                continue;
            }
            let (u, v) = k.project(&pc).unwrap();
            let s = stride as f64;
            let (cu, cv) = ((u + 0.5) / s - 0.5, (v + 0.5) / s - 0.5);
            let r = (0.5 * spacing as f64 * k.fx / (pc.z as f64 * s))
                .floor()
                .clamp(0.0, 8.0) as i64;
            for y in cv.round() as i64 - r..=cv.round() as i64 + r {
                for x in cu.round() as i64 - r..=cu.round() as i64 + r {
                    if (0..w).contains(&x) && (0..h).contains(&y) {
                        let d = &mut depth[(y * w + x) as usize];
                        if *d == 0.0 || pc.z < *d {
                            *d = pc.z;
                        }
                    }
                }
            }
        }
        depth
    }

    #[test]
    fn box_rendering_matches_whole_image_splatting() {
        let (pts, nrm) = sphere(3000);
        let k = intrinsics();
        let mut scratch = RenderScratch::default();
        // Inside, across the border (clipped) and wholly outside the image; strides 1–4.
        for (i, (x, z)) in [(0.0, 0.4), (0.15, 0.5), (-0.2, 0.3), (1.0, 0.5)]
            .iter()
            .enumerate()
        {
            for stride in 1..=4 {
                let pose = Iso3::new(Vec3::new(*x, 0.02, *z), Vec3::new(0.3, i as f32, 0.1));
                let want = reference(&pts, &nrm, &pose, stride, 0.004);
                let input = RenderInput {
                    points_in_object: &pts,
                    normals_in_object: Some(&nrm),
                    point_spacing_m: 0.004,
                };
                let whole = render_depth(&pts, Some(&nrm), &pose, &k, (320, 240), stride, 0.004);
                let view = render_box(&input, &pose, &k, (320, 240), stride, &mut scratch);
                assert_eq!((view.width, view.height), (whole.width, whole.height));
                assert_eq!(view.bounds, whole.bounds);
                let mut differ = 0;
                for y in 0..whole.height {
                    for x in 0..whole.width {
                        let k = (y * whole.width + x) as usize;
                        assert_eq!(view.at(x, y), (whole.depth_m[k], whole.point_index[k]));
                        // Hole filling only adds pixels; rendered ones agree to float rounding.
                        if want[k] > 0.0 && (whole.depth_m[k] - want[k]).abs() > 1e-5 {
                            differ += 1;
                        }
                        if want[k] == 0.0 && whole.depth_m[k] > 0.0 {
                            assert!(whole.point_index[k] != NO_POINT);
                        }
                    }
                }
                assert!(
                    differ == 0,
                    "case {i} stride {stride}: {differ} pixels differ"
                );
                let any = want.iter().any(|&d| d > 0.0);
                assert_eq!(any, whole.bounds[0] < whole.bounds[2], "case {i}");
            }
        }
    }
}
