//! Figures of a streamed run (`sa6d eval --stream`): how often the prior was followed, what a
//! tracked frame costs beside a full-pipeline one, accuracy by how the answer was reached, and
//! how fast the stream notices that the object left and came back.

use std::collections::{BTreeMap, HashMap};

use crate::engine::contract::Track;
use crate::eval::protocol::{quantile, StreamAnswer};
use crate::eval::score::TargetResult;

/// Frames after a change until the stream's answer follows it, per change.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Reinit {
    /// Object taken away: frames answered FOUND before the first LOST / NOT_PRESENT (0 when
    /// the first frame without the object says so); `None` when the stream never said so.
    pub to_lost: Vec<Option<usize>>,
    /// Object back: frames answered NOT_PRESENT before the first FOUND; `None` when never.
    pub to_found: Vec<Option<usize>>,
}

/// How each (scene, object) stream followed removals and returns of the object.
pub fn reinit(stream: &[StreamAnswer]) -> Reinit {
    let mut by_stream: BTreeMap<(u32, u32), Vec<&StreamAnswer>> = BTreeMap::new();
    for a in stream {
        by_stream
            .entry((a.frame.scene_id, a.obj_id))
            .or_default()
            .push(a);
    }
    let mut out = Reinit::default();
    for answers in by_stream.values() {
        for (i, w) in answers.windows(2).enumerate() {
            if w[0].frame.present == w[1].frame.present {
                continue;
            }
            let now_present = w[1].frame.present;
            let phase = answers[i + 1..]
                .iter()
                .take_while(|a| a.frame.present == now_present);
            let delay = phase
                .enumerate()
                .find(|(_, a)| a.found == now_present)
                .map(|(k, _)| k);
            if now_present {
                out.to_found.push(delay);
            } else {
                out.to_lost.push(delay);
            }
        }
    }
    out
}

fn state_name(t: Track) -> &'static str {
    match t {
        Track::Unspecified => "first frame",
        Track::Tracking => "tracking",
        Track::Redetected => "re-detected",
        Track::Lost => "lost",
    }
}

fn delays(d: &[Option<usize>]) -> String {
    if d.is_empty() {
        return "none in the sequences".into();
    }
    let never = d.iter().filter(|x| x.is_none()).count();
    let worst = d.iter().flatten().max().copied().unwrap_or(0);
    format!(
        "{} changes, at most {worst} frames late{}",
        d.len(),
        if never > 0 {
            format!(", {never} never")
        } else {
            String::new()
        }
    )
}

/// ADD-0.1d over the frames of `stream` that show the object, from `results`.
fn accuracy(results: &[TargetResult], stream: &[StreamAnswer]) -> f64 {
    let right: HashMap<(u32, u32, u32), bool> = results
        .iter()
        .map(|r| ((r.scene_id, r.im_id, r.obj_id), r.correct(0.1)))
        .collect();
    let shown: Vec<&StreamAnswer> = stream.iter().filter(|a| a.frame.present).collect();
    let ok = shown
        .iter()
        .filter(|a| {
            right
                .get(&(a.frame.scene_id, a.frame.im_id, a.obj_id))
                .copied()
                .unwrap_or(false)
        })
        .count();
    ok as f64 / shown.len().max(1) as f64
}

/// The side-by-side line: the stream against the full pipeline on every frame
/// (`unstreamed` scores the latter); `None` without a baseline.
fn baseline_line(
    results: &[TargetResult],
    unstreamed: &[TargetResult],
    stream: &[StreamAnswer],
) -> Option<String> {
    let base: Vec<(bool, f64)> = stream.iter().filter_map(|a| a.unstreamed).collect();
    if base.len() != stream.len() || stream.is_empty() {
        return None;
    }
    let ms: Vec<f64> = stream.iter().map(|a| a.ms).collect();
    let base_ms: Vec<f64> = base.iter().map(|b| b.1).collect();
    let absent: Vec<bool> = stream
        .iter()
        .zip(&base)
        .filter(|(a, _)| !a.frame.present)
        .map(|(_, b)| !b.0)
        .collect();
    let absent_line = if absent.is_empty() {
        String::new()
    } else {
        format!(
            "; frames without the object answered NOT_PRESENT {:.1} % (full pipeline)",
            100.0 * absent.iter().filter(|&&n| n).count() as f64 / absent.len() as f64
        )
    };
    Some(format!(
        "- side by side on the same frames: ADD-0.1d stream {:.3}, full pipeline on every frame {:.3}; latency stream p50 {:.1} / p99 {:.1} ms, full pipeline p50 {:.1} / p99 {:.1} ms{absent_line}",
        accuracy(results, stream),
        accuracy(unstreamed, stream),
        quantile(&ms, 0.5),
        quantile(&ms, 0.99),
        quantile(&base_ms, 0.5),
        quantile(&base_ms, 0.99),
    ))
}

/// The report's lines for `sa6d eval --stream`; `results` scores the streamed answers to the
/// frames that show the object, `unstreamed` the full pipeline's answers to the same frames
/// (empty without a baseline).
pub fn tracking_report(
    results: &[TargetResult],
    unstreamed: &[TargetResult],
    stream: &[StreamAnswer],
) -> String {
    let right: HashMap<(u32, u32, u32), bool> = results
        .iter()
        .map(|r| ((r.scene_id, r.im_id, r.obj_id), r.correct(0.1)))
        .collect();
    let mut lines = vec![format!("## stream: {} frames", stream.len())];
    for t in [
        Track::Tracking,
        Track::Redetected,
        Track::Lost,
        Track::Unspecified,
    ] {
        let of: Vec<&StreamAnswer> = stream.iter().filter(|a| a.track == t).collect();
        if of.is_empty() {
            continue;
        }
        let ms: Vec<f64> = of.iter().map(|a| a.ms).collect();
        let present: Vec<bool> = of
            .iter()
            .filter(|a| a.frame.present)
            .map(|a| {
                a.found
                    && right
                        .get(&(a.frame.scene_id, a.frame.im_id, a.obj_id))
                        .copied()
                        .unwrap_or(false)
            })
            .collect();
        let add = if present.is_empty() {
            String::new()
        } else {
            let ok = present.iter().filter(|&&r| r).count();
            format!(
                ", ADD-0.1d {:.3} over {} frames showing the object",
                ok as f64 / present.len() as f64,
                present.len()
            )
        };
        lines.push(format!(
            "- {}: {} frames ({:.1} %), p50 {:.1} ms, p99 {:.1} ms{add}",
            state_name(t),
            of.len(),
            100.0 * of.len() as f64 / stream.len().max(1) as f64,
            quantile(&ms, 0.5),
            quantile(&ms, 0.99),
        ));
    }
    let absent: Vec<&StreamAnswer> = stream.iter().filter(|a| !a.frame.present).collect();
    if !absent.is_empty() {
        let said = absent.iter().filter(|a| !a.found).count();
        lines.push(format!(
            "- frames without the object: {said} of {} answered NOT_PRESENT ({:.1} %)",
            absent.len(),
            100.0 * said as f64 / absent.len() as f64
        ));
    }
    lines.extend(baseline_line(results, unstreamed, stream));
    let r = reinit(stream);
    lines.push(format!(
        "- object taken away → LOST / NOT_PRESENT: {}",
        delays(&r.to_lost)
    ));
    lines.push(format!("- object back → FOUND: {}", delays(&r.to_found)));
    lines.join("\n")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::protocol::SequenceFrame;

    fn answer(im_id: u32, present: bool, found: bool) -> StreamAnswer {
        StreamAnswer {
            frame: SequenceFrame {
                scene_id: 1,
                im_id,
                present,
            },
            obj_id: 3,
            found,
            track: if found { Track::Tracking } else { Track::Lost },
            ms: 10.0,
            unstreamed: None,
        }
    }

    #[test]
    fn removal_and_return_delays_count_frames_until_the_answer_follows() {
        // Present 0–1, away 2–4 (the first away frame still answered found), back 5–7 (found on
        // the second frame back).
        let stream = [
            answer(0, true, true),
            answer(1, true, true),
            answer(2, false, true),
            answer(3, false, false),
            answer(4, false, false),
            answer(5, true, false),
            answer(6, true, true),
            answer(7, true, true),
        ];
        let r = reinit(&stream);
        assert_eq!(r.to_lost, vec![Some(1)]);
        assert_eq!(r.to_found, vec![Some(1)]);
        let never = [answer(0, true, true), answer(1, false, true)];
        assert_eq!(reinit(&never).to_lost, vec![None]);
        let text = tracking_report(&[], &[], &stream);
        assert!(text.contains("2 of 3 answered NOT_PRESENT"), "{text}");
        assert!(text.contains("at most 1 frames late"), "{text}");
    }
}
