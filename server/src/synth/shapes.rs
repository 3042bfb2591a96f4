//! Primitive meshes, all closed with outward counter-clockwise faces, in mm: boxes (UV atlas so
//! that every face shows another part of the texture), solids of revolution (cans, bottles, bowls
//! from a profile), tori and superquadrics.

use crate::math::{Point3, Vec3};
use crate::synth::mesh::{Material, Mesh};

/// A box of `size` (mm) centred at the origin; faces map to the cells of a 3×2 texture atlas.
pub fn cuboid(size: Vec3, material: Material) -> Mesh {
    let mut m = Mesh::new(material);
    let h = size * 0.5;
    // (normal, u axis, v axis) with u × v = normal, so corners in (u, v) order are CCW outside.
    let faces: [(Vec3, Vec3, Vec3); 6] = [
        (Vec3::x(), Vec3::y(), Vec3::z()),
        (-Vec3::x(), -Vec3::y(), Vec3::z()),
        (Vec3::y(), -Vec3::x(), Vec3::z()),
        (-Vec3::y(), Vec3::x(), Vec3::z()),
        (Vec3::z(), Vec3::x(), Vec3::y()),
        (-Vec3::z(), Vec3::x(), -Vec3::y()),
    ];
    for (k, (n, u, v)) in faces.iter().enumerate() {
        let (cu, cv) = ((k % 3) as f32 / 3.0, (k / 3) as f32 / 2.0);
        let centre = n.component_mul(&h);
        let (su, sv) = (u.component_mul(&h).norm(), v.component_mul(&h).norm());
        let base = m.positions.len() as u32;
        for (a, b) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
            let p = centre + u * (a * su) + v * (b * sv);
            let uv = [cu + (a + 1.0) / 2.0 / 3.0, cv + (b + 1.0) / 2.0 / 2.0];
            m.vertex(Point3::from(p), *n, uv);
        }
        m.faces.push([base, base + 1, base + 2]);
        m.faces.push([base, base + 2, base + 3]);
    }
    m
}

/// A (nu × nv) quad grid from a parametric surface `f(s, t) → (position, normal)` with s, t in
/// 0..1; the surface must turn `∂/∂s × ∂/∂t` outward. UVs are (s, t) scaled by `uv_scale`.
pub fn grid<F: Fn(f32, f32) -> (Vec3, Vec3)>(
    nu: u32,
    nv: u32,
    uv_scale: [f32; 2],
    material: Material,
    f: F,
) -> Mesh {
    let mut m = Mesh::new(material);
    append_grid(&mut m, nu, nv, uv_scale, [0.0, 0.0], &f);
    m
}

fn append_grid<F: Fn(f32, f32) -> (Vec3, Vec3)>(
    m: &mut Mesh,
    nu: u32,
    nv: u32,
    uv_scale: [f32; 2],
    uv_offset: [f32; 2],
    f: &F,
) {
    let base = m.positions.len() as u32;
    for j in 0..=nv {
        for i in 0..=nu {
            let (s, t) = (i as f32 / nu as f32, j as f32 / nv as f32);
            let (p, n) = f(s, t);
            m.vertex(
                Point3::from(p),
                n,
                [
                    uv_offset[0] + s * uv_scale[0],
                    uv_offset[1] + t * uv_scale[1],
                ],
            );
        }
    }
    let idx = |i: u32, j: u32| base + j * (nu + 1) + i;
    for j in 0..nv {
        for i in 0..nu {
            let (a, b, c, d) = (idx(i, j), idx(i + 1, j), idx(i + 1, j + 1), idx(i, j + 1));
            m.faces.push([a, b, c]);
            m.faces.push([a, c, d]);
        }
    }
}

/// A solid of revolution about z from a profile of (radius, z) points in mm, traced so that the
/// solid lies to its left (bottom centre → outside → top → inside for bowls), starting and
/// ending on the axis. Corners sharper than ~35° get hard normals. UV: u around, v along the profile.
pub fn lathe(profile: &[(f32, f32)], segments: u32, material: Material) -> Mesh {
    let mut m = Mesh::new(material);
    let n = profile.len();
    if n < 2 {
        return m;
    }
    let seg_normal = |k: usize| {
        let (r0, z0) = profile[k];
        let (r1, z1) = profile[k + 1];
        let (dr, dz) = (r1 - r0, z1 - z0);
        let len = (dr * dr + dz * dz).sqrt().max(1e-9);
        (dz / len, -dr / len)
    };
    let lengths: Vec<f32> = (0..n - 1)
        .map(|k| {
            let (dr, dz) = (
                profile[k + 1].0 - profile[k].0,
                profile[k + 1].1 - profile[k].1,
            );
            (dr * dr + dz * dz).sqrt()
        })
        .collect();
    let total: f32 = lengths.iter().sum::<f32>().max(1e-9);
    let mut acc = 0.0;
    for k in 0..n - 1 {
        let (nr, nz) = seg_normal(k);
        // Smooth the joint with a neighbour segment when the turn is gentle.
        let joint = |other: Option<usize>| match other {
            Some(o) => {
                let (or, oz) = seg_normal(o);
                if nr * or + nz * oz > 0.82 {
                    let (sr, sz) = (nr + or, nz + oz);
                    let l = (sr * sr + sz * sz).sqrt();
                    (sr / l, sz / l)
                } else {
                    (nr, nz)
                }
            }
            None => (nr, nz),
        };
        let n0 = joint(k.checked_sub(1));
        let n1 = joint((k + 2 < n).then_some(k + 1));
        let (p0, p1) = (profile[k], profile[k + 1]);
        let (v0, v1) = (acc / total, (acc + lengths[k]) / total);
        acc += lengths[k];
        let f = |s: f32, t: f32| {
            let th = s * std::f32::consts::TAU;
            let (c, sn) = (th.cos(), th.sin());
            let r = p0.0 + (p1.0 - p0.0) * t;
            let z = p0.1 + (p1.1 - p0.1) * t;
            let (a, b) = (n0.0 + (n1.0 - n0.0) * t, n0.1 + (n1.1 - n0.1) * t);
            (Vec3::new(r * c, r * sn, z), Vec3::new(a * c, a * sn, b))
        };
        append_grid(&mut m, segments, 1, [1.0, v1 - v0], [0.0, v0], &f);
    }
    m
}

/// A closed cylinder of radius `r` and height `h` (mm), centred, axis z; the texture wraps around.
pub fn cylinder(r: f32, h: f32, segments: u32, material: Material) -> Mesh {
    lathe(
        &[(0.0, -h / 2.0), (r, -h / 2.0), (r, h / 2.0), (0.0, h / 2.0)],
        segments,
        material,
    )
}

/// A torus about z: tube radius `r` at distance `big_r` from the axis (mm).
pub fn torus(big_r: f32, r: f32, seg_major: u32, seg_minor: u32, material: Material) -> Mesh {
    grid(seg_major, seg_minor, [3.0, 1.0], material, |s, t| {
        let (th, ph) = (s * std::f32::consts::TAU, t * std::f32::consts::TAU);
        let n = Vec3::new(ph.cos() * th.cos(), ph.cos() * th.sin(), ph.sin());
        let p = Vec3::new(
            (big_r + r * ph.cos()) * th.cos(),
            (big_r + r * ph.cos()) * th.sin(),
            r * ph.sin(),
        );
        (p, n)
    })
}

fn spow(x: f32, e: f32) -> f32 {
    x.signum() * x.abs().powf(e)
}

/// A superquadric with semi-axes `a` (mm) and shape exponents `e1` (latitude), `e2` (longitude):
/// 1 = ellipsoid, → 0 = box, 2 = octahedron-like.
pub fn superquadric(a: Vec3, e1: f32, e2: f32, nu: u32, nv: u32, material: Material) -> Mesh {
    use std::f32::consts::{FRAC_PI_2, PI};
    grid(nu, nv, [1.0, 1.0], material, |s, t| {
        let w = -PI + s * 2.0 * PI;
        let eta = -FRAC_PI_2 + t * PI;
        let (ce, se, cw, sw) = (eta.cos(), eta.sin(), w.cos(), w.sin());
        let p = Vec3::new(
            a.x * spow(ce, e1) * spow(cw, e2),
            a.y * spow(ce, e1) * spow(sw, e2),
            a.z * spow(se, e1),
        );
        let n = Vec3::new(
            spow(ce, 2.0 - e1) * spow(cw, 2.0 - e2) / a.x,
            spow(ce, 2.0 - e1) * spow(sw, 2.0 - e2) / a.y,
            spow(se, 2.0 - e1) / a.z,
        );
        let n = if n.norm() < 1e-9 {
            Vec3::new(0.0, 0.0, se.signum())
        } else {
            n
        };
        (p, n)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    fn mat() -> Material {
        Material::plain([0.5; 3])
    }

    #[test]
    fn volumes_are_positive_and_right() {
        let b = cuboid(Vec3::new(10.0, 20.0, 30.0), mat());
        assert!((b.signed_volume() - 6000.0).abs() < 1e-3);
        let c = cylinder(10.0, 20.0, 64, mat());
        let exact = PI * 100.0 * 20.0;
        assert!(
            (c.signed_volume() / exact - 1.0).abs() < 0.01,
            "{}",
            c.signed_volume()
        );
        let t = torus(30.0, 10.0, 64, 32, mat());
        let exact = 2.0 * PI * PI * 30.0 * 100.0;
        assert!(
            (t.signed_volume() / exact - 1.0).abs() < 0.01,
            "{}",
            t.signed_volume()
        );
        let s = superquadric(Vec3::new(10.0, 20.0, 30.0), 1.0, 1.0, 64, 32, mat());
        let exact = 4.0 / 3.0 * PI * 6000.0;
        assert!(
            (s.signed_volume() / exact - 1.0).abs() < 0.02,
            "{}",
            s.signed_volume()
        );
        // A bowl: outer radius 50, wall 5, height 40 → volume of the shell.
        let bowl = lathe(
            &[
                (0.0, 0.0),
                (50.0, 0.0),
                (50.0, 40.0),
                (45.0, 40.0),
                (45.0, 5.0),
                (0.0, 5.0),
            ],
            64,
            mat(),
        );
        let exact = PI * (2500.0 * 40.0 - 2025.0 * 35.0);
        assert!((bowl.signed_volume() / exact - 1.0).abs() < 0.01);
    }

    #[test]
    fn normals_point_outward() {
        for (k, m) in [
            cylinder(10.0, 20.0, 16, mat()),
            torus(30.0, 10.0, 16, 8, mat()),
            superquadric(Vec3::new(10.0, 20.0, 30.0), 0.5, 0.5, 16, 16, mat()),
            cuboid(Vec3::new(5.0, 6.0, 7.0), mat()),
        ]
        .into_iter()
        .enumerate()
        {
            for f in &m.faces {
                let [a, b, c] = f.map(|i| m.positions[i as usize]);
                let fn_ = (b - a).cross(&(c - a));
                if fn_.norm() < 0.05 {
                    continue;
                }
                let vn =
                    m.normals[f[0] as usize] + m.normals[f[1] as usize] + m.normals[f[2] as usize];
                assert!(
                    fn_.dot(&vn) > 0.0,
                    "mesh {k}: vertex normals disagree with winding {:?}",
                    [a, b, c]
                );
            }
        }
    }
}
