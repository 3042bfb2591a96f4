//! The object catalogue: distinctive compound shapes (drill-, animal-, hole-puncher-, mug-like
//! unions of primitives), textured boxes/cans/bottles (appearance fixes their rotation), and
//! near-textureless symmetric clutter (bowls, tori, plain cans, blobs). Sizes 4–25 cm.

use std::f32::consts::FRAC_PI_2;
use std::sync::Arc;

use nalgebra::UnitQuaternion;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::math::{Real, Vec3};
use crate::synth::mesh::{Material, Mesh, ObjectKind, ObjectModel, Symmetry, Texture};
use crate::synth::shapes::{cuboid, cylinder, lathe, superquadric, torus};
use crate::synth::textures;

/// The families the generator can draw.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Family {
    /// Power-drill-like: body, chuck, handle, battery.
    Drill,
    /// Quadruped/duck-like: body, head, snout, legs or base, tail.
    Animal,
    /// Hole-puncher-like: base plate, lever, posts, tray.
    Puncher,
    /// Mug with a torus handle.
    Mug,
    /// Printed box.
    TexturedBox,
    /// Can with a wrapped label.
    Can,
    /// Bottle with a label and a cap.
    Bottle,
    /// Plain bowl (symmetric, textureless).
    Bowl,
    /// Plain ring (symmetric, textureless).
    Ring,
    /// Plain cylinder (symmetric, textureless).
    PlainCan,
    /// Noise-textured superquadric blob.
    Blob,
}

/// Target families in the order they are handed out: shape and appearance alternate.
pub const TARGET_CYCLE: [Family; 8] = [
    Family::Drill,
    Family::TexturedBox,
    Family::Animal,
    Family::Can,
    Family::Puncher,
    Family::Bottle,
    Family::Mug,
    Family::TexturedBox,
];

/// Distractor families (clutter only).
pub const DISTRACTOR_CYCLE: [Family; 6] = [
    Family::Bowl,
    Family::Ring,
    Family::PlainCan,
    Family::Blob,
    Family::TexturedBox,
    Family::Bottle,
];

fn q(axis: Vec3, angle: f32) -> UnitQuaternion<Real> {
    UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(axis), angle)
}

fn place(mut m: Mesh, rot: UnitQuaternion<Real>, at: Vec3) -> Mesh {
    m.transform(Vec3::repeat(1.0), &rot, at);
    m
}

fn tex(t: Texture) -> Arc<Texture> {
    Arc::new(t)
}

fn glossy(c: [f32; 3], specular: f32) -> Material {
    Material {
        specular,
        shininess: 40.0,
        ..Material::plain(c)
    }
}

/// Upright plus lying on each side (boxes, blobs).
fn box_rests() -> Vec<UnitQuaternion<Real>> {
    vec![
        UnitQuaternion::identity(),
        q(Vec3::x(), FRAC_PI_2),
        q(Vec3::y(), FRAC_PI_2),
    ]
}

/// Upright plus lying on the side (cans, bottles).
fn side_rests() -> Vec<UnitQuaternion<Real>> {
    vec![UnitQuaternion::identity(), q(Vec3::x(), FRAC_PI_2)]
}

fn upright() -> Vec<UnitQuaternion<Real>> {
    vec![UnitQuaternion::identity()]
}

/// Builds one object of a family; sizes and colours jitter with the RNG.
pub fn build(family: Family, rng: &mut ChaCha8Rng, name: String, kind: ObjectKind) -> ObjectModel {
    let j = |rng: &mut ChaCha8Rng| rng.gen_range(0.85f32..1.15);
    let (parts, rests, symmetry) = match family {
        Family::Drill => {
            let s = j(rng);
            let body_c = textures::random_colour(rng);
            let body = place(
                cylinder(30.0 * s, 150.0 * s, 32, glossy(body_c, 0.4)),
                q(Vec3::y(), FRAC_PI_2),
                Vec3::new(0.0, 0.0, 170.0 * s),
            );
            let chuck = place(
                cylinder(14.0 * s, 45.0 * s, 24, glossy([0.55, 0.55, 0.58], 0.8)),
                q(Vec3::y(), FRAC_PI_2),
                Vec3::new(95.0 * s, 0.0, 170.0 * s),
            );
            let bit = place(
                cylinder(4.0 * s, 40.0 * s, 12, glossy([0.7, 0.7, 0.72], 0.9)),
                q(Vec3::y(), FRAC_PI_2),
                Vec3::new(135.0 * s, 0.0, 170.0 * s),
            );
            let handle = place(
                superquadric(
                    Vec3::new(20.0, 17.0, 62.0) * s,
                    0.4,
                    0.6,
                    24,
                    16,
                    Material::plain([0.08, 0.08, 0.09]),
                ),
                q(Vec3::y(), -0.3),
                Vec3::new(-25.0 * s, 0.0, 95.0 * s),
            );
            let battery = place(
                cuboid(
                    Vec3::new(90.0, 60.0, 38.0) * s,
                    Material::plain(body_c.map(|c| c * 0.5)),
                ),
                UnitQuaternion::identity(),
                Vec3::new(-30.0 * s, 0.0, 19.0 * s),
            );
            let trigger = place(
                cuboid(
                    Vec3::new(14.0, 10.0, 28.0) * s,
                    Material::plain([0.8, 0.1, 0.1]),
                ),
                UnitQuaternion::identity(),
                Vec3::new(0.0, 0.0, 128.0 * s),
            );
            (
                vec![body, chuck, bit, handle, battery, trigger],
                upright(),
                Symmetry::None,
            )
        }
        Family::Animal => {
            let s = j(rng) * 0.9;
            let skin = Material::textured(tex(textures::noise(rng, 128)), 0.15);
            let body = place(
                superquadric(
                    Vec3::new(65.0, 38.0, 35.0) * s,
                    0.9,
                    0.9,
                    32,
                    20,
                    skin.clone(),
                ),
                UnitQuaternion::identity(),
                Vec3::new(0.0, 0.0, 80.0 * s),
            );
            let head = place(
                superquadric(
                    Vec3::new(26.0, 24.0, 24.0) * s,
                    1.0,
                    1.0,
                    24,
                    16,
                    skin.clone(),
                ),
                UnitQuaternion::identity(),
                Vec3::new(70.0 * s, 0.0, 130.0 * s),
            );
            let snout = place(
                superquadric(
                    Vec3::new(22.0, 11.0, 9.0) * s,
                    0.7,
                    1.0,
                    16,
                    12,
                    Material::plain(textures::random_colour(rng)),
                ),
                UnitQuaternion::identity(),
                Vec3::new(98.0 * s, 0.0, 124.0 * s),
            );
            let tail = place(
                superquadric(Vec3::new(30.0, 6.0, 6.0) * s, 1.0, 1.0, 16, 8, skin.clone()),
                q(Vec3::y(), -0.7),
                Vec3::new(-78.0 * s, 0.0, 108.0 * s),
            );
            let ear = |y: f32| {
                place(
                    superquadric(Vec3::new(6.0, 7.0, 16.0) * s, 1.0, 1.0, 10, 8, skin.clone()),
                    q(Vec3::x(), y.signum() * 0.4),
                    Vec3::new(66.0 * s, y * s, 160.0 * s),
                )
            };
            let mut parts = vec![body, head, snout, tail, ear(14.0), ear(-14.0)];
            for (x, y) in [(40.0, 20.0), (40.0, -20.0), (-40.0, 20.0), (-40.0, -20.0)] {
                parts.push(place(
                    cylinder(8.0 * s, 60.0 * s, 12, skin.clone()),
                    UnitQuaternion::identity(),
                    Vec3::new(x * s, y * s, 30.0 * s),
                ));
            }
            (parts, upright(), Symmetry::None)
        }
        Family::Puncher => {
            let s = j(rng);
            let c = textures::random_colour(rng);
            let base = place(
                cuboid(
                    Vec3::new(150.0, 75.0, 16.0) * s,
                    Material::plain(c.map(|x| x * 0.4)),
                ),
                UnitQuaternion::identity(),
                Vec3::new(0.0, 0.0, 8.0 * s),
            );
            let lever = place(
                superquadric(
                    Vec3::new(70.0, 36.0, 9.0) * s,
                    0.3,
                    0.3,
                    24,
                    12,
                    glossy(c, 0.5),
                ),
                q(Vec3::y(), 0.14),
                Vec3::new(-10.0 * s, 0.0, 62.0 * s),
            );
            let mut parts = vec![base, lever];
            for y in [-22.0, 22.0] {
                parts.push(place(
                    cylinder(9.0 * s, 45.0 * s, 16, glossy([0.6, 0.6, 0.62], 0.8)),
                    UnitQuaternion::identity(),
                    Vec3::new(45.0 * s, y * s, 38.0 * s),
                ));
            }
            parts.push(place(
                cuboid(
                    Vec3::new(30.0, 75.0, 26.0) * s,
                    Material::plain([0.15, 0.15, 0.15]),
                ),
                UnitQuaternion::identity(),
                Vec3::new(58.0 * s, 0.0, 28.0 * s),
            ));
            (parts, upright(), Symmetry::None)
        }
        Family::Mug => {
            let s = j(rng);
            let (r, h, w) = (40.0 * s, 95.0 * s, 5.0 * s);
            let m = Material::textured(tex(textures::label(rng, 128)), 0.3);
            let cup = lathe(
                &[
                    (0.0, 0.0),
                    (r, 0.0),
                    (r, h),
                    (r - w, h),
                    (r - w, w),
                    (0.0, w),
                ],
                40,
                m,
            );
            let handle = place(
                torus(
                    27.0 * s,
                    7.0 * s,
                    24,
                    12,
                    Material::plain(textures::random_colour(rng)),
                ),
                q(Vec3::x(), FRAC_PI_2),
                Vec3::new(r + 10.0 * s, 0.0, h * 0.5),
            );
            (vec![cup, handle], upright(), Symmetry::None)
        }
        Family::TexturedBox => {
            let size = Vec3::new(
                rng.gen_range(60.0..200.0),
                rng.gen_range(40.0..120.0),
                rng.gen_range(60.0..220.0),
            );
            let m = Material::textured(tex(textures::any_object_texture(rng, 384)), 0.2);
            (vec![cuboid(size, m)], box_rests(), Symmetry::None)
        }
        Family::Can => {
            let (r, h) = (rng.gen_range(30.0..55.0), rng.gen_range(70.0..160.0));
            let m = Material::textured(tex(textures::label(rng, 256)), 0.35);
            let rim = 3.0;
            let profile = [
                (0.0, 0.0),
                (r - rim, 0.0),
                (r, rim),
                (r, h - rim),
                (r - rim, h),
                (0.0, h),
            ];
            (vec![lathe(&profile, 48, m)], side_rests(), Symmetry::None)
        }
        Family::Bottle => {
            let (r, h) = (rng.gen_range(28.0..45.0), rng.gen_range(150.0..240.0));
            let neck = r * 0.38;
            let profile = [
                (0.0, 0.0),
                (r * 0.92, 0.0),
                (r, 0.05 * h),
                (r, 0.58 * h),
                (r * 0.8, 0.7 * h),
                (neck * 1.2, 0.8 * h),
                (neck, 0.86 * h),
                (neck, 0.9 * h),
                (0.0, 0.9 * h),
            ];
            let m = Material::textured(tex(textures::label(rng, 256)), 0.5);
            let body = lathe(&profile, 40, m);
            let cap = place(
                cylinder(
                    neck * 1.15,
                    0.1 * h,
                    24,
                    Material::plain(textures::random_colour(rng)),
                ),
                UnitQuaternion::identity(),
                Vec3::new(0.0, 0.0, 0.95 * h),
            );
            (vec![body, cap], side_rests(), Symmetry::None)
        }
        Family::Bowl => {
            let (r, h, w) = (rng.gen_range(50.0..110.0), rng.gen_range(35.0..70.0), 5.0);
            let profile = [
                (0.0, 0.0),
                (r * 0.5, 0.0),
                (r * 0.85, h * 0.35),
                (r, h),
                (r - w, h),
                (r * 0.85 - w, h * 0.35),
                (r * 0.5 - w, w),
                (0.0, w),
            ];
            let m = Material::textured(tex(textures::plain(rng, 64)), 0.3);
            (
                vec![lathe(&profile, 48, m)],
                upright(),
                Symmetry::ContinuousZ,
            )
        }
        Family::Ring => {
            let (big, small) = (rng.gen_range(35.0..70.0), rng.gen_range(10.0..20.0));
            let m = Material::textured(tex(textures::plain(rng, 64)), 0.3);
            (
                vec![torus(big, small, 48, 16, m)],
                upright(),
                Symmetry::ContinuousZ,
            )
        }
        Family::PlainCan => {
            let (r, h) = (rng.gen_range(25.0..50.0), rng.gen_range(50.0..150.0));
            let m = Material::textured(tex(textures::plain(rng, 64)), 0.4);
            (
                vec![cylinder(r, h, 40, m)],
                side_rests(),
                Symmetry::ContinuousZ,
            )
        }
        Family::Blob => {
            let a = Vec3::new(
                rng.gen_range(25.0..70.0),
                rng.gen_range(20.0..50.0),
                rng.gen_range(20.0..60.0),
            );
            let (e1, e2) = (rng.gen_range(0.3..1.6), rng.gen_range(0.3..1.6));
            let m = Material::textured(tex(textures::noise(rng, 128)), 0.2);
            (
                vec![superquadric(a, e1, e2, 32, 20, m)],
                box_rests(),
                Symmetry::None,
            )
        }
    };
    let mut model = ObjectModel {
        name,
        kind,
        parts,
        rests,
        symmetry,
    };
    model.recentre();
    model
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn every_family_builds_within_size_limits() {
        let all = [
            Family::Drill,
            Family::Animal,
            Family::Puncher,
            Family::Mug,
            Family::TexturedBox,
            Family::Can,
            Family::Bottle,
            Family::Bowl,
            Family::Ring,
            Family::PlainCan,
            Family::Blob,
        ];
        for (i, f) in all.into_iter().enumerate() {
            let mut rng = ChaCha8Rng::seed_from_u64(i as u64);
            let m = build(f, &mut rng, format!("{f:?}"), ObjectKind::Shape);
            let (lo, hi) = m.bounds();
            let ext = hi - lo;
            assert!(ext.max() <= 260.0 && ext.max() >= 40.0, "{f:?}: {ext:?}");
            assert!(
                ((lo.coords + hi.coords) * 0.5).norm() < 1e-3,
                "{f:?} not centred"
            );
            assert!(
                m.triangle_count() >= 12 && m.triangle_count() < 20_000,
                "{f:?}"
            );
        }
    }
}
