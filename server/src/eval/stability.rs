//! Are answers stable from one frame to the next? On a static video two consecutive frames show
//! nearly the same picture, so one right and the next wrong is a pose jumping across the cell:
//! the flip rate counts such pairs among consecutive queried frames of each scene and object.

use std::collections::BTreeMap;

use crate::eval::score::TargetResult;

/// Consecutive-frame pairs and how many of them flip between right and wrong at ADD-0.1d.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FlipReport {
    /// Pairs of consecutive queried frames (same scene, same object, next image id queried).
    pub pairs: usize,
    /// Of those, pairs where exactly one answer is right.
    pub flips: usize,
}

impl FlipReport {
    /// `flips / pairs`, `None` without pairs.
    pub fn rate(&self) -> Option<f64> {
        (self.pairs > 0).then(|| self.flips as f64 / self.pairs as f64)
    }

    /// The report's line for `sa6d eval`.
    pub fn line(&self) -> String {
        match self.rate() {
            Some(r) => format!(
                "flip rate (consecutive frames, one right and one wrong at ADD-0.1d): {:.3} ({} of {} pairs)",
                r, self.flips, self.pairs
            ),
            None => "flip rate: no consecutive frames queried".into(),
        }
    }
}

/// Counts flips over `results`: per (scene, object), the targets in image order, each compared
/// with the next one. An object seen twice in a frame counts once (its best instance).
pub fn flip_report(results: &[TargetResult]) -> FlipReport {
    let mut by_track: BTreeMap<(u32, u32), BTreeMap<u32, bool>> = BTreeMap::new();
    for r in results {
        let right = r.correct(0.1);
        by_track
            .entry((r.scene_id, r.obj_id))
            .or_default()
            .entry(r.im_id)
            .and_modify(|c| *c |= right)
            .or_insert(right);
    }
    let mut report = FlipReport::default();
    for frames in by_track.values() {
        let right: Vec<bool> = frames.values().copied().collect();
        for w in right.windows(2) {
            report.pairs += 1;
            report.flips += usize::from(w[0] != w[1]);
        }
    }
    report
}

#[cfg(test)]
mod tests {
    use super::*;

    fn result(scene_id: u32, im_id: u32, obj_id: u32, error_mm: f64) -> TargetResult {
        TargetResult {
            scene_id,
            im_id,
            obj_id,
            gt_index: 0,
            visib_fract: None,
            diameter_mm: 100.0,
            symmetric: false,
            score: Some(0.5),
            error_mm,
            rot_err_deg: 0.0,
            trans_err_mm: 0.0,
        }
    }

    #[test]
    fn flips_count_consecutive_frames_of_one_scene_and_object() {
        let results = [
            // Scene 1, object 2: right, wrong, wrong, right (given out of order): 2 flips.
            result(1, 3, 2, 500.0),
            result(1, 1, 2, 1.0),
            result(1, 4, 2, 500.0),
            result(1, 9, 2, 1.0),
            // Scene 1, object 5: right, right: no flip.
            result(1, 1, 5, 2.0),
            result(1, 3, 5, 2.0),
            // Scene 2, object 2: one frame, no pair; never paired with scene 1.
            result(2, 2, 2, 500.0),
        ];
        let r = flip_report(&results);
        assert_eq!((r.pairs, r.flips), (4, 2));
        assert_eq!(r.rate(), Some(0.5));
        assert_eq!(flip_report(&[]).rate(), None);
        assert!(flip_report(&[]).line().contains("no consecutive"));
    }
}
