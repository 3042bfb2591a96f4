//! A second segmentor's opinion on registration's target masks. Where the geometric rules merge
//! the object with a neighbour in most references, the fused cloud holds the neighbour too and
//! d̂ grows with it. The learned grouping often keeps the two apart, so each reference's target
//! is cut to the learned segment that holds the object. The cut cloud is fused beside the uncut
//! one and replaces it only when it is much smaller: the learned grouping splits thin objects
//! that the rules keep whole, and a cut that only trims must not shrink the model.

use crate::vision::segment::{Segmentation, NO_SEGMENT};

/// The uncut cloud's d̂ over the cut cloud's above which the uncut one took in a neighbour and
/// the cut masks are used.
pub const NEIGHBOUR_GROWTH: f32 = 1.25;

/// `mask` cut to the one segment of `cut` that holds the object: the segment at the projected
/// object centre `centre_px` when at least half of it lies inside `mask`, else the one with the
/// most pixels inside it (a centre on a hole falls back to the overlap, not to the nearest
/// segment, which may be the neighbour). `None` when the cut would leave fewer than `min_px`
/// pixels (the caller keeps `mask`).
pub fn cut_mask(
    mask: &[bool],
    cut: &Segmentation,
    centre_px: Option<(f64, f64)>,
    min_px: usize,
) -> Option<Vec<bool>> {
    if mask.len() != cut.labels.len() {
        return None;
    }
    let n = cut.segments.len();
    let (mut inside, mut total) = (vec![0usize; n + 1], vec![0usize; n + 1]);
    for (&l, &m) in cut.labels.iter().zip(mask) {
        let l = (l as usize).min(n);
        total[l] += 1;
        inside[l] += usize::from(m);
    }
    inside[NO_SEGMENT as usize] = 0;
    let at_centre = centre_px
        .and_then(|(u, v)| cut.segment_near(u, v, 0))
        .filter(|&l| {
            let l = l as usize;
            l != NO_SEGMENT as usize && l <= n && 2 * inside[l] >= total[l]
        });
    let best = at_centre.or_else(|| (1..=n as u32).max_by_key(|&l| inside[l as usize]))?;
    let out: Vec<bool> = cut
        .labels
        .iter()
        .zip(mask)
        .map(|(&l, &m)| m && l == best)
        .collect();
    (out.iter().filter(|x| **x).count() >= min_px).then_some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 6×2 frame: the rules' mask covers columns 0–4; the learned grouping puts columns 0–2
    /// in segment 1 (the object) and 3–5 in segment 2 (a neighbour half inside the mask).
    fn scene() -> (Vec<bool>, Segmentation) {
        let mask: Vec<bool> = (0..12).map(|i| i % 6 <= 4).collect();
        let labels: Vec<u32> = (0..12).map(|i| if i % 6 <= 2 { 1 } else { 2 }).collect();
        (
            mask,
            Segmentation::from_labels(6, 2, labels, None, None).unwrap(),
        )
    }

    #[test]
    fn the_segment_under_the_centre_is_kept_and_the_neighbour_cut() {
        let (mask, seg) = scene();
        let out = cut_mask(&mask, &seg, Some((1.0, 0.0)), 1).unwrap();
        let want: Vec<bool> = (0..12).map(|i| i % 6 <= 2).collect();
        assert_eq!(out, want);
    }

    #[test]
    fn a_centre_on_a_segment_mostly_outside_the_mask_falls_back_to_the_largest_overlap() {
        let (mut mask, seg) = scene();
        // Segment 2 now has 1 of its 6 pixels inside the mask; segment 1 all 6.
        for (i, m) in mask.iter_mut().enumerate() {
            *m = i % 6 <= 2 || i == 3;
        }
        let out = cut_mask(&mask, &seg, Some((5.0, 1.0)), 1).unwrap();
        assert_eq!(out.iter().filter(|x| **x).count(), 6);
        assert!(!out[3], "the neighbour's pixel is cut");
    }

    #[test]
    fn too_small_a_cut_or_a_size_mismatch_keeps_the_mask() {
        let (mask, seg) = scene();
        assert!(cut_mask(&mask, &seg, Some((1.0, 0.0)), 7).is_none());
        assert!(cut_mask(&mask[..6], &seg, None, 1).is_none());
    }
}
