//! Symmetry of an object's cloud: its principal axes, an axis of revolution fitted to its
//! normals, and ([`detect`]) whether turning it about such an axis leaves its shape and its
//! colours unchanged. Registration keeps the answer in the model, the evaluation and the
//! scene generator use it to say which objects ADD-S must score.

use crate::math::{Point3, Real, Vec3};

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
    Some((extent_centre(points, &axes), axes))
}

/// The middle of a cloud's extent along each of three orthonormal `axes` (2nd to 98th
/// percentile), object frame; see [`principal_axes`].
pub fn extent_centre(points: &[Point3], axes: &[Vec3; 3]) -> Point3 {
    let n = points.len().max(1) as Real;
    let c = points.iter().fold(Vec3::zeros(), |a, p| a + p.coords) / n;
    let mut centre = c;
    if points.is_empty() {
        return Point3::from(centre);
    }
    for axis in axes {
        let mut t: Vec<Real> = points.iter().map(|p| (p.coords - c).dot(axis)).collect();
        t.sort_by(|a, b| a.total_cmp(b));
        let lo = t[(t.len() - 1) / 50];
        let hi = t[t.len() - 1 - (t.len() - 1) / 50];
        centre += axis * (0.5 * (lo + hi));
    }
    Point3::from(centre)
}

/// Normals within this angle (degrees) of a face direction lie on that face.
const FACE_CONE_DEG: Real = 10.0;
/// Smallest share of the normals on the six faces of the found axes for a cloud to count as
/// a box: nearly all of a box's normals are there, about a third of a capped cylinder's.
const MIN_FACE_SHARE: Real = 0.6;
/// Face directions tried: the normals, thinned to about this many.
const FACE_CANDIDATES: usize = 256;

/// The three orthogonal face normals of a box-like cloud (unit, object frame): the direction
/// most normals share, then the most shared one across it. A near-cube's principal axes are
/// any directions (its second moments are all alike), so turns about them do not map its
/// faces onto each other; its face normals do. `None` unless most normals lie on those faces.
pub fn face_axes(normals: &[Vec3]) -> Option<[Vec3; 3]> {
    if normals.len() < 10 {
        return None;
    }
    let (cos, sin) = (
        FACE_CONE_DEG.to_radians().cos(),
        FACE_CONE_DEG.to_radians().sin(),
    );
    let step = (normals.len() / FACE_CANDIDATES).max(1);
    let candidates: Vec<Vec3> = normals.iter().step_by(step).copied().collect();
    let support = |u: &Vec3| normals.iter().filter(|n| n.dot(u).abs() >= cos).count();
    let most_shared = |across: Option<&Vec3>| {
        candidates
            .iter()
            .filter(|u| across.is_none_or(|a| u.dot(a).abs() <= sin))
            .max_by_key(|u| support(u))
            .map(|u| face_mean(normals, u, cos))
    };
    let first = most_shared(None)?;
    let second = most_shared(Some(&first))?;
    let second = (second - first * first.dot(&second)).try_normalize(1e-6)?;
    let axes = [first, second, first.cross(&second)];
    let on_faces = normals
        .iter()
        .filter(|n| axes.iter().any(|a| n.dot(a).abs() >= cos))
        .count();
    (on_faces as Real >= MIN_FACE_SHARE * normals.len() as Real).then_some(axes)
}

/// The mean of the normals within the cone of `u` (either sense, turned to `u`'s), unit.
fn face_mean(normals: &[Vec3], u: &Vec3, cos: Real) -> Vec3 {
    let sum = normals.iter().fold(Vec3::zeros(), |acc, n| {
        let d = n.dot(u);
        if d >= cos {
            acc + n
        } else if d <= -cos {
            acc - n
        } else {
            acc
        }
    });
    sum.try_normalize(1e-6).unwrap_or(*u)
}

/// Side-wall normals whose component across the axis is shorter than this are caps (ignored).
const MIN_SIDE_NORMAL: Real = 0.7;
/// Largest smallest-eigenvalue of the normals' second moment for a cloud to count as a surface
/// of revolution (its side normals all lie across the axis; a cube has 1/3).
const MAX_AXIAL_NORMAL_MOMENT: Real = 0.2;

/// The axis of a surface of revolution fitted to a cloud with normals: the direction that the
/// normals are most nearly perpendicular to (smallest eigenvector of their second moment), and
/// the point where the side-wall normal lines meet, by iteratively reweighted least squares so
/// that a handle's or a spout's normals (which meet elsewhere) fall out. Where flat ends push
/// the axial share over [`MAX_AXIAL_NORMAL_MOMENT`] (a can's or a bottle's caps: ~0.26 on the
/// generated can), the caps are left out and the side normals tested instead
/// ([`capped_revolution`]). `None` when the normals do not look like a surface of revolution's.
pub fn revolution_axis(points: &[Point3], normals: &[Vec3]) -> Option<(Point3, Vec3)> {
    if points.len() < 10 || normals.len() != points.len() {
        return None;
    }
    let mut moment = crate::math::Mat3::zeros();
    for n in normals {
        moment += n * n.transpose();
    }
    let eig = (moment / normals.len() as Real).symmetric_eigen();
    let k = (0..3).min_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]))?;
    let axial = eig.eigenvalues[k];
    if axial.is_nan() {
        return None;
    }
    let mut axis = eig.eigenvectors.column(k).into_owned().normalize();
    if axial > MAX_AXIAL_NORMAL_MOMENT {
        // Caps: large flat ends can make the axis any of the three eigenvectors (a squat can's
        // is the largest), so each is tried without its caps, smallest moment first.
        let mut order = [0usize, 1, 2];
        order.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
        axis = order
            .into_iter()
            .map(|j| eig.eigenvectors.column(j).into_owned().normalize())
            .find(|a| capped_revolution(normals, a))?;
    }
    let across = |v: &Vec3| v - axis * v.dot(&axis);
    // Side points with their normals' direction across the axis.
    let side: Vec<(Vec3, Vec3)> = points
        .iter()
        .zip(normals)
        .filter_map(|(p, n)| {
            let m = across(n);
            let len = m.norm();
            (len >= MIN_SIDE_NORMAL).then(|| (across(&p.coords), m / len))
        })
        .collect();
    if side.len() < 10 {
        return None;
    }
    let extent = side
        .iter()
        .map(|(q, _)| q.norm())
        .fold(0.0 as Real, Real::max)
        .max(1e-3);
    let mut centre = side.iter().fold(Vec3::zeros(), |a, (q, _)| a + q) / side.len() as Real;
    let mut scale = extent;
    for _ in 0..6 {
        // Minimise the weighted squared distances of the centre from the normal lines; the
        // `axis axisᵀ` term pins the component along the axis (which a turn ignores) to 0.
        let (mut lhs, mut rhs) = (axis * axis.transpose(), Vec3::zeros());
        for (q, m) in &side {
            let off = across(&(q - centre));
            let r = (off - m * off.dot(m)).norm();
            let w = 1.0 / (1.0 + (r / scale).powi(2));
            let proj = crate::math::Mat3::identity() - m * m.transpose() - axis * axis.transpose();
            lhs += proj * w;
            rhs += proj * q * w;
        }
        centre = lhs.try_inverse()? * rhs;
        scale = (scale * 0.5).max(0.05 * extent);
    }
    centre
        .iter()
        .all(|c| c.is_finite())
        .then(|| (Point3::from(centre), axis))
}

/// Whether normals whose axial moment is too large for [`revolution_axis`] still describe a
/// capped surface of revolution about `axis` (a can, a bottle: flat ends add axial normals).
/// Without the caps (normals within 45° of the axis) the side normals must lie across the axis
/// (axial moment ≤ [`MAX_SIDE_AXIAL_MOMENT`]), make up most of the cloud, and point evenly all
/// around it: the second and fourth circular harmonics of their directions stay small, which a
/// box (four directions) fails.
fn capped_revolution(normals: &[Vec3], axis: &Vec3) -> bool {
    let (u, v) = basis_across(axis);
    let (mut n_side, mut axial, mut h2, mut h4) = (0usize, 0.0f64, [0.0f64; 2], [0.0f64; 2]);
    for n in normals {
        let a = n.dot(axis);
        if a.abs() > std::f32::consts::FRAC_1_SQRT_2 {
            continue;
        }
        n_side += 1;
        axial += (a * a) as f64;
        let theta = (n.dot(&v) as f64).atan2(n.dot(&u) as f64);
        h2[0] += (2.0 * theta).cos();
        h2[1] += (2.0 * theta).sin();
        h4[0] += (4.0 * theta).cos();
        h4[1] += (4.0 * theta).sin();
    }
    if n_side < 10 || (n_side as f64) < MIN_SIDE_SHARE * normals.len() as f64 {
        return false;
    }
    let m = n_side as f64;
    let harmonic = |h: [f64; 2]| (h[0] * h[0] + h[1] * h[1]).sqrt() / m;
    axial / m <= MAX_SIDE_AXIAL_MOMENT as f64
        && harmonic(h2) <= MAX_SIDE_HARMONIC
        && harmonic(h4) <= MAX_SIDE_HARMONIC
}

/// Share of side normals (away from the caps) a capped surface of revolution needs.
const MIN_SIDE_SHARE: f64 = 0.5;
/// Largest axial moment of the side normals of a capped surface of revolution.
const MAX_SIDE_AXIAL_MOMENT: Real = 0.06;
/// Largest magnitude of the side normals' second and fourth circular harmonics.
const MAX_SIDE_HARMONIC: f64 = 0.35;

/// What turning an object about an axis does to it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum SymmetryClass {
    /// The shape alone fixes the rotation.
    #[default]
    None,
    /// The shape turns into itself about the axis, the colours do not: colour fixes the rotation.
    TextureFixed,
    /// A surface of revolution whose colours do not change when turned: the roll is arbitrary.
    Continuous,
    /// A half turn about the axis changes neither shape nor colour.
    Discrete,
}

/// The symmetry [`detect`] found, with the axis it is about (object frame).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Symmetry {
    /// What kind.
    pub class: SymmetryClass,
    /// A point on the axis (the origin for [`SymmetryClass::None`]).
    pub axis_point: Point3,
    /// Unit direction of the axis (zero for [`SymmetryClass::None`]).
    pub axis_dir: Vec3,
}

/// Angular sectors of the revolution test (30° each).
const SECTORS: usize = 12;
/// Share of points on slices whose sectors agree on the radius ([`revolution_support`]) for a
/// cloud to count as a surface of revolution: a mug's handle (a tenth of its points) fails it.
const MIN_REVOLUTION_SUPPORT: f64 = 0.92;
/// Share of a cloud's points that must land on it after a half turn for the turn to map the
/// shape onto itself.
const MIN_HALF_TURN_OVERLAP: f64 = 0.85;
/// Extra share of colour mismatches (over the cloud's own neighbour-to-neighbour rate) above
/// which a turn changes the object's look: print, not plain paint.
const MIN_TEXTURE_MISMATCH: f64 = 0.12;
/// Turns of the colour test about an axis of revolution, degrees.
const COLOUR_TEST_TURNS_DEG: [Real; 3] = [60.0, 120.0, 180.0];

/// Classifies a cloud (object frame, with normals and, when known, colours; `spacing_m` its
/// point spacing). Without colours a geometric symmetry counts as a symmetry of the look too.
pub fn detect(
    points: &[Point3],
    normals: &[Vec3],
    colors: Option<&[[u8; 3]]>,
    spacing_m: Real,
) -> Symmetry {
    let Ok(tree) = crate::geometry::kdtree::KdTree::new(points) else {
        return Symmetry::default();
    };
    let colors = colors.filter(|c| c.len() == points.len());
    let reach = 1.5 * spacing_m.max(1e-4);
    let mismatch_of = |point: &Point3, dir: &Vec3, angle: Real| {
        turned_colour_mismatch(points, colors, &tree, point, dir, angle, reach)
    };
    let baseline = colors.map_or(0.0, |c| neighbour_mismatch(points, c, &tree, reach));
    let printed = |mismatch: f64| colors.is_some() && mismatch - baseline >= MIN_TEXTURE_MISMATCH;
    if let Some((point, dir)) = revolution_axis(points, normals) {
        if revolution_support(points, &point, &dir, spacing_m) >= MIN_REVOLUTION_SUPPORT {
            let worst = COLOUR_TEST_TURNS_DEG
                .iter()
                .map(|a| mismatch_of(&point, &dir, a.to_radians()).1)
                .fold(0.0, f64::max);
            let class = if printed(worst) {
                SymmetryClass::TextureFixed
            } else {
                SymmetryClass::Continuous
            };
            return Symmetry {
                class,
                axis_point: point,
                axis_dir: dir,
            };
        }
    }
    let Some((centre, axes)) = principal_axes(points) else {
        return Symmetry::default();
    };
    let mut found: Option<Symmetry> = None;
    for dir in axes {
        let (overlap, mismatch) = mismatch_of(&centre, &dir, std::f32::consts::PI);
        if overlap < MIN_HALF_TURN_OVERLAP {
            continue;
        }
        let class = if printed(mismatch) {
            SymmetryClass::TextureFixed
        } else {
            SymmetryClass::Discrete
        };
        let s = Symmetry {
            class,
            axis_point: centre,
            axis_dir: dir.normalize(),
        };
        // A half turn that leaves the look unchanged is what callers must know about first.
        if class == SymmetryClass::Discrete {
            return s;
        }
        found.get_or_insert(s);
    }
    found.unwrap_or_default()
}

/// Unit vectors completing `axis` to a right-handed basis.
fn basis_across(axis: &Vec3) -> (Vec3, Vec3) {
    let t = if axis.x.abs() < 0.9 {
        Vec3::x()
    } else {
        Vec3::y()
    };
    let u = (t - axis * t.dot(axis)).normalize();
    (u, axis.cross(&u))
}

/// Share of points in height slices (along the axis) where every angular sector sees the
/// surface at the slice's radius: per slice and sector the median distance from the axis, and
/// a point is supported when its sector's median lies within two point spacings (and 3 %) of
/// the median over the slice's sectors. A surface of revolution passes whatever part of it is
/// unseen; a box (corners farther out than faces) and a handle (farther out in its sectors)
/// do not.
fn revolution_support(points: &[Point3], point: &Point3, dir: &Vec3, spacing_m: Real) -> f64 {
    let (u, v) = basis_across(dir);
    let slice = 2.0 * spacing_m.max(1e-4);
    let mut by_cell: std::collections::BTreeMap<(i32, usize), Vec<Real>> = Default::default();
    for p in points {
        let d = p - point;
        let t = d.dot(dir);
        let q = d - dir * t;
        let phi = q.dot(&v).atan2(q.dot(&u)).rem_euclid(std::f32::consts::TAU);
        let sector = ((phi / std::f32::consts::TAU * SECTORS as Real) as usize).min(SECTORS - 1);
        by_cell
            .entry(((t / slice).round() as i32, sector))
            .or_default()
            .push(q.norm());
    }
    let median = |v: &mut Vec<Real>| {
        v.sort_by(|a, b| a.total_cmp(b));
        v[v.len() / 2]
    };
    let mut slices: std::collections::BTreeMap<i32, Vec<(Real, usize)>> = Default::default();
    for ((t, _), radii) in by_cell.iter_mut() {
        let n = radii.len();
        slices.entry(*t).or_default().push((median(radii), n));
    }
    let mut supported = 0usize;
    for sectors in slices.values() {
        let mut medians: Vec<Real> = sectors.iter().map(|s| s.0).collect();
        let centre = median(&mut medians);
        let tolerance = 2.0 * spacing_m + 0.03 * centre;
        supported += sectors
            .iter()
            .filter(|(m, _)| (m - centre).abs() <= tolerance)
            .map(|(_, n)| n)
            .sum::<usize>();
    }
    supported as f64 / points.len().max(1) as f64
}

/// Whether two colours of one surface differ in a way shading cannot explain: another hue, or
/// a brightness ratio beyond what a change of light gives (print on a plain ground).
fn colours_differ(a: [u8; 3], b: [u8; 3]) -> bool {
    let sum = |c: [u8; 3]| c[0] as f32 + c[1] as f32 + c[2] as f32;
    let (sa, sb) = (sum(a), sum(b));
    let (lo, hi) = (sa.min(sb), sa.max(sb));
    if hi > 3.0 * lo.max(15.0) {
        return true;
    }
    if lo < 60.0 {
        return false;
    }
    let chroma = |c: [u8; 3], s: f32| [c[0] as f32 / s, c[1] as f32 / s];
    let (ca, cb) = (chroma(a, sa), chroma(b, sb));
    ((ca[0] - cb[0]).powi(2) + (ca[1] - cb[1]).powi(2)).sqrt() > 0.06
}

/// After turning the cloud by `angle` about the line (`point`, `dir`): the share of points that
/// land within `reach` of the cloud, and the share of those whose colour differs from the
/// colour where they land (0 without colours).
fn turned_colour_mismatch(
    points: &[Point3],
    colors: Option<&[[u8; 3]]>,
    tree: &crate::geometry::kdtree::KdTree,
    point: &Point3,
    dir: &Vec3,
    angle: Real,
    reach: Real,
) -> (f64, f64) {
    let r = crate::math::Iso3::rotation(dir.normalize() * angle);
    let (mut landed, mut differ) = (0usize, 0usize);
    for (i, p) in points.iter().enumerate() {
        let q = point + r.transform_vector(&(p - point));
        if let Some((j, _)) = tree.nearest_within(&q, reach * reach, None) {
            landed += 1;
            if colors.is_some_and(|c| colours_differ(c[i], c[j])) {
                differ += 1;
            }
        }
    }
    (
        landed as f64 / points.len().max(1) as f64,
        differ as f64 / landed.max(1) as f64,
    )
}

/// Share of points whose colour differs from their nearest other point's: the rate of print
/// edges (and noise) that a turn's mismatch is measured against.
fn neighbour_mismatch(
    points: &[Point3],
    colors: &[[u8; 3]],
    tree: &crate::geometry::kdtree::KdTree,
    reach: Real,
) -> f64 {
    let mut out = Vec::new();
    let (mut n, mut differ) = (0usize, 0usize);
    for (i, p) in points.iter().enumerate() {
        tree.knn_into(p, 2, &mut out);
        if let Some(&(j, d2)) = out.iter().find(|(j, _)| *j != i) {
            if d2 <= reach * reach {
                n += 1;
                differ += colours_differ(colors[i], colors[j]) as usize;
            }
        }
    }
    differ as f64 / n.max(1) as f64
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A closed cylinder about z centred at the origin (radius, half height, point step), each
    /// point coloured by `paint(angle about z, point, normal)`.
    pub(crate) fn cylinder(
        radius: Real,
        half_height: Real,
        step: Real,
        paint: impl Fn(Real, &Point3, &Vec3) -> [u8; 3],
    ) -> (Vec<Point3>, Vec<Vec3>, Vec<[u8; 3]>) {
        let (mut p, mut n, mut c) = (Vec::new(), Vec::new(), Vec::new());
        let around = (std::f32::consts::TAU * radius / step).round() as usize;
        for i in 0..around {
            let a = i as Real * std::f32::consts::TAU / around as Real;
            let mut z = -half_height;
            while z <= half_height {
                let (point, normal) = (
                    Point3::new(radius * a.cos(), radius * a.sin(), z),
                    Vec3::new(a.cos(), a.sin(), 0.0),
                );
                c.push(paint(a, &point, &normal));
                p.push(point);
                n.push(normal);
                z += step;
            }
        }
        for sign in [-1.0, 1.0] {
            let mut x = -radius;
            while x <= radius {
                let mut y = -radius;
                while y <= radius {
                    if x * x + y * y <= radius * radius {
                        let point = Point3::new(x, y, sign * half_height);
                        let normal = Vec3::new(0.0, 0.0, sign);
                        let a = y.atan2(x).rem_euclid(std::f32::consts::TAU);
                        c.push(paint(a, &point, &normal));
                        p.push(point);
                        n.push(normal);
                    }
                    y += step;
                }
                x += step;
            }
        }
        (p, n, c)
    }

    /// The surface of a box centred at the origin with half-extents `half` along x, y, z
    /// (point step), each point coloured by `paint(face index 0..6, point)`.
    pub(crate) fn cuboid(
        half: Vec3,
        step: Real,
        paint: impl Fn(usize, &Point3) -> [u8; 3],
    ) -> (Vec<Point3>, Vec<Vec3>, Vec<[u8; 3]>) {
        let (mut p, mut n, mut c) = (Vec::new(), Vec::new(), Vec::new());
        for axis in 0..3 {
            let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
            for (k, sign) in [-1.0, 1.0].into_iter().enumerate() {
                let mut a = -half[u];
                while a <= half[u] {
                    let mut b = -half[v];
                    while b <= half[v] {
                        let mut q = Vec3::zeros();
                        q[axis] = sign * half[axis];
                        q[u] = a;
                        q[v] = b;
                        let point = Point3::from(q);
                        c.push(paint(2 * axis + k, &point));
                        p.push(point);
                        n.push(Vec3::ith(axis, sign));
                        b += step;
                    }
                    a += step;
                }
            }
        }
        (p, n, c)
    }

    /// A near-cube's face normals are its turn axes whatever its second moments say, as are a
    /// long box's; a capped cylinder has no faces to speak of.
    #[test]
    fn face_axes_of_boxes_and_not_of_cylinders() {
        let grey = |_: usize, _: &Point3| [128u8; 3];
        for half in [
            Vec3::new(0.047, 0.0446, 0.0449),
            Vec3::new(0.08, 0.03, 0.02),
        ] {
            let (_, n, _) = cuboid(half, 0.003, grey);
            // Turned away from the object frame's axes, so that nothing is found by accident.
            let turn = crate::math::Iso3::rotation(Vec3::new(0.3, -0.5, 0.2));
            let n: Vec<Vec3> = n.iter().map(|v| turn * v).collect();
            let axes = face_axes(&n).expect("a box has faces");
            for k in 0..3 {
                let face = turn * Vec3::ith(k, 1.0);
                let best = axes.iter().map(|a| a.dot(&face).abs()).fold(0.0, Real::max);
                assert!(best > 0.999, "{half:?}: face {k} off the axes {axes:?}");
            }
        }
        let (_, n, _) = cylinder(0.035, 0.05, 0.003, |_, _, _| [128; 3]);
        assert_eq!(face_axes(&n), None);
    }

    /// A printed can has a texture-fixed roll about its axis; the same can unpainted is
    /// continuously symmetric about it; a can with an unseen strip (lying on a table) is still
    /// a surface of revolution.
    #[test]
    fn cans_printed_and_plain() {
        let label = |a: Real, _: &Point3, _: &Vec3| match (a / 1.2) as usize {
            0 => [210, 40, 40],
            1 => [40, 180, 60],
            2 => [40, 70, 210],
            _ => [230, 230, 230],
        };
        let (p, n, c) = cylinder(0.035, 0.05, 0.003, label);
        let s = detect(&p, &n, Some(&c), 0.003);
        assert_eq!(s.class, SymmetryClass::TextureFixed, "{s:?}");
        assert!(s.axis_dir.z.abs() > 0.99, "{s:?}");
        let grey = |_: Real, p: &Point3, _: &Vec3| [(120.0 + 400.0 * p.z) as u8; 3];
        let (p, n, c) = cylinder(0.035, 0.05, 0.003, grey);
        let s = detect(&p, &n, Some(&c), 0.003);
        assert_eq!(s.class, SymmetryClass::Continuous, "{s:?}");
        assert!(s.axis_point.coords.xy().norm() < 0.003, "{s:?}");
        // Without colours the shape's symmetry is the look's too.
        assert_eq!(detect(&p, &n, None, 0.003).class, SymmetryClass::Continuous);
        let seen: Vec<usize> = (0..p.len()).filter(|&i| p[i].y > -0.03).collect();
        let seen_p: Vec<Point3> = seen.iter().map(|&i| p[i]).collect();
        let seen_n: Vec<Vec3> = seen.iter().map(|&i| n[i]).collect();
        let seen_c: Vec<[u8; 3]> = seen.iter().map(|&i| c[i]).collect();
        let s = detect(&seen_p, &seen_n, Some(&seen_c), 0.003);
        assert_eq!(s.class, SymmetryClass::Continuous, "{s:?}");
    }

    /// The revolution test itself: a can passes about its axis, a box about its long axis does
    /// not (its corners lie farther out than its faces), nor does a can with a handle.
    #[test]
    fn revolution_support_tells_cans_from_boxes_and_handles() {
        let (p, _, _) = cylinder(0.035, 0.05, 0.003, |_, _, _| [0; 3]);
        let z = Vec3::z();
        assert!(revolution_support(&p, &Point3::origin(), &z, 0.003) >= MIN_REVOLUTION_SUPPORT);
        let (b, _) =
            crate::engine::score::tests::box_surface(Vec3::new(0.019, 0.045, 0.088), 0.003);
        assert!(revolution_support(&b, &Point3::origin(), &z, 0.003) < MIN_REVOLUTION_SUPPORT);
        let mut mug = p.clone();
        for i in 0..400 {
            let t = i as Real / 400.0 * std::f32::consts::PI - std::f32::consts::FRAC_PI_2;
            for j in 0..4 {
                let y = (j as Real - 1.5) * 0.003;
                mug.push(Point3::new(0.035 + 0.03 * t.cos(), y, 0.03 * t.sin()));
            }
        }
        assert!(revolution_support(&mug, &Point3::origin(), &z, 0.003) < MIN_REVOLUTION_SUPPORT);
    }

    /// Boxes: plain is symmetric under half turns; painted by octant, no half turn keeps the
    /// look; an L-shaped block has no symmetry at all.
    #[test]
    fn boxes_plain_printed_and_an_l_block() {
        let (p, n) = crate::engine::score::tests::box_surface(Vec3::new(0.06, 0.04, 0.02), 0.003);
        let plain = vec![[150u8, 140, 130]; p.len()];
        let s = detect(&p, &n, Some(&plain), 0.003);
        assert_eq!(s.class, SymmetryClass::Discrete, "{s:?}");
        let octant: Vec<[u8; 3]> = p
            .iter()
            .map(|q| {
                let bit = |v: Real| if v > 0.0 { 200u8 } else { 40 };
                [bit(q.x), bit(q.y), bit(q.z + 0.01)]
            })
            .collect();
        let s = detect(&p, &n, Some(&octant), 0.003);
        assert_eq!(s.class, SymmetryClass::TextureFixed, "{s:?}");
        let (q, m) = crate::engine::score::tests::box_surface(Vec3::new(0.02, 0.02, 0.05), 0.003);
        let shift = Vec3::new(0.04, 0.0, -0.03);
        let l_points: Vec<Point3> = p
            .iter()
            .copied()
            .chain(q.iter().map(|x| x + shift))
            .collect();
        let l_normals: Vec<Vec3> = n.iter().chain(m.iter()).copied().collect();
        let s = detect(&l_points, &l_normals, None, 0.003);
        assert_eq!(s.class, SymmetryClass::None, "{s:?}");
    }
}
