//! Refinement (RFM): robust point-to-plane ICP from each pose hypothesis against the canonical
//! cloud, then a render-and-compare score (depth agreement × silhouette IoU) picks the answer.

use rayon::prelude::*;

use crate::engine::score::{
    depth_tolerance_m, render_and_score, Appearance, PoseScore, RenderInput, TargetMask,
};
use crate::error::Result;
use crate::frame::RgbdFrame;
use crate::geometry::colored_icp::{icp_coloured, ColourField, ColouredIcpParams};
use crate::geometry::icp::{icp_point_to_plane, IcpParams, RobustKernel};
use crate::geometry::pipeline::PreparedCloud;
use crate::math::{Iso3, Point3, Real};

/// Where a hypothesis came from (bounded set, for logs and the ablation report).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Source {
    /// The region proposal's refined global registration (T_init).
    Rpm,
    /// A raw RANSAC / FGR estimate of the region proposal.
    Global,
    /// Crop retrieval over in-plane rotations.
    Retrieval,
    /// Keypoint matches lifted to 3D, RANSAC + Kabsch.
    Keypoints,
    /// The caller's prior (e.g. the previous frame's pose).
    Prior,
    /// A fixed start (ICP-only ablation).
    Naive,
}

impl Source {
    /// Short name for logs.
    pub fn name(self) -> &'static str {
        match self {
            Source::Rpm => "rpm",
            Source::Global => "global",
            Source::Retrieval => "retrieval",
            Source::Keypoints => "keypoints",
            Source::Prior => "prior",
            Source::Naive => "naive",
        }
    }
}

/// A candidate pose, `camera_from_object` in metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hypothesis {
    /// The pose.
    pub camera_from_object: Iso3,
    /// Its origin.
    pub source: Source,
}

/// A hypothesis after (optional) ICP and scoring.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Refined {
    /// Final pose, metres.
    pub camera_from_object: Iso3,
    /// Origin of the hypothesis it started from.
    pub source: Source,
    /// Render-and-compare figures.
    pub score: PoseScore,
    /// Share of local points within the fine ICP distance (0 without ICP).
    pub icp_fitness: f64,
}

/// What the scorer compares against: the frame, the target segment, the canonical cloud.
pub struct ScoringContext<'a> {
    /// The query frame (depth in mm).
    pub frame: &'a RgbdFrame,
    /// Target segment with its box.
    pub target: TargetMask<'a>,
    /// Canonical cloud (object frame) with normals, kd-tree.
    pub canonical: &'a PreparedCloud,
    /// d̂, metres.
    pub diameter_m: Real,
    /// Point spacing of the canonical cloud (its voxel), metres.
    pub spacing_m: Real,
    /// Largest coarse-to-full resolution factor of the rendering (the scorer picks one so that
    /// canonical points land at most one coarse pixel apart).
    pub max_stride: u32,
}

impl<'a> ScoringContext<'a> {
    /// A context for one query: finds the segment's box once; `max_stride` as on the field.
    pub fn new(
        frame: &'a RgbdFrame,
        mask: &'a [bool],
        canonical: &'a PreparedCloud,
        diameter_m: Real,
        spacing_m: Real,
        max_stride: u32,
    ) -> Self {
        Self {
            frame,
            target: TargetMask::new(mask, frame.width()),
            canonical,
            diameter_m,
            spacing_m,
            max_stride,
        }
    }

    /// Scores one pose.
    pub fn score(&self, camera_from_object: &Iso3) -> PoseScore {
        let c = &self.canonical.cloud;
        let z = camera_from_object.translation.vector.z.max(0.05);
        let spacing_px = self.spacing_m as f64 * self.frame.intrinsics.fx / z as f64;
        let stride = (spacing_px.ceil() as u32).clamp(1, self.max_stride.max(1));
        let input = RenderInput {
            points_in_object: &c.points,
            normals_in_object: c.normals.as_deref(),
            point_spacing_m: self.spacing_m,
        };
        let appearance = c.colors.as_deref().map(|point_colors| Appearance {
            point_colors,
            observed_rgb: &self.frame.rgb,
        });
        render_and_score(
            &input,
            camera_from_object,
            &self.frame.intrinsics,
            stride,
            &self.frame.depth_mm,
            Some(&self.target),
            depth_tolerance_m(self.diameter_m),
            appearance,
        )
    }

    /// Scores several poses on all cores; the scores come back in the poses' order.
    pub fn score_all(&self, poses: &[Iso3]) -> Vec<PoseScore> {
        poses.par_iter().map(|p| self.score(p)).collect()
    }
}

/// Source stride of the coarse ICP stages of [`icp_refine`]: every second local point brings the
/// pose into the fine basin as well as every point does, in about 0.7× the time.
const COARSE_STRIDE: usize = 2;
/// A stage stops once an update turns less than this (radians) and moves less than
/// [`SETTLED_TRANSLATION_M`]: such a step moves the posed cloud by hundredths of a millimetre.
const SETTLED_ROTATION_RAD: f64 = 1e-4;
/// See [`SETTLED_ROTATION_RAD`]; metres.
const SETTLED_TRANSLATION_M: f64 = 1e-5;
/// A stage keeps every local point when striding would leave fewer than this many.
const MIN_STRIDED: usize = 64;

/// ICP of the local cloud (camera frame) onto the canonical cloud, coarse then fine, from
/// `camera_from_object`; returns the refined pose and the fine fitness.
pub fn icp_refine(
    local: &PreparedCloud,
    canonical: &PreparedCloud,
    camera_from_object: &Iso3,
    diameter_m: Real,
    voxel_m: Real,
) -> Result<(Iso3, f64)> {
    let (coarse, _) = icp_stages(
        local,
        canonical,
        camera_from_object,
        &coarse_stages(diameter_m, voxel_m),
    )?;
    icp_stages(local, canonical, &coarse, &fine_stage(voxel_m))
}

/// The coarse stages of [`icp_refine`]: they only have to bring the pose into the fine basin,
/// and every second local point is enough for that. Iterations 10 / 10: each stage converges
/// within them from a start in its basin.
fn coarse_stages(diameter_m: Real, voxel_m: Real) -> [(Real, usize, usize); 2] {
    [
        (0.12 * diameter_m, 10, COARSE_STRIDE),
        (2.0 * voxel_m, 10, COARSE_STRIDE),
    ]
}

/// The last stage of [`icp_refine`], on every local point; its fitness is the refined one.
fn fine_stage(voxel_m: Real) -> [(Real, usize, usize); 1] {
    [(voxel_m, 8, 1)]
}

/// ICP at the fine distances only (two voxels, then one): settles a pose that is already
/// close without letting it slide to another basin.
pub fn icp_fine(
    local: &PreparedCloud,
    canonical: &PreparedCloud,
    camera_from_object: &Iso3,
    voxel_m: Real,
) -> Result<(Iso3, f64)> {
    let stages = FINE_STAGES.map(|(voxels, iters)| (voxels * voxel_m, iters, 1));
    icp_stages(local, canonical, camera_from_object, &stages)
}

/// The stages of [`icp_fine`] and [`icp_fine_coloured`]: (correspondence distance in voxels,
/// iterations).
const FINE_STAGES: [(Real, usize); 2] = [(2.0, 8), (1.0, 6)];

/// Weight of the geometric term of [`icp_fine_coloured`] (the paper's λ, as Open3D sets it).
const COLOURED_GEOMETRIC_SHARE: f64 = 0.968;
/// Chromaticity residual beyond which [`icp_fine_coloured`]'s photometric term grows linearly.
const COLOURED_CHROMA_HUBER: f64 = 0.05;

/// The colour cost of [`icp_fine_coloured`] at `camera_from_object` itself (one pass of its
/// first stage's pairs, no refinement): how well the print agrees with a pose before any ICP.
pub fn colour_cost_at(
    local: &PreparedCloud,
    canonical: &PreparedCloud,
    field: &ColourField,
    camera_from_object: &Iso3,
    voxel_m: Real,
) -> Result<f64> {
    coloured_stages(
        local,
        canonical,
        field,
        camera_from_object,
        voxel_m,
        &FINE_STAGES[..1],
        1,
    )
    .map(|r| r.2)
}

/// [`icp_fine`] with the photometric term of coloured ICP on the canonical cloud's
/// [`ColourField`]: the same two fine stages, so a pose that the print pins where the shape
/// does not (a printed can's roll) settles where the print agrees.
pub fn icp_fine_coloured(
    local: &PreparedCloud,
    canonical: &PreparedCloud,
    field: &ColourField,
    camera_from_object: &Iso3,
    voxel_m: Real,
) -> Result<(Iso3, f64, f64)> {
    coloured_stages(
        local,
        canonical,
        field,
        camera_from_object,
        voxel_m,
        &FINE_STAGES,
        usize::MAX,
    )
}

/// Coloured ICP over `stages` of (correspondence distance in voxels, iterations), each capped
/// at `max_iterations`: the pose, the fitness and the colour cost where it ended.
fn coloured_stages(
    local: &PreparedCloud,
    canonical: &PreparedCloud,
    field: &ColourField,
    camera_from_object: &Iso3,
    voxel_m: Real,
    stages: &[(Real, usize)],
    max_iterations: usize,
) -> Result<(Iso3, f64, f64)> {
    let normals = canonical
        .cloud
        .normals
        .as_deref()
        .ok_or_else(|| crate::Error::invalid("canonical.normals", "missing"))?;
    let colors = local
        .cloud
        .colors
        .as_deref()
        .ok_or_else(|| crate::Error::invalid("local.colors", "missing"))?;
    let mut object_from_camera = camera_from_object.inverse();
    let (mut fitness, mut colour_cost) = (0.0, f64::INFINITY);
    for &(voxels, iters) in stages {
        let dist = voxels * voxel_m;
        let params = ColouredIcpParams {
            max_correspondence_m: dist,
            max_iterations: iters.min(max_iterations),
            geometric_share: COLOURED_GEOMETRIC_SHARE,
            geometric_kernel: RobustKernel::Tukey(dist as f64),
            colour_kernel: RobustKernel::Huber(COLOURED_CHROMA_HUBER),
            min_rotation_rad: SETTLED_ROTATION_RAD,
            min_translation_m: SETTLED_TRANSLATION_M,
        };
        let r = icp_coloured(
            &local.cloud.points,
            colors,
            &canonical.cloud.points,
            normals,
            field,
            &canonical.tree,
            &object_from_camera,
            &params,
        )?;
        object_from_camera = r.icp.target_from_source;
        fitness = r.icp.fitness;
        colour_cost = r.colour_cost;
    }
    Ok((object_from_camera.inverse(), fitness, colour_cost))
}

/// Runs ICP stages of (correspondence distance, iterations, source stride) in order: a stride
/// of k uses every k-th local point.
fn icp_stages(
    local: &PreparedCloud,
    canonical: &PreparedCloud,
    camera_from_object: &Iso3,
    stages: &[(Real, usize, usize)],
) -> Result<(Iso3, f64)> {
    let normals = canonical
        .cloud
        .normals
        .as_deref()
        .ok_or_else(|| crate::Error::invalid("canonical.normals", "missing"))?;
    let mut object_from_camera = camera_from_object.inverse();
    let mut fitness = 0.0;
    let mut strided: Vec<Point3> = Vec::new();
    for &(dist, iters, stride) in stages {
        let params = IcpParams {
            max_correspondence_m: dist,
            max_iterations: iters,
            kernel: RobustKernel::Tukey(dist as f64),
            min_rotation_rad: SETTLED_ROTATION_RAD,
            min_translation_m: SETTLED_TRANSLATION_M,
            ..Default::default()
        };
        let source: &[Point3] = if stride > 1 && local.cloud.points.len() >= MIN_STRIDED * stride {
            strided.clear();
            strided.extend(local.cloud.points.iter().step_by(stride).copied());
            &strided
        } else {
            &local.cloud.points
        };
        let r = icp_point_to_plane(
            source,
            &canonical.cloud.points,
            normals,
            &canonical.tree,
            &object_from_camera,
            &params,
        )?;
        object_from_camera = r.target_from_source;
        fitness = r.fitness;
    }
    Ok((object_from_camera.inverse(), fitness))
}

/// The first of every group of poses within 1 % of d̂ and 2° of an earlier one, as
/// (hypothesis index, pose, fitness), in the input's order (as one at a time would judge them).
fn distinct(
    poses: impl IntoIterator<Item = (usize, Iso3, f64)>,
    diameter_m: Real,
) -> Vec<(usize, Iso3, f64)> {
    let mut kept: Vec<(usize, Iso3, f64)> = Vec::new();
    for (i, pose, fitness) in poses {
        let duplicate = kept.iter().any(|(_, o, _)| {
            let dt = (o.translation.vector - pose.translation.vector).norm();
            let dr = o.rotation.angle_to(&pose.rotation);
            dt < 0.01 * diameter_m && dr < 2f32.to_radians()
        });
        if !duplicate {
            kept.push((i, pose, fitness));
        }
    }
    kept
}

/// Refines (when `icp`) and scores every hypothesis; returns them best first. Hypotheses that
/// converge within 1 % of d̂ and 2° of an earlier one are dropped, so the list stays short:
/// once after the coarse ICP stages (a duplicate there ends in the same fine basin, so it
/// skips the fine stage) and again after the fine one. The ICP runs and the scoring each go
/// over all cores; the result does not depend on the thread count.
pub fn refine_all(
    hypotheses: &[Hypothesis],
    local: &PreparedCloud,
    ctx: &ScoringContext<'_>,
    icp: bool,
    voxel_m: Real,
) -> Result<Vec<Refined>> {
    let d = ctx.diameter_m;
    let kept = if icp {
        let coarse: Vec<(Iso3, f64)> = hypotheses
            .par_iter()
            .map(|h| {
                let stages = coarse_stages(d, voxel_m);
                icp_stages(local, ctx.canonical, &h.camera_from_object, &stages)
            })
            .collect::<Result<_>>()?;
        let starts = distinct(
            coarse.into_iter().enumerate().map(|(i, (p, f))| (i, p, f)),
            d,
        );
        let fine: Vec<(usize, Iso3, f64)> = starts
            .par_iter()
            .map(|&(i, pose, _)| {
                icp_stages(local, ctx.canonical, &pose, &fine_stage(voxel_m))
                    .map(|(p, f)| (i, p, f))
            })
            .collect::<Result<_>>()?;
        distinct(fine, d)
    } else {
        distinct(
            hypotheses
                .iter()
                .enumerate()
                .map(|(i, h)| (i, h.camera_from_object, 0.0)),
            d,
        )
    };
    let poses: Vec<Iso3> = kept.iter().map(|k| k.1).collect();
    let scores = ctx.score_all(&poses);
    let mut out: Vec<Refined> = kept
        .iter()
        .zip(scores)
        .map(|(&(i, pose, icp_fitness), score)| Refined {
            camera_from_object: pose,
            source: hypotheses[i].source,
            score,
            icp_fitness,
        })
        .collect();
    out.sort_by(|a, b| {
        b.score
            .score
            .total_cmp(&a.score.score)
            .then(b.icp_fitness.total_cmp(&a.icp_fitness))
    });
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::Vec3;

    #[test]
    fn distinct_keeps_the_first_of_each_group_in_order() {
        let d = 0.2;
        let pose = |x: f32, deg: f32| {
            Iso3::new(
                Vec3::new(x, 0.0, 0.5),
                Vec3::new(0.0, 0.0, deg.to_radians()),
            )
        };
        // 1 mm and 1° from the first: a duplicate (within 2 mm = 1 % of d̂, and 2°); 3 mm
        // away, or 3° turned: distinct.
        let poses = [
            pose(0.0, 0.0),
            pose(0.001, 1.0),
            pose(0.003, 0.0),
            pose(0.0, 3.0),
            pose(0.0031, 0.5),
        ];
        let kept = distinct(poses.iter().enumerate().map(|(i, p)| (i, *p, 0.0)), d);
        let ids: Vec<usize> = kept.iter().map(|k| k.0).collect();
        assert_eq!(ids, vec![0, 2, 3]);
        assert!(distinct(std::iter::empty(), d).is_empty());
    }
}
