//! Which segments of posed reference views are the object: multi-view consistency of segment
//! labels in the object frame (registration step 4, before fusion).
//!
//! Each reference's positive segment is only a seed: it can be a part of the object (segmentors
//! split at part junctions), the wrong segment (centre occluded), or the object merged with a
//! neighbour. Because every reference pose is known, a point of one view can be checked in every
//! other view: where that view sees the same surface (depth agrees) its label says whether it is
//! the object there. So:
//! 1. **Clean the seeds**: drop seed points that the views seeing them label as not-object more
//!    often than as object (a fused-in neighbour, a wrong positive).
//! 2. **Grow**: add any segment of any view whose points largely lie on the cleaned object surface
//!    seen by other views (a part that another view's positive covered, or a view whose positive
//!    was missing); repeat until nothing changes, re-cleaning as labels change.
//! 3. **Clean the result** the same way, at full resolution.

use rayon::prelude::*;

use super::super::kdtree::KdTree;
use crate::error::{Error, Result};
use crate::frame::DepthMm;
use crate::math::{Intrinsics, Iso3, Point3};
use crate::units::{m_from_mm, m_from_mm_f64};

/// One segmented reference view with its pose.
#[derive(Debug, Clone, Copy)]
pub struct SegmentedView<'a> {
    /// Depth image, mm.
    pub depth_mm: &'a DepthMm,
    /// Intrinsics of this view.
    pub intrinsics: Intrinsics,
    /// Reference pose, metres.
    pub camera_from_object: Iso3,
    /// Row-major labels (same size as the depth): 0 = no segment, else a segment id.
    pub labels: &'a [u32],
}

/// Knobs of [`select_object_segments`].
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
#[non_exhaustive]
pub struct SelectionParams {
    /// Depth agreement band, metres: another view sees a point when its observed depth is within
    /// this of the point's depth; default 5 mm.
    pub(crate) depth_tolerance_m: f32,
    /// A segment point lies on the object surface when a cleaned object point is this close; default 4 mm.
    pub(crate) match_radius_m: f32,
    /// Share of a segment's points on the object surface needed to add it; default 0.5.
    pub(crate) grow_fraction: f32,
    /// Pixel stride of the sampled points used while growing; default 3.
    pub(crate) sample_step_px: u32,
    /// Segments with fewer sampled points are never added; default 15.
    pub(crate) min_segment_samples: usize,
    /// Only points within this multiple of the seeds' extent (95th percentile of their distance
    /// to the object origin) are tested while growing, which keeps the far background cheap;
    /// default 2.
    pub(crate) search_extent: f32,
    /// A segment that touches the object surface (at least this share of its points on it, and 3)
    /// and lies almost wholly inside the object's ball is added too: a part the segmentor split
    /// off at a junction in every view; default 0.02.
    pub(crate) touch_fraction: f32,
    /// Radius of that ball as a multiple of the seeds' extent; default 1.5.
    pub(crate) ball_extent: f32,
    /// Share of the segment's points that must lie inside that ball; default 0.9.
    pub(crate) ball_share: f32,
    /// Growth rounds at most; default 4.
    pub(crate) max_rounds: usize,
    /// A point is dropped when at least this many views contradict it and they outnumber those
    /// that confirm it; default 2.
    pub(crate) min_contradictions: u32,
    /// ...unless at least this many other views confirm it (a part that the segmentor splits off
    /// in most views but keeps with the object in a few); default 2.
    pub(crate) min_confirmations: u32,
    /// ...but only while fewer than this many views see the point (confirm or contradict it);
    /// beyond, the plain majority above decides. With many references the segmentor merges the
    /// object with the support or a neighbour in a whole run of similar views, whose foreign
    /// pixels then confirm one another far more than twice; the majority removes them. With
    /// few views two confirmations are telling, and a majority there would cost the parts that
    /// the segmentor splits off in most views. Default 24, so a 20-reference registration (at
    /// most 19 other views) keeps the confirmation rule.
    pub(crate) majority_from_views: u32,
}

impl Default for SelectionParams {
    fn default() -> Self {
        Self {
            depth_tolerance_m: 0.005,
            match_radius_m: 0.004,
            grow_fraction: 0.3,
            sample_step_px: 3,
            search_extent: 2.0,
            touch_fraction: 0.02,
            ball_extent: 1.5,
            ball_share: 0.9,
            min_segment_samples: 15,
            max_rounds: 4,
            min_contradictions: 2,
            min_confirmations: 2,
            majority_from_views: 24,
        }
    }
}

impl SelectionParams {
    /// Whether a point with `yes` confirming and `no` contradicting views stays.
    fn keeps(&self, yes: u32, no: u32) -> bool {
        let confirmations_suffice =
            yes >= self.min_confirmations && yes + no < self.majority_from_views;
        confirmations_suffice || no < self.min_contradictions || no <= yes
    }
}

/// What [`select_object_segments`] decided, per view.
#[derive(Debug, Clone, PartialEq)]
pub struct SegmentSelection {
    /// Per view: the object mask (selected segments minus contradicted pixels).
    pub masks: Vec<Vec<bool>>,
    /// Per view: the selected segment ids, ascending.
    pub segments: Vec<Vec<u32>>,
    /// Segments added by growth, over all views.
    pub added: usize,
    /// Pixels removed by the final cleaning, over all views.
    pub removed_px: usize,
}

fn check(views: &[SegmentedView<'_>], seeds: &[Vec<u32>]) -> Result<()> {
    if seeds.len() != views.len() {
        return Err(Error::invalid(
            "seeds",
            format!("{} seed lists for {} views", seeds.len(), views.len()),
        ));
    }
    for (i, v) in views.iter().enumerate() {
        let n = v.depth_mm.width as usize * v.depth_mm.height as usize;
        if v.depth_mm.data.len() != n {
            return Err(Error::invalid(
                format!("views[{i}].depth_mm"),
                "buffer size mismatch",
            ));
        }
        if v.labels.len() != n {
            return Err(Error::invalid(
                format!("views[{i}].labels"),
                format!("{} labels for {n} pixels", v.labels.len()),
            ));
        }
        let k = v.intrinsics;
        if !(k.fx > 0.0 && k.fy > 0.0 && k.fx.is_finite() && k.fy.is_finite()) {
            return Err(Error::invalid(
                format!("views[{i}].intrinsics"),
                "fx, fy must be finite and > 0",
            ));
        }
        if !v
            .camera_from_object
            .translation
            .vector
            .iter()
            .all(|x| x.is_finite())
        {
            return Err(Error::invalid(
                format!("views[{i}].camera_from_object"),
                "translation is not finite",
            ));
        }
    }
    Ok(())
}

/// `point_in_object` of pixel `i` of view `v`, if its depth is valid.
fn lift(v: &SegmentedView<'_>, object_from_camera: &Iso3, i: usize) -> Option<Point3> {
    let d = v.depth_mm.data[i];
    if !(d.is_finite() && d > 0.0) {
        return None;
    }
    let w = v.depth_mm.width as usize;
    let p = v
        .intrinsics
        .back_project((i % w) as f64, (i / w) as f64, m_from_mm_f64(d));
    Some(object_from_camera * p)
}

/// (confirming, contradicting) views of `p` (object frame) given per-view object masks; view
/// `own` is skipped. A view confirms when it sees `p`'s surface inside its mask, contradicts when
/// it sees it outside its mask or sees through `p` (free space).
fn votes(
    p: &Point3,
    own: usize,
    views: &[SegmentedView<'_>],
    masks: &[Vec<bool>],
    tol: f32,
) -> (u32, u32) {
    let (mut yes, mut no) = (0u32, 0u32);
    for (j, v) in views.iter().enumerate() {
        if j == own {
            continue;
        }
        let pc = v.camera_from_object * p;
        let Some((u, vv)) = v.intrinsics.project(&pc) else {
            continue;
        };
        let (u, vv) = ((u + 0.5).floor(), (vv + 0.5).floor());
        if u < 0.0 || vv < 0.0 || u >= v.depth_mm.width as f64 || vv >= v.depth_mm.height as f64 {
            continue;
        }
        let k = vv as usize * v.depth_mm.width as usize + u as usize;
        let z_obs = m_from_mm(v.depth_mm.data[k]);
        if !(z_obs.is_finite() && z_obs > 0.0) {
            continue;
        }
        if (pc.z - z_obs).abs() <= tol {
            if masks[j][k] {
                yes += 1;
            } else {
                no += 1;
            }
        } else if pc.z < z_obs - tol {
            no += 1;
        }
    }
    (yes, no)
}

fn masks_of(views: &[SegmentedView<'_>], selected: &[Vec<u32>]) -> Vec<Vec<bool>> {
    views
        .iter()
        .zip(selected)
        .map(|(v, s)| {
            v.labels
                .iter()
                .map(|l| s.binary_search(l).is_ok())
                .collect()
        })
        .collect()
}

/// Decides, per view, which pixels show the object; `seeds[i]` are view `i`'s seed segment ids
/// (the positive, possibly none). See the module docs.
pub fn select_object_segments(
    views: &[SegmentedView<'_>],
    seeds: &[Vec<u32>],
    params: &SelectionParams,
) -> Result<SegmentSelection> {
    check(views, seeds)?;
    let object_from_camera: Vec<Iso3> = views
        .iter()
        .map(|v| v.camera_from_object.inverse())
        .collect();
    let tol = params.depth_tolerance_m;
    // Sampled points per view: (label, point_in_object).
    let step = params.sample_step_px.max(1) as usize;
    let samples: Vec<Vec<(u32, Point3)>> = views
        .par_iter()
        .enumerate()
        .map(|(vi, v)| {
            let w = v.depth_mm.width as usize;
            let h = v.depth_mm.height as usize;
            let mut out = Vec::new();
            for y in (0..h).step_by(step) {
                for x in (0..w).step_by(step) {
                    let i = y * w + x;
                    let l = v.labels[i];
                    if l == 0 {
                        continue;
                    }
                    if let Some(p) = lift(v, &object_from_camera[vi], i) {
                        out.push((l, p));
                    }
                }
            }
            out
        })
        .collect();
    let mut selected: Vec<Vec<u32>> = seeds
        .iter()
        .map(|s| {
            let mut s = s.clone();
            s.sort_unstable();
            s.dedup();
            s
        })
        .collect();
    let mut seed_dist: Vec<f32> = samples
        .iter()
        .zip(&selected)
        .flat_map(|(s, sel)| {
            s.iter()
                .filter(|(l, _)| sel.binary_search(l).is_ok())
                .map(|(_, p)| p.coords.norm())
        })
        .collect();
    seed_dist.sort_by(f32::total_cmp);
    let seed_extent = seed_dist
        .get(seed_dist.len() * 95 / 100)
        .copied()
        .unwrap_or(0.0);
    let search_r2 = (seed_extent * params.search_extent).powi(2);
    let ball_r2 = (seed_extent * params.ball_extent).powi(2);
    // Per view: the segments that could ever be added (enough points, enough of them near
    // enough), as label → (points, inside the ball), and their points near enough to test.
    type Candidates = (
        std::collections::BTreeMap<u32, (usize, usize)>,
        Vec<(u32, Point3)>,
    );
    let candidates: Vec<Candidates> = samples
        .par_iter()
        .map(|s| {
            let mut stats: std::collections::BTreeMap<u32, (usize, usize, usize)> =
                Default::default();
            for (l, p) in s {
                let e = stats.entry(*l).or_default();
                let d2 = p.coords.norm_squared();
                e.0 += 1;
                e.1 += usize::from(d2 <= search_r2);
                e.2 += usize::from(d2 <= ball_r2);
            }
            stats.retain(|_, &mut (n, near, inside)| {
                let n_f = n as f32;
                n >= params.min_segment_samples
                    && (near as f32 >= params.grow_fraction * n_f
                        || inside as f32 >= params.ball_share * n_f)
            });
            let near: Vec<(u32, Point3)> = s
                .iter()
                .filter(|(l, p)| stats.contains_key(l) && p.coords.norm_squared() <= search_r2)
                .copied()
                .collect();
            let stats = stats
                .into_iter()
                .map(|(l, (n, _, inside))| (l, (n, inside)))
                .collect();
            (stats, near)
        })
        .collect();
    let mut added = 0usize;
    // Labels only ever grow, so a point's confirmations only rise and its contradictions only
    // fall: the cleaned surface and the set of points on it only grow. Each round therefore tests
    // only the points not yet on the surface, against the surface points new in that round.
    let mut in_surface: Vec<Vec<bool>> = samples.iter().map(|s| vec![false; s.len()]).collect();
    let mut on_surface: Vec<Vec<bool>> =
        candidates.iter().map(|c| vec![false; c.1.len()]).collect();
    let mut surface_len = 0usize;
    let r2 = params.match_radius_m * params.match_radius_m;
    for _round in 0..params.max_rounds {
        let masks = masks_of(views, &selected);
        // Cleaned object surface: selected samples that the other views do not contradict.
        let fresh: Vec<Vec<usize>> = samples
            .par_iter()
            .enumerate()
            .map(|(vi, s)| {
                let sel = &selected[vi];
                s.iter()
                    .enumerate()
                    .filter(|&(k, (l, p))| {
                        !in_surface[vi][k] && sel.binary_search(l).is_ok() && {
                            let (yes, no) = votes(p, vi, views, &masks, tol);
                            params.keeps(yes, no)
                        }
                    })
                    .map(|(k, _)| k)
                    .collect()
            })
            .collect();
        let mut fresh_points = Vec::new();
        for (vi, f) in fresh.iter().enumerate() {
            for &k in f {
                in_surface[vi][k] = true;
                fresh_points.push(samples[vi][k].1);
            }
        }
        surface_len += fresh_points.len();
        if surface_len < 3 || fresh_points.is_empty() {
            break;
        }
        let tree = KdTree::new(&fresh_points)?;
        // Per view, the unselected segments with enough of their points on that surface.
        let grown: Vec<Vec<u32>> = candidates
            .par_iter()
            .zip(on_surface.par_iter_mut())
            .enumerate()
            .map(|(vi, ((stats, near), on_flags))| {
                let sel = &selected[vi];
                let mut on: std::collections::BTreeMap<u32, usize> = Default::default();
                for ((l, p), flag) in near.iter().zip(on_flags.iter_mut()) {
                    if sel.binary_search(l).is_ok() {
                        continue;
                    }
                    if !*flag && tree.nearest_within(p, r2, None).is_some() {
                        *flag = true;
                    }
                    if *flag {
                        *on.entry(*l).or_default() += 1;
                    }
                }
                stats
                    .iter()
                    .filter(|(l, _)| sel.binary_search(l).is_err())
                    .filter(|&(l, &(n, inside))| {
                        let on = on.get(l).copied().unwrap_or(0);
                        let (n_f, on_f) = (n as f32, on as f32);
                        let overlaps = on_f >= params.grow_fraction * n_f;
                        let attached = on >= 3
                            && on_f >= params.touch_fraction * n_f
                            && inside as f32 >= params.ball_share * n_f;
                        overlaps || attached
                    })
                    .map(|(l, _)| *l)
                    .collect()
            })
            .collect();
        let new: usize = grown.iter().map(Vec::len).sum();
        if new == 0 {
            break;
        }
        added += new;
        for (s, g) in selected.iter_mut().zip(grown) {
            s.extend(g);
            s.sort_unstable();
        }
    }
    // Final cleaning at full resolution against the final labels.
    let label_masks = masks_of(views, &selected);
    let cleaned: Vec<(Vec<bool>, usize)> = views
        .par_iter()
        .enumerate()
        .map(|(vi, v)| {
            let mut m = label_masks[vi].clone();
            let mut removed = 0usize;
            for (i, inside) in m.iter_mut().enumerate() {
                if !*inside {
                    continue;
                }
                let Some(p) = lift(v, &object_from_camera[vi], i) else {
                    continue;
                };
                let (yes, no) = votes(&p, vi, views, &label_masks, tol);
                if !params.keeps(yes, no) {
                    *inside = false;
                    removed += 1;
                }
            }
            (m, removed)
        })
        .collect();
    let removed_px = cleaned.iter().map(|c| c.1).sum();
    Ok(SegmentSelection {
        masks: cleaned.into_iter().map(|c| c.0).collect(),
        segments: selected,
        added,
        removed_px,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::Vec3;

    /// A synthetic pair of boxes seen from `n` cameras around them: the object is the cube at the
    /// origin (two halves, labels 1 and 2, as a segmentor splitting at a junction would), the
    /// neighbour a cube beside it (label 3). Rendered by ray casting planes is overkill here: each
    /// view is a depth image of the ground plane z = 0.15 m with the labels painted where the
    /// boxes project.
    fn views(n: usize) -> (Vec<DepthMm>, Vec<Vec<u32>>, Vec<Iso3>, Intrinsics) {
        let k = Intrinsics {
            fx: 200.0,
            fy: 200.0,
            cx: 79.5,
            cy: 59.5,
        };
        let (w, h) = (160u32, 120u32);
        let mut depths = Vec::new();
        let mut labels = Vec::new();
        let mut poses = Vec::new();
        for i in 0..n {
            // Cameras looking straight down from slightly different positions (small shifts
            // keep the scene a depth map of a height field: object and neighbour are 4 cm tall
            // blocks on a plane).
            let shift = Vec3::new(0.01 * (i as f32 - n as f32 / 2.0), 0.005 * i as f32, 0.0);
            let camera_from_object = Iso3::translation(shift.x, shift.y, 0.5 + shift.z);
            let mut d = vec![0f32; (w * h) as usize];
            let mut l = vec![0u32; (w * h) as usize];
            for y in 0..h {
                for x in 0..w {
                    // Ray through the pixel, in object coordinates (no rotation).
                    let dir = Vec3::new(
                        (x as f32 - k.cx as f32) / k.fx as f32,
                        (y as f32 - k.cy as f32) / k.fy as f32,
                        1.0,
                    );
                    let origin = -shift - Vec3::new(0.0, 0.0, 0.5);
                    // Top faces at z = -0.02 (object, |x|,|y| < 0.02) and the neighbour at x in
                    // [0.03, 0.07]; plane at z = 0.02.
                    let hit = |z: f32| origin + dir * ((z - origin.z) / dir.z);
                    let top = hit(-0.02);
                    let idx = (y * w + x) as usize;
                    if top.x.abs() < 0.02 && top.y.abs() < 0.02 {
                        d[idx] = (top.z - origin.z) * 1e3;
                        l[idx] = if top.x < 0.0 { 1 } else { 2 };
                    } else if top.x > 0.03 && top.x < 0.07 && top.y.abs() < 0.02 {
                        d[idx] = (top.z - origin.z) * 1e3;
                        l[idx] = 3;
                    } else {
                        d[idx] = (hit(0.02).z - origin.z) * 1e3;
                    }
                }
            }
            depths.push(DepthMm {
                width: w,
                height: h,
                data: d,
            });
            labels.push(l);
            poses.push(camera_from_object);
        }
        (depths, labels, poses, k)
    }

    fn run(seeds: Vec<Vec<u32>>, merge_in: &[usize]) -> SegmentSelection {
        run_with(seeds, merge_in, SelectionParams::default())
    }

    fn run_with(
        seeds: Vec<Vec<u32>>,
        merge_in: &[usize],
        params: SelectionParams,
    ) -> SegmentSelection {
        let n = seeds.len();
        let (depths, mut labels, poses, k) = views(n);
        // In the listed views the segmentor merged the neighbour into segment 1.
        for &i in merge_in {
            for l in labels[i].iter_mut() {
                if *l == 3 {
                    *l = 1;
                }
            }
        }
        let vs: Vec<SegmentedView<'_>> = (0..n)
            .map(|i| SegmentedView {
                depth_mm: &depths[i],
                intrinsics: k,
                camera_from_object: poses[i],
                labels: &labels[i],
            })
            .collect();
        // Every pixel: at f = 200 px a 3-pixel stride is 7 mm, wider than the match radius.
        let params = SelectionParams {
            sample_step_px: 1,
            ..params
        };
        select_object_segments(&vs, &seeds, &params).unwrap()
    }

    #[test]
    fn grows_split_parts_from_other_views_seeds() {
        // Half the views' positive is the left half, the others' the right half.
        let seeds: Vec<Vec<u32>> = (0..6)
            .map(|i| vec![if i % 2 == 0 { 1 } else { 2 }])
            .collect();
        let sel = run(seeds, &[]);
        for s in &sel.segments {
            assert_eq!(
                s,
                &vec![1, 2],
                "both halves in every view: {:?}",
                sel.segments
            );
        }
    }

    #[test]
    fn a_missing_positive_is_filled_and_the_neighbour_stays_out() {
        let mut seeds: Vec<Vec<u32>> = (0..6).map(|_| vec![1, 2]).collect();
        seeds[3].clear();
        let sel = run(seeds, &[]);
        assert_eq!(sel.segments[3], vec![1, 2]);
        assert!(sel.segments.iter().all(|s| !s.contains(&3)));
    }

    #[test]
    fn a_merged_neighbour_is_cut_from_the_mask() {
        let seeds: Vec<Vec<u32>> = (0..6).map(|_| vec![1, 2]).collect();
        let (depths, labels, poses, k) = views(6);
        let sel = run(seeds, &[2]);
        // View 2's mask keeps the object and drops (almost all of) the neighbour.
        let _ = (&depths, &poses, &k);
        let m = &sel.masks[2];
        let neighbour = labels[2]
            .iter()
            .zip(m)
            .filter(|(l, m)| **l == 3 && **m)
            .count();
        let neighbour_px = labels[2].iter().filter(|l| **l == 3).count();
        let object_kept = labels[2]
            .iter()
            .zip(m)
            .filter(|(l, m)| (**l == 1 || **l == 2) && **m)
            .count();
        let object_px = labels[2].iter().filter(|l| **l == 1 || **l == 2).count();
        assert!(
            neighbour * 10 < neighbour_px,
            "{neighbour} of {neighbour_px} neighbour px kept"
        );
        assert!(
            object_kept * 10 > object_px * 9,
            "{object_kept} of {object_px} object px kept"
        );
    }

    #[test]
    fn a_neighbour_merged_in_a_run_of_views_is_outvoted_by_the_majority() {
        // Three of eight views merged the neighbour into their positive: each of its pixels
        // there is confirmed by the two other merged views, contradicted by the five others.
        let seeds: Vec<Vec<u32>> = (0..8).map(|_| vec![1, 2]).collect();
        let merged = [1, 3, 5];
        let (_, labels, _, _) = views(8);
        let neighbour_kept = |sel: &SegmentSelection| -> (usize, usize) {
            merged.iter().fold((0, 0), |(kept, all), &i| {
                let n = labels[i].iter().filter(|l| **l == 3).count();
                let k = labels[i]
                    .iter()
                    .zip(&sel.masks[i])
                    .filter(|(l, m)| **l == 3 && **m)
                    .count();
                (kept + k, all + n)
            })
        };
        let majority = run_with(
            seeds.clone(),
            &merged,
            SelectionParams {
                majority_from_views: 0,
                ..Default::default()
            },
        );
        let (kept, all) = neighbour_kept(&majority);
        assert!(kept * 10 < all, "{kept} of {all} neighbour px kept");
        assert!(majority.segments.iter().all(|s| !s.contains(&3)));
        // With any two confirmations enough (the default with fewer views than
        // `majority_from_views`), the run of merged views keeps it.
        let two_suffice = run(seeds, &merged);
        let (kept, all) = neighbour_kept(&two_suffice);
        assert!(kept * 2 > all, "only {kept} of {all} neighbour px kept");
    }

    #[test]
    fn rejects_mismatched_inputs() {
        let (depths, labels, poses, k) = views(2);
        let vs = [SegmentedView {
            depth_mm: &depths[0],
            intrinsics: k,
            camera_from_object: poses[0],
            labels: &labels[0][..10],
        }];
        let err = select_object_segments(&vs, &[vec![1]], &SelectionParams::default()).unwrap_err();
        assert!(err.to_string().contains("labels"), "{err}");
        let _ = &labels[1];
        let _ = &depths[1];
        let err = select_object_segments(&vs, &[], &SelectionParams::default()).unwrap_err();
        assert!(err.to_string().contains("seeds"), "{err}");
    }
}
