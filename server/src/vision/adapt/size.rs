//! Size plausibility of a segment: the references show how large the object's visible surface is
//! in the world (mm², independent of distance), so a query segment far larger than any positive
//! (the object merged with a neighbour, or a bigger item) or far smaller (a fragment) is less
//! likely the target, however similar its appearance.

use serde::{Deserialize, Serialize};

/// The visible-area range the references support, and how much leaving it costs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SizePrior {
    /// Smallest plausible visible area, mm² (occlusion shrinks a view; 0 = no lower bound).
    pub min_area_mm2: f32,
    /// Largest plausible visible area, mm² (0 = no prior at all).
    pub max_area_mm2: f32,
    /// Score lost per unit of natural-log area ratio outside `[min, max]`.
    pub weight: f32,
}

impl SizePrior {
    /// No size prior: every segment keeps its cosine.
    pub fn off() -> Self {
        Self {
            min_area_mm2: 0.0,
            max_area_mm2: 0.0,
            weight: 0.0,
        }
    }

    /// The range from the positives' areas (mm², 0 = unknown): from `lo_slack` × their 10th
    /// percentile to `hi_slack` × their 90th, robust to a wrong positive or two. Off when fewer
    /// than two areas are known or `weight` is 0.
    pub fn from_areas(areas_mm2: &[f32], weight: f32, lo_slack: f32, hi_slack: f32) -> Self {
        let mut a: Vec<f32> = areas_mm2
            .iter()
            .copied()
            .filter(|v| v.is_finite() && *v > 0.0)
            .collect();
        if a.len() < 2 || !(weight > 0.0 && weight.is_finite()) {
            return Self::off();
        }
        a.sort_by(f32::total_cmp);
        let q = |p: f32| a[((a.len() - 1) as f32 * p).round() as usize];
        Self {
            min_area_mm2: q(0.1) * lo_slack.max(0.0),
            max_area_mm2: q(0.9) * hi_slack.max(1.0),
            weight,
        }
    }

    /// Score penalty of a segment of `area_mm2` (0 inside the range, or when either is unknown).
    pub fn penalty(&self, area_mm2: f32) -> f32 {
        if self.weight <= 0.0 || self.max_area_mm2 <= 0.0 || area_mm2.is_nan() || area_mm2 <= 0.0 {
            return 0.0;
        }
        let over = (area_mm2 / self.max_area_mm2).ln().max(0.0);
        let under = if self.min_area_mm2 > 0.0 {
            (self.min_area_mm2 / area_mm2).ln().max(0.0)
        } else {
            0.0
        };
        self.weight * (over + under)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn penalty_grows_outside_the_positive_range_only() {
        let p = SizePrior::from_areas(&[100.0, 110.0, 120.0, 0.0, 130.0], 0.5, 0.5, 1.5);
        assert!((p.max_area_mm2 - 195.0).abs() < 1e-3, "{p:?}");
        assert!((p.min_area_mm2 - 50.0).abs() < 1e-3, "{p:?}");
        assert_eq!(p.penalty(120.0), 0.0);
        assert_eq!(p.penalty(0.0), 0.0, "unknown area is not penalised");
        let twice = p.penalty(390.0);
        assert!((twice - 0.5 * 2f32.ln()).abs() < 1e-5, "{twice}");
        assert!(p.penalty(25.0) > 0.3);
        assert_eq!(
            SizePrior::from_areas(&[100.0], 0.5, 0.5, 1.5),
            SizePrior::off()
        );
        assert_eq!(SizePrior::off().penalty(1e9), 0.0);
    }
}
