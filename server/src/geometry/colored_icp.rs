//! Coloured ICP after Park, Zhou and Koltun ("Colored Point Cloud Registration Revisited",
//! ICCV 2017): point-to-plane ICP plus a photometric term on the target's intensity field,
//! which pins down the rotations that the shape leaves free (a printed can about its axis).
//!
//! The target carries, per point, its intensity and the intensity gradient in its tangent
//! plane ([`ColourField`]); a source point's photometric residual is the target's intensity
//! continued linearly to where the point lands, against the point's own intensity. The query's
//! light differs from the references', so each iteration first fits the source intensities as
//! a gain and offset of the target's (least squares over the pairs) and compares after it.
//! [`rotational_ambiguity`] says when the geometric term alone cannot fix a rotation.

use nalgebra::{Matrix3, Matrix6, Rotation3, Translation3, UnitQuaternion, Vector3, Vector6};
use rayon::prelude::*;

use super::kdtree::KdTree;
use crate::error::{Error, Result};
use crate::math::{Iso3, Point3, Vec3};

/// Neighbours of each target point that its intensity gradient is fitted to.
const GRADIENT_NEIGHBOURS: usize = 10;
/// An intensity step (0–1 scale) that weighs as much as one correspondence distance of depth:
/// the photometric term decides only where geometry is nearly flat.
const INTENSITY_SCALE: f64 = 0.1;
/// Smallest share of the rotational stiffness the weakest rotation axis may have before the
/// shape counts as ambiguous about it (a cylinder has almost none about its axis).
pub const AMBIGUOUS_STIFFNESS_SHARE: f64 = 0.02;

/// Intensity of a colour on a 0–1 scale (the mean of the channels).
#[inline]
pub fn intensity(c: [u8; 3]) -> f32 {
    (c[0] as f32 + c[1] as f32 + c[2] as f32) / (3.0 * 255.0)
}

/// Per target point: intensity and its gradient in the point's tangent plane (per metre).
#[derive(Debug, Clone, PartialEq)]
pub struct ColourField {
    /// Intensity, 0–1.
    pub intensity: Vec<f32>,
    /// Gradient of the intensity along the surface, per metre, perpendicular to the normal.
    pub gradient: Vec<Vec3>,
}

impl ColourField {
    /// Fits each point's gradient to its neighbours' intensities projected onto its tangent
    /// plane (least squares, the normal component held at zero).
    pub fn of_cloud(
        points: &[Point3],
        normals: &[Vec3],
        colors: &[[u8; 3]],
        tree: &KdTree,
    ) -> Result<Self> {
        if normals.len() != points.len() || colors.len() != points.len() {
            return Err(Error::invalid(
                "colour field",
                "needs one normal and one colour per point",
            ));
        }
        let intensity: Vec<f32> = colors.iter().map(|&c| intensity(c)).collect();
        let gradient = points
            .par_iter()
            .zip(normals.par_iter())
            .map_init(Vec::new, |near, (p, n)| {
                tree.knn_into(p, GRADIENT_NEIGHBOURS + 1, near);
                let i0 = intensity[near.first().map_or(0, |x| x.0)] as f64;
                let n = n.cast::<f64>();
                let (mut a, mut b) = (n * n.transpose(), Vector3::<f64>::zeros());
                for &(j, _) in near.iter().skip(1) {
                    let d = (points[j] - p).cast::<f64>();
                    let v = d - n * d.dot(&n);
                    a += v * v.transpose();
                    b += v * (intensity[j] as f64 - i0);
                }
                let g = a.try_inverse().map_or(Vector3::zeros(), |inv| inv * b);
                let g = g - n * g.dot(&n);
                Vec3::new(g.x as f32, g.y as f32, g.z as f32)
            })
            .collect();
        Ok(Self {
            intensity,
            gradient,
        })
    }
}

/// The target side of a coloured registration.
pub struct ColourTarget<'a> {
    /// Points.
    pub points: &'a [Point3],
    /// Unit normals, one per point.
    pub normals: &'a [Vec3],
    /// Intensity field, one entry per point.
    pub field: &'a ColourField,
    /// Tree over `points`.
    pub tree: &'a KdTree,
}

/// The refined transform and its fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ColoredIcpResult {
    /// Refined `target_from_source`.
    pub target_from_source: Iso3,
    /// Share of source points with a target point within the correspondence distance.
    pub fitness: f64,
}

/// Refines `init` (target_from_source) by the joint geometric and photometric objective;
/// `source_intensity` holds one intensity per source point. Residuals beyond
/// `max_correspondence_m` (or the matching intensity step) get no weight (Tukey).
pub fn colored_icp(
    source: &[Point3],
    source_intensity: &[f32],
    target: &ColourTarget<'_>,
    init: &Iso3,
    max_correspondence_m: f32,
    iterations: usize,
) -> Result<ColoredIcpResult> {
    if source_intensity.len() != source.len() {
        return Err(Error::invalid(
            "source_intensity",
            "needs one intensity per source point",
        ));
    }
    if !(max_correspondence_m.is_finite() && max_correspondence_m > 0.0) {
        return Err(Error::invalid("max_correspondence_m", "must be > 0"));
    }
    let max2 = max_correspondence_m * max_correspondence_m;
    let sigma_g = max_correspondence_m as f64;
    let mut t = *init;
    let (mut gain, mut offset) = (1.0f64, 0.0f64);
    let mut fitness = 0.0;
    for _ in 0..iterations {
        let m = t;
        let pairs: Vec<Option<(usize, Point3)>> = source
            .par_iter()
            .map(|s| {
                let p = m * s;
                target
                    .tree
                    .nearest_within(&p, max2, None)
                    .map(|(j, _)| (j, p))
            })
            .collect();
        let matched = pairs.iter().flatten().count();
        fitness = matched as f64 / source.len().max(1) as f64;
        if matched < 12 {
            break;
        }
        let (h, g) = normal_equations(&pairs, source_intensity, target, gain, offset, sigma_g);
        (gain, offset) = brightness_fit(&pairs, source_intensity, target);
        let Some(xi) = h.cholesky().map(|c| c.solve(&g)) else {
            break;
        };
        let omega = Vector3::new(xi[0], xi[1], xi[2]);
        let v = Vector3::new(xi[3], xi[4], xi[5]);
        let dr = Rotation3::new(omega);
        t = Iso3::from_parts(
            Translation3::new(v.x as f32, v.y as f32, v.z as f32),
            UnitQuaternion::from_rotation_matrix(&dr.cast::<f32>()),
        ) * t;
        if omega.norm() < 1e-6 && v.norm() < 1e-7 {
            break;
        }
    }
    Ok(ColoredIcpResult {
        target_from_source: t,
        fitness,
    })
}

/// Tukey's biweight of a residual already divided by its scale.
#[inline]
fn tukey(r: f64) -> f64 {
    if r.abs() >= 1.0 {
        0.0
    } else {
        let u = 1.0 - r * r;
        u * u
    }
}

/// The Gauss–Newton system of one iteration (twist order: rotation, translation), both terms
/// scaled to unit size: depth by `sigma_g`, intensity by [`INTENSITY_SCALE`].
fn normal_equations(
    pairs: &[Option<(usize, Point3)>],
    source_intensity: &[f32],
    target: &ColourTarget<'_>,
    gain: f64,
    offset: f64,
    sigma_g: f64,
) -> (Matrix6<f64>, Vector6<f64>) {
    pairs
        .par_iter()
        .zip(source_intensity.par_iter())
        .fold(
            || (Matrix6::<f64>::zeros(), Vector6::<f64>::zeros()),
            |(mut h, mut g), (pair, &i_s)| {
                let Some((j, p)) = pair else {
                    return (h, g);
                };
                let p64 = p.coords.cast::<f64>();
                let q = target.points[*j].coords.cast::<f64>();
                let n = target.normals[*j].cast::<f64>();
                let d = target.field.gradient[*j].cast::<f64>();
                let r_g = (p64 - q).dot(&n) / sigma_g;
                let jg =
                    Vector6::from_iterator(p64.cross(&n).iter().chain(n.iter()).copied()) / sigma_g;
                let predicted = target.field.intensity[*j] as f64 + d.dot(&(p64 - q));
                let r_c = (gain * predicted + offset - i_s as f64) / INTENSITY_SCALE;
                let jc = Vector6::from_iterator(p64.cross(&d).iter().chain(d.iter()).copied())
                    * (gain / INTENSITY_SCALE);
                let (wg, wc) = (tukey(r_g), tukey(r_c / 3.0));
                h += jg * jg.transpose() * wg + jc * jc.transpose() * wc;
                g -= jg * (r_g * wg) + jc * (r_c * wc);
                (h, g)
            },
        )
        .reduce(
            || (Matrix6::zeros(), Vector6::zeros()),
            |a, b| (a.0 + b.0, a.1 + b.1),
        )
}

/// Gain and offset that map the target's intensities onto the source's over the pairs
/// (least squares), so that a change of light does not read as a turn.
fn brightness_fit(
    pairs: &[Option<(usize, Point3)>],
    source_intensity: &[f32],
    target: &ColourTarget<'_>,
) -> (f64, f64) {
    let (mut n, mut sx, mut sy, mut sxx, mut sxy) = (0f64, 0f64, 0f64, 0f64, 0f64);
    for (pair, &y) in pairs.iter().zip(source_intensity) {
        if let Some((j, _)) = pair {
            let x = target.field.intensity[*j] as f64;
            let y = y as f64;
            n += 1.0;
            sx += x;
            sy += y;
            sxx += x * x;
            sxy += x * y;
        }
    }
    let var = sxx - sx * sx / n.max(1.0);
    if n < 2.0 || var < 1e-6 * n {
        return (1.0, 0.0);
    }
    let gain = ((sxy - sx * sy / n) / var).clamp(0.25, 4.0);
    (gain, (sy - gain * sx) / n)
}

/// How weakly the point-to-plane fit of `source` (under `target_from_source`) constrains its
/// weakest rotation: the smallest eigenvalue of the rotational block of the geometric normal
/// matrix over the largest, with the rotation axis it belongs to (target frame). Near 0 about
/// a cylinder's axis, well above [`AMBIGUOUS_STIFFNESS_SHARE`] for a box.
pub fn rotational_ambiguity(
    source: &[Point3],
    target_points: &[Point3],
    target_normals: &[Vec3],
    tree: &KdTree,
    target_from_source: &Iso3,
    max_correspondence_m: f32,
) -> Option<(f64, Vec3)> {
    let max2 = max_correspondence_m * max_correspondence_m;
    let mut matched = 0usize;
    let mut centre = Vector3::<f64>::zeros();
    let landed: Vec<(Vector3<f64>, Vector3<f64>)> = source
        .iter()
        .filter_map(|s| {
            let p = target_from_source * s;
            let (j, _) = tree.nearest_within(&p, max2, None)?;
            Some((p.coords.cast::<f64>(), target_normals[j].cast::<f64>()))
        })
        .inspect(|(p, _)| {
            matched += 1;
            centre += p;
        })
        .collect();
    if matched < 12 || target_points.is_empty() {
        return None;
    }
    // About the matched points' centre (the rotational block then mixes little with the
    // translations), and with the translations optimised out (Schur complement): a cylinder
    // turned about a parallel line through that centre is the turn about its axis plus a
    // shift, which the translations absorb.
    centre /= matched as f64;
    let mut h = Matrix6::<f64>::zeros();
    for (p, n) in &landed {
        let j = Vector6::from_iterator((p - centre).cross(n).iter().chain(n.iter()).copied());
        h += j * j.transpose();
    }
    let h_rr = h.fixed_view::<3, 3>(0, 0).into_owned();
    let h_rt = h.fixed_view::<3, 3>(0, 3).into_owned();
    let h_tt = h.fixed_view::<3, 3>(3, 3).into_owned();
    let k: Matrix3<f64> = h_rr - h_rt * h_tt.try_inverse()? * h_rt.transpose();
    let eig = k.symmetric_eigen();
    let (lo, hi) = (0..3).fold((0usize, 0usize), |(lo, hi), i| {
        (
            if eig.eigenvalues[i] < eig.eigenvalues[lo] {
                i
            } else {
                lo
            },
            if eig.eigenvalues[i] > eig.eigenvalues[hi] {
                i
            } else {
                hi
            },
        )
    });
    let max = eig.eigenvalues[hi];
    if max <= 0.0 {
        return None;
    }
    let axis = eig.eigenvectors.column(lo);
    Some((
        eig.eigenvalues[lo].max(0.0) / max,
        Vec3::new(axis.x as f32, axis.y as f32, axis.z as f32),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A cylinder about z whose side carries a smooth print (intensity varying with the angle),
    /// as a dense cloud with normals and colours.
    fn printed_cylinder(step: f32) -> (Vec<Point3>, Vec<Vec3>, Vec<[u8; 3]>) {
        let (r, h) = (0.035f32, 0.05f32);
        let (mut p, mut n, mut c) = (Vec::new(), Vec::new(), Vec::new());
        let around = (std::f32::consts::TAU * r / step).round() as usize;
        for i in 0..around {
            let a = i as f32 * std::f32::consts::TAU / around as f32;
            let v = (128.0 + 100.0 * (3.0 * a).sin() + 20.0 * (7.0 * a).cos()) as u8;
            let mut z = -h;
            while z <= h {
                p.push(Point3::new(r * a.cos(), r * a.sin(), z));
                n.push(Vec3::new(a.cos(), a.sin(), 0.0));
                c.push([v, v / 2, 255 - v]);
                z += step;
            }
        }
        (p, n, c)
    }

    /// Geometry alone leaves a printed cylinder's roll free (ambiguous about its axis); the
    /// coloured ICP recovers a 6° roll that point-to-plane ICP keeps, under a change of light.
    #[test]
    fn colour_fixes_the_roll_that_geometry_leaves_free() {
        let (p, n, c) = printed_cylinder(0.0015);
        let tree = KdTree::new(&p).unwrap();
        let field = ColourField::of_cloud(&p, &n, &c, &tree).unwrap();
        let target = ColourTarget {
            points: &p,
            normals: &n,
            field: &field,
            tree: &tree,
        };
        // The source: the front half of the cylinder seen in a camera frame, darker light.
        let truth = Iso3::new(Vec3::new(0.0, 0.0, 0.5), Vec3::new(1.3, 0.0, 0.2));
        let object_from_camera = truth.inverse();
        let front: Vec<usize> = (0..p.len())
            .step_by(3)
            .filter(|&i| p[i].x > -0.01)
            .collect();
        let source: Vec<Point3> = front.iter().map(|&i| truth * p[i]).collect();
        let source_i: Vec<f32> = front
            .iter()
            .map(|&i| 0.7 * intensity(c[i]) + 0.05)
            .collect();
        let (ratio, axis) =
            rotational_ambiguity(&source, &p, &n, &tree, &object_from_camera, 0.003).unwrap();
        assert!(ratio < AMBIGUOUS_STIFFNESS_SHARE, "ratio {ratio}");
        assert!(axis.z.abs() > 0.95, "axis {axis:?}");
        let rolled = Iso3::rotation(Vec3::new(0.0, 0.0, 6f32.to_radians())) * object_from_camera;
        let r = colored_icp(&source, &source_i, &target, &rolled, 0.006, 30).unwrap();
        let err = r
            .target_from_source
            .rotation
            .angle_to(&object_from_camera.rotation)
            .to_degrees();
        assert!(err < 1.0, "roll left {err}°");
        assert!(r.fitness > 0.9, "{r:?}");
    }
}
