//! Scene layouts: objects resting on the table (z = 0, world frame in mm) in stable poses with
//! random yaw, kept apart by oriented-rectangle (2D OBB) rejection so nothing interpenetrates;
//! lights; and the occluder placement that makes test targets 30–80 % hidden.

use nalgebra::UnitQuaternion;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::math::{Iso3, Point3, Real, Vec3};
use crate::synth::mesh::ObjectModel;

/// Clearance kept between footprints, mm.
pub const MARGIN_MM: f32 = 4.0;

/// What one stable rest looks like from above: its lowest point and its footprint box.
#[derive(Debug, Clone, Copy)]
pub struct RestInfo {
    /// rest_from_object.
    pub rotation: UnitQuaternion<Real>,
    /// Lowest z of the object after `rotation` (mm); lifting by −min_z puts it on the table.
    pub min_z: f32,
    /// Highest z of the object after `rotation` (mm).
    pub max_z: f32,
    /// Whether the top is a flat face another object can rest on: vertices within
    /// [`FLAT_TOP_MM`] of the top span at least [`FLAT_TOP_SPAN`] of the footprint both ways.
    pub flat_top: bool,
    /// Footprint box in the rest frame: centre (x, y), half sizes (x, y), mm.
    pub centre: [f32; 2],
    /// Half sizes of the footprint box, mm.
    pub half: [f32; 2],
}

/// How close to the top (mm) a vertex lies to belong to a flat top.
pub const FLAT_TOP_MM: f32 = 2.0;
/// Share of the footprint, along each axis, that a flat top's vertices span.
pub const FLAT_TOP_SPAN: f32 = 0.6;

/// Footprints of every rest of a model.
pub fn rest_infos(model: &ObjectModel) -> Vec<RestInfo> {
    model
        .rests
        .iter()
        .map(|rot| {
            let mut lo = Vec3::repeat(Real::MAX);
            let mut hi = Vec3::repeat(Real::MIN);
            for p in model.parts.iter().flat_map(|m| &m.positions) {
                let r = rot * p.coords;
                lo = lo.inf(&r);
                hi = hi.sup(&r);
            }
            let (mut top_lo, mut top_hi) = ([Real::MAX; 2], [Real::MIN; 2]);
            for p in model.parts.iter().flat_map(|m| &m.positions) {
                let r = rot * p.coords;
                if r.z >= hi.z - FLAT_TOP_MM {
                    top_lo = [top_lo[0].min(r.x), top_lo[1].min(r.y)];
                    top_hi = [top_hi[0].max(r.x), top_hi[1].max(r.y)];
                }
            }
            let span = |k: usize, size: Real| (top_hi[k] - top_lo[k]) >= FLAT_TOP_SPAN * size;
            RestInfo {
                rotation: *rot,
                min_z: lo.z,
                max_z: hi.z,
                flat_top: span(0, hi.x - lo.x) && span(1, hi.y - lo.y),
                centre: [(lo.x + hi.x) / 2.0, (lo.y + hi.y) / 2.0],
                half: [(hi.x - lo.x) / 2.0, (hi.y - lo.y) / 2.0],
            }
        })
        .collect()
}

/// An oriented rectangle on the table.
#[derive(Debug, Clone, Copy)]
pub struct Footprint {
    /// Centre (x, y), mm.
    pub centre: [f32; 2],
    /// Half sizes along the rectangle's own axes, mm.
    pub half: [f32; 2],
    /// Rotation of the rectangle about z, radians.
    pub yaw: f32,
}

impl Footprint {
    /// Whether two rectangles (grown by `margin`) overlap: separating-axis test.
    pub fn overlaps(&self, o: &Footprint, margin: f32) -> bool {
        let axes = |yaw: f32| [[yaw.cos(), yaw.sin()], [-yaw.sin(), yaw.cos()]];
        let (aa, ab) = (axes(self.yaw), axes(o.yaw));
        let d = [o.centre[0] - self.centre[0], o.centre[1] - self.centre[1]];
        let dot = |a: [f32; 2], b: [f32; 2]| a[0] * b[0] + a[1] * b[1];
        for axis in aa.iter().chain(ab.iter()) {
            let ra =
                self.half[0] * dot(aa[0], *axis).abs() + self.half[1] * dot(aa[1], *axis).abs();
            let rb = o.half[0] * dot(ab[0], *axis).abs() + o.half[1] * dot(ab[1], *axis).abs();
            if dot(d, *axis).abs() > ra + rb + margin {
                return false;
            }
        }
        true
    }

    /// Radius of the circle around the centre that holds the rectangle.
    pub fn radius(&self) -> f32 {
        (self.half[0] * self.half[0] + self.half[1] * self.half[1]).sqrt()
    }
}

/// One object in a scene.
#[derive(Debug, Clone)]
pub struct Placement {
    /// Index of the model in the dataset's model list.
    pub model: usize,
    /// Pose of the object in the world (mm).
    pub world_from_object: Iso3,
    /// Its footprint on the table.
    pub footprint: Footprint,
    /// World height of its top, mm.
    pub top_mm: f32,
    /// Whether another object can rest on its top ([`RestInfo::flat_top`]).
    pub flat_top: bool,
}

/// Lighting of a scene (world frame).
#[derive(Debug, Clone, Copy)]
pub struct Light {
    /// Unit vector towards the directional light.
    pub towards_light: Vec3,
    /// Directional intensity.
    pub diffuse: f32,
    /// Ambient intensity.
    pub ambient: f32,
    /// Light tint (multiplies everything).
    pub tint: [f32; 3],
}

/// A whole static scene: objects, table style and light.
#[derive(Debug, Clone)]
pub struct Layout {
    /// Objects on the table; the first is the scene's target.
    pub placements: Vec<Placement>,
    /// Index of the table top among the generated tables.
    pub table: usize,
    /// The light.
    pub light: Light,
}

/// A random light from the upper hemisphere.
pub fn random_light(rng: &mut ChaCha8Rng) -> Light {
    let az: f32 = rng.gen_range(0.0..std::f32::consts::TAU);
    let el: f32 = rng.gen_range(35.0f32..85.0).to_radians();
    let warm: f32 = rng.gen_range(-0.06..0.06);
    Light {
        towards_light: Vec3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin()),
        diffuse: rng.gen_range(0.55..0.85),
        ambient: rng.gen_range(0.25..0.42),
        tint: [1.0 + warm, 1.0, 1.0 - warm],
    }
}

/// Tries to put `model` at a position from `propose` (called once per try) in a random stable
/// rest and yaw, away from everything already placed. Returns false if every try collided.
pub fn try_place(
    rng: &mut ChaCha8Rng,
    model: usize,
    rests: &[RestInfo],
    upright_prob: f64,
    placed: &mut Vec<Placement>,
    tries: usize,
    mut propose: impl FnMut(&mut ChaCha8Rng, &RestInfo) -> [f32; 2],
) -> bool {
    for _ in 0..tries {
        let rest = if rests.len() == 1 || rng.gen_bool(upright_prob) {
            &rests[0]
        } else {
            &rests[rng.gen_range(1..rests.len())]
        };
        let yaw: f32 = rng.gen_range(0.0..std::f32::consts::TAU);
        let xy = propose(rng, rest);
        let (c, s) = (yaw.cos(), yaw.sin());
        let centre = [
            xy[0] + c * rest.centre[0] - s * rest.centre[1],
            xy[1] + s * rest.centre[0] + c * rest.centre[1],
        ];
        let fp = Footprint {
            centre,
            half: rest.half,
            yaw,
        };
        if placed.iter().any(|p| p.footprint.overlaps(&fp, MARGIN_MM)) {
            continue;
        }
        let rot = UnitQuaternion::from_axis_angle(&Vec3::z_axis(), yaw) * rest.rotation;
        placed.push(Placement {
            model,
            world_from_object: Iso3::from_parts(Vec3::new(xy[0], xy[1], -rest.min_z).into(), rot),
            footprint: fp,
            top_mm: rest.max_z - rest.min_z,
            flat_top: rest.flat_top,
        });
        return true;
    }
    false
}

/// Tries to put `model` on top of a placed object with a flat top (clutter on clutter: a can
/// lying on a box), its centre over the support's top, its footprint clear of every other
/// object's. Returns false when no support exists or every try collided.
pub fn try_stack(
    rng: &mut ChaCha8Rng,
    model: usize,
    rests: &[RestInfo],
    placed: &mut Vec<Placement>,
    tries: usize,
) -> bool {
    let supports: Vec<usize> = (0..placed.len()).filter(|&k| placed[k].flat_top).collect();
    if supports.is_empty() {
        return false;
    }
    for _ in 0..tries {
        let s = supports[rng.gen_range(0..supports.len())];
        let rest = &rests[rng.gen_range(0..rests.len())];
        let support = placed[s].footprint;
        let (sc, ss) = (support.yaw.cos(), support.yaw.sin());
        let (ox, oy) = (
            rng.gen_range(-0.5f32..0.5) * support.half[0],
            rng.gen_range(-0.5f32..0.5) * support.half[1],
        );
        let xy = [
            support.centre[0] + sc * ox - ss * oy,
            support.centre[1] + ss * ox + sc * oy,
        ];
        let yaw: f32 = rng.gen_range(0.0..std::f32::consts::TAU);
        let (c, sn) = (yaw.cos(), yaw.sin());
        let fp = Footprint {
            centre: [
                xy[0] + c * rest.centre[0] - sn * rest.centre[1],
                xy[1] + sn * rest.centre[0] + c * rest.centre[1],
            ],
            half: rest.half,
            yaw,
        };
        let clear = placed
            .iter()
            .enumerate()
            .all(|(k, p)| k == s || !p.footprint.overlaps(&fp, MARGIN_MM));
        if !clear {
            continue;
        }
        let base = placed[s].top_mm;
        let rot = UnitQuaternion::from_axis_angle(&Vec3::z_axis(), yaw) * rest.rotation;
        placed.push(Placement {
            model,
            world_from_object: Iso3::from_parts(
                Vec3::new(xy[0], xy[1], base - rest.min_z).into(),
                rot,
            ),
            footprint: fp,
            top_mm: base + rest.max_z - rest.min_z,
            flat_top: rest.flat_top,
        });
        return true;
    }
    false
}

/// A point on a ring of radii `r` around the origin.
pub fn ring_point(rng: &mut ChaCha8Rng, r: (f32, f32)) -> [f32; 2] {
    let a: f32 = rng.gen_range(0.0..std::f32::consts::TAU);
    let d = rng.gen_range(r.0..r.1);
    [d * a.cos(), d * a.sin()]
}

/// Centre of the target's top-ish point, where cameras aim (world, mm).
pub fn aim_point(p: &Placement, height_mm: f32) -> Point3 {
    let t = p.world_from_object.translation.vector;
    Point3::new(t.x, t.y, height_mm * 0.5)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn flat_rest(half: f32, height: f32) -> RestInfo {
        RestInfo {
            rotation: UnitQuaternion::identity(),
            min_z: -height / 2.0,
            max_z: height / 2.0,
            flat_top: true,
            centre: [0.0, 0.0],
            half: [half, half],
        }
    }

    #[test]
    fn stacked_objects_rest_on_a_flat_top_and_clear_the_others() {
        let mut rng = rand::SeedableRng::seed_from_u64(3);
        let mut placed = Vec::new();
        let (box_rest, cube_rest) = (flat_rest(80.0, 60.0), flat_rest(20.0, 30.0));
        assert!(try_place(
            &mut rng,
            0,
            &[box_rest],
            1.0,
            &mut placed,
            1,
            |_, _| [0.0, 0.0]
        ));
        assert!(try_stack(&mut rng, 1, &[cube_rest], &mut placed, 20));
        let top = &placed[1];
        assert!((top.world_from_object.translation.vector.z - (60.0 + 15.0)).abs() < 1e-3);
        assert!((top.top_mm - 90.0).abs() < 1e-3);
        let c = top.footprint.centre;
        assert!(
            c[0].abs() <= 40.0 + 1e-3 && c[1].abs() <= 40.0 + 1e-3,
            "{c:?}"
        );
        // Nothing to stand on: a round top is no support.
        let mut round = Vec::new();
        let ball = RestInfo {
            flat_top: false,
            ..flat_rest(30.0, 60.0)
        };
        assert!(try_place(
            &mut rng,
            0,
            &[ball],
            1.0,
            &mut round,
            1,
            |_, _| [0.0, 0.0]
        ));
        assert!(!try_stack(&mut rng, 1, &[cube_rest], &mut round, 20));
    }

    #[test]
    fn obb_overlap() {
        let a = Footprint {
            centre: [0.0, 0.0],
            half: [50.0, 10.0],
            yaw: 0.0,
        };
        let mut b = Footprint {
            centre: [0.0, 30.0],
            half: [50.0, 10.0],
            yaw: 0.0,
        };
        assert!(!a.overlaps(&b, 4.0));
        assert!(a.overlaps(&b, 12.0));
        b.yaw = std::f32::consts::FRAC_PI_2; // now a vertical bar reaching down to y = -20
        assert!(a.overlaps(&b, 0.0));
        b.centre = [70.0, 0.0];
        assert!(!a.overlaps(&b, 4.0));
    }
}
