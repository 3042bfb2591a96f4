//! Lengths in one place. The wire, stored objects, datasets and frames carry millimetres
//! (`depth_mm`, `translation_mm`, `diameter_mm`); geometry and the pose stages work in metres.
//! Every conversion between the two goes through this module.

use crate::math::{Iso3, Real};

/// Millimetres per metre.
pub const MM_PER_M: Real = 1000.0;

/// A length in mm as metres.
#[inline]
pub fn m_from_mm(mm: Real) -> Real {
    mm * 1e-3
}

/// A depth in mm as metres in f64, the precision back-projection works in.
#[inline]
pub fn m_from_mm_f64(mm: Real) -> f64 {
    mm as f64 * 1e-3
}

/// A length in metres as mm.
#[inline]
pub fn mm_from_m(m: Real) -> Real {
    m * MM_PER_M
}

/// A pose with its translation in mm (the contract's) with the translation in metres (the
/// pipeline's); the rotation is unchanged.
pub fn pose_mm_to_m(pose_mm: &Iso3) -> Iso3 {
    Iso3::from_parts(
        (pose_mm.translation.vector / MM_PER_M).into(),
        pose_mm.rotation,
    )
}

/// A pose with its translation in metres turned into mm.
pub fn pose_m_to_mm(pose_m: &Iso3) -> Iso3 {
    Iso3::from_parts(
        (pose_m.translation.vector * MM_PER_M).into(),
        pose_m.rotation,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn conversions_round_trip() {
        assert!((m_from_mm(1500.0) - 1.5).abs() < 1e-6);
        assert!((m_from_mm_f64(250.0) - 0.25).abs() < 1e-12);
        assert!((mm_from_m(0.25) - 250.0).abs() < 1e-4);
        let pose = Iso3::translation(100.0, -20.0, 800.0);
        let back = pose_m_to_mm(&pose_mm_to_m(&pose));
        assert!((back.translation.vector - pose.translation.vector).norm() < 1e-3);
    }
}
