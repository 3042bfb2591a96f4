//! Score polishing: a short greedy search over rotations that moves a refined pose to where the
//! render-and-compare score (depth, silhouette and colour) is highest, then a fine ICP.
//!
//! ICP only sees geometry, so on shapes with a symmetry the texture breaks (a printed can
//! turned about its axis, a box turned end for end) it stops wherever it started. The score
//! includes colour agreement, so climbing it recovers the turn that geometry cannot. Only the
//! rotation is searched: translation is what ICP measures well, and the score's optimum in
//! depth is biased by mixed pixels at the silhouette.

use rayon::prelude::*;

use crate::engine::refine::{icp_fine, Refined, ScoringContext};
use crate::error::Result;
use crate::geometry::pipeline::PreparedCloud;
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
        for _ in 0..MOVES_PER_STEP {
            let poses = neighbours(&best.camera_from_object, centre, rot_deg);
            let winner = poses
                .into_iter()
                .zip(ctx.score_all(&poses))
                .max_by(|a, b| a.1.score.total_cmp(&b.1.score));
            match winner {
                Some((pose, score)) if score.score > best.score.score => {
                    best.camera_from_object = pose;
                    best.score = score;
                }
                _ => break,
            }
        }
    }
    best
}

/// Principal axes and centre of a cloud (object frame): the axes about which a shape is most
/// likely to look the same when turned. The centre is the middle of the cloud's extent along
/// each axis (2nd to 98th percentile), not its centroid: a box or can whose canonical cloud
/// misses a face keeps its true middle, so a half turn about it lands on the same silhouette.
pub fn principal_axes(points: &[Point3]) -> Option<(Point3, [Vec3; 3])> {
    if points.len() < 3 {
        return None;
    }
    let n = points.len() as Real;
    let c = points.iter().fold(Vec3::zeros(), |a, p| a + p.coords) / n;
    let mut cov = crate::math::Mat3::zeros();
    for p in points {
        let d = p.coords - c;
        cov += d * d.transpose();
    }
    let eig = (cov / n).symmetric_eigen();
    let axes = [0, 1, 2].map(|i| eig.eigenvectors.column(i).into_owned());
    let mut centre = c;
    for axis in &axes {
        let mut t: Vec<Real> = points.iter().map(|p| (p.coords - c).dot(axis)).collect();
        t.sort_by(|a, b| a.total_cmp(b));
        let lo = t[(t.len() - 1) / 50];
        let hi = t[t.len() - 1 - (t.len() - 1) / 50];
        centre += axis * (0.5 * (lo + hi));
    }
    Some((Point3::from(centre), axes))
}

/// The pose turned by `angle_rad` about `axis` through `centre` (both in the object frame).
fn turned(pose: &Iso3, centre: &Point3, axis: &Vec3, angle_rad: Real) -> Iso3 {
    let r = Iso3::rotation(axis.normalize() * angle_rad);
    let to_centre = Iso3::translation(centre.x, centre.y, centre.z);
    pose * to_centre * r * to_centre.inverse()
}

/// Turn step of the sweep about each principal axis, degrees: coarse enough to stay cheap (33
/// scored poses per polished hypothesis), fine enough that the rotation climb's first step
/// (16°) reaches the optimum from the nearest turn.
const SWEEP_STEP_DEG: Real = 30.0;

/// The best-scoring of a pose and its turns about the cloud's principal axes (a sweep in
/// [`SWEEP_STEP_DEG`] steps, which includes the quarter and half turns): catches the turn about
/// a can's or bottle's axis that only the print tells, and the end-for-end flips of boxes, which
/// no local search reaches.
fn best_turn(ctx: &ScoringContext<'_>, start: &Refined, axes: &(Point3, [Vec3; 3])) -> Refined {
    let turns = (360.0 / SWEEP_STEP_DEG).round() as usize;
    let poses: Vec<Iso3> = axes
        .1
        .iter()
        .flat_map(|axis| {
            (1..turns).map(move |k| {
                turned(
                    &start.camera_from_object,
                    &axes.0,
                    axis,
                    k as Real * std::f32::consts::TAU / turns as Real,
                )
            })
        })
        .collect();
    let mut best = *start;
    for (pose, score) in poses.iter().zip(ctx.score_all(&poses)) {
        if score.score > best.score.score {
            best.camera_from_object = *pose;
            best.score = score;
        }
    }
    best
}

/// Polishes the first `top` refined poses (best first on input): rotation climb, fine ICP of
/// the local cloud, re-score; keeps whichever of before/after scores higher, then re-sorts.
pub fn polish_top(
    ctx: &ScoringContext<'_>,
    local: &PreparedCloud,
    voxel_m: Real,
    refined: &mut [Refined],
    top: usize,
) -> Result<()> {
    let n = top.min(refined.len());
    let Some(axes) = principal_axes(&ctx.canonical.cloud.points) else {
        refined.sort_by(|a, b| b.score.score.total_cmp(&a.score.score));
        return Ok(());
    };
    // Each of the top poses is polished on its own: all of them at once, over all cores.
    refined[..n]
        .par_iter_mut()
        .try_for_each(|r| -> Result<()> {
            let turned = best_turn(ctx, r, &axes);
            let climbed = climb_rotation(ctx, &turned, &axes.0);
            if climbed.camera_from_object == r.camera_from_object {
                return Ok(());
            }
            let (pose, icp_fitness) =
                icp_fine(local, ctx.canonical, &climbed.camera_from_object, voxel_m)?;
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
        })?;
    refined.sort_by(|a, b| b.score.score.total_cmp(&a.score.score));
    Ok(())
}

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
        let (mut points, mut normals, mut colors) = (Vec::new(), Vec::new(), Vec::new());
        let around = (std::f32::consts::TAU * radius / step).round() as usize;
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
        for i in 0..around {
            let a = i as Real * std::f32::consts::TAU / around as Real;
            let (c, s) = (a.cos(), a.sin());
            let mut z = -half_height;
            while z <= half_height {
                points.push(Point3::new(radius * c, radius * s, z));
                normals.push(Vec3::new(c, s, 0.0));
                colors.push(sector(a));
                z += step;
            }
        }
        for sign in [-1.0, 1.0] {
            let mut x = -radius;
            while x <= radius {
                let mut y = -radius;
                while y <= radius {
                    if x * x + y * y <= radius * radius {
                        points.push(Point3::new(x, y, sign * half_height));
                        normals.push(Vec3::new(0.0, 0.0, sign));
                        colors.push([128, 128, 128]);
                    }
                    y += step;
                }
                x += step;
            }
        }
        PointCloud {
            points,
            normals: Some(normals),
            colors: Some(colors),
        }
    }

    /// The sweep about the principal axes and the climb find a printed can's roll from a start
    /// turned 110° about its axis, where ICP would stay.
    #[test]
    fn sweep_and_climb_recover_the_roll_of_a_printed_can() {
        let k = Intrinsics {
            fx: 300.0,
            fy: 300.0,
            cx: 159.5,
            cy: 119.5,
        };
        let fine = printed_can(0.035, 0.05, 0.0015);
        let truth = Iso3::new(Vec3::new(0.0, 0.0, 0.45), Vec3::new(1.2, 0.3, 0.0));
        let r = render_depth(
            &fine.points,
            fine.normals.as_deref(),
            &truth,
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
        let coarse = printed_can(0.035, 0.05, 0.004);
        let canonical = PreparedCloud {
            tree: KdTree::new(&coarse.points).unwrap(),
            features: Vec::new(),
            cloud: coarse,
        };
        let ctx = ScoringContext::new(&frame, &mask, &canonical, 0.12, 0.004, 8);
        let axes = principal_axes(&canonical.cloud.points).unwrap();
        assert!(axes.0.coords.norm() < 0.002, "centre {:?}", axes.0);
        let start_pose = truth * Iso3::rotation(Vec3::new(0.0, 0.0, 110f32.to_radians()));
        let start = Refined {
            camera_from_object: start_pose,
            source: Source::Rpm,
            score: ctx.score(&start_pose),
            icp_fitness: 0.0,
        };
        let turned = best_turn(&ctx, &start, &axes);
        let climbed = climb_rotation(&ctx, &turned, &axes.0);
        let err = climbed
            .camera_from_object
            .rotation
            .angle_to(&truth.rotation);
        assert!(err < 8f32.to_radians(), "{} deg", err.to_degrees());
        assert!(climbed.score.score > start.score.score + 0.1, "{climbed:?}");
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
}
