//! Does the reported confidence mean something? A robot cell rejects answers below a threshold,
//! so what matters is whether confident answers are the right ones: the ranking quality (AUROC of
//! confidence for "correct at ADD-0.1d" against "wrong") and the accuracy among the most
//! confident answers at several coverages.

use crate::eval::score::TargetResult;

/// Shares of the answered targets, most confident first, whose accuracy is reported.
pub const COVERAGES: [f64; 4] = [0.25, 0.5, 0.75, 1.0];

/// How well the confidence of a run's answers separates right from wrong.
#[derive(Debug, Clone, PartialEq)]
pub struct ConfidenceReport {
    /// Targets that got an answer (only those carry a confidence).
    pub answered: usize,
    /// Of those, correct at ADD-0.1d.
    pub correct: usize,
    /// Probability that a random correct answer has a higher confidence than a random wrong
    /// one (ties count half); `None` when either group is empty.
    pub auroc: Option<f64>,
    /// `(coverage, ADD-0.1d among the most confident coverage × answered)`, per [`COVERAGES`].
    pub accuracy_at_coverage: Vec<(f64, f64)>,
    /// Lowest confidence threshold at which the answers kept are at least 90 % correct, with the
    /// share of answers it keeps; `None` when no threshold reaches 90 %.
    pub threshold_for_90: Option<(f64, f64)>,
}

/// Builds the report from per-target results (unanswered targets are left out).
pub fn confidence_report(results: &[TargetResult]) -> ConfidenceReport {
    let mut answered: Vec<(f64, bool)> = results
        .iter()
        .filter_map(|r| {
            r.score
                .filter(|s| s.is_finite())
                .map(|s| (s, r.correct(0.1)))
        })
        .collect();
    answered.sort_by(|a, b| b.0.total_cmp(&a.0));
    let n = answered.len();
    let correct = answered.iter().filter(|a| a.1).count();
    let accuracy_at_coverage = COVERAGES
        .iter()
        .filter_map(|&c| {
            let k = ((c * n as f64).round() as usize).clamp(1, n.max(1));
            (n > 0).then(|| {
                let hits = answered[..k].iter().filter(|a| a.1).count();
                (c, hits as f64 / k as f64)
            })
        })
        .collect();
    // Walk down the ranking; the last prefix (ending at a confidence change) that is still
    // ≥ 90 % correct gives the lowest usable threshold.
    let mut threshold_for_90 = None;
    let mut hits = 0;
    for (i, &(conf, ok)) in answered.iter().enumerate() {
        hits += ok as usize;
        let at_boundary = answered.get(i + 1).is_none_or(|next| next.0 < conf);
        if at_boundary && hits as f64 >= 0.9 * (i + 1) as f64 {
            threshold_for_90 = Some((conf, (i + 1) as f64 / n as f64));
        }
    }
    ConfidenceReport {
        answered: n,
        correct,
        auroc: auroc(&answered),
        accuracy_at_coverage,
        threshold_for_90,
    }
}

/// Mann–Whitney estimate over `(confidence, correct)` pairs sorted by confidence, descending.
fn auroc(sorted_desc: &[(f64, bool)]) -> Option<f64> {
    let pos = sorted_desc.iter().filter(|a| a.1).count();
    let neg = sorted_desc.len() - pos;
    if pos == 0 || neg == 0 {
        return None;
    }
    // For each wrong answer, count correct ones ranked above it (ties: half).
    let mut wins = 0.0;
    let mut i = 0;
    let mut pos_above = 0usize;
    while i < sorted_desc.len() {
        let mut j = i;
        while j < sorted_desc.len() && sorted_desc[j].0 == sorted_desc[i].0 {
            j += 1;
        }
        let group = &sorted_desc[i..j];
        let group_pos = group.iter().filter(|a| a.1).count();
        let group_neg = group.len() - group_pos;
        wins += group_neg as f64 * (pos_above as f64 + 0.5 * group_pos as f64);
        pos_above += group_pos;
        i = j;
    }
    Some(wins / (pos * neg) as f64)
}

impl ConfidenceReport {
    /// Human-readable lines for the eval report.
    pub fn lines(&self) -> Vec<String> {
        let mut out = vec![format!(
            "confidence vs correctness (ADD-0.1d), {} answered, {} correct: AUROC {}",
            self.answered,
            self.correct,
            self.auroc.map_or_else(
                || "n/a (one group empty)".to_string(),
                |a| format!("{a:.3}")
            )
        )];
        let cov: Vec<String> = self
            .accuracy_at_coverage
            .iter()
            .map(|(c, a)| format!("{:.0} % → {a:.3}", c * 100.0))
            .collect();
        out.push(format!(
            "ADD-0.1d of the most confident answers: {}",
            cov.join(", ")
        ));
        out.push(match self.threshold_for_90 {
            Some((t, keep)) => format!(
                "min_confidence {t:.3} keeps {:.0} % of answers at ≥ 90 % correct",
                keep * 100.0
            ),
            None => "no confidence threshold gives ≥ 90 % correct answers".to_string(),
        });
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn result(score: Option<f64>, error_mm: f64) -> TargetResult {
        TargetResult {
            scene_id: 1,
            im_id: 1,
            obj_id: 1,
            gt_index: 0,
            visib_fract: None,
            diameter_mm: 100.0,
            symmetric: false,
            score,
            error_mm,
            rot_err_deg: 0.0,
            trans_err_mm: 0.0,
        }
    }

    #[test]
    fn a_confidence_that_ranks_right_answers_first_has_auroc_one() {
        let rs = vec![
            result(Some(0.9), 1.0),
            result(Some(0.8), 2.0),
            result(Some(0.3), 50.0),
            result(None, f64::INFINITY),
        ];
        let rep = confidence_report(&rs);
        assert_eq!((rep.answered, rep.correct), (3, 2));
        assert_eq!(rep.auroc, Some(1.0));
        assert_eq!(rep.accuracy_at_coverage[1], (0.5, 1.0));
        assert_eq!(rep.accuracy_at_coverage[3].1, 2.0 / 3.0);
        let (t, keep) = rep.threshold_for_90.unwrap();
        assert_eq!(t, 0.8);
        assert!((keep - 2.0 / 3.0).abs() < 1e-12);
    }

    #[test]
    fn reversed_and_tied_rankings() {
        let reversed = vec![result(Some(0.9), 50.0), result(Some(0.1), 1.0)];
        let rep = confidence_report(&reversed);
        assert_eq!(rep.auroc, Some(0.0));
        assert_eq!(rep.threshold_for_90, None);
        let tied = vec![result(Some(0.5), 50.0), result(Some(0.5), 1.0)];
        assert_eq!(confidence_report(&tied).auroc, Some(0.5));
        let all_right = vec![result(Some(0.5), 1.0)];
        assert_eq!(confidence_report(&all_right).auroc, None);
        assert!(confidence_report(&[]).accuracy_at_coverage.is_empty());
    }
}
