//! Does the engine know when the object is not there? A robot cell asks for an item the bin may
//! not hold; a pose for an absent item sends the arm to the wrong place. The report counts the
//! engine's own decisions on frames that show the object and frames that do not, and how many
//! absent queries one confidence threshold rejects while it keeps 95 % of present answers.

use crate::eval::protocol::{quantile, AbsentAnswer};
use crate::eval::score::TargetResult;

/// Share of present answers the reported confidence threshold keeps.
pub const KEEP_PRESENT_SHARE: f64 = 0.95;

/// Presence figures of a run with absent queries.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PresenceReport {
    /// Queries for objects in the frame.
    pub present: usize,
    /// Of those, answered FOUND.
    pub present_found: usize,
    /// Queries for objects not in the frame.
    pub absent: usize,
    /// Of those, answered NOT_PRESENT.
    pub absent_rejected: usize,
    /// Highest confidence threshold that keeps [`KEEP_PRESENT_SHARE`] of the present queries
    /// answered, `None` when fewer were answered at all.
    pub threshold: Option<f64>,
    /// Absent queries not answered, or answered below `threshold`.
    pub absent_rejected_at_threshold: usize,
    /// Latency of the absent queries, ms: p50 and p99 (0 without any).
    pub absent_latency_ms: (f64, f64),
}

/// Builds the report from the present targets' results and the absent answers.
pub fn presence_report(results: &[TargetResult], absent: &[AbsentAnswer]) -> PresenceReport {
    let mut kept: Vec<f64> = results.iter().filter_map(|r| r.score).collect();
    kept.sort_by(|a, b| b.total_cmp(a));
    let need = (KEEP_PRESENT_SHARE * results.len() as f64).ceil() as usize;
    let threshold = (need > 0 && need <= kept.len()).then(|| kept[need - 1]);
    let rejected_at = |t: f64| {
        absent
            .iter()
            .filter(|a| !a.found || (a.confidence as f64) < t)
            .count()
    };
    PresenceReport {
        present: results.len(),
        present_found: kept.len(),
        absent: absent.len(),
        absent_rejected: absent.iter().filter(|a| !a.found).count(),
        threshold,
        absent_rejected_at_threshold: threshold.map_or(0, rejected_at),
        absent_latency_ms: {
            let ms: Vec<f64> = absent.iter().map(|a| a.ms).collect();
            (quantile(&ms, 0.5), quantile(&ms, 0.99))
        },
    }
}

impl PresenceReport {
    /// The report's lines for `sa6d eval --detect-presence`.
    pub fn lines(&self) -> Vec<String> {
        let pct = |a: usize, n: usize| 100.0 * a as f64 / n.max(1) as f64;
        let mut out = vec![format!(
            "presence, the engine's decision: FOUND on {:.1} % of {} present queries, NOT_PRESENT on {:.1} % of {} absent ones (absent query latency p50 {:.0} ms, p99 {:.0} ms)",
            pct(self.present_found, self.present),
            self.present,
            pct(self.absent_rejected, self.absent),
            self.absent,
            self.absent_latency_ms.0,
            self.absent_latency_ms.1
        )];
        out.push(match self.threshold {
            Some(t) => format!(
                "presence by confidence ≥ {t:.3} (keeps {:.0} % of present queries): NOT_PRESENT on {:.1} % of absent ones",
                100.0 * KEEP_PRESENT_SHARE,
                pct(self.absent_rejected_at_threshold, self.absent)
            ),
            None => format!(
                "presence by confidence: fewer than {:.0} % of present queries were answered",
                100.0 * KEEP_PRESENT_SHARE
            ),
        });
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn present(score: Option<f64>) -> TargetResult {
        TargetResult {
            scene_id: 1,
            im_id: 0,
            obj_id: 1,
            gt_index: 0,
            visib_fract: None,
            diameter_mm: 100.0,
            symmetric: false,
            score,
            error_mm: 1.0,
            rot_err_deg: 0.0,
            trans_err_mm: 0.0,
        }
    }

    fn absent(found: bool, confidence: f32) -> AbsentAnswer {
        AbsentAnswer {
            obj_id: 1,
            found,
            confidence,
            cues: None,
            ms: if found { 100.0 } else { 20.0 },
        }
    }

    #[test]
    fn the_threshold_keeps_95_percent_of_present_answers() {
        // 20 present: confidences 0.05, 0.10, …, 0.95 and one unanswered.
        let mut results: Vec<TargetResult> =
            (1..20).map(|k| present(Some(k as f64 * 0.05))).collect();
        results.push(present(None));
        let answers = [absent(false, 0.0), absent(true, 0.07), absent(true, 0.5)];
        let r = presence_report(&results, &answers);
        assert_eq!((r.present, r.present_found), (20, 19));
        assert_eq!((r.absent, r.absent_rejected), (3, 1));
        // 19 of 20 must be kept: the 19th highest confidence, 0.05; only the unanswered
        // absent query is below it.
        assert!((r.threshold.unwrap() - 0.05).abs() < 1e-9);
        assert_eq!(r.absent_rejected_at_threshold, 1);
        assert_eq!(r.absent_latency_ms, (100.0, 100.0));
        // With two present queries unanswered, no threshold keeps 95 %.
        results[0].score = None;
        assert_eq!(presence_report(&results, &answers).threshold, None);
        assert!(presence_report(&results, &answers).lines()[1].contains("fewer than"));
    }
}
