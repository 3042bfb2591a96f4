//! [`ObjectModel`]: everything registration learns about one object, as plain serialisable data
//! (the service persists it; [`MODEL_VERSION`] guards the layout).
//!
//! Units: metres in the object frame (the engine converts to mm only at the contract boundary).

use std::sync::{Arc, OnceLock};

use serde::{Deserialize, Serialize};

use crate::engine::polish::TurnAxes;
use crate::error::{Error, Result};
use crate::geometry::colored_icp::{colour_field, ColourField};
use crate::geometry::pipeline::PreparedCloud;
use crate::geometry::symmetry::Symmetry;
use crate::math::{Iso3, Point3, Real, Vec3};

/// Layout version of [`ObjectModel`]; bump whenever a field changes meaning or type.
pub const MODEL_VERSION: u32 = 4;

/// One reference view kept for the query stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReferenceView {
    /// Pose of the object in the reference camera, metres.
    pub camera_from_object: Iso3,
    /// Unit direction from the object toward the reference camera, object frame.
    pub viewing_direction_in_object: Vec3,
    /// Roll angles (radians) of the stored crop embeddings, one per embedding.
    pub crop_rolls_rad: Vec<Real>,
    /// Unit crop embeddings, `crop_rolls_rad.len() × embedding_dim`, row-major.
    pub crop_embeddings: Vec<f32>,
    /// Keypoints of the unrolled reference crop lifted to the object frame (metres).
    pub keypoints_in_object: Vec<Point3>,
    /// Their unit descriptors, `keypoints_in_object.len() × descriptor_dim`, row-major.
    pub keypoint_descriptors: Vec<f32>,
    /// Whether this view's positive segment survived the adaptation's outlier check.
    pub positive_kept: bool,
}

/// The fused canonical cloud in the object frame, with what registration against it needs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CanonicalCloud {
    /// Fused points, object frame, metres.
    pub points_in_object: Vec<Point3>,
    /// Outward unit normals, one per point.
    pub normals_in_object: Vec<Vec3>,
    /// Mean colour of the views that saw each point.
    pub colors: Vec<[u8; 3]>,
    /// FPFH descriptors, `points × 33`, row-major (empty when not computed).
    pub fpfh: Vec<f32>,
    /// Voxel side the cloud was fused at, metres (also its point spacing).
    pub voxel_m: Real,
}

/// A registered object.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObjectModel {
    /// [`MODEL_VERSION`] at creation.
    pub version: u32,
    /// Diameter estimated from the canonical cloud, metres.
    pub diameter_m: Real,
    /// The canonical cloud.
    pub canonical: CanonicalCloud,
    /// Reference views (crops, embeddings, keypoints), in input order.
    pub references: Vec<ReferenceView>,
    /// Width of each crop embedding.
    pub embedding_dim: u32,
    /// Width of each keypoint descriptor.
    pub descriptor_dim: u32,
    /// The self-adapted segment representation (the vision module's state).
    pub adapted: crate::vision::AdaptedState,
    /// The canonical cloud's registration index, built on the first query (not serialised).
    #[serde(skip)]
    pub canonical_index: CanonicalIndexCache,
}

/// The canonical cloud made ready for registration ([`crate::engine::rpm::canonical_index`]),
/// built once per model instead of once per query, and shared by every query of the model.
///
/// It is derived data: equality ignores it, a clone starts empty (the clone's cloud may be
/// changed), and it is rebuilt when its size no longer matches the cloud.
///
/// It also holds the polish's turn axes ([`crate::engine::polish::TurnAxes::of_cloud`]), the
/// cloud's symmetry and its colour field for coloured ICP, which depend only on the canonical
/// cloud too.
#[derive(Default)]
pub struct CanonicalIndexCache(
    OnceLock<Arc<PreparedCloud>>,
    OnceLock<(usize, Option<TurnAxes>)>,
    OnceLock<(usize, Symmetry)>,
    OnceLock<Arc<ColourField>>,
);

impl Clone for CanonicalIndexCache {
    fn clone(&self) -> Self {
        Self::default()
    }
}

impl PartialEq for CanonicalIndexCache {
    fn eq(&self, _: &Self) -> bool {
        true
    }
}

impl std::fmt::Debug for CanonicalIndexCache {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let built = self.0.get().map(|p| p.cloud.len());
        f.debug_struct("CanonicalIndexCache")
            .field("points", &built)
            .finish()
    }
}

/// Where a model's bytes go, for the size report.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct ModelSize {
    /// Canonical cloud: points, normals, colours, FPFH.
    pub canonical_bytes: usize,
    /// Crop embeddings of all references.
    pub embedding_bytes: usize,
    /// Keypoints and descriptors of all references.
    pub keypoint_bytes: usize,
    /// The adapted representation (approximate: its JSON length).
    pub adapted_bytes: usize,
    /// Everything together.
    pub total_bytes: usize,
}

impl ObjectModel {
    /// Heap bytes held, by part (what the memory-per-object goal is measured on).
    pub fn size(&self) -> ModelSize {
        let c = &self.canonical;
        let canonical_bytes = c.points_in_object.len() * std::mem::size_of::<Point3>()
            + c.normals_in_object.len() * std::mem::size_of::<Vec3>()
            + c.colors.len() * 3
            + c.fpfh.len() * 4;
        let embedding_bytes = self
            .references
            .iter()
            .map(|r| r.crop_embeddings.len() * 4 + r.crop_rolls_rad.len() * 4)
            .sum();
        let keypoint_bytes = self
            .references
            .iter()
            .map(|r| {
                r.keypoints_in_object.len() * std::mem::size_of::<Point3>()
                    + r.keypoint_descriptors.len() * 4
            })
            .sum();
        let adapted_bytes = serde_json::to_string(&self.adapted)
            .map(|s| s.len())
            .unwrap_or(0);
        ModelSize {
            canonical_bytes,
            embedding_bytes,
            keypoint_bytes,
            adapted_bytes,
            total_bytes: canonical_bytes + embedding_bytes + keypoint_bytes + adapted_bytes,
        }
    }

    /// Heap bytes held in total.
    pub fn size_bytes(&self) -> usize {
        self.size().total_bytes
    }

    /// Checks the invariants the query stage indexes by, so a corrupt or foreign model is an
    /// error rather than a panic.
    pub fn validate(&self) -> Result<()> {
        if self.version != MODEL_VERSION {
            return Err(Error::FailedPrecondition(format!(
                "object model version {} is not the supported {MODEL_VERSION}",
                self.version
            )));
        }
        let c = &self.canonical;
        let n = c.points_in_object.len();
        if n < 3 {
            return Err(Error::invalid("model.canonical", "fewer than 3 points"));
        }
        if c.normals_in_object.len() != n || c.colors.len() != n {
            return Err(Error::invalid(
                "model.canonical",
                "normals and colours must have one entry per point",
            ));
        }
        if !c.fpfh.is_empty() && c.fpfh.len() != n * 33 {
            return Err(Error::invalid(
                "model.canonical.fpfh",
                "must be points × 33",
            ));
        }
        if !(self.diameter_m.is_finite() && self.diameter_m > 0.0) {
            return Err(Error::invalid("model.diameter_m", "must be finite and > 0"));
        }
        let (e, d) = (self.embedding_dim as usize, self.descriptor_dim as usize);
        for (i, r) in self.references.iter().enumerate() {
            if r.crop_embeddings.len() != r.crop_rolls_rad.len() * e {
                return Err(Error::invalid(
                    format!("model.references[{i}].crop_embeddings"),
                    "must be rolls × embedding_dim",
                ));
            }
            if r.keypoint_descriptors.len() != r.keypoints_in_object.len() * d {
                return Err(Error::invalid(
                    format!("model.references[{i}].keypoint_descriptors"),
                    "must be keypoints × descriptor_dim",
                ));
            }
        }
        Ok(())
    }

    /// The canonical cloud's registration index (points, normals, colours, kd-tree, FPFH),
    /// built on the first call and then shared: queries no longer rebuild the kd-tree.
    pub fn canonical_index(&self) -> Result<Arc<PreparedCloud>> {
        let n = self.canonical.points_in_object.len();
        if let Some(index) = self.canonical_index.0.get().filter(|p| p.cloud.len() == n) {
            return Ok(Arc::clone(index));
        }
        let index = Arc::new(crate::engine::rpm::canonical_index(&self.canonical)?);
        // A racing query may have set it first; both built the same index from the same cloud.
        if self.canonical_index.0.set(Arc::clone(&index)).is_err() {
            tracing::trace!("canonical index built concurrently");
        }
        Ok(index)
    }

    /// The canonical cloud's colour field ([`colour_field`]) for coloured ICP, built on the
    /// first call and then shared, like [`Self::canonical_index`].
    pub fn colour_field(&self) -> Result<Arc<ColourField>> {
        let n = self.canonical.points_in_object.len();
        if let Some(field) = self.canonical_index.3.get().filter(|f| f.values.len() == n) {
            return Ok(Arc::clone(field));
        }
        let index = self.canonical_index()?;
        let c = &self.canonical;
        let field = Arc::new(colour_field(
            &c.points_in_object,
            &c.normals_in_object,
            &c.colors,
            &index.tree,
        )?);
        if self.canonical_index.3.set(Arc::clone(&field)).is_err() {
            tracing::trace!("colour field built concurrently");
        }
        Ok(field)
    }

    /// How the object looks the same when turned ([`crate::geometry::symmetry::detect`] on the
    /// canonical cloud): registration reports it and the polish samples finer where only the
    /// print fixes the rotation. Computed on the first call, like [`Self::turn_axes`].
    pub fn symmetry(&self) -> Symmetry {
        let c = &self.canonical;
        let n = c.points_in_object.len();
        let compute = || {
            crate::geometry::symmetry::detect(
                &c.points_in_object,
                &c.normals_in_object,
                Some(&c.colors),
                c.voxel_m,
            )
        };
        match self.canonical_index.2.get() {
            Some((m, symmetry)) if *m == n => *symmetry,
            Some(_) => compute(),
            None => self.canonical_index.2.get_or_init(|| (n, compute())).1,
        }
    }

    /// The polish's turn axes of the canonical cloud (`None` when it has too few points),
    /// computed on the first call and then reused: they depend only on the cloud.
    pub fn turn_axes(&self) -> Option<TurnAxes> {
        let c = &self.canonical;
        let n = c.points_in_object.len();
        let compute = || {
            let normals = (c.normals_in_object.len() == n).then_some(&c.normals_in_object[..]);
            TurnAxes::of_cloud(&c.points_in_object, normals)
        };
        match self.canonical_index.1.get() {
            Some((m, axes)) if *m == n => *axes,
            Some(_) => compute(),
            None => self.canonical_index.1.get_or_init(|| (n, compute())).1,
        }
    }

    /// Embedding `k` of reference `r`.
    pub fn embedding(&self, r: usize, k: usize) -> &[f32] {
        let e = self.embedding_dim as usize;
        &self.references[r].crop_embeddings[k * e..(k + 1) * e]
    }

    /// Descriptor of keypoint `k` of reference `r`.
    pub fn descriptor(&self, r: usize, k: usize) -> &[f32] {
        let d = self.descriptor_dim as usize;
        &self.references[r].keypoint_descriptors[k * d..(k + 1) * d]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::testutil::{canonical, frozen_state};

    fn model() -> ObjectModel {
        let voxel = crate::engine::rpm::registration_voxel_m(0.15);
        ObjectModel {
            version: MODEL_VERSION,
            diameter_m: 0.15,
            canonical: canonical(voxel),
            references: Vec::new(),
            embedding_dim: 2,
            descriptor_dim: 1,
            adapted: frozen_state(),
            canonical_index: CanonicalIndexCache::default(),
        }
    }

    #[test]
    fn canonical_index_is_built_once_and_never_goes_stale() {
        let m = model();
        let a = m.canonical_index().unwrap();
        let b = m.canonical_index().unwrap();
        assert!(Arc::ptr_eq(&a, &b), "the second query must reuse the index");
        let (f, g) = (m.colour_field().unwrap(), m.colour_field().unwrap());
        assert!(Arc::ptr_eq(&f, &g), "the colour field is built once");
        assert_eq!(f.values.len(), m.canonical.points_in_object.len());
        assert_eq!(a.cloud.len(), m.canonical.points_in_object.len());
        assert_eq!(a.features.len(), a.cloud.len());
        // A clone is equal but starts without an index, so changing its cloud is safe.
        let mut c = m.clone();
        assert_eq!(c, m);
        c.canonical.points_in_object.truncate(100);
        c.canonical.normals_in_object.truncate(100);
        c.canonical.colors.truncate(100);
        c.canonical.fpfh.truncate(100 * 33);
        assert_eq!(c.canonical_index().unwrap().cloud.len(), 100);
        // The turn axes are computed once and follow a changed cloud.
        assert_eq!(m.turn_axes(), m.turn_axes());
        assert!(m.canonical_index.1.get().is_some());
        let axes = TurnAxes::of_cloud(
            &m.canonical.points_in_object,
            Some(&m.canonical.normals_in_object),
        );
        assert_eq!(m.turn_axes(), axes);
        let _ = c.turn_axes();
        c.canonical.points_in_object.truncate(50);
        c.canonical.normals_in_object.truncate(50);
        c.canonical.colors.truncate(50);
        c.canonical.fpfh.truncate(50 * 33);
        let small = TurnAxes::of_cloud(
            &c.canonical.points_in_object,
            Some(&c.canonical.normals_in_object),
        );
        assert_eq!(c.turn_axes(), small);
        // So is the symmetry.
        assert_eq!(m.symmetry(), m.symmetry());
        assert!(m.canonical_index.2.get().is_some());
        let _ = c.symmetry();
        c.canonical.points_in_object.truncate(40);
        c.canonical.normals_in_object.truncate(40);
        c.canonical.colors.truncate(40);
        c.canonical.fpfh.truncate(40 * 33);
        let fresh = crate::geometry::symmetry::detect(
            &c.canonical.points_in_object,
            &c.canonical.normals_in_object,
            Some(&c.canonical.colors),
            c.canonical.voxel_m,
        );
        assert_eq!(c.symmetry(), fresh);
        // The serialised model does not carry the index.
        let json = serde_json::to_string(&m).unwrap();
        let back: ObjectModel = serde_json::from_str(&json).unwrap();
        assert_eq!(back, m);
        assert!(back.canonical_index.0.get().is_none());
    }
}
