//! Choosing which posed frames become references: a seeded random draw (the paper's 20-reference
//! protocol) or farthest-point sampling of viewing directions (its 64-reference protocol).

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::math::{Iso3, Vec3};

/// How references are drawn from the candidate frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum RefSelect {
    /// A seeded uniform draw without replacement.
    Random,
    /// Farthest-point sampling of the viewing directions (spread over the view sphere).
    Fps,
}

impl std::str::FromStr for RefSelect {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "random" => Ok(Self::Random),
            "fps" => Ok(Self::Fps),
            other => Err(Error::invalid(
                "ref_select",
                format!("unknown `{other}`, expected random or fps"),
            )),
        }
    }
}

/// Unit direction from the object centre toward the camera, in the object frame: where on the
/// view sphere this frame was taken from.
pub fn viewing_direction_in_object(camera_from_object: &Iso3) -> Vec3 {
    let camera_in_object = camera_from_object.inverse().translation.vector;
    let n = camera_in_object.norm();
    if n > 0.0 {
        camera_in_object / n
    } else {
        Vec3::z()
    }
}

/// Indices (ascending) of `count` frames among `poses`; all of them when `count >= poses.len()`.
pub fn select_references(
    poses: &[Iso3],
    count: usize,
    how: RefSelect,
    seed: u64,
) -> Result<Vec<usize>> {
    if count == 0 {
        return Err(Error::invalid("refs", "must be at least 1"));
    }
    if poses.is_empty() {
        return Err(Error::invalid("refs", "no candidate reference frames"));
    }
    if count >= poses.len() {
        return Ok((0..poses.len()).collect());
    }
    let mut picked = match how {
        RefSelect::Random => {
            let mut idx: Vec<usize> = (0..poses.len()).collect();
            idx.shuffle(&mut ChaCha8Rng::seed_from_u64(seed));
            idx.truncate(count);
            idx
        }
        RefSelect::Fps => farthest_directions(poses, count, seed),
    };
    picked.sort_unstable();
    Ok(picked)
}

/// Greedy farthest-point sampling on the view sphere (angular distance), from a seeded start.
fn farthest_directions(poses: &[Iso3], count: usize, seed: u64) -> Vec<usize> {
    let dirs: Vec<Vec3> = poses.iter().map(viewing_direction_in_object).collect();
    let start = (seed as usize) % dirs.len();
    let mut picked = vec![start];
    // Cosine to the nearest picked direction (the largest cosine); lower is farther.
    let mut nearest_cos: Vec<f32> = dirs.iter().map(|d| d.dot(&dirs[start])).collect();
    nearest_cos[start] = f32::INFINITY;
    while picked.len() < count {
        let (next, _) = nearest_cos
            .iter()
            .enumerate()
            .min_by(|a, b| a.1.total_cmp(b.1).then(a.0.cmp(&b.0)))
            .expect("non-empty");
        picked.push(next);
        for (i, d) in dirs.iter().enumerate() {
            if nearest_cos[i].is_finite() {
                nearest_cos[i] = nearest_cos[i].max(d.dot(&dirs[next]));
            }
        }
        nearest_cos[next] = f32::INFINITY;
    }
    picked
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::Point3;

    /// A camera at `eye` (object frame) looking at the origin.
    fn pose_from_eye(eye: Vec3) -> Iso3 {
        let up = if eye.normalize().z.abs() > 0.9 {
            Vec3::y()
        } else {
            Vec3::z()
        };
        let object_from_camera = Iso3::face_towards(&Point3::from(eye), &Point3::origin(), &up);
        object_from_camera.inverse()
    }

    #[test]
    fn viewing_direction_points_at_the_camera() {
        let eye = Vec3::new(0.3, -0.4, 0.0);
        let d = viewing_direction_in_object(&pose_from_eye(eye));
        assert!((d - eye.normalize()).norm() < 1e-5, "{d:?}");
    }

    #[test]
    fn fps_spreads_over_the_sphere_and_random_is_seeded() {
        // 40 views bunched near +x and 4 far from them: FPS with 5 must take all 4 far ones.
        let mut poses: Vec<Iso3> = (0..40)
            .map(|i| {
                let a = i as f32 * 0.01;
                pose_from_eye(Vec3::new(1.0, a, 0.5 * a))
            })
            .collect();
        for eye in [-Vec3::x(), Vec3::y(), -Vec3::y(), Vec3::z()] {
            poses.push(pose_from_eye(eye * 0.5));
        }
        let fps = select_references(&poses, 5, RefSelect::Fps, 0).unwrap();
        for far in 40..44 {
            assert!(fps.contains(&far), "{fps:?}");
        }
        let r1 = select_references(&poses, 5, RefSelect::Random, 3).unwrap();
        let r2 = select_references(&poses, 5, RefSelect::Random, 3).unwrap();
        let r3 = select_references(&poses, 5, RefSelect::Random, 4).unwrap();
        assert_eq!(r1, r2);
        assert_ne!(r1, r3);
        assert_eq!(r1.len(), 5);
        assert_eq!(
            select_references(&poses, 100, RefSelect::Fps, 0)
                .unwrap()
                .len(),
            44
        );
        assert!(select_references(&poses, 0, RefSelect::Fps, 0).is_err());
        assert!(select_references(&[], 3, RefSelect::Random, 0).is_err());
        assert!("fps".parse::<RefSelect>().is_ok());
        assert!("best".parse::<RefSelect>().is_err());
    }
}
