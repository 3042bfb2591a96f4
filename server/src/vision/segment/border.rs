//! Walks of the 4-neighbour grid shared by the post-growth steps (small-segment merging, part
//! joining, enclosure joining, colour rejoining), so each step states only what it counts along
//! a border, not how the border is found.

/// The 4-neighbours of pixel `i` in a `w`×`h` row-major grid (left, right, up, down).
#[inline]
pub(super) fn neighbours(i: usize, w: usize, h: usize) -> impl Iterator<Item = usize> {
    let (x, y) = (i % w, i / w);
    [
        (x > 0).then(|| i - 1),
        (x + 1 < w).then(|| i + 1),
        (y > 0).then(|| i - w),
        (y + 1 < h).then(|| i + w),
    ]
    .into_iter()
    .flatten()
}

/// Calls `f(i, j, labels[i], labels[j])` once for every unordered pair of 4-neighbouring pixels
/// whose labels differ (`j` is the right or lower neighbour of `i`), in row-major order of `i`,
/// right neighbour first. Pairs with the unlabelled value 0 on one side are included: they count
/// towards a segment's perimeter.
#[inline]
pub(super) fn for_each_border_pair<F>(labels: &[u32], w: usize, h: usize, mut f: F)
where
    F: FnMut(usize, usize, u32, u32),
{
    debug_assert_eq!(labels.len(), w * h);
    for y in 0..h {
        let row = y * w;
        for x in 0..w {
            let i = row + x;
            let a = labels[i];
            if x + 1 < w {
                let b = labels[i + 1];
                if a != b {
                    f(i, i + 1, a, b);
                }
            }
            if y + 1 < h {
                let b = labels[i + w];
                if a != b {
                    f(i, i + w, a, b);
                }
            }
        }
    }
}

/// The first pixel, walking from border pixel `i` away from its neighbour `across` (a
/// 4-neighbour) for at most `max_steps` further pixels inside `i`'s own label, that satisfies
/// `accept` (`i` itself first). Border pixels often lie on a depth hole or on the crease itself,
/// so a border is judged a few pixels inside each side.
pub(super) fn step_inside<F>(
    labels: &[u32],
    w: usize,
    i: usize,
    across: usize,
    max_steps: usize,
    accept: F,
) -> Option<usize>
where
    F: Fn(usize) -> bool,
{
    let step = i as isize - across as isize;
    let mut k = i;
    for taken in 0..=max_steps {
        if accept(k) {
            return Some(k);
        }
        if taken == max_steps {
            break;
        }
        let next = k as isize + step;
        let ok = next >= 0
            && (next as usize) < labels.len()
            && (step.abs() != 1 || (next as usize) / w == k / w);
        if !ok || labels[next as usize] != labels[i] {
            return None;
        }
        k = next as usize;
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn border_pairs_are_each_differing_neighbour_pair_once() {
        // 3×2 grid:  1 1 2
        //            0 1 2
        let labels = [1, 1, 2, 0, 1, 2];
        let mut pairs = Vec::new();
        for_each_border_pair(&labels, 3, 2, |i, j, a, b| pairs.push((i, j, a, b)));
        assert_eq!(
            pairs,
            vec![(0, 3, 1, 0), (1, 2, 1, 2), (3, 4, 0, 1), (4, 5, 1, 2)]
        );
    }

    #[test]
    fn step_inside_stays_in_the_label_and_the_row() {
        // One row of 5: labels 1 1 1 2 2; accept only pixel 0.
        let labels = [1, 1, 1, 2, 2];
        assert_eq!(step_inside(&labels, 5, 2, 3, 3, |k| k == 0), Some(0));
        assert_eq!(step_inside(&labels, 5, 2, 3, 1, |k| k == 0), None);
        // Walking right from pixel 3 leaves label 2 at the row's end.
        assert_eq!(step_inside(&labels, 5, 3, 2, 3, |k| k == 0), None);
        // 2×2 grid: walking right from pixel 1 must not wrap to the next row.
        assert_eq!(step_inside(&[1, 1, 1, 1], 2, 1, 0, 2, |k| k == 2), None);
    }

    #[test]
    fn neighbours_stay_inside_the_grid() {
        let mut corner: Vec<usize> = neighbours(0, 3, 2).collect();
        corner.sort_unstable();
        assert_eq!(corner, vec![1, 3]);
        let mut middle: Vec<usize> = neighbours(4, 3, 2).collect();
        middle.sort_unstable();
        assert_eq!(middle, vec![1, 3, 5]);
    }
}
