//! Seeded synthetic registration workloads (the benchmark's and the unit tests'): a ~12 cm
//! drill-like object built from boxes and cylinders, sampled as a model with normals, and a
//! simulated depth-camera view of it on a table plane, occluded, noisy, in the camera frame.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::cloud::PointCloud;
use crate::math::{Intrinsics, Iso3, Point3, Vec3};

#[derive(Clone, Copy)]
enum Prim {
    /// Axis-aligned box.
    Cuboid { lo: Vec3, hi: Vec3 },
    /// Cylinder along axis `ax` (0 = x, 2 = z) through `c` (the other two coords), from `a` to `b`.
    Cylinder {
        ax: usize,
        c: [f32; 2],
        r: f32,
        a: f32,
        b: f32,
    },
}

fn others(ax: usize) -> (usize, usize) {
    match ax {
        0 => (1, 2),
        1 => (0, 2),
        _ => (0, 1),
    }
}

impl Prim {
    fn area(&self) -> f32 {
        match *self {
            Prim::Cuboid { lo, hi } => {
                let d = hi - lo;
                2.0 * (d.x * d.y + d.y * d.z + d.x * d.z)
            }
            Prim::Cylinder { r, a, b, .. } => 2.0 * std::f32::consts::PI * r * (b - a + r),
        }
    }

    fn inside(&self, p: &Point3, eps: f32) -> bool {
        match *self {
            Prim::Cuboid { lo, hi } => (0..3).all(|k| p[k] > lo[k] + eps && p[k] < hi[k] - eps),
            Prim::Cylinder { ax, c, r, a, b } => {
                let (i, j) = others(ax);
                let d2 = (p[i] - c[0]).powi(2) + (p[j] - c[1]).powi(2);
                p[ax] > a + eps && p[ax] < b - eps && d2 < (r - eps).powi(2)
            }
        }
    }

    fn sample(&self, rng: &mut ChaCha8Rng) -> (Point3, Vec3) {
        match *self {
            Prim::Cuboid { lo, hi } => {
                let d = hi - lo;
                let areas = [
                    d.y * d.z,
                    d.y * d.z,
                    d.x * d.z,
                    d.x * d.z,
                    d.x * d.y,
                    d.x * d.y,
                ];
                let total: f32 = areas.iter().sum();
                let mut pick = rng.gen::<f32>() * total;
                let mut face = 5;
                for (f, a) in areas.iter().enumerate() {
                    if pick < *a {
                        face = f;
                        break;
                    }
                    pick -= a;
                }
                let axis = face / 2;
                let mut p = Point3::new(
                    rng.gen_range(lo.x..hi.x),
                    rng.gen_range(lo.y..hi.y),
                    rng.gen_range(lo.z..hi.z),
                );
                let mut n = Vec3::zeros();
                if face % 2 == 0 {
                    p[axis] = lo[axis];
                    n[axis] = -1.0;
                } else {
                    p[axis] = hi[axis];
                    n[axis] = 1.0;
                }
                (p, n)
            }
            Prim::Cylinder { ax, c, r, a, b } => {
                let (i, j) = others(ax);
                let side = (b - a) / (b - a + r);
                let th = rng.gen_range(0.0..std::f32::consts::TAU);
                let mut p = Point3::origin();
                let mut n = Vec3::zeros();
                if rng.gen::<f32>() < side {
                    p[ax] = rng.gen_range(a..b);
                    p[i] = c[0] + r * th.cos();
                    p[j] = c[1] + r * th.sin();
                    n[i] = th.cos();
                    n[j] = th.sin();
                } else {
                    let rr = r * rng.gen::<f32>().sqrt();
                    let top = rng.gen_bool(0.5);
                    p[ax] = if top { b } else { a };
                    p[i] = c[0] + rr * th.cos();
                    p[j] = c[1] + rr * th.sin();
                    n[ax] = if top { 1.0 } else { -1.0 };
                }
                (p, n)
            }
        }
    }
}

/// The object: a base plate, a grip, a motor body and a chuck; base on z = 0 (the table).
fn drill() -> Vec<Prim> {
    vec![
        Prim::Cuboid {
            lo: Vec3::new(-0.03, -0.022, 0.0),
            hi: Vec3::new(0.025, 0.022, 0.016),
        },
        Prim::Cylinder {
            ax: 2,
            c: [-0.008, 0.0],
            r: 0.014,
            a: 0.016,
            b: 0.062,
        },
        Prim::Cylinder {
            ax: 0,
            c: [0.0, 0.076],
            r: 0.02,
            a: -0.03,
            b: 0.06,
        },
        Prim::Cuboid {
            lo: Vec3::new(-0.03, -0.012, 0.092),
            hi: Vec3::new(0.01, 0.012, 0.102),
        },
        Prim::Cylinder {
            ax: 0,
            c: [0.0, 0.076],
            r: 0.008,
            a: 0.06,
            b: 0.09,
        },
    ]
}

fn sample_surface(prims: &[Prim], n: usize, rng: &mut ChaCha8Rng) -> (Vec<Point3>, Vec<Vec3>) {
    let areas: Vec<f32> = prims.iter().map(Prim::area).collect();
    let total: f32 = areas.iter().sum();
    let mut pts = Vec::with_capacity(n);
    let mut nrm = Vec::with_capacity(n);
    while pts.len() < n {
        let mut pick = rng.gen::<f32>() * total;
        let mut k = prims.len() - 1;
        for (i, a) in areas.iter().enumerate() {
            if pick < *a {
                k = i;
                break;
            }
            pick -= a;
        }
        let (p, v) = prims[k].sample(rng);
        // Surfaces buried inside another part are not part of the object's skin.
        if prims
            .iter()
            .enumerate()
            .any(|(i, q)| i != k && q.inside(&p, 1e-5))
        {
            continue;
        }
        pts.push(p);
        nrm.push(v);
    }
    (pts, nrm)
}

/// The model cloud: `n` surface samples in the object frame, with true outward normals.
pub fn object_model(n: usize, seed: u64) -> PointCloud {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (p, v) = sample_surface(&drill(), n, &mut rng);
    PointCloud {
        points: p,
        normals: Some(v),
        colors: None,
    }
}

/// Settings of a simulated view.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ViewParams {
    /// Total query points (object + table); default 10 000.
    pub query_points: usize,
    /// Share of the visible object removed by an occluder entering from one side; default 0.3.
    pub occluded_fraction: f64,
    /// Gaussian noise per coordinate, metres; default 1 mm.
    pub noise_sigma_m: f32,
    /// Share of query points that are table-plane outliers; default 0.2.
    pub table_fraction: f64,
}

impl Default for ViewParams {
    fn default() -> Self {
        Self {
            query_points: 10_000,
            occluded_fraction: 0.3,
            noise_sigma_m: 0.001,
            table_fraction: 0.2,
        }
    }
}

/// A simulated capture: the cloud in the camera frame and the true pose.
pub struct SyntheticView {
    /// `point_in_camera` samples (object and table), metres.
    pub cloud_in_camera: PointCloud,
    /// Ground truth: `point_in_camera = camera_from_object * point_in_object`.
    pub camera_from_object: Iso3,
}

/// A random camera looking at the object from 25–65° above the table, 0.45–0.6 m away.
pub fn random_camera_from_object(rng: &mut ChaCha8Rng) -> Iso3 {
    let centre = Vec3::new(0.02, 0.0, 0.05);
    let el = rng.gen_range(25f32..65.0).to_radians();
    let az = rng.gen_range(0.0..std::f32::consts::TAU);
    let dist = rng.gen_range(0.45f32..0.6);
    let eye = centre + dist * Vec3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
    let fwd = (centre - eye).normalize();
    let down = -Vec3::z();
    let y = (down - down.dot(&fwd) * fwd).normalize();
    let x = y.cross(&fwd);
    let roll = rng.gen_range(-0.5f32..0.5);
    let (xr, yr) = (
        x * roll.cos() + y * roll.sin(),
        -x * roll.sin() + y * roll.cos(),
    );
    let rot = nalgebra::Matrix3::from_columns(&[xr, yr, fwd]);
    let object_from_camera = Iso3::from_parts(
        nalgebra::Translation3::from(eye),
        nalgebra::UnitQuaternion::from_matrix(&rot),
    );
    object_from_camera.inverse()
}

fn gaussian(rng: &mut ChaCha8Rng) -> f32 {
    let u1: f32 = rng.gen_range(f32::EPSILON..1.0);
    let u2: f32 = rng.gen();
    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}

/// Renders one view: z-buffered dense samples of object and table, an occluder, subsampling to
/// `query_points`, noise. Deterministic for a seed.
pub fn simulate_view(params: &ViewParams, seed: u64) -> SyntheticView {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let camera_from_object = random_camera_from_object(&mut rng);
    let k = Intrinsics {
        fx: 600.0,
        fy: 600.0,
        cx: 320.0,
        cy: 240.0,
    };
    let (w, h) = (640usize, 480usize);
    let dense = (params.query_points * 8).max(200_000);
    let (obj, obj_n) = sample_surface(&drill(), dense, &mut rng);
    let table: Vec<Point3> = (0..dense)
        .map(|_| {
            Point3::new(
                rng.gen_range(-0.13f32..0.17),
                rng.gen_range(-0.15f32..0.15),
                0.0,
            )
        })
        .collect();
    let project = |p: &Point3| -> Option<(usize, f32, f64, f64)> {
        let (u, v) = k.project(p)?;
        if u < 0.0 || v < 0.0 || u >= w as f64 || v >= h as f64 {
            return None;
        }
        Some((v as usize * w + u as usize, p.z, u, v))
    };
    let eye_in_object = camera_from_object.inverse() * Point3::origin();
    let mut zbuf = vec![f32::INFINITY; w * h];
    let obj_cam: Vec<Point3> = obj.iter().map(|p| camera_from_object * p).collect();
    let tab_cam: Vec<Point3> = table.iter().map(|p| camera_from_object * p).collect();
    for p in obj_cam.iter().chain(&tab_cam) {
        if let Some((i, z, _, _)) = project(p) {
            zbuf[i] = zbuf[i].min(z);
        }
    }
    let tol = 0.002;
    let mut visible_obj: Vec<(Point3, f64)> = Vec::new();
    let theta = rng.gen_range(0.0..std::f64::consts::TAU);
    for (p_obj, (p, n)) in obj.iter().zip(obj_cam.iter().zip(&obj_n)) {
        if n.dot(&(eye_in_object - p_obj)) <= 0.0 {
            continue;
        }
        if let Some((i, z, u, v)) = project(p) {
            if z <= zbuf[i] + tol {
                visible_obj.push((*p, u * theta.cos() + v * theta.sin()));
            }
        }
    }
    let visible_tab: Vec<Point3> = tab_cam
        .iter()
        .filter(|p| project(p).is_some_and(|(i, z, _, _)| z <= zbuf[i] + tol))
        .copied()
        .collect();
    // The occluder covers the side of the image where the projection along theta is largest.
    visible_obj.sort_by(|a, b| a.1.total_cmp(&b.1));
    let keep = ((1.0 - params.occluded_fraction) * visible_obj.len() as f64) as usize;
    visible_obj.truncate(keep);
    let n_table = (params.query_points as f64 * params.table_fraction).round() as usize;
    let n_obj = params.query_points - n_table;
    let pick = |pool: &[Point3], n: usize, rng: &mut ChaCha8Rng| -> Vec<Point3> {
        let mut idx: Vec<usize> = (0..pool.len()).collect();
        let n = n.min(pool.len());
        for i in 0..n {
            let j = rng.gen_range(i..pool.len());
            idx.swap(i, j);
        }
        idx[..n].iter().map(|&i| pool[i]).collect()
    };
    let obj_pool: Vec<Point3> = visible_obj.iter().map(|v| v.0).collect();
    let mut points = pick(&obj_pool, n_obj, &mut rng);
    points.extend(pick(&visible_tab, n_table, &mut rng));
    for p in &mut points {
        let s = params.noise_sigma_m;
        *p += Vec3::new(
            s * gaussian(&mut rng),
            s * gaussian(&mut rng),
            s * gaussian(&mut rng),
        );
    }
    SyntheticView {
        cloud_in_camera: PointCloud::from_points(points),
        camera_from_object,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn views_are_deterministic_and_sized() {
        let p = ViewParams {
            query_points: 3000,
            ..Default::default()
        };
        let a = simulate_view(&p, 4);
        let b = simulate_view(&p, 4);
        assert_eq!(a.cloud_in_camera, b.cloud_in_camera);
        assert_eq!(a.cloud_in_camera.len(), 3000);
        let m = object_model(2000, 1);
        assert_eq!(m.len(), 2000);
        let (lo, hi) = m.points.iter().fold(
            (Point3::new(1.0, 1.0, 1.0), Point3::new(-1.0, -1.0, -1.0)),
            |(l, h), p| (l.inf(p), h.sup(p)),
        );
        assert!((hi - lo).norm() > 0.1 && (hi - lo).norm() < 0.16);
    }
}
