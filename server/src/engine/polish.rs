//! Score polishing: a short greedy search over rotations that moves a refined pose to where the
//! render-and-compare score (depth, silhouette and colour) is highest, then a fine ICP.
//!
//! ICP only sees geometry, so on shapes with a symmetry the texture breaks (a printed can
//! turned about its axis, a box turned end for end) it stops wherever it started. The score
//! includes colour agreement, so climbing it recovers the turn that geometry cannot. Only the
//! rotation is searched: translation is what ICP measures well, and the score's optimum in
//! depth is biased by mixed pixels at the silhouette.

use rayon::prelude::*;

use crate::engine::refine::{colour_cost_at, icp_fine, icp_fine_coloured, Refined, ScoringContext};
use crate::error::Result;
use crate::geometry::colored_icp::ColourField;
use crate::geometry::pipeline::PreparedCloud;
use crate::geometry::symmetry::{
    extent_centre, face_axes, principal_axes, revolution_axis, SymmetryClass,
};
use crate::math::{Iso3, Point3, Real, Vec3};

/// Rotation steps of the search, degrees, coarse to fine.
const STEPS_DEG: [Real; 4] = [16.0, 8.0, 4.0, 2.0];
/// Accepted moves per step size before the step shrinks.
const MOVES_PER_STEP: usize = 4;

/// The 6 neighbours of a pose at one step: ± a turn about each object axis through `centre`
/// (the canonical cloud's centroid, object frame), so the silhouette stays put whatever the
/// object frame's origin.
fn neighbours(pose: &Iso3, centre: &Point3, rot_deg: Real) -> [Iso3; 6] {
    let a = rot_deg.to_radians();
    let mut out = [*pose; 6];
    for axis in 0..3 {
        for (k, sign) in [1.0, -1.0].into_iter().enumerate() {
            out[axis * 2 + k] = turned(pose, centre, &Vec3::ith(axis, 1.0), sign * a);
        }
    }
    out
}

/// Climbs the score over rotations about `centre` from `start`; returns the best pose found with its score
/// (never worse than the start's).
pub fn climb_rotation(ctx: &ScoringContext<'_>, start: &Refined, centre: &Point3) -> Refined {
    let mut best = *start;
    for rot_deg in STEPS_DEG {
        // The neighbour that undoes the last move is the pose it came from: already beaten.
        let mut undo: Option<usize> = None;
        for _ in 0..MOVES_PER_STEP {
            let (moves, poses): (Vec<usize>, Vec<Iso3>) =
                neighbours(&best.camera_from_object, centre, rot_deg)
                    .into_iter()
                    .enumerate()
                    .filter(|(k, _)| Some(*k) != undo)
                    .unzip();
            let winner = moves
                .into_iter()
                .zip(poses.iter().zip(ctx.score_all(&poses)))
                .max_by(|a, b| a.1 .1.score.total_cmp(&b.1 .1.score));
            match winner {
                Some((k, (pose, score))) if score.score > best.score.score => {
                    best.camera_from_object = *pose;
                    best.score = score;
                    // Neighbours come in (+, −) pairs per axis.
                    undo = Some(k ^ 1);
                }
                _ => break,
            }
        }
    }
    best
}

/// The pose turned by `angle_rad` about `axis` through `centre` (both in the object frame).
fn turned(pose: &Iso3, centre: &Point3, axis: &Vec3, angle_rad: Real) -> Iso3 {
    let r = Iso3::rotation(axis.normalize() * angle_rad);
    let to_centre = Iso3::translation(centre.x, centre.y, centre.z);
    pose * to_centre * r * to_centre.inverse()
}

/// The turn axes of the sweep: lines (a point and a unit direction, object frame) about which
/// a shape most likely looks the same when turned. A box's face normals ([`face_axes`]), else
/// the cloud's principal axes, through the middle of its extent, except that the one closest
/// to a fitted axis of revolution (see [`revolution_axis`]) gives way to it: a mug's handle
/// pulls the principal axes and their centre off the body's axis, so turns about them move the body and lose to the wrong roll,
/// while turns about the body's own axis keep it in place and let the handle decide.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TurnAxes {
    /// `(point on the axis, unit direction)`, object frame.
    pub lines: [(Point3, Vec3); 3],
    /// Centre of the rotation climb (the middle of the cloud's extent).
    pub centre: Point3,
    /// The fitted axis of revolution (point, unit direction), when the normals describe one.
    pub revolution: Option<(Point3, Vec3)>,
}

/// Largest angle between a principal axis and the axis of revolution for the latter to take
/// its place, degrees.
const REVOLUTION_AXIS_MATCH_DEG: Real = 30.0;

impl TurnAxes {
    /// The sweep axes of a canonical cloud (points and, when known, normals).
    pub fn of_cloud(points: &[Point3], normals: Option<&[Vec3]>) -> Option<Self> {
        let faces = normals.and_then(face_axes);
        let (centre, axes) = match faces {
            Some(f) => (extent_centre(points, &f), f),
            None => principal_axes(points)?,
        };
        let mut lines = axes.map(|a| (centre, a));
        let revolution = normals.and_then(|n| revolution_axis(points, n));
        if let Some((point, dir)) = revolution {
            let (k, cos) = (0..3)
                .map(|k| (k, axes[k].dot(&dir).abs()))
                .max_by(|a, b| a.1.total_cmp(&b.1))?;
            if cos >= REVOLUTION_AXIS_MATCH_DEG.to_radians().cos() {
                lines[k] = (point, dir);
            }
        }
        Some(Self {
            lines,
            centre,
            revolution,
        })
    }
}

/// Turn step of the sweep about each axis, degrees: coarse enough to stay cheap (33 scored
/// poses per polished hypothesis), fine enough that the rotation climb's first step (16°)
/// reaches the optimum from the nearest turn.
const SWEEP_STEP_DEG: Real = 30.0;

/// The `k` best-scoring of a pose and its turns about the sweep axes (in [`SWEEP_STEP_DEG`]
/// steps, which include the quarter and half turns), at least 1.5 steps apart: the basins a
/// climb starts from. Catches the turn about a can's or bottle's axis that only the print
/// tells, a mug's turn that only the handle tells, and the end-for-end flips of boxes, which
/// no local search reaches; more than one start, because the best turn at that step is not
/// always the basin that climbs highest.
fn top_turns(ctx: &ScoringContext<'_>, start: &Refined, axes: &TurnAxes, k: usize) -> Vec<Refined> {
    let turns = (360.0 / SWEEP_STEP_DEG).round() as usize;
    let mut poses: Vec<Iso3> = vec![start.camera_from_object];
    for (point, axis) in &axes.lines {
        poses.extend((1..turns).map(|j| {
            let angle = j as Real * std::f32::consts::TAU / turns as Real;
            turned(&start.camera_from_object, point, axis, angle)
        }));
    }
    let mut all: Vec<Refined> = poses
        .iter()
        .zip(ctx.score_all(&poses))
        .map(|(pose, score)| Refined {
            camera_from_object: *pose,
            score,
            ..*start
        })
        .collect();
    all.sort_by(|a, b| b.score.score.total_cmp(&a.score.score));
    let apart = 1.5 * SWEEP_STEP_DEG.to_radians();
    let mut out: Vec<Refined> = Vec::with_capacity(k);
    for r in all {
        let rot = &r.camera_from_object.rotation;
        if out
            .iter()
            .all(|o| o.camera_from_object.rotation.angle_to(rot) > apart)
        {
            out.push(r);
            if out.len() == k {
                break;
            }
        }
    }
    out
}

/// Basins the rotation climb starts from per polished pose ([`top_turns`]).
const CLIMB_STARTS: usize = 3;

/// Coarsest rendering stride of the polish for an object that only its print fixes
/// ([`SymmetryClass::TextureFixed`]): its roll rests on print a few pixels wide, which the
/// coarser renderings of the other stages average away.
const PRINT_MAX_STRIDE: u32 = 2;

/// The polish's coarsest rendering stride for an object of symmetry `class`: finer where the
/// print alone decides, as elsewhere for the others.
pub fn polish_max_stride(class: SymmetryClass, max_stride: u32) -> u32 {
    match class {
        SymmetryClass::TextureFixed => max_stride.min(PRINT_MAX_STRIDE),
        _ => max_stride,
    }
}

/// Two climbed basins whose rotations differ by less than this, degrees, are one answer to
/// [`polish_top`]'s turn rival.
const RIVAL_MIN_TURN_DEG: Real = 15.0;

/// Polishes the first `top` refined poses (best first on input; every pose is scored again with
/// `ctx`, whose rendering stride may be finer than the refinement's): turn sweep about `axes` (the
/// canonical cloud's [`TurnAxes`]; without them only a re-sort), a rotation climb from each of
/// the [`CLIMB_STARTS`] best turns, fine ICP of the local cloud, re-score; keeps whichever of
/// before/after scores higher, then re-sorts.
///
/// Returns the turn rival of the pose ranked first: the best score of a climbed basin turned
/// clearly away from it, over its own score (0 when it was not polished or no basin was): near
/// 1 when a turn that the print or the shape should rule out fits almost as well.
pub fn polish_top(
    ctx: &ScoringContext<'_>,
    local: &PreparedCloud,
    voxel_m: Real,
    refined: &mut [Refined],
    top: usize,
    axes: Option<&TurnAxes>,
) -> Result<f32> {
    let n = top.min(refined.len());
    let Some(axes) = axes else {
        refined.sort_by(|a, b| b.score.score.total_cmp(&a.score.score));
        return Ok(0.0);
    };
    // Scores rendered at another stride do not compare with the polish's: every pose is scored
    // again here, so that the polish and the final ranking compare like with like.
    let poses: Vec<Iso3> = refined.iter().map(|r| r.camera_from_object).collect();
    for (r, score) in refined.iter_mut().zip(ctx.score_all(&poses)) {
        r.score = score;
    }
    // Each of the top poses is polished on its own: all of them at once, over all cores.
    let rivals: Vec<f32> = refined[..n]
        .par_iter_mut()
        .map(|r| polish_one(ctx, local, voxel_m, r, axes))
        .collect::<Result<_>>()?;
    let mut ranked: Vec<(Refined, f32)> = refined
        .iter()
        .enumerate()
        .map(|(i, r)| (*r, rivals.get(i).copied().unwrap_or(0.0)))
        .collect();
    ranked.sort_by(|a, b| b.0.score.score.total_cmp(&a.0.score.score));
    for (slot, (r, _)) in refined.iter_mut().zip(&ranked) {
        *slot = *r;
    }
    Ok(ranked.first().map_or(0.0, |(_, rival)| *rival))
}

/// The tracker's polish of a prior that is already close: its turns about `axes` are scored
/// ([`top_turns`]), and only when one scores higher than the prior itself (a near-cube a
/// quarter turn off, a roll that the print rules out) do the climb and fine ICP of
/// [`polish_top`] run from it. Cheap while the prior holds, as on nearly every tracked frame.
/// `r`'s score must come from `ctx`.
pub fn polish_turns(
    ctx: &ScoringContext<'_>,
    local: &PreparedCloud,
    voxel_m: Real,
    r: &mut Refined,
    axes: Option<&TurnAxes>,
) -> Result<()> {
    let Some(axes) = axes else {
        return Ok(());
    };
    let Some(best) = top_turns(ctx, r, axes, 1).into_iter().next() else {
        return Ok(());
    };
    if best.camera_from_object == r.camera_from_object {
        return Ok(());
    }
    let climbed = climb_rotation(ctx, &best, &axes.centre);
    settle_if_better(ctx, local, voxel_m, r, &climbed.camera_from_object)
}

/// Fine ICP from `from`, and its pose in place of `r` when it then scores higher: the end of a
/// climb, which the score found and ICP settles.
fn settle_if_better(
    ctx: &ScoringContext<'_>,
    local: &PreparedCloud,
    voxel_m: Real,
    r: &mut Refined,
    from: &Iso3,
) -> Result<()> {
    let (pose, icp_fitness) = icp_fine(local, ctx.canonical, from, voxel_m)?;
    let score = ctx.score(&pose);
    if score.score > r.score.score {
        *r = Refined {
            camera_from_object: pose,
            source: r.source,
            score,
            icp_fitness,
        };
    }
    Ok(())
}

/// Polishes one pose in place (see [`polish_top`]) and returns its turn rival.
fn polish_one(
    ctx: &ScoringContext<'_>,
    local: &PreparedCloud,
    voxel_m: Real,
    r: &mut Refined,
    axes: &TurnAxes,
) -> Result<f32> {
    let climbed: Vec<Refined> = top_turns(ctx, r, axes, CLIMB_STARTS)
        .iter()
        .map(|t| climb_rotation(ctx, t, &axes.centre))
        .collect();
    let Some(best) = climbed
        .iter()
        .copied()
        .max_by(|a, b| a.score.score.total_cmp(&b.score.score))
    else {
        return Ok(0.0);
    };
    let apart = RIVAL_MIN_TURN_DEG.to_radians();
    let rival = climbed
        .iter()
        .filter(|c| {
            c.camera_from_object
                .rotation
                .angle_to(&best.camera_from_object.rotation)
                > apart
        })
        .map(|c| c.score.score)
        .fold(0.0f32, f32::max);
    let top_score = best.score.score.max(r.score.score);
    if best.camera_from_object != r.camera_from_object {
        settle_if_better(ctx, local, voxel_m, r, &best.camera_from_object)?;
    }
    Ok(if top_score > 0.0 {
        rival / top_score
    } else {
        0.0
    })
}

/// Share of the polished answer's geometric fit (depth agreement × silhouette IoU) that the
/// coloured ICP's pose must keep: the print may only move the pose where the shape leaves it
/// free, which changes the geometric fit by the rendering's noise, not more.
const MIN_KEPT_GEOMETRY: f32 = 0.95;

/// The polish's last step: coloured ICP ([`icp_fine_coloured`], on the canonical cloud's colour
/// `field`) settles what the geometry leaves free (a printed can's roll, left between the
/// rotation climb's steps, where the rendered score is too coarse to tell), and is plain fine
/// ICP where the geometry pins every direction. The pose is kept unless it fits the geometry
/// clearly worse; scores and fitness follow the pose. A local cloud without colours is left as
/// it is. With `screen`, the other rolls are only settled when their print agrees better before
/// ICP ([`screened_starts`]): for a tracked prior, whose roll nearly always holds.
pub fn settle_by_colour(
    ctx: &ScoringContext<'_>,
    local: &PreparedCloud,
    field: &ColourField,
    voxel_m: Real,
    answer: &mut Refined,
    roll_axis: Option<(Point3, Vec3)>,
    screen: bool,
) -> Result<()> {
    if local.cloud.colors.is_none() {
        return Ok(());
    }
    let mut starts = vec![answer.camera_from_object];
    if let Some((point, dir)) = roll_axis {
        starts.extend((1..ROLL_STARTS).map(|k| {
            let angle = k as Real * std::f32::consts::TAU / ROLL_STARTS as Real;
            turned(&answer.camera_from_object, &point, &dir, angle)
        }));
    }
    if screen && starts.len() > 1 {
        starts = screened_starts(ctx, local, field, voxel_m, &starts)?;
    }
    let settled: Vec<(Iso3, f64, f64)> = starts
        .par_iter()
        .map(|start| icp_fine_coloured(local, ctx.canonical, field, start, voxel_m))
        .collect::<Result<_>>()?;
    let poses: Vec<Iso3> = settled.iter().map(|s| s.0).collect();
    let scores = ctx.score_all(&poses);
    let geometry = |s: &crate::engine::score::PoseScore| s.depth_agreement * s.silhouette_iou;
    let floor = MIN_KEPT_GEOMETRY * geometry(&answer.score);
    let points = &ctx.canonical.cloud.points;
    let centre = Point3::from(
        points.iter().fold(Vec3::zeros(), |a, p| a + p.coords) / points.len().max(1) as Real,
    );
    let centre_at = |pose: &Iso3| pose * centre;
    let reach = MAX_SETTLE_MOVE_VOXELS * voxel_m;
    let kept = |k: usize| {
        geometry(&scores[k]) >= floor
            && (centre_at(&settled[k].0) - centre_at(&answer.camera_from_object)).norm() <= reach
    };
    if !kept(0) {
        return Ok(());
    }
    // The answer settled, unless another roll's print agrees clearly better.
    let mut pick = 0;
    for k in 1..settled.len() {
        if kept(k)
            && settled[k].2 < ROLL_SWITCH_COST_SHARE * settled[0].2
            && settled[k].2 < settled[pick].2
        {
            pick = k;
        }
    }
    let (pose, icp_fitness, _) = settled[pick];
    *answer = Refined {
        camera_from_object: pose,
        score: scores[pick],
        icp_fitness,
        ..*answer
    };
    Ok(())
}

/// The starts of a screened [`settle_by_colour`]: the answer's, and the other roll whose
/// print agrees best before any ICP ([`colour_cost_at`]) when it agrees better than the
/// answer does: a prior whose roll holds settles from itself alone, at a twelfth of the cost.
fn screened_starts(
    ctx: &ScoringContext<'_>,
    local: &PreparedCloud,
    field: &ColourField,
    voxel_m: Real,
    starts: &[Iso3],
) -> Result<Vec<Iso3>> {
    let costs: Vec<f64> = starts
        .par_iter()
        .map(|s| colour_cost_at(local, ctx.canonical, field, s, voxel_m))
        .collect::<Result<_>>()?;
    let best = (1..starts.len()).min_by(|&a, &b| costs[a].total_cmp(&costs[b]));
    Ok(match best {
        Some(k) if costs[k] < costs[0] => vec![starts[0], starts[k]],
        _ => vec![starts[0]],
    })
}

/// Farthest the object's centre may move in [`settle_by_colour`], in voxels of the local cloud
/// (its first stage's correspondence distance): a pose that went farther has left the answer's
/// basin, which a settle only refines.
const MAX_SETTLE_MOVE_VOXELS: Real = 2.0;

/// Another roll replaces the settled answer only when its colour cost is below this share of
/// the answer's: between rolls that are equally right the cost varies by about a tenth.
const ROLL_SWITCH_COST_SHARE: f64 = 0.8;

/// Starts of [`settle_by_colour`] about an axis of revolution: 30° apart, within the basin of
/// coloured ICP of the nearest.
const ROLL_STARTS: usize = 12;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::refine::Source;
    use crate::frame::{DepthMm, RgbdFrame};
    use crate::geometry::cloud::PointCloud;
    use crate::geometry::kdtree::KdTree;
    use crate::geometry::render::{render_depth, NO_POINT};
    use crate::math::{Intrinsics, Vec3};

    /// A closed cylinder (axis z, centred at the origin) whose side is printed with hue sectors
    /// around the axis: geometry cannot tell its roll, the print can.
    fn printed_can(radius: Real, half_height: Real, step: Real) -> PointCloud {
        let sector = |a: Real| -> [u8; 3] {
            match ((a.rem_euclid(std::f32::consts::TAU)) / 1.2) as usize {
                0 => [210, 40, 40],
                1 => [40, 180, 60],
                2 => [40, 70, 210],
                3 => [220, 200, 40],
                4 => [200, 60, 200],
                _ => [230, 230, 230],
            }
        };
        let paint = |a: Real, _: &Point3, n: &Vec3| {
            if n.z == 0.0 {
                sector(a)
            } else {
                [128, 128, 128]
            }
        };
        let (points, normals, colors) =
            crate::geometry::symmetry::tests::cylinder(radius, half_height, step, paint);
        PointCloud {
            points,
            normals: Some(normals),
            colors: Some(colors),
        }
    }

    /// A near-cube (94 × 89 × 90 mm) with each face printed in its own colour: its shape
    /// barely tells its quarter turns apart, its print does.
    fn printed_cube(step: Real) -> PointCloud {
        const FACES: [[u8; 3]; 6] = [
            [210, 40, 40],
            [40, 180, 60],
            [40, 70, 210],
            [220, 200, 40],
            [200, 60, 200],
            [230, 230, 230],
        ];
        let half = Vec3::new(0.047, 0.0446, 0.0449);
        let (points, normals, colors) =
            crate::geometry::symmetry::tests::cuboid(half, step, |f, _| FACES[f]);
        PointCloud {
            points,
            normals: Some(normals),
            colors: Some(colors),
        }
    }

    /// A frame of the fine printed can under `truth` (320×240, shaded left to right as the
    /// references never were) and the can's mask.
    fn printed_can_frame(truth: &Iso3) -> (RgbdFrame, Vec<bool>) {
        printed_frame(&printed_can(0.035, 0.05, 0.0015), truth)
    }

    /// A frame of the printed cloud `fine` under `truth`, shaded as in [`printed_can_frame`],
    /// and its mask.
    fn printed_frame(fine: &PointCloud, truth: &Iso3) -> (RgbdFrame, Vec<bool>) {
        let k = Intrinsics {
            fx: 300.0,
            fy: 300.0,
            cx: 159.5,
            cy: 119.5,
        };
        let r = render_depth(
            &fine.points,
            fine.normals.as_deref(),
            truth,
            &k,
            (320, 240),
            1,
            0.002,
        );
        let colors = fine.colors.as_ref().unwrap();
        let mut rgb = image::RgbImage::from_pixel(320, 240, image::Rgb([60, 60, 60]));
        let mut depth = vec![900.0f32; 320 * 240];
        for (i, &idx) in r.point_index.iter().enumerate() {
            if idx != NO_POINT {
                let u = i as u32 % 320;
                // Shading the canonical colours never saw.
                let shade = 0.5 + 0.5 * u as f32 / 320.0;
                let c = colors[idx as usize].map(|x| (x as f32 * shade) as u8);
                rgb.put_pixel(u, i as u32 / 320, image::Rgb(c));
                depth[i] = r.depth_m[i] * 1e3;
            }
        }
        let mask: Vec<bool> = depth.iter().map(|&d| d < 800.0).collect();
        let depth = DepthMm {
            width: 320,
            height: 240,
            data: depth,
        };
        let frame = RgbdFrame::new(rgb, depth, k).unwrap();
        (frame, mask)
    }

    /// What a whole polish of the printed can needs: its frame and mask under a true pose, the
    /// coarse canonical cloud, the local cloud of the frame, the turn axes.
    struct CanScene {
        frame: RgbdFrame,
        mask: Vec<bool>,
        canonical: PreparedCloud,
        local: PreparedCloud,
        axes: TurnAxes,
    }

    impl CanScene {
        /// [`polish_top`] of one pose starting at `start`, scored at strides up to `max_stride`:
        /// the polished pose and its turn rival.
        fn polish_from(&self, start: &Iso3, max_stride: u32) -> (Refined, f32) {
            let ctx = ScoringContext::new(
                &self.frame,
                &self.mask,
                &self.canonical,
                0.12,
                0.004,
                max_stride,
            );
            let mut refined = vec![Refined {
                camera_from_object: *start,
                source: Source::Rpm,
                score: ctx.score(start),
                icp_fitness: 0.0,
            }];
            let rival =
                polish_top(&ctx, &self.local, 0.004, &mut refined, 1, Some(&self.axes)).unwrap();
            (refined[0], rival)
        }
    }

    /// The printed can seen under `truth` ([`printed_can_frame`]), made ready for [`polish_top`].
    fn printed_can_scene(truth: &Iso3) -> CanScene {
        printed_scene(
            &printed_can(0.035, 0.05, 0.0015),
            printed_can(0.035, 0.05, 0.004),
            truth,
        )
    }

    /// The printed cloud `fine` seen under `truth` ([`printed_frame`]), with `coarse` (the same
    /// object at a 4 mm step) as the canonical cloud.
    fn printed_scene(fine: &PointCloud, coarse: PointCloud, truth: &Iso3) -> CanScene {
        let (frame, mask) = printed_frame(fine, truth);
        let prepare = |c: PointCloud| PreparedCloud {
            tree: KdTree::new(&c.points).unwrap(),
            features: Vec::new(),
            cloud: c,
        };
        let canonical = prepare(coarse);
        let raw = crate::geometry::cloud::from_rgbd(&frame, Some(&mask)).unwrap();
        let local = prepare(crate::geometry::cloud::voxel_downsample(&raw, 0.004).unwrap());
        let axes = TurnAxes::of_cloud(&canonical.cloud.points, canonical.cloud.normals.as_deref())
            .unwrap();
        CanScene {
            frame,
            mask,
            canonical,
            local,
            axes,
        }
    }

    /// The sweep about the principal axes and the climb find a printed can's roll from a start
    /// turned 110° about its axis, where ICP would stay.
    #[test]
    fn sweep_and_climb_recover_the_roll_of_a_printed_can() {
        let truth = Iso3::new(Vec3::new(0.0, 0.0, 0.45), Vec3::new(1.2, 0.3, 0.0));
        let (frame, mask) = printed_can_frame(&truth);
        let coarse = printed_can(0.035, 0.05, 0.004);
        let canonical = PreparedCloud {
            tree: KdTree::new(&coarse.points).unwrap(),
            features: Vec::new(),
            cloud: coarse,
        };
        let ctx = ScoringContext::new(&frame, &mask, &canonical, 0.12, 0.004, 8);
        let axes = TurnAxes::of_cloud(&canonical.cloud.points, canonical.cloud.normals.as_deref())
            .unwrap();
        assert!(
            axes.centre.coords.norm() < 0.002,
            "centre {:?}",
            axes.centre
        );
        let start_pose = truth * Iso3::rotation(Vec3::new(0.0, 0.0, 110f32.to_radians()));
        let start = Refined {
            camera_from_object: start_pose,
            source: Source::Rpm,
            score: ctx.score(&start_pose),
            icp_fitness: 0.0,
        };
        let turned = top_turns(&ctx, &start, &axes, 1)[0];
        let climbed = climb_rotation(&ctx, &turned, &axes.centre);
        let err = climbed
            .camera_from_object
            .rotation
            .angle_to(&truth.rotation);
        assert!(err < 8f32.to_radians(), "{} deg", err.to_degrees());
        assert!(climbed.score.score > start.score.score + 0.1, "{climbed:?}");
    }

    /// The tracker's polish: a printed near-cube a quarter turn off comes back (its principal
    /// axes, its second moments all alike, point anywhere; its faces do not), and a pose that is
    /// already right is left exactly as it was.
    #[test]
    fn tracked_polish_turns_a_near_cube_back_and_keeps_a_right_pose() {
        let truth = Iso3::new(Vec3::new(0.0, 0.0, 0.5), Vec3::new(0.6, 0.4, 0.2));
        // The canonical cloud misses a quarter of one face, as a fused one misses what no
        // reference saw: its principal axes then leave the faces.
        let full = printed_cube(0.004);
        let seen: Vec<usize> = (0..full.points.len())
            .filter(|&i| {
                let p = full.points[i];
                !(p.z < -0.044 && p.x > 0.0 && p.y > 0.0)
            })
            .collect();
        let canonical = PointCloud {
            points: seen.iter().map(|&i| full.points[i]).collect(),
            normals: full
                .normals
                .as_ref()
                .map(|n| seen.iter().map(|&i| n[i]).collect()),
            colors: full
                .colors
                .as_ref()
                .map(|c| seen.iter().map(|&i| c[i]).collect()),
        };
        let scene = printed_scene(&printed_cube(0.0015), canonical, &truth);
        let ctx = ScoringContext::new(&scene.frame, &scene.mask, &scene.canonical, 0.16, 0.004, 8);
        let start = |pose: Iso3| Refined {
            camera_from_object: pose,
            source: Source::Prior,
            score: ctx.score(&pose),
            icp_fitness: 0.0,
        };
        for axis in [Vec3::z(), Vec3::y()] {
            let mut r = start(truth * Iso3::rotation(axis * 90f32.to_radians()));
            polish_turns(&ctx, &scene.local, 0.004, &mut r, Some(&scene.axes)).unwrap();
            let err = r.camera_from_object.rotation.angle_to(&truth.rotation);
            assert!(
                err < 5f32.to_radians(),
                "{axis:?}: {} deg",
                err.to_degrees()
            );
        }
        let mut right = start(truth);
        let before = right;
        polish_turns(&ctx, &scene.local, 0.004, &mut right, Some(&scene.axes)).unwrap();
        assert_eq!(right, before);
    }

    /// The whole polish: a printed can's pose turned 90° about its axis comes back (the turn
    /// sweep, the climbs and the fine ICP), while the same can unpainted reports a continuous
    /// symmetry (so its roll is not a fact to be corrected) and the printed one does not.
    #[test]
    fn polish_corrects_a_quarter_turn_of_a_printed_can() {
        let truth = Iso3::new(Vec3::new(0.0, 0.0, 0.45), Vec3::new(1.2, 0.3, 0.0));
        let scene = printed_can_scene(&truth);
        let start_pose = truth * Iso3::rotation(Vec3::new(0.0, 0.0, 90f32.to_radians()));
        let (polished, _) = scene.polish_from(&start_pose, 8);
        let err = polished
            .camera_from_object
            .rotation
            .angle_to(&truth.rotation);
        assert!(err < 5f32.to_radians(), "{} deg", err.to_degrees());
        let symmetry = |colors: &[[u8; 3]]| {
            crate::geometry::symmetry::detect(
                &scene.canonical.cloud.points,
                scene.canonical.cloud.normals.as_deref().unwrap(),
                Some(colors),
                0.004,
            )
            .class
        };
        let grey = vec![[150u8, 150, 150]; scene.canonical.cloud.points.len()];
        assert_eq!(symmetry(&grey), SymmetryClass::Continuous);
        let printed = scene.canonical.cloud.colors.as_deref().unwrap();
        assert_eq!(symmetry(printed), SymmetryClass::TextureFixed);
    }

    /// Coloured ICP settles a printed can's roll left between the polish's steps (8° off), and
    /// the answer carries the settled pose's score; started from rolls about the can's axis, it
    /// corrects a roll of 100°.
    #[test]
    fn settling_by_colour_fixes_a_small_roll_of_a_printed_can() {
        let truth = Iso3::new(Vec3::new(0.0, 0.0, 0.45), Vec3::new(1.2, 0.3, 0.0));
        let scene = printed_can_scene(&truth);
        let ctx = ScoringContext::new(&scene.frame, &scene.mask, &scene.canonical, 0.12, 0.004, 2);
        let c = &scene.canonical;
        let field = crate::geometry::colored_icp::colour_field(
            &c.cloud.points,
            c.cloud.normals.as_deref().unwrap(),
            c.cloud.colors.as_deref().unwrap(),
            &c.tree,
        )
        .unwrap();
        let start_pose = truth * Iso3::rotation(Vec3::new(0.0, 0.0, 8f32.to_radians()));
        let mut answer = Refined {
            camera_from_object: start_pose,
            source: Source::Rpm,
            score: ctx.score(&start_pose),
            icp_fitness: 0.0,
        };
        settle_by_colour(&ctx, &scene.local, &field, 0.004, &mut answer, None, false).unwrap();
        let err = answer.camera_from_object.rotation.angle_to(&truth.rotation);
        assert!(err < 2f32.to_radians(), "{} deg", err.to_degrees());
        assert_eq!(answer.score, ctx.score(&answer.camera_from_object));
        // A roll far outside one ICP's reach comes back from the starts about the can's axis.
        let start_pose = truth * Iso3::rotation(Vec3::new(0.0, 0.0, 100f32.to_radians()));
        let answer = Refined {
            camera_from_object: start_pose,
            score: ctx.score(&start_pose),
            ..answer
        };
        let axis = scene.axes.revolution;
        assert!(axis.is_some_and(|(_, dir)| dir.z.abs() > 0.99), "{axis:?}");
        // Screened (the tracker's settle) as well as from every start.
        for screen in [false, true] {
            let mut answer = answer;
            settle_by_colour(&ctx, &scene.local, &field, 0.004, &mut answer, axis, screen).unwrap();
            let err = answer.camera_from_object.rotation.angle_to(&truth.rotation);
            assert!(
                err < 2f32.to_radians(),
                "from 100°, screened {screen}: {} deg",
                err.to_degrees()
            );
        }
        // A roll that holds is the screen's only start: no other roll's print agrees better.
        let right = truth * Iso3::rotation(Vec3::new(0.0, 0.0, 3f32.to_radians()));
        let (point, dir) = axis.unwrap();
        let starts: Vec<Iso3> = std::iter::once(right)
            .chain((1..ROLL_STARTS).map(|k| {
                let angle = k as Real * std::f32::consts::TAU / ROLL_STARTS as Real;
                turned(&right, &point, &dir, angle)
            }))
            .collect();
        let kept = screened_starts(&ctx, &scene.local, &field, 0.004, &starts).unwrap();
        assert_eq!(kept, vec![right], "{} starts kept", kept.len());
    }

    /// Scores carried in from another rendering do not decide the ranking: a far-off pose that
    /// arrives first with a high score loses to the true pose once both are scored again.
    #[test]
    fn the_polish_ranks_by_its_own_scores() {
        let truth = Iso3::new(Vec3::new(0.0, 0.0, 0.45), Vec3::new(1.2, 0.3, 0.0));
        let scene = printed_can_scene(&truth);
        let ctx = ScoringContext::new(&scene.frame, &scene.mask, &scene.canonical, 0.12, 0.004, 2);
        let off = Iso3::translation(0.2, 0.0, 0.0) * truth;
        let carried = |pose: Iso3, score: f32| Refined {
            camera_from_object: pose,
            source: Source::Rpm,
            score: crate::engine::score::PoseScore {
                score,
                ..Default::default()
            },
            icp_fitness: 0.0,
        };
        let mut refined = vec![carried(off, 0.99), carried(truth, 0.01)];
        polish_top(
            &ctx,
            &scene.local,
            0.004,
            &mut refined,
            1,
            Some(&scene.axes),
        )
        .unwrap();
        let miss =
            (refined[0].camera_from_object.translation.vector - truth.translation.vector).norm();
        assert!(miss < 0.01, "{miss} m from the truth");
        assert_eq!(refined[1].score, ctx.score(&refined[1].camera_from_object));
        assert!(refined[0].score.score > refined[1].score.score);
    }

    /// The turn rival says how close a clearly turned pose comes: far below 1 for a printed can
    /// whose print shows, near 1 for the same can unpainted, whose rolls all fit alike.
    #[test]
    fn the_turn_rival_is_high_only_where_nothing_tells_the_roll() {
        let truth = Iso3::new(Vec3::new(0.0, 0.0, 0.45), Vec3::new(1.2, 0.3, 0.0));
        let mut scene = printed_can_scene(&truth);
        let printed = scene.polish_from(&truth, 2).1;
        let n = scene.canonical.cloud.points.len();
        scene.canonical.cloud.colors = Some(vec![[150u8, 150, 150]; n]);
        let plain = scene.polish_from(&truth, 2).1;
        assert!(printed < 0.85, "printed {printed}");
        assert!(plain > 0.95 && plain <= 1.0, "plain {plain}");
    }

    /// Only an object that its print alone fixes is polished finer than the other stages.
    #[test]
    fn only_printed_symmetric_objects_are_polished_finer() {
        assert_eq!(polish_max_stride(SymmetryClass::TextureFixed, 8), 2);
        assert_eq!(polish_max_stride(SymmetryClass::TextureFixed, 1), 1);
        for class in [
            SymmetryClass::None,
            SymmetryClass::Continuous,
            SymmetryClass::Discrete,
        ] {
            assert_eq!(polish_max_stride(class, 8), 8, "{class:?}");
        }
    }

    /// The turning centre is the middle of the extent, not the centroid: a box missing one face
    /// (as a canonical cloud may) keeps its true middle.
    #[test]
    fn principal_axes_centre_is_the_middle_of_the_extent() {
        let (pts, _) = crate::engine::score::tests::box_surface(Vec3::new(0.06, 0.03, 0.02), 0.002);
        let open: Vec<Point3> = pts.into_iter().filter(|p| p.x < 0.0599).collect();
        let (centre, _) = principal_axes(&open).unwrap();
        assert!(centre.coords.norm() < 0.002, "{centre:?}");
    }

    /// A mug: an open cylinder (axis z through the origin) with a handle, a half torus on its
    /// +x side. The handle pulls the principal axes' centre off the body's axis; the fitted
    /// axis of revolution stays on it and replaces the principal axis along z.
    #[test]
    fn revolution_axis_of_a_mug_ignores_the_handle() {
        let (radius, half_height, step) = (0.04, 0.05, 0.002);
        let (mut points, mut normals) = (Vec::new(), Vec::new());
        let around = (std::f32::consts::TAU * radius / step).round() as usize;
        for i in 0..around {
            let a = i as Real * std::f32::consts::TAU / around as Real;
            let mut z = -half_height;
            while z <= half_height {
                points.push(Point3::new(radius * a.cos(), radius * a.sin(), z));
                normals.push(Vec3::new(a.cos(), a.sin(), 0.0));
                z += step;
            }
        }
        // Handle: a tube of radius 8 mm along a half circle of radius 30 mm in the x–z plane,
        // centred on the wall at x = radius.
        let (big, small) = (0.03, 0.008);
        for i in 0..60 {
            let t = -std::f32::consts::FRAC_PI_2 + i as Real * std::f32::consts::PI / 59.0;
            let spine = Vec3::new(radius + big * t.cos(), 0.0, big * t.sin());
            let (e1, e2) = (Vec3::new(t.cos(), 0.0, t.sin()), Vec3::new(0.0, 1.0, 0.0));
            for j in 0..24 {
                let u = j as Real * std::f32::consts::TAU / 24.0;
                let n = e1 * u.cos() + e2 * u.sin();
                points.push(Point3::from(spine + n * small));
                normals.push(n);
            }
        }
        let (centre, _) = principal_axes(&points).unwrap();
        assert!(centre.x > 0.008, "principal centre {centre:?}");
        let (point, axis) = revolution_axis(&points, &normals).unwrap();
        assert!(axis.z.abs() > 0.995, "axis {axis:?}");
        assert!(point.x.abs() < 0.002 && point.y.abs() < 0.002, "{point:?}");
        let axes = TurnAxes::of_cloud(&points, Some(&normals)).unwrap();
        assert!(axes
            .lines
            .iter()
            .any(|(p, a)| a.z.abs() > 0.995 && p.x.abs() < 0.002));
        // A closed can whose flat ends hold a quarter of its normals (axial moment above
        // MAX_AXIAL_NORMAL_MOMENT) still has its axis, found without the caps.
        let can = printed_can(0.035, 0.05, 0.002);
        let (point, axis) = revolution_axis(&can.points, can.normals.as_ref().unwrap()).unwrap();
        assert!(axis.z.abs() > 0.995, "can axis {axis:?}");
        assert!(point.x.abs() < 0.002 && point.y.abs() < 0.002, "{point:?}");
        // So does a squat one, whose caps make the axis the largest eigenvector.
        let squat = printed_can(0.04, 0.03, 0.002);
        let (_, axis) = revolution_axis(&squat.points, squat.normals.as_ref().unwrap()).unwrap();
        assert!(axis.z.abs() > 0.995, "squat can axis {axis:?}");
        // A box has no axis of revolution, nor a cube (caps or not: its sides face 4 ways).
        let (pts, nrm) =
            crate::engine::score::tests::box_surface(Vec3::new(0.03, 0.03, 0.03), 0.003);
        assert!(revolution_axis(&pts, &nrm).is_none());
        let (pts, nrm) =
            crate::engine::score::tests::box_surface(Vec3::new(0.05, 0.04, 0.03), 0.003);
        assert!(revolution_axis(&pts, &nrm).is_none());
    }
}
