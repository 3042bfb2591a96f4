//! Wrist-camera-like viewpoints: look-at poses on a sphere around a point of the table
//! (world z up, table at z = 0, mm) and intrinsics like a consumer RGB-D camera.

use nalgebra::{Matrix3, Rotation3, UnitQuaternion};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::math::{Intrinsics, Iso3, Point3, Real, Vec3};

/// Image width of generated frames.
pub const WIDTH: u32 = 640;
/// Image height of generated frames.
pub const HEIGHT: u32 = 480;

/// Where a view looks from, relative to the point it looks at.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Viewpoint {
    /// Azimuth about world z, radians.
    pub azimuth: f32,
    /// Elevation above the table plane, radians.
    pub elevation: f32,
    /// Distance from the look-at point, mm.
    pub distance_mm: f32,
    /// Roll about the optical axis, radians.
    pub roll: f32,
}

/// Intrinsics of one generated dataset: fx ≈ fy in 570–620 px, principal point near the centre.
pub fn sample_intrinsics(rng: &mut ChaCha8Rng) -> Intrinsics {
    let fx: f64 = rng.gen_range(570.0..620.0);
    Intrinsics {
        fx,
        fy: fx * rng.gen_range(0.997..1.003),
        cx: WIDTH as f64 / 2.0 + rng.gen_range(-4.0..4.0),
        cy: HEIGHT as f64 / 2.0 + rng.gen_range(-4.0..4.0),
    }
}

/// Camera pose (camera_from_world; camera x right, y down, z forward) looking from `eye` at
/// `target` with world z up in the image, then rolled by `roll` about the optical axis.
pub fn look_at(eye: Point3, target: Point3, roll: f32) -> Iso3 {
    let z = (target - eye).normalize();
    let up = if z.cross(&Vec3::z()).norm() < 1e-4 {
        Vec3::y()
    } else {
        Vec3::z()
    };
    let x = z.cross(&up).normalize(); // right
    let y = z.cross(&x); // down
    let world_from_camera_r = Matrix3::from_columns(&[x, y, z]);
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(
        world_from_camera_r,
    )) * UnitQuaternion::from_axis_angle(&Vec3::z_axis(), roll);
    let world_from_camera = Iso3::from_parts(eye.coords.into(), rot);
    world_from_camera.inverse()
}

impl Viewpoint {
    /// The camera pose of this viewpoint around `target`.
    pub fn camera_from_world(&self, target: Point3) -> Iso3 {
        let (ca, sa) = (self.azimuth.cos(), self.azimuth.sin());
        let (ce, se) = (self.elevation.cos(), self.elevation.sin());
        let dir = Vec3::new(ce * ca, ce * sa, se);
        look_at(target + dir * self.distance_mm, target, self.roll)
    }
}

/// `n` viewpoints spread all around (azimuth stratified over 360°, elevation stratified
/// in 20–70°, shuffled pairing), at `distance_mm` ranges like a robot's reference sweep.
pub fn spread_viewpoints(
    rng: &mut ChaCha8Rng,
    n: usize,
    distance_mm: (f32, f32),
) -> Vec<Viewpoint> {
    let offset: f32 = rng.gen_range(0.0..1.0);
    let mut elev_slots: Vec<usize> = (0..n).collect();
    // Fisher–Yates with our RNG, so elevation is not tied to azimuth order.
    for i in (1..n).rev() {
        let j = rng.gen_range(0..=i);
        elev_slots.swap(i, j);
    }
    (0..n)
        .map(|i| {
            let az = (i as f32 + offset) / n as f32 * std::f32::consts::TAU;
            let e = (elev_slots[i] as f32 + rng.gen_range(0.0..1.0)) / n as f32;
            Viewpoint {
                azimuth: az + rng.gen_range(-0.1..0.1),
                elevation: (20.0 + 50.0 * e).to_radians(),
                distance_mm: rng.gen_range(distance_mm.0..distance_mm.1),
                roll: rng.gen_range(-0.15..0.15),
            }
        })
        .collect()
}

/// One random viewpoint: elevation 20–70°, distance 0.4–1.2 m (biased to the near half).
pub fn random_viewpoint(rng: &mut ChaCha8Rng) -> Viewpoint {
    let u: f32 = rng.gen_range(0.0..1.0);
    Viewpoint {
        azimuth: rng.gen_range(0.0..std::f32::consts::TAU),
        elevation: rng.gen_range(20.0f32..70.0).to_radians(),
        distance_mm: 400.0 + 800.0 * u * u,
        roll: rng.gen_range(-0.2..0.2),
    }
}

/// Largest camera travel between consecutive frames of a sweep (azimuth part), mm.
const SWEEP_STEP_MAX_MM: f32 = 18.0;

/// `n` poses (camera_from_world) of a 30 Hz camera on a slowly moving arm, for test sequences:
/// from `start` around `aim`, the azimuth advancing 1–2.2° a frame in one direction (at most
/// [`SWEEP_STEP_MAX_MM`] of travel), while elevation (±3°), distance (±3 %), roll (±1.5°) and
/// the look-at point (±10 mm) drift on slow waves of 40–90 frames that start at zero.
pub fn sweep_cameras(rng: &mut ChaCha8Rng, start: Viewpoint, aim: Point3, n: usize) -> Vec<Iso3> {
    let radius_mm = start.distance_mm * start.elevation.cos();
    let step = rng
        .gen_range(1.0f32..2.2)
        .to_radians()
        .min(SWEEP_STEP_MAX_MM / radius_mm);
    let step = if rng.gen_bool(0.5) { step } else { -step };
    let roll = rng.gen_range(-0.1f32..0.1);
    let mut wave = |amplitude: f32| {
        let period = rng.gen_range(40.0f32..90.0);
        let phase = rng.gen_range(0.0..std::f32::consts::TAU);
        move |i: f32| amplitude * ((std::f32::consts::TAU * i / period + phase).sin() - phase.sin())
    };
    let elevation = wave(3f32.to_radians());
    let distance = wave(0.03);
    let roll_wave = wave(1.5f32.to_radians());
    let (aim_x, aim_y) = (wave(10.0), wave(10.0));
    (0..n)
        .map(|i| {
            let f = i as f32;
            let vp = Viewpoint {
                azimuth: start.azimuth + step * f,
                elevation: start.elevation + elevation(f),
                distance_mm: start.distance_mm * (1.0 + distance(f)),
                roll: roll + roll_wave(f),
            };
            vp.camera_from_world(aim + Vec3::new(aim_x(f), aim_y(f), 0.0))
        })
        .collect()
}

/// Where `camera_from_world` stands as seen from `target` (roll 0): the start of a sweep that
/// continues from a given camera.
pub fn viewpoint_of(camera_from_world: &Iso3, target: Point3) -> Viewpoint {
    let d = eye_in_world(camera_from_world) - target;
    Viewpoint {
        azimuth: d.y.atan2(d.x),
        elevation: (d.z / d.norm()).asin(),
        distance_mm: d.norm(),
        roll: 0.0,
    }
}

/// The camera's position in the world.
pub fn eye_in_world(camera_from_world: &Iso3) -> Point3 {
    camera_from_world.inverse() * Point3::origin()
}

/// Elevation (radians) of the camera above the table as seen from `target`.
pub fn elevation_of(camera_from_world: &Iso3, target: Point3) -> Real {
    let d = eye_in_world(camera_from_world) - target;
    (d.z / d.norm()).asin()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn look_at_puts_target_on_the_optical_axis_with_up_up() {
        let eye = Point3::new(500.0, 200.0, 400.0);
        let target = Point3::new(10.0, -20.0, 30.0);
        let c = look_at(eye, target, 0.0);
        let t = c * target;
        assert!(t.x.abs() < 1e-3 && t.y.abs() < 1e-3 && t.z > 0.0);
        // A point above the target appears higher in the image (smaller y).
        let above = c * (target + Vec3::z() * 100.0);
        assert!(above.y < 0.0);
        assert!((c.rotation.to_rotation_matrix().matrix().determinant() - 1.0).abs() < 1e-5);
    }

    #[test]
    fn spread_views_cover_the_circle_and_elevation_band() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let v = spread_viewpoints(&mut rng, 20, (450.0, 700.0));
        let mut quadrant = [0; 4];
        for p in &v {
            let e = p.elevation.to_degrees();
            assert!((20.0..=70.0).contains(&e));
            quadrant[((p.azimuth.rem_euclid(std::f32::consts::TAU)) / std::f32::consts::FRAC_PI_2)
                as usize
                % 4] += 1;
            let c = p.camera_from_world(Point3::origin());
            assert!((elevation_of(&c, Point3::origin()) - p.elevation).abs() < 1e-3);
        }
        assert!(quadrant.iter().all(|&q| q >= 4), "{quadrant:?}");
    }
}
