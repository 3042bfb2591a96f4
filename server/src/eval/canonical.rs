//! How clean a registered model's canonical cloud is against the true model: the error of its
//! diameter d̂ and the share of its points off the true surface. Neighbouring segments fused
//! into the cloud show as both, and d̂ scales every threshold after registration.

use rayon::prelude::*;

use crate::dataset::{Dataset, ModelMesh};
use crate::error::{Error, Result};
use crate::geometry::kdtree::KdTree;
use crate::math::Point3;
use crate::units::mm_from_m;

/// A canonical point farther than this from the true surface (mm) counts as off the surface.
pub const OFF_SURFACE_MM: f32 = 5.0;

/// Longest spacing of the surface samples along a triangle's edges (mm): no surface point is
/// farther than spacing / √3 from a sample, well inside [`OFF_SURFACE_MM`].
const SURFACE_SAMPLE_MM: f32 = 1.0;

/// The canonical cloud of one registered object against its true model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FusionCheck {
    /// True diameter (models_info.json), mm.
    pub true_diameter_mm: f32,
    /// (d̂ − d) / d, percent.
    pub diameter_error_pct: f32,
    /// Share (0..=1) of canonical points farther than [`OFF_SURFACE_MM`] from the true surface.
    pub off_surface_share: f32,
}

impl FusionCheck {
    /// Compares d̂ (`diameter_mm`) and the canonical points (object frame, mm) with the truth.
    pub fn new(
        diameter_mm: f32,
        true_diameter_mm: f32,
        canonical_mm: &[Point3],
        surface: &MeshSurface,
    ) -> Self {
        Self {
            true_diameter_mm,
            diameter_error_pct: 100.0 * (diameter_mm - true_diameter_mm) / true_diameter_mm,
            off_surface_share: surface.share_farther_than(canonical_mm, OFF_SURFACE_MM),
        }
    }
}

/// Checks object `obj_id`'s registered model against `ds`'s models (models_info.json and the
/// mesh): d̂ in mm, canonical points in the object frame in metres.
pub fn check_against_dataset(
    ds: &Dataset,
    obj_id: u32,
    diameter_mm: f32,
    canonical_in_object: &[Point3],
) -> Result<FusionCheck> {
    let true_diameter_mm = ds.model_info(obj_id)?.diameter_mm as f32;
    let surface = MeshSurface::new(&ds.load_model(obj_id)?)?;
    let canonical_mm: Vec<Point3> = canonical_in_object
        .iter()
        .map(|p| p.map(mm_from_m))
        .collect();
    Ok(FusionCheck::new(
        diameter_mm,
        true_diameter_mm,
        &canonical_mm,
        &surface,
    ))
}

/// A model mesh's surface, densely sampled and indexed, for distances to it.
pub struct MeshSurface {
    tree: KdTree,
}

impl MeshSurface {
    /// Samples every triangle of `mesh` (vertices in mm); a mesh without faces is its vertices.
    pub fn new(mesh: &ModelMesh) -> Result<Self> {
        let mut samples = mesh.vertices_mm.clone();
        for f in &mesh.faces {
            let [a, b, c] = f.map(|i| mesh.vertices_mm[i as usize]);
            sample_triangle(a, b, c, SURFACE_SAMPLE_MM, &mut samples);
        }
        if samples.is_empty() {
            return Err(Error::invalid("mesh", "no vertices"));
        }
        Ok(Self {
            tree: KdTree::new(&samples)?,
        })
    }

    /// Distance (mm) from `p` (mm) to the nearest surface sample.
    pub fn distance_mm(&self, p: &Point3) -> f32 {
        self.tree.nearest(p).1.sqrt()
    }

    /// Share (0..=1) of `points_mm` farther than `limit_mm` from the surface; 0 for no points.
    pub fn share_farther_than(&self, points_mm: &[Point3], limit_mm: f32) -> f32 {
        if points_mm.is_empty() {
            return 0.0;
        }
        let far = points_mm
            .par_iter()
            .filter(|p| self.distance_mm(p) > limit_mm)
            .count();
        far as f32 / points_mm.len() as f32
    }
}

/// Appends the points of a barycentric grid over triangle abc whose steps along each edge are
/// at most `spacing` long (the corners excepted: they are vertices already).
fn sample_triangle(a: Point3, b: Point3, c: Point3, spacing: f32, out: &mut Vec<Point3>) {
    let longest = (b - a).norm().max((c - b).norm()).max((a - c).norm());
    let n = (longest / spacing).ceil() as usize;
    if n <= 1 || !longest.is_finite() {
        return;
    }
    let step = 1.0 / n as f32;
    for i in 0..=n {
        for j in 0..=n - i {
            let (u, v) = (i as f32 * step, j as f32 * step);
            out.push(a + (b - a) * u + (c - a) * v);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 100 mm square in the z = 0 plane, two triangles.
    fn square_mm() -> ModelMesh {
        ModelMesh {
            vertices_mm: vec![
                Point3::new(0.0, 0.0, 0.0),
                Point3::new(100.0, 0.0, 0.0),
                Point3::new(100.0, 100.0, 0.0),
                Point3::new(0.0, 100.0, 0.0),
            ],
            faces: vec![[0, 1, 2], [0, 2, 3]],
            colors: None,
            normals: None,
            uvs: None,
        }
    }

    #[test]
    fn distance_to_mesh_is_distance_to_its_faces_not_its_vertices() {
        let surface = MeshSurface::new(&square_mm()).unwrap();
        // The square's middle is 70 mm from every vertex but on the surface.
        assert!(surface.distance_mm(&Point3::new(50.0, 50.0, 0.0)) < 0.6);
        let above = surface.distance_mm(&Point3::new(37.3, 61.9, 3.0));
        assert!((above - 3.0).abs() < 0.1, "{above}");
    }

    #[test]
    fn off_surface_share_counts_points_beyond_the_limit() {
        let surface = MeshSurface::new(&square_mm()).unwrap();
        let points = [
            Point3::new(10.0, 20.0, 1.0),
            Point3::new(60.0, 30.0, -4.0),
            Point3::new(50.0, 50.0, 7.0),
            Point3::new(150.0, 50.0, 0.0),
        ];
        let share = surface.share_farther_than(&points, OFF_SURFACE_MM);
        assert!((share - 0.5).abs() < 1e-6, "{share}");
        assert_eq!(surface.share_farther_than(&[], OFF_SURFACE_MM), 0.0);
    }

    #[test]
    fn fusion_check_reports_the_diameter_error_in_percent() {
        let surface = MeshSurface::new(&square_mm()).unwrap();
        let check = FusionCheck::new(150.0, 100.0, &[Point3::new(1.0, 1.0, 0.0)], &surface);
        assert!((check.diameter_error_pct - 50.0).abs() < 1e-4);
        assert_eq!(check.off_surface_share, 0.0);
    }
}
