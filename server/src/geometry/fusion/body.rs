//! The object's body in a fused cloud. A reference whose target mask runs into a neighbour (a
//! segment merged across objects that no other view sees well enough to contradict) adds the
//! neighbour's surface to the fusion; that surface lies across free space from the object, so
//! it forms a cluster of its own that only the leaking view backs.

use rayon::prelude::*;

use crate::error::Result;
use crate::geometry::kdtree::KdTree;
use crate::math::Point3;

/// Fused points chained by steps shorter than this many fusion voxels form one cluster: long
/// enough to bridge the holes of one surface, shorter than the gap to a separate object.
pub const BODY_LINK_VOXELS: f32 = 4.0;

/// Only a cluster holding at least this share of the points can be the body, so that a few
/// stray points near the origin cannot be taken for it.
const MIN_BODY_SHARE: f32 = 0.1;

/// Which fused points (object frame) belong to the object: the cluster (points chained within
/// `link_m`) that comes nearest the object origin, among those holding at least
/// [`MIN_BODY_SHARE`] of the points, and every other cluster most of whose points are backed by
/// at least `min_support` views (`support`, one count per point) — a part of the object split
/// off by a hole in the depth is seen by several views, a neighbour leaked through one view's
/// mask is not.
pub fn object_body(
    points: &[Point3],
    support: &[u16],
    link_m: f32,
    min_support: usize,
) -> Result<Vec<bool>> {
    if points.is_empty() {
        return Ok(Vec::new());
    }
    let cluster = clusters(points, link_m)?;
    let count = cluster.iter().max().map_or(0, |c| c + 1);
    let body = body_cluster(points, &cluster, count);
    let backed = backed_clusters(support, &cluster, count, min_support);
    Ok(cluster.iter().map(|&c| c == body || backed[c]).collect())
}

/// Per point, the index of its cluster (connected components of the `link_m` neighbour graph),
/// clusters numbered from 0.
fn clusters(points: &[Point3], link_m: f32) -> Result<Vec<usize>> {
    let tree = KdTree::new(points)?;
    let neighbours: Vec<Vec<usize>> = points
        .par_iter()
        .map_init(Vec::new, |buf, p| {
            tree.radius_into(p, link_m, buf);
            buf.iter().map(|r| r.0).collect()
        })
        .collect();
    let mut cluster = vec![usize::MAX; points.len()];
    let mut count = 0;
    let mut stack = Vec::new();
    for start in 0..points.len() {
        if cluster[start] != usize::MAX {
            continue;
        }
        cluster[start] = count;
        stack.push(start);
        while let Some(i) = stack.pop() {
            for &j in &neighbours[i] {
                if cluster[j] == usize::MAX {
                    cluster[j] = count;
                    stack.push(j);
                }
            }
        }
        count += 1;
    }
    Ok(cluster)
}

/// The cluster that comes nearest the origin among those large enough to be the body (all of
/// them when none is).
fn body_cluster(points: &[Point3], cluster: &[usize], count: usize) -> usize {
    let mut size = vec![0usize; count];
    let mut nearest = vec![f32::INFINITY; count];
    for (p, &c) in points.iter().zip(cluster) {
        size[c] += 1;
        nearest[c] = nearest[c].min(p.coords.norm_squared());
    }
    let min_size = (MIN_BODY_SHARE * points.len() as f32).ceil() as usize;
    let large = |c: &usize| size[*c] >= min_size;
    let candidates: Vec<usize> = if (0..count).any(|c| large(&c)) {
        (0..count).filter(large).collect()
    } else {
        (0..count).collect()
    };
    candidates
        .into_iter()
        .min_by(|a, b| nearest[*a].total_cmp(&nearest[*b]))
        .unwrap_or(0)
}

/// Per cluster, whether at least half of its points have `min_support` or more backing views.
fn backed_clusters(
    support: &[u16],
    cluster: &[usize],
    count: usize,
    min_support: usize,
) -> Vec<bool> {
    let mut size = vec![0usize; count];
    let mut backed = vec![0usize; count];
    for (&s, &c) in support.iter().zip(cluster) {
        size[c] += 1;
        backed[c] += usize::from(s as usize >= min_support);
    }
    size.iter()
        .zip(&backed)
        .map(|(&n, &b)| 2 * b >= n)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 3 mm grid over the square [x0, x0 + side] × [0, side] at height z, metres.
    fn patch(x0: f32, side: f32, z: f32) -> Vec<Point3> {
        let n = (side / 0.003) as usize;
        (0..n * n)
            .map(|i| Point3::new(x0 + (i % n) as f32 * 0.003, (i / n) as f32 * 0.003, z))
            .collect()
    }

    #[test]
    fn a_detached_cluster_only_one_view_backs_is_not_the_object() {
        let object = patch(-0.05, 0.1, 0.0);
        let neighbour = patch(0.2, 0.05, 0.0);
        let split_part = patch(-0.05, 0.03, 0.05);
        let points: Vec<Point3> = [&object[..], &neighbour, &split_part].concat();
        let mut support = vec![5u16; object.len()];
        support.extend(vec![1u16; neighbour.len()]);
        support.extend(vec![3u16; split_part.len()]);
        let body = object_body(&points, &support, 0.012, 2).unwrap();
        let (a, b) = (object.len(), object.len() + neighbour.len());
        assert!(body[..a].iter().all(|k| *k));
        assert!(body[a..b].iter().all(|k| !*k));
        assert!(body[b..].iter().all(|k| *k));
    }

    #[test]
    fn the_body_is_the_large_cluster_nearest_the_origin() {
        // A few stray points at the origin are not the body; of two large clusters the one
        // nearer the origin is, even when it is the smaller.
        let strays = [Point3::origin(); 3];
        let near = patch(0.02, 0.06, 0.0);
        let far = patch(0.3, 0.09, 0.0);
        let points: Vec<Point3> = [&strays[..], &near, &far].concat();
        let support = vec![1u16; points.len()];
        let body = object_body(&points, &support, 0.012, 2).unwrap();
        let (a, b) = (strays.len(), strays.len() + near.len());
        assert!(body[..a].iter().all(|k| !*k));
        assert!(body[a..b].iter().all(|k| *k));
        assert!(body[b..].iter().all(|k| !*k));
        assert!(object_body(&[], &[], 0.012, 2).unwrap().is_empty());
    }
}
