//! Coloured ICP (Park, Zhou and Koltun, "Colored Point Cloud Registration Revisited", ICCV
//! 2017): point-to-plane geometry plus a photometric term on the target's colour, continued
//! over each target point's tangent plane by its colour gradient, so that the print pins the
//! degrees of freedom the shape leaves free (the roll of a printed can about its axis).
//!
//! The colour compared is chromaticity (the red and green shares of a point's brightness), not
//! intensity: it divides out the shading, which differs between the views fused into a
//! canonical cloud and the query, and would otherwise pull the pose toward matching light
//! instead of print.

use nalgebra::{Vector3, Vector6};
use rayon::prelude::*;

use super::cloud::check_points;
use super::icp::{
    finished, settled, symmetric_from_lower, update_from_twist, IcpResult, RobustKernel,
};
use super::kabsch::check_transform;
use super::kdtree::KdTree;
use crate::error::{Error, Result};
use crate::math::{Iso3, Point3, Vec3};

/// Colour channels compared: the red and green shares of the brightness.
const CHANNELS: usize = 2;
/// Brightness (r + g + b) below which a point's chromaticity is too noisy to compare.
const MIN_BRIGHTNESS: u32 = 60;
/// Neighbours (the point included) of a target point's colour-gradient fit.
const GRADIENT_NEIGHBOURS: usize = 12;
/// Fewest neighbours with a usable colour for a gradient fit; fewer leave the gradient 0.
const MIN_GRADIENT_NEIGHBOURS: usize = 4;
/// Source points per parallel work item (fixed, so sums do not depend on the thread count).
const CHUNK: usize = 256;
/// Largest squared chromaticity residual a pair adds to the colour cost.
const COLOUR_COST_CAP: f64 = 0.01;
/// Marks a source point without a previous neighbour.
const NO_GUESS: u32 = u32::MAX;

/// Red and green shares of a colour's brightness, `None` when it is too dark to tell; shared
/// with the rendered score's colour agreement ([`crate::engine::appearance`]).
#[inline]
pub fn chromaticity(c: [u8; 3]) -> Option<[f64; CHANNELS]> {
    let sum = c[0] as u32 + c[1] as u32 + c[2] as u32;
    (sum >= MIN_BRIGHTNESS).then(|| {
        let s = sum as f64;
        [c[0] as f64 / s, c[1] as f64 / s]
    })
}

/// [`chromaticity`] in the storage precision of the field and the source points.
#[inline]
fn chromaticity_f32(c: [u8; 3]) -> Option<[f32; CHANNELS]> {
    chromaticity(c).map(|v| v.map(|x| x as f32))
}

/// A target cloud's colour as a field over its surface: per point, its chromaticity (`None`
/// where too dark) and each channel's gradient in the point's tangent plane (per metre).
#[derive(Debug, Clone, PartialEq)]
pub struct ColourField {
    /// Chromaticity per point.
    pub values: Vec<Option<[f32; CHANNELS]>>,
    /// Tangent-plane gradient of each channel per point, 1/metre (zero where unknown).
    pub gradients: Vec<[Vec3; CHANNELS]>,
}

/// The colour field of a cloud with normals and colours: each point's gradient is the least-
/// squares plane through its [`GRADIENT_NEIGHBOURS`] nearest neighbours' colours, projected
/// onto its tangent plane (the paper's eq. 10 with the normal constraint solved exactly).
pub fn colour_field(
    points: &[Point3],
    normals: &[Vec3],
    colors: &[[u8; 3]],
    tree: &KdTree,
) -> Result<ColourField> {
    check_points(points, "points")?;
    if normals.len() != points.len() || colors.len() != points.len() || tree.len() != points.len() {
        return Err(Error::invalid(
            "colors",
            "need one normal and one colour per point and a tree over the points",
        ));
    }
    let values: Vec<Option<[f32; CHANNELS]>> =
        colors.iter().map(|&c| chromaticity_f32(c)).collect();
    let gradients = points
        .par_iter()
        .zip(normals.par_iter())
        .zip(values.par_iter())
        .map_init(Vec::new, |near, ((p, n), value)| {
            let Some(value) = value else {
                return [Vec3::zeros(); CHANNELS];
            };
            tree.knn_into(p, GRADIENT_NEIGHBOURS, near);
            tangent_gradient(
                p,
                n,
                value,
                near.iter().map(|&(j, _)| (&points[j], values[j])),
            )
        })
        .collect();
    Ok(ColourField { values, gradients })
}

/// Least-squares gradient of each channel over the tangent plane at `p` (normal `n`, value
/// `value`) from neighbours' positions and values; zero with too few usable neighbours or a
/// degenerate spread.
fn tangent_gradient<'a>(
    p: &Point3,
    n: &Vec3,
    value: &[f32; CHANNELS],
    neighbours: impl Iterator<Item = (&'a Point3, Option<[f32; CHANNELS]>)>,
) -> [Vec3; CHANNELS] {
    let zero = [Vec3::zeros(); CHANNELS];
    let n = n.cast::<f64>();
    let helper = if n.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let u = n.cross(&helper).normalize();
    let v = n.cross(&u);
    let (mut sxx, mut sxy, mut syy) = (0f64, 0f64, 0f64);
    let mut rhs = [[0f64; 2]; CHANNELS];
    let mut count = 0usize;
    for (q, qv) in neighbours {
        let Some(qv) = qv else { continue };
        let o = (q - p).cast::<f64>();
        let (x, y) = (o.dot(&u), o.dot(&v));
        if x == 0.0 && y == 0.0 {
            continue;
        }
        sxx += x * x;
        sxy += x * y;
        syy += y * y;
        for c in 0..CHANNELS {
            let d = (qv[c] - value[c]) as f64;
            rhs[c][0] += x * d;
            rhs[c][1] += y * d;
        }
        count += 1;
    }
    let det = sxx * syy - sxy * sxy;
    // A spread along one line only fixes the gradient along it: no fit.
    if count + 1 < MIN_GRADIENT_NEIGHBOURS || det <= 1e-6 * (sxx + syy).powi(2) {
        return zero;
    }
    let mut out = zero;
    for c in 0..CHANNELS {
        let a = (syy * rhs[c][0] - sxy * rhs[c][1]) / det;
        let b = (sxx * rhs[c][1] - sxy * rhs[c][0]) / det;
        out[c] = (u * a + v * b).cast::<f32>();
    }
    out
}

/// Coloured-ICP settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ColouredIcpParams {
    /// Pairs farther apart than this are ignored, metres.
    pub max_correspondence_m: f32,
    /// Iteration cap.
    pub max_iterations: usize,
    /// Weight of the geometric term, in (0, 1]; the photometric term gets the rest (the
    /// paper's λ).
    pub geometric_share: f64,
    /// Kernel on the plane residuals (metres).
    pub geometric_kernel: RobustKernel,
    /// Kernel on the chromaticity residuals.
    pub colour_kernel: RobustKernel,
    /// Stop when an update turns less than this (radians) and moves less than `min_translation_m`.
    pub min_rotation_rad: f64,
    /// See `min_rotation_rad`; metres.
    pub min_translation_m: f64,
}

/// One chunk's sums: the geometric and the photometric normal equations (lower triangles),
/// their right-hand sides, and the geometric pair count.
#[derive(Clone, Copy)]
struct Sums {
    geometric: [f64; 21],
    geometric_b: Vector6<f64>,
    colour: [f64; 21],
    colour_b: Vector6<f64>,
    pairs: usize,
    /// Sum of the truncated squared chromaticity residuals, and their count.
    colour_cost: f64,
    colour_pairs: usize,
}

impl Sums {
    fn zero() -> Self {
        Self {
            geometric: [0.0; 21],
            geometric_b: Vector6::zeros(),
            colour: [0.0; 21],
            colour_b: Vector6::zeros(),
            pairs: 0,
            colour_cost: 0.0,
            colour_pairs: 0,
        }
    }

    fn add(&mut self, o: &Sums) {
        for (a, x) in self.geometric.iter_mut().zip(&o.geometric) {
            *a += x;
        }
        for (a, x) in self.colour.iter_mut().zip(&o.colour) {
            *a += x;
        }
        self.geometric_b += o.geometric_b;
        self.colour_b += o.colour_b;
        self.pairs += o.pairs;
        self.colour_cost += o.colour_cost;
        self.colour_pairs += o.colour_pairs;
    }
}

/// Adds `w · jᵀj` and `−w · j · r` to normal equations.
#[inline]
fn accumulate(lower: &mut [f64; 21], b: &mut Vector6<f64>, j: &Vector6<f64>, r: f64, w: f64) {
    let wj = w * j;
    let mut k = 0;
    for row in 0..6 {
        for col in 0..=row {
            lower[k] += wj[row] * j[col];
            k += 1;
        }
    }
    *b -= wj * r;
}

/// A direction of the pose update is left free by the geometry when its curvature, in units
/// where a turn counts as the displacement it causes at the cloud's radius, is below this
/// share of the stiffest direction's.
const FREE_DIRECTION_SHARE: f64 = 0.02;

/// The update of one iteration: geometry decides every direction it pins; the photometric term
/// acts only on the directions the geometric curvature leaves free (the paper's joint
/// objective restricted to them), so the print corrects the roll of a can without pulling the
/// pose that the shape already fixes toward the colours' blur. `lever_m` makes turns and moves
/// comparable. `None` when the system is singular.
fn update(s: &Sums, lever_m: f64, max_step_m: f64) -> Option<Vector6<f64>> {
    let scale = Vector6::new(1.0 / lever_m, 1.0 / lever_m, 1.0 / lever_m, 1.0, 1.0, 1.0);
    let scaling = nalgebra::Matrix6::from_diagonal(&scale);
    let hg = scaling * symmetric_from_lower(&s.geometric) * scaling;
    let hc = scaling * symmetric_from_lower(&s.colour) * scaling;
    let (bg, bc) = (scaling * s.geometric_b, scaling * s.colour_b);
    let eigen = hg.symmetric_eigen();
    let stiffest = eigen.eigenvalues.max();
    let mut free = nalgebra::Matrix6::<f64>::zeros();
    for k in 0..6 {
        if eigen.eigenvalues[k] < FREE_DIRECTION_SHARE * stiffest {
            let e = eigen.eigenvectors.column(k);
            free += e * e.transpose();
        }
    }
    let h = hg + free * hc * free;
    let b = bg + free * bc;
    let step = h.cholesky()?.solve(&b);
    // A pair found within the correspondence distance says nothing about a point moved farther:
    // the step is shortened to half of it (in the scaled units, a turn as its displacement).
    let length = step.norm();
    let step = if length > max_step_m {
        step * (max_step_m / length)
    } else {
        step
    };
    Some(scaling * step)
}

/// What coloured ICP ends with.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ColouredIcpResult {
    /// The refined transform and its geometric fit.
    pub icp: IcpResult,
    /// Mean truncated squared chromaticity residual of the last iteration's pairs (infinite
    /// without any): how well the print agrees where the pose ended.
    pub colour_cost: f64,
}

/// Refines `init` (`target_from_source`) by coloured ICP: `source` with its colours against a
/// target with normals and a [`ColourField`]. Source points too dark for a chromaticity take
/// part in the geometric term only.
#[allow(clippy::too_many_arguments)]
pub fn icp_coloured(
    source: &[Point3],
    source_colors: &[[u8; 3]],
    target: &[Point3],
    target_normals: &[Vec3],
    field: &ColourField,
    target_tree: &KdTree,
    init: &Iso3,
    params: &ColouredIcpParams,
) -> Result<ColouredIcpResult> {
    check_points(source, "source")?;
    check_points(target, "target")?;
    check_transform(init, "init")?;
    if source_colors.len() != source.len() {
        return Err(Error::invalid(
            "source_colors",
            "need one colour per source point",
        ));
    }
    if target_normals.len() != target.len()
        || field.values.len() != target.len()
        || field.gradients.len() != target.len()
        || target_tree.len() != target.len()
    {
        return Err(Error::invalid(
            "field",
            "need one normal and one colour value per target point and a tree over the target",
        ));
    }
    if !(params.max_correspondence_m.is_finite() && params.max_correspondence_m > 0.0) {
        return Err(Error::invalid("max_correspondence_m", "must be > 0"));
    }
    if !(params.geometric_share > 0.0 && params.geometric_share <= 1.0) {
        return Err(Error::invalid("geometric_share", "must be in (0, 1]"));
    }
    let source_values: Vec<Option<[f32; CHANNELS]>> =
        source_colors.iter().map(|&c| chromaticity_f32(c)).collect();
    // Turns are about the target's centroid, so that they and moves separate.
    let centre = target
        .iter()
        .fold(Vector3::<f64>::zeros(), |a, p| a + p.coords.cast::<f64>())
        / target.len() as f64;
    let lever_m = (target
        .iter()
        .map(|p| (p.coords.cast::<f64>() - centre).norm_squared())
        .sum::<f64>()
        / target.len() as f64)
        .sqrt()
        .max(1e-6);
    let (wg, wc) = (params.geometric_share, 1.0 - params.geometric_share);
    let max2 = params.max_correspondence_m * params.max_correspondence_m;
    let mut t = *init;
    let mut iterations = 0;
    let mut last_nn = vec![NO_GUESS; source.len()];
    let mut colour_cost = f64::INFINITY;
    for _ in 0..params.max_iterations {
        iterations += 1;
        let m = t;
        let partial: Vec<Sums> = source
            .par_chunks(CHUNK)
            .zip(source_values.par_chunks(CHUNK))
            .zip(last_nn.par_chunks_mut(CHUNK))
            .map(|((points, values), guesses)| {
                let mut sums = Sums::zero();
                for ((s, sv), guess) in points.iter().zip(values).zip(guesses) {
                    let ps = m * s;
                    let hint = (*guess != NO_GUESS).then_some(*guess as usize);
                    let Some((j, _)) = target_tree.nearest_within(&ps, max2, hint) else {
                        continue;
                    };
                    *guess = j as u32;
                    let nt = target_normals[j].cast::<f64>();
                    let pt = target[j].coords.cast::<f64>();
                    let p = ps.coords.cast::<f64>();
                    let arm = p - centre;
                    let rg = (p - pt).dot(&nt);
                    let w = params.geometric_kernel.weight(rg);
                    if w > 0.0 {
                        let c = arm.cross(&nt);
                        let jg = Vector6::new(c.x, c.y, c.z, nt.x, nt.y, nt.z);
                        accumulate(&mut sums.geometric, &mut sums.geometric_b, &jg, rg, wg * w);
                        sums.pairs += 1;
                    }
                    let (Some(sv), Some(tv)) = (sv, field.values[j]) else {
                        continue;
                    };
                    // The target's colour continued to the source point's foot on its plane.
                    let foot = p - nt * rg;
                    for ch in 0..CHANNELS {
                        let g = field.gradients[j][ch].cast::<f64>();
                        let rc = tv[ch] as f64 + g.dot(&(foot - pt)) - sv[ch] as f64;
                        sums.colour_cost += rc.powi(2).min(COLOUR_COST_CAP);
                        sums.colour_pairs += 1;
                        let w = params.colour_kernel.weight(rc);
                        if w <= 0.0 {
                            continue;
                        }
                        let c = arm.cross(&g);
                        let jc = Vector6::new(c.x, c.y, c.z, g.x, g.y, g.z);
                        accumulate(&mut sums.colour, &mut sums.colour_b, &jc, rc, wc * w);
                    }
                }
                sums
            })
            .collect();
        let mut sums = Sums::zero();
        for p in &partial {
            sums.add(p);
        }
        if sums.colour_pairs > 0 {
            colour_cost = sums.colour_cost / sums.colour_pairs as f64;
        }
        if sums.pairs < 6 {
            break;
        }
        let Some(xi) = update(&sums, lever_m, 0.5 * params.max_correspondence_m as f64) else {
            break;
        };
        t = update_from_twist(&xi, &centre) * t;
        if settled(&xi, params.min_rotation_rad, params.min_translation_m) {
            break;
        }
    }
    Ok(ColouredIcpResult {
        icp: finished(
            source,
            &last_nn,
            target_tree,
            &t,
            params.max_correspondence_m,
            iterations,
        ),
        colour_cost,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::icp::{icp_point_to_plane, IcpParams};
    use crate::geometry::symmetry::tests::cylinder;
    use crate::math::Real;

    /// A can's side printed with a colour that turns with the angle about its axis (grey caps).
    fn printed(a: Real, _: &Point3, n: &Vec3) -> [u8; 3] {
        if n.z != 0.0 {
            return [128, 128, 128];
        }
        [
            (128.0 + 90.0 * a.cos()) as u8,
            (128.0 + 90.0 * a.sin()) as u8,
            110,
        ]
    }

    fn plain(_: Real, _: &Point3, _: &Vec3) -> [u8; 3] {
        [150, 150, 150]
    }

    /// Coloured ICP of a finely sampled, darker half of a can (what a camera sees) against its
    /// coarse canonical cloud, from the true pose turned 12° about the axis; returns the
    /// remaining roll of coloured and of point-to-plane ICP, degrees.
    fn remaining_roll(paint: fn(Real, &Point3, &Vec3) -> [u8; 3]) -> (Real, Real) {
        let (target, normals, colors) = cylinder(0.035, 0.05, 0.004, paint);
        let tree = KdTree::new(&target).unwrap();
        let field = colour_field(&target, &normals, &colors, &tree).unwrap();
        let camera_from_object = Iso3::new(Vec3::new(0.0, 0.0, 0.5), Vec3::new(1.3, 0.0, 0.0));
        let (fine, fine_normals, fine_colors) = cylinder(0.035, 0.05, 0.0015, paint);
        let (mut source, mut source_colors) = (Vec::new(), Vec::new());
        for ((p, n), c) in fine.iter().zip(&fine_normals).zip(&fine_colors) {
            let in_camera = camera_from_object * p;
            // Seen from the camera, in a light that the canonical colours never saw.
            if (camera_from_object * n).dot(&in_camera.coords) < 0.0 {
                source.push(in_camera);
                source_colors.push(c.map(|x| (x as f32 * 0.6) as u8));
            }
        }
        let truth = camera_from_object.inverse();
        let start = Iso3::rotation(Vec3::new(0.0, 0.0, 12f32.to_radians())) * truth;
        let coloured = icp_coloured(
            &source,
            &source_colors,
            &target,
            &normals,
            &field,
            &tree,
            &start,
            &ColouredIcpParams {
                max_correspondence_m: 0.008,
                max_iterations: 30,
                geometric_share: 0.968,
                geometric_kernel: RobustKernel::Tukey(0.008),
                colour_kernel: RobustKernel::Huber(0.05),
                min_rotation_rad: 1e-5,
                min_translation_m: 1e-6,
            },
        )
        .unwrap();
        let geometric = icp_point_to_plane(
            &source,
            &target,
            &normals,
            &tree,
            &start,
            &IcpParams {
                max_correspondence_m: 0.008,
                kernel: RobustKernel::Tukey(0.008),
                ..Default::default()
            },
        )
        .unwrap();
        let roll = |r: &IcpResult| {
            r.target_from_source
                .rotation
                .angle_to(&truth.rotation)
                .to_degrees()
        };
        (roll(&coloured.icp), roll(&geometric))
    }

    /// The print corrects a roll that geometry leaves where it started, under other light.
    #[test]
    fn coloured_icp_corrects_the_roll_of_a_printed_can() {
        let (coloured, geometric) = remaining_roll(printed);
        assert!(coloured < 1.0, "coloured ICP left {coloured}°");
        assert!(geometric > 8.0, "point-to-plane ICP left {geometric}°");
    }

    /// Without print, coloured ICP is point-to-plane ICP: the roll stays where it started
    /// (it is not a fact the data holds), it does not wander.
    #[test]
    fn coloured_icp_leaves_the_roll_of_a_plain_can_alone() {
        let (coloured, _) = remaining_roll(plain);
        assert!((coloured - 12.0).abs() < 1.0, "roll {coloured}°");
    }

    /// On a flat patch whose red share grows linearly along x, the fitted gradient is that
    /// slope, along x, in the plane.
    #[test]
    fn colour_gradient_of_a_linear_ramp() {
        let (mut points, mut colors) = (Vec::new(), Vec::new());
        for i in 0..30 {
            for j in 0..30 {
                let (x, y) = (i as Real * 0.002, j as Real * 0.002);
                points.push(Point3::new(x, y, 0.0));
                // r + g + b = 300, red share 0.2 + 5·x (per metre).
                let r = (300.0 * (0.2 + 5.0 * x)).round();
                colors.push([r as u8, (200.0 - r).max(0.0) as u8, 100]);
            }
        }
        let normals = vec![Vec3::z(); points.len()];
        let tree = KdTree::new(&points).unwrap();
        let field = colour_field(&points, &normals, &colors, &tree).unwrap();
        let g = field.gradients[15 * 30 + 15][0];
        assert!(
            (g.x - 5.0).abs() < 0.3 && g.y.abs() < 0.3 && g.z.abs() < 1e-4,
            "{g:?}"
        );
        assert!(colour_field(&points, &normals[1..], &colors, &tree).is_err());
    }
}
