//! Pose error metrics: ADD, ADD-S (closest-point, through a k-d tree), rotation and translation
//! error. Model points and translations are in mm.

use kiddo::{ImmutableKdTree, SquaredEuclidean};

use crate::math::{Iso3, Point3};

/// ADD: mean distance between model points moved by the true and by the estimated pose (mm).
pub fn add_mm(points_in_object: &[Point3], gt: &Iso3, est: &Iso3) -> f64 {
    if points_in_object.is_empty() {
        return f64::INFINITY;
    }
    let sum: f64 = points_in_object
        .iter()
        .map(|p| ((gt * p) - (est * p)).norm() as f64)
        .sum();
    sum / points_in_object.len() as f64
}

/// Model points posed by the ground truth in a k-d tree, for ADD-S against many estimates.
pub struct PosedModelTree {
    tree: ImmutableKdTree<f32, 3>,
}

impl PosedModelTree {
    /// Builds the tree of `gt * p` for every model point (at least one point).
    pub fn new(points_in_object: &[Point3], gt: &Iso3) -> Option<Self> {
        if points_in_object.is_empty() {
            return None;
        }
        let pts: Vec<[f32; 3]> = points_in_object
            .iter()
            .map(|p| {
                let q = gt * p;
                [q.x, q.y, q.z]
            })
            .collect();
        ImmutableKdTree::new_from_slice(&pts)
            .ok()
            .map(|tree| Self { tree })
    }

    /// ADD-S: mean distance from each estimated-pose model point to the closest ground-truth
    /// posed model point (mm). Symmetric objects are scored without their ambiguity.
    pub fn adds_mm(&self, points_in_object: &[Point3], est: &Iso3) -> f64 {
        if points_in_object.is_empty() {
            return f64::INFINITY;
        }
        let sum: f64 = points_in_object
            .iter()
            .map(|p| {
                let q = est * p;
                let nn = self
                    .tree
                    .query(&[q.x, q.y, q.z])
                    .nearest_one::<SquaredEuclidean<f32>>()
                    .execute();
                (nn.distance as f64).sqrt()
            })
            .sum();
        sum / points_in_object.len() as f64
    }
}

/// ADD-S without a prebuilt tree.
pub fn adds_mm(points_in_object: &[Point3], gt: &Iso3, est: &Iso3) -> f64 {
    match PosedModelTree::new(points_in_object, gt) {
        Some(t) => t.adds_mm(points_in_object, est),
        None => f64::INFINITY,
    }
}

/// Angle of the rotation taking the estimated orientation to the true one, degrees.
pub fn rotation_error_deg(gt: &Iso3, est: &Iso3) -> f64 {
    gt.rotation.angle_to(&est.rotation).to_degrees() as f64
}

/// Distance between the true and estimated translations (mm).
pub fn translation_error_mm(gt: &Iso3, est: &Iso3) -> f64 {
    (gt.translation.vector - est.translation.vector).norm() as f64
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::Vec3;

    fn cube_corners(h: f32) -> Vec<Point3> {
        let mut v = Vec::new();
        for x in [-h, h] {
            for y in [-h, h] {
                for z in [-h, h] {
                    v.push(Point3::new(x, y, z));
                }
            }
        }
        v
    }

    #[test]
    fn identical_poses_have_zero_error() {
        let pts = cube_corners(50.0);
        let g = Iso3::new(Vec3::new(10.0, -5.0, 700.0), Vec3::new(0.2, 0.4, -1.0));
        assert!(add_mm(&pts, &g, &g) < 1e-4);
        assert!(adds_mm(&pts, &g, &g) < 1e-4);
        assert!(rotation_error_deg(&g, &g) < 1e-3);
        assert!(translation_error_mm(&g, &g) < 1e-6);
    }

    #[test]
    fn known_perturbations_match_hand_computation() {
        let pts = cube_corners(50.0);
        let g = Iso3::new(Vec3::new(0.0, 0.0, 600.0), Vec3::zeros());
        // A pure 12 mm shift: every point moves 12 mm.
        let shifted = Iso3::new(Vec3::new(12.0, 0.0, 600.0), Vec3::zeros());
        assert!((add_mm(&pts, &g, &shifted) - 12.0).abs() < 1e-4);
        assert!((translation_error_mm(&g, &shifted) - 12.0).abs() < 1e-5);
        // 90° about z: each corner (±50, ±50, ±50) moves by |R p − p| = √2 · 50√2 = 100 mm
        // (its xy radius is 50√2 and a 90° turn moves it by √2 times that).
        let turned = Iso3::new(
            Vec3::new(0.0, 0.0, 600.0),
            Vec3::new(0.0, 0.0, std::f32::consts::FRAC_PI_2),
        );
        assert!((add_mm(&pts, &g, &turned) - 100.0).abs() < 1e-3);
        assert!((rotation_error_deg(&g, &turned) - 90.0).abs() < 1e-3);
        // The cube's corners map onto themselves under 90° about z: ADD-S is 0.
        assert!(adds_mm(&pts, &g, &turned) < 1e-3);
        // A 30 mm shift along x for ADD-S: the four x = +50 corners become x = 80 (nearest
        // original corner 30 mm away), the four x = −50 corners become x = −20 (nearest: the
        // x = −50 corner 30 mm away, vs 70 mm to x = +50): mean 30 mm.
        let s30 = Iso3::new(Vec3::new(30.0, 0.0, 600.0), Vec3::zeros());
        assert!((adds_mm(&pts, &g, &s30) - 30.0).abs() < 1e-3);
        // 70 mm shift: the x = −50 corners land on x = 20, now 30 mm from x = +50: mean
        // (4·70 + 4·30) / 8 = 50 mm, while ADD says 70.
        let s70 = Iso3::new(Vec3::new(70.0, 0.0, 600.0), Vec3::zeros());
        assert!((adds_mm(&pts, &g, &s70) - 50.0).abs() < 1e-3);
        assert!((add_mm(&pts, &g, &s70) - 70.0).abs() < 1e-3);
    }
}
