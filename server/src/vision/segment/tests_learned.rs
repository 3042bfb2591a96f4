//! The learned segmentor's mechanics with stand-in pair models: the model's answer decides
//! every merge, rows have the model's width, and training rows follow the ground truth.

use super::affinity::PAIR_FEATURES;
use super::learned::training_rows;
use super::tests::{frame_from, region, table_z};
use super::*;
use std::sync::{Arc, Mutex};

/// Answers `p` for every pair and remembers the rows it saw.
struct Constant {
    p: f32,
    seen: Mutex<Vec<usize>>,
}

impl PairScorer for Constant {
    fn same_object(&self, rows: &[f32]) -> Result<Vec<f32>> {
        assert!(rows.len().is_multiple_of(PAIR_FEATURES), "ragged rows");
        assert!(rows.iter().all(|v| v.is_finite()), "non-finite feature");
        self.seen.lock().unwrap().push(rows.len() / PAIR_FEATURES);
        Ok(vec![self.p; rows.len() / PAIR_FEATURES])
    }
}

/// Two boxes side by side on the table, touching, their tops 40 mm apart in depth.
fn two_boxes() -> (RgbdFrame, Vec<bool>, Vec<bool>) {
    let (a, b) = (region(40, 90, 40, 100), region(90, 140, 40, 100));
    let depth = |u: u32, v: u32| {
        if (40..90).contains(&u) && (40..100).contains(&v) {
            880.0
        } else if (90..140).contains(&u) && (40..100).contains(&v) {
            920.0
        } else {
            table_z(u, v)
        }
    };
    let colour = |u: u32, _v: u32| if u < 90 { [200, 60, 60] } else { [60, 60, 200] };
    (frame_from(depth, colour, 0.5, 3), a, b)
}

fn scorer(p: f32) -> Arc<Constant> {
    Arc::new(Constant {
        p,
        seen: Mutex::new(Vec::new()),
    })
}

#[test]
fn the_pair_model_decides_which_regions_merge() {
    let (f, a, b) = two_boxes();
    let never = scorer(0.0);
    let seg = LearnedSegmentor::new(never.clone(), SegmentorConfig::default())
        .segment(&f)
        .unwrap();
    assert!(seg.best_iou(&a).unwrap().1 > 0.85, "box a kept apart");
    assert!(seg.best_iou(&b).unwrap().1 > 0.85, "box b kept apart");
    assert_eq!(never.seen.lock().unwrap().len(), 1, "no merge: one round");
    let always = scorer(1.0);
    let seg = LearnedSegmentor::new(always.clone(), SegmentorConfig::default())
        .segment(&f)
        .unwrap();
    let both: Vec<bool> = a.iter().zip(&b).map(|(x, y)| *x || *y).collect();
    assert!(
        seg.best_iou(&both).unwrap().1 > 0.85,
        "everything adjacent merged"
    );
    assert!(seg.best_iou(&a).unwrap().1 < 0.6);
}

#[test]
fn a_model_answering_the_wrong_number_of_pairs_is_an_error() {
    struct Short;
    impl PairScorer for Short {
        fn same_object(&self, _rows: &[f32]) -> Result<Vec<f32>> {
            Ok(Vec::new())
        }
    }
    let (f, _, _) = two_boxes();
    let err = LearnedSegmentor::new(Arc::new(Short), SegmentorConfig::default())
        .segment(&f)
        .unwrap_err();
    assert!(err.to_string().contains("pair model"), "{err}");
}

#[test]
fn training_rows_label_pairs_by_the_ground_truth_instances() {
    let (f, a, b) = two_boxes();
    let instance: Vec<u32> = a
        .iter()
        .zip(&b)
        .map(|(&x, &y)| {
            if x {
                1
            } else if y {
                2
            } else {
                0
            }
        })
        .collect();
    let rows = training_rows(&f, &instance, &SegmentorConfig::default()).unwrap();
    assert_eq!(rows.features.len(), rows.same.len() * PAIR_FEATURES);
    assert_eq!(rows.weight.len(), rows.same.len());
    assert!(!rows.same.is_empty(), "the two boxes are adjacent");
    assert!(
        rows.same.iter().all(|&s| s == 0),
        "two instances: no pair is one object"
    );
    assert!(rows.oracle.best_iou(&a).unwrap().1 > 0.85);
    assert!(rows.oracle.best_iou(&b).unwrap().1 > 0.85);
    let wrong = training_rows(&f, &instance[1..], &SegmentorConfig::default()).unwrap_err();
    assert!(wrong.to_string().contains("instance_full"), "{wrong}");
}
