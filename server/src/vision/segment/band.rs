//! The support-plane band: plane removal takes every point within the inlier distance of the
//! plane (about a centimetre at a metre), so an object's lowest centimetre goes with the table,
//! and a thin object lying on it (a marker) loses half of itself. The table's points face along
//! the plane normal; an object's side or rounded flank does not. So band pixels that are not
//! plane-like, lie on the camera's side of the plane and continue an object segment's surface
//! without a depth step are given back to that segment, grown outwards from it ring by ring.
//! About 40 % of them are table, though, so the pixels given back are flagged: they count for
//! the segment's mask (IoU, identification) but not for its geometry (see
//! [`super::Segmentation::geometry_mask`]).

use super::border::neighbours;
use super::grow::{HalfRes, Role};
use super::plane::SupportPlane;
use super::SegmentorConfig;

/// Gives band pixels back to the segment they continue (see the module docs): a pixel on the
/// support plane's band whose normal makes |cos| < `band_reclaim_cos` with the plane normal and
/// whose depth is within the depth-step threshold of a labelled 4-neighbour takes that label and
/// becomes free. Pixels behind the plane, with an unknown normal, or reachable only through
/// plane-like pixels stay support. Labels keep their values.
/// Hands back which half-resolution pixels it gave back (empty when re-claim is off).
pub(super) fn reclaim_band(
    half: &HalfRes,
    plane: &SupportPlane,
    labels: &mut [u32],
    role: &mut [Role],
    cfg: &SegmentorConfig,
) -> Vec<bool> {
    if cfg.band_reclaim_cos <= 0.0 {
        return Vec::new();
    }
    let (w, h) = (half.w, half.h);
    let pn = plane.plane.normal;
    let candidate = |i: usize| -> bool {
        if role[i] != Role::Support || half.z_smooth[i] <= 0.0 {
            return false;
        }
        let n = half.normal[i];
        if n == [0.0; 3] {
            return false;
        }
        let p = half.point(i);
        let d = plane.plane.signed_distance_mm(p);
        let cos = (n[0] * pn[0] + n[1] * pn[1] + n[2] * pn[2]).abs();
        let band = plane.threshold_mm(p[2]);
        d > 0.0 && d < band && cos < cfg.band_reclaim_cos
    };
    let ok: Vec<bool> = (0..w * h).map(candidate).collect();
    let mut frontier: Vec<usize> = (0..w * h).filter(|&i| labels[i] != 0).collect();
    let mut claimed = 0usize;
    let mut from_band = vec![false; w * h];
    while !frontier.is_empty() {
        let mut next = Vec::new();
        for &i in &frontier {
            let (l, zi) = (labels[i], half.z_smooth[i]);
            for j in neighbours(i, w, h) {
                if labels[j] != 0 || !ok[j] {
                    continue;
                }
                let zj = half.z_smooth[j];
                if (zi - zj).abs() < cfg.depth_step_rel * zi.min(zj) {
                    labels[j] = l;
                    role[j] = Role::Free;
                    from_band[j] = true;
                    next.push(j);
                }
            }
        }
        claimed += next.len();
        frontier = next;
    }
    tracing::trace!(claimed, "support band pixels given back");
    from_band
}
