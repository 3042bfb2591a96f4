//! The last step of an answer, shared by the full pipeline and the tracker: the polish (turn
//! sweep, rotation climb, fine ICP), the colour settle of the best pose, and its scores again
//! at the refinement's stride. A tracked prior takes the same step as a detected pose, so a
//! wrong turn that the geometry fits (a box a quarter turn off, a bottle's drifted roll) is
//! put right by the print on the next frame instead of being followed.

use crate::engine::model::ObjectModel;
use crate::engine::polish::{polish_max_stride, polish_top, polish_turns, settle_by_colour};
use crate::engine::refine::{Refined, ScoringContext};
use crate::error::Result;
use crate::geometry::pipeline::PreparedCloud;
use crate::geometry::symmetry::SymmetryClass;
use crate::math::{Iso3, Real};

/// Coarsest rendering stride of the pose scoring; the scorer renders at the canonical cloud's
/// point spacing in pixels where that is finer.
pub const SCORE_MAX_STRIDE: u32 = 8;

/// How much of the polish an answer gets.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Polish {
    /// A detected answer: the first `n` poses (best first), each with the whole turn sweep and
    /// rotation climb, scored at the print's resolution where the print alone fixes the
    /// rotation; the best one's roll settled by colour from several starts.
    Detected(usize),
    /// A tracked prior, already close: its turns, climbed only when one beats it
    /// ([`polish_turns`]), and the colour settle from the pose alone, at the refinement's
    /// stride.
    Tracked,
}

/// Polishes `refined` (best first) against the pixels `ctx` scores and the observed `local`
/// cloud as `polish` says, settles the best one by colour, and re-sorts; every score comes
/// back at the refinement's stride ([`SCORE_MAX_STRIDE`]), which the confidence was fitted on.
/// Returns the turn rival of the answer (0 for an object that looks the same turned, and for a
/// tracked one).
pub fn finish(
    model: &ObjectModel,
    ctx: &ScoringContext<'_>,
    local: &PreparedCloud,
    voxel_m: Real,
    refined: &mut [Refined],
    polish: Polish,
) -> Result<f32> {
    let symmetry = model.symmetry().class;
    let max_stride = match polish {
        Polish::Detected(_) => polish_max_stride(symmetry, SCORE_MAX_STRIDE),
        Polish::Tracked => SCORE_MAX_STRIDE,
    };
    let ctx = ScoringContext { max_stride, ..*ctx };
    let axes = model.turn_axes();
    let rival = match polish {
        Polish::Detected(top) => polish_top(&ctx, local, voxel_m, refined, top, axes.as_ref())?,
        Polish::Tracked => {
            if let Some(first) = refined.first_mut() {
                polish_turns(&ctx, local, voxel_m, first, axes.as_ref())?;
            }
            0.0
        }
    };
    // A symmetric object's free turn is not a fact the print holds (`Continuous`,
    // `Discrete`); elsewhere the geometry's curvature says where the colour may act.
    if matches!(symmetry, SymmetryClass::TextureFixed | SymmetryClass::None) {
        if let Some(first) = refined.first_mut() {
            let field = model.colour_field()?;
            // A printed surface of revolution may have any roll: coloured ICP starts from
            // several, unless a tracked prior already holds it.
            let roll_axis = (symmetry == SymmetryClass::TextureFixed)
                .then(|| axes.and_then(|a| a.revolution))
                .flatten();
            let screen = polish == Polish::Tracked;
            settle_by_colour(&ctx, local, &field, voxel_m, first, roll_axis, screen)?;
        }
    }
    if max_stride != SCORE_MAX_STRIDE {
        // The confidence was fitted on scores at the refinement's stride: the answer
        // reports those, in the polish's ranking.
        let coarse = ScoringContext {
            max_stride: SCORE_MAX_STRIDE,
            ..ctx
        };
        let poses: Vec<Iso3> = refined.iter().map(|r| r.camera_from_object).collect();
        for (r, score) in refined.iter_mut().zip(coarse.score_all(&poses)) {
            r.score = score;
        }
    }
    // A turn of an object that looks the same turned is the same answer, not a rival.
    Ok(
        if matches!(
            symmetry,
            SymmetryClass::Continuous | SymmetryClass::Discrete
        ) {
            0.0
        } else {
            rival
        },
    )
}
