//! Query-time use and persistence of an [`AdaptedState`].

use super::{standardise, AdaptedState, Representation, STATE_VERSION};
use crate::error::{Error, Result};
use crate::vision::features::{FeatureGrid, SegmentCells};
use nalgebra::{DMatrix, DVector};

impl AdaptedState {
    /// Normalised representations of the given segments of one frame.
    pub fn represent(
        &self,
        grid: &FeatureGrid,
        segments: &[SegmentCells],
    ) -> Result<Vec<Vec<f32>>> {
        if grid.dim != self.feature_dim {
            return Err(Error::invalid(
                "features",
                format!(
                    "have {} channels, the adapted state expects {}",
                    grid.dim, self.feature_dim
                ),
            ));
        }
        if self.version != STATE_VERSION {
            return Err(Error::FailedPrecondition(format!(
                "adapted state version {} is not the supported {STATE_VERSION}",
                self.version
            )));
        }
        // Only the cells some segment covers go through the head.
        let mut used = vec![u32::MAX; grid.cells()];
        let mut order = Vec::new();
        for s in segments {
            for &(c, _) in &s.cells {
                if used[c as usize] == u32::MAX {
                    used[c as usize] = order.len() as u32;
                    order.push(c);
                }
            }
        }
        let mut x = DMatrix::zeros(grid.dim, order.len());
        for (k, &c) in order.iter().enumerate() {
            x.column_mut(k).copy_from_slice(grid.descriptor(c as usize));
        }
        let y = match &self.representation {
            Representation::Frozen { mean, inv_std } => {
                standardise(&mut x, mean, inv_std);
                x
            }
            Representation::Head(h) => h.forward(&x),
        };
        Ok(segments
            .iter()
            .map(|s| {
                let mut m = DVector::<f32>::zeros(y.nrows());
                for &(c, w) in &s.cells {
                    m.axpy(w, &y.column(used[c as usize] as usize), 1.0);
                }
                let n = m.norm().max(1e-12);
                (m / n).iter().copied().collect()
            })
            .collect())
    }

    /// Similarity of a normalised representation to the object: cos(r*) blended with its
    /// nearest prototypes as `prototype_mix` says (before any size penalty).
    pub fn similarity(&self, rep: &[f32]) -> f32 {
        let dot = |v: &[f32]| rep.iter().zip(v).map(|(a, b)| a * b).sum::<f32>();
        let cos_target = dot(&self.target);
        if self.prototype_mix.weight <= 0.0 {
            return cos_target;
        }
        let mut near: Vec<f32> = self.prototypes.iter().map(|p| dot(p)).collect();
        self.prototype_mix.blend(cos_target, &mut near)
    }

    /// JSON text of the state (for persistence by object sessions).
    pub fn to_json(&self) -> Result<String> {
        serde_json::to_string(self).map_err(|e| Error::Internal(format!("serialise state: {e}")))
    }

    /// Parses a state, rejecting other versions and inconsistent sizes.
    pub fn from_json(text: &str) -> Result<Self> {
        let s: AdaptedState = serde_json::from_str(text)
            .map_err(|e| Error::invalid("adapted_state", format!("not a valid state: {e}")))?;
        if s.version != STATE_VERSION {
            return Err(Error::invalid(
                "adapted_state.version",
                format!("{} is not the supported {STATE_VERSION}", s.version),
            ));
        }
        let out = match &s.representation {
            Representation::Frozen { mean, inv_std } => {
                if mean.len() != s.feature_dim || inv_std.len() != s.feature_dim {
                    return Err(Error::invalid(
                        "adapted_state",
                        "standardisation size mismatch",
                    ));
                }
                s.feature_dim
            }
            Representation::Head(h) => {
                h.validate(s.feature_dim)?;
                h.d_out
            }
        };
        if s.target.len() != out {
            return Err(Error::invalid(
                "adapted_state.target",
                format!("has {} values, expected {out}", s.target.len()),
            ));
        }
        if let Some(i) = s.prototypes.iter().position(|p| p.len() != out) {
            return Err(Error::invalid(
                format!("adapted_state.prototypes[{i}]"),
                format!("has {} values, expected {out}", s.prototypes[i].len()),
            ));
        }
        let w = s.prototype_mix.weight;
        if !(0.0..=1.0).contains(&w) || s.prototype_mix.top_k == 0 {
            return Err(Error::invalid(
                "adapted_state.prototype_mix",
                format!(
                    "weight {w} must lie in [0, 1] and top_k {} be at least 1",
                    s.prototype_mix.top_k
                ),
            ));
        }
        Ok(s)
    }
}
