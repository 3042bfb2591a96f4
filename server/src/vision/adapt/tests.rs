//! Adaptation tests: gradients against finite differences, separation of a planted positive that
//! frozen features miss, robustness to wrong positives, presence threshold, serialisation.

use super::*;
use crate::math::{Intrinsics, Iso3};
use crate::vision::features::{FeatureGrid, SegmentCells};
use crate::vision::identify::identify;
use crate::vision::segment::Segmentation;
use rand::seq::SliceRandom;
use rand::Rng;

const DIM: usize = 6;
const CELLS_PER_SEG: usize = 10;
const SEGS: usize = 6;

/// One synthetic frame of a scene: the target plus `SEGS - 1` of five recurring distractor
/// objects, each segment `CELLS_PER_SEG` cells. Channel 0 carries the target's identity
/// non-linearly (|x0| ≈ 1 with a random sign per view; distractors x0 ≈ 0); the other channels
/// hold a fixed signature per distractor and a random one per view for the target. Averaged
/// frozen features barely see the target; a head with a ReLU can. Returns the grid, segment
/// cells and the target's segment index (None when absent).
fn synthetic_frame(
    rng: &mut ChaCha8Rng,
    with_target: bool,
) -> (FeatureGrid, Vec<SegmentCells>, Option<usize>) {
    let mut sig_rng = ChaCha8Rng::seed_from_u64(1234);
    let signatures: Vec<Vec<f32>> = (0..5)
        .map(|_| (0..DIM).map(|_| standard_normal(&mut sig_rng)).collect())
        .collect();
    let target = with_target.then(|| rng.gen_range(0..SEGS));
    let mut kinds: Vec<usize> = (0..5).collect();
    kinds.shuffle(rng);
    let mut data = Vec::with_capacity(SEGS * CELLS_PER_SEG * DIM);
    let mut segments = Vec::new();
    let mut next_kind = kinds.into_iter().cycle();
    for s in 0..SEGS {
        let (id, nuisance): (f32, Vec<f32>) = if Some(s) == target {
            let sign = if rng.gen_bool(0.5) { 1.0 } else { -1.0 };
            (sign, (0..DIM).map(|_| standard_normal(rng)).collect())
        } else {
            let k = next_kind.next().unwrap();
            (
                0.0,
                signatures[k]
                    .iter()
                    .map(|v| v + 0.3 * standard_normal(rng))
                    .collect(),
            )
        };
        let mut cells = Vec::new();
        for c in 0..CELLS_PER_SEG {
            data.push(id + 0.05 * standard_normal(rng));
            for v in nuisance.iter().skip(1) {
                data.push(v + 0.1 * standard_normal(rng));
            }
            cells.push(((s * CELLS_PER_SEG + c) as u32, 1.0 / CELLS_PER_SEG as f32));
        }
        segments.push(SegmentCells {
            segment_id: s as u32 + 1,
            cells,
            area_mm2: 0.0,
        });
    }
    let grid = FeatureGrid::new((SEGS * CELLS_PER_SEG) as u32, 1, 8, DIM, data).unwrap();
    (grid, segments, target)
}

fn synthetic_refs(n: usize, seed: u64) -> Vec<Reference> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            let (features, segments, positive) = synthetic_frame(&mut rng, true);
            Reference {
                features,
                segments,
                positive,
                centre_gap_mm: None,
            }
        })
        .collect()
}

/// Share of fresh query frames in which the state picks the planted segment.
fn hit_rate(state: &AdaptedState, seed: u64) -> f64 {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut hits = 0;
    for _ in 0..40 {
        let (grid, cells, target) = synthetic_frame(&mut rng, true);
        let reps = state.represent(&grid, &cells).unwrap();
        let best = reps
            .iter()
            .enumerate()
            .map(|(k, r)| {
                (
                    k,
                    r.iter().zip(&state.target).map(|(a, b)| a * b).sum::<f32>(),
                )
            })
            .max_by(|a, b| a.1.total_cmp(&b.1))
            .unwrap()
            .0;
        hits += (Some(best) == target) as usize;
    }
    hits as f64 / 40.0
}

fn unit_columns(rows: usize, cols: usize, seed: u64) -> DMatrix<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let m = DMatrix::from_fn(rows, cols, |_, _| standard_normal(&mut rng));
    normalise_columns(&m).0
}

/// The loss-only path gives the very same number as the full one (the adaptation's stop test
/// uses it), for one and for several positives.
#[test]
fn info_nce_loss_alone_is_the_full_loss() {
    let r = unit_columns(7, 30, 4);
    for (pos, neg) in [
        (vec![3], vec![0, 1, 2, 4, 5]),
        ((0..8).collect::<Vec<_>>(), (8..30).collect::<Vec<_>>()),
    ] {
        let full = info_nce(&r, &pos, &neg, 0.07).0;
        assert_eq!(
            info_nce_loss(&r, &pos, &neg, 0.07).to_bits(),
            full.to_bits()
        );
    }
}

#[test]
fn info_nce_gradient_matches_finite_differences() {
    let r = unit_columns(5, 9, 1);
    let (pos, neg) = (vec![0, 3, 5], vec![1, 2, 4, 6, 7, 8]);
    let tau = 0.07;
    let (_, g) = info_nce(&r, &pos, &neg, tau);
    let eps = 1e-3f32;
    let mut worst = 0f32;
    for c in 0..r.ncols() {
        for k in 0..r.nrows() {
            let (mut a, mut b) = (r.clone(), r.clone());
            a[(k, c)] += eps;
            b[(k, c)] -= eps;
            let fd =
                (info_nce(&a, &pos, &neg, tau).0 - info_nce(&b, &pos, &neg, tau).0) / (2.0 * eps);
            worst = worst.max((fd - g[(k, c)]).abs() / (1.0 + fd.abs()));
        }
    }
    assert!(worst < 2e-2, "worst relative gradient error {worst}");
    // And the loss itself on a case computable by hand: two positives, one negative, orthogonal.
    let mut r = DMatrix::<f32>::zeros(2, 3);
    r[(0, 0)] = 1.0;
    r[(0, 1)] = 1.0;
    r[(1, 2)] = 1.0;
    let (loss, _) = info_nce(&r, &[0, 1], &[2], 0.5);
    let expect = -(2f32.exp() / (2f32.exp() + 1.0)).ln();
    assert!((loss - expect).abs() < 1e-5, "{loss} vs {expect}");
}

/// The pair sum written out term by term, as the paper states it.
fn naive_info_nce(r: &DMatrix<f32>, pos: &[usize], neg: &[usize], tau: f32) -> f64 {
    let sim = |a: usize, b: usize| (r.column(a).dot(&r.column(b)) / tau) as f64;
    let pairs: Vec<(usize, usize)> = if pos.len() == 1 {
        vec![(pos[0], pos[0])]
    } else {
        pos.iter()
            .flat_map(|&i| pos.iter().filter(move |&&j| j != i).map(move |&j| (i, j)))
            .collect()
    };
    let total: f64 = pairs
        .iter()
        .map(|&(i, j)| {
            let z = sim(i, j).exp() + neg.iter().map(|&n| sim(i, n).exp()).sum::<f64>();
            -(sim(i, j).exp() / z).ln()
        })
        .sum();
    total / pairs.len() as f64
}

/// The factored loss (negatives' log-sum-exp shared by a positive's pairs) is the pair sum.
#[test]
fn info_nce_matches_the_pair_sum_written_out() {
    let r = unit_columns(6, 40, 9);
    for (pos, neg) in [
        (vec![2], (3..40).collect::<Vec<_>>()),
        ((0..12).collect::<Vec<_>>(), (12..40).collect::<Vec<_>>()),
        (vec![0, 1], vec![]),
    ] {
        let got = info_nce(&r, &pos, &neg, 0.07).0 as f64;
        let want = naive_info_nce(&r, &pos, &neg, 0.07);
        assert!(
            (got - want).abs() <= 1e-4 * (1.0 + want.abs()),
            "{got} vs {want} ({} positives)",
            pos.len()
        );
    }
}

#[test]
fn head_gradient_matches_finite_differences() {
    let refs = synthetic_refs(4, 2);
    let mut batch = build_batch(refs.iter(), DIM, 64);
    let (mean, inv_std) = standardisation(&batch.x);
    standardise(&mut batch.x, &mean, &inv_std);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let head = Head::init(DIM, 12, 4, mean, inv_std, &mut || standard_normal(&mut rng));
    let (pos, neg) = split(&refs, &batch, &[]);
    // Occlusion-augmented cell weights, so the check covers that path too.
    let weight = occluded_weights(&batch, 0.7, &mut ChaCha8Rng::seed_from_u64(4));
    assert!(weight.iter().filter(|&&w| w == 0.0).count() > 0);
    let loss_of = |h: &Head| {
        let fw = h.forward_standardised(&batch.x);
        let (r, _) = normalise_columns(&segment_means(&fw.y, &batch, &weight));
        info_nce(&r, &pos, &neg, 0.5).0
    };
    let fw = head.forward_standardised(&batch.x);
    let (r, norms) = normalise_columns(&segment_means(&fw.y, &batch, &weight));
    let (_, d_r) = info_nce(&r, &pos, &neg, 0.5);
    let g = head.backward(&batch.x, &fw, &d_m_from_d_r(&r, &norms, &d_r), &|c| {
        let s = batch.segments.partition_point(|seg| seg.3 <= c);
        (s, weight[c])
    });
    let eps = 2e-3f32;
    let mut checked = 0;
    for (which, grad) in [(0, &g.w1), (1, &g.b1), (2, &g.w2), (3, &g.b2)] {
        for i in (0..grad.len()).step_by(3) {
            let mut a = head.clone();
            let mut b = head.clone();
            let pa = [&mut a.w1, &mut a.b1, &mut a.w2, &mut a.b2];
            let pb = [&mut b.w1, &mut b.b1, &mut b.w2, &mut b.b2];
            pa.into_iter().nth(which).unwrap()[i] += eps;
            pb.into_iter().nth(which).unwrap()[i] -= eps;
            let fd = (loss_of(&a) - loss_of(&b)) / (2.0 * eps);
            let an = grad.as_slice()[i];
            assert!(
                (fd - an).abs() < 2e-2 * (1.0 + fd.abs()),
                "param set {which} index {i}: finite difference {fd} vs analytic {an}"
            );
            checked += 1;
        }
    }
    assert!(checked > 20);
}

#[test]
fn adaptation_lowers_the_loss_and_finds_what_frozen_features_miss() {
    let refs = synthetic_refs(20, 4);
    let cfg = AdaptConfig::default();
    let adapted = adapt(&refs, &cfg).unwrap();
    let frozen = frozen(&refs).unwrap();
    let s = &adapted.stats;
    assert!(
        s.final_loss < 0.5 * s.initial_loss,
        "loss {} -> {}",
        s.initial_loss,
        s.final_loss
    );
    assert!(s.iterations > 0 && s.iterations <= 2 * cfg.max_iterations);
    let (a, f) = (hit_rate(&adapted, 99), hit_rate(&frozen, 99));
    assert!(a >= 0.9, "adapted hit rate {a}");
    assert!(a >= f + 0.3, "adapted {a} vs frozen {f}");
    // Deterministic: the same inputs give the same state.
    assert_eq!(adapt(&refs, &cfg).unwrap().target, adapted.target);
}

#[test]
fn survives_twenty_percent_wrong_positives() {
    let mut refs = synthetic_refs(20, 5);
    let planted = [1usize, 6, 11, 16];
    for &i in &planted {
        let p = refs[i].positive.unwrap();
        refs[i].positive = Some((p + 1) % SEGS);
    }
    let robust = adapt(&refs, &AdaptConfig::default()).unwrap();
    let caught = planted
        .iter()
        .filter(|i| robust.stats.dropped_references.contains(i))
        .count();
    assert!(caught >= 3, "dropped {:?}", robust.stats.dropped_references);
    let naive = adapt(
        &refs,
        &AdaptConfig {
            reject_outliers: false,
            ..AdaptConfig::default()
        },
    )
    .unwrap();
    let (r, n) = (hit_rate(&robust, 7), hit_rate(&naive, 7));
    assert!(r >= 0.9 && r >= n, "robust {r} vs naive {n}");
}

#[test]
fn absent_object_is_reported_not_present() {
    let refs = synthetic_refs(20, 6);
    let state = adapt(&refs, &AdaptConfig::default()).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let mut rejected = 0;
    let mut found = 0;
    for _ in 0..20 {
        let (grid, cells, _) = synthetic_frame(&mut rng, false);
        let seg = segmentation_for(&cells);
        let id = identify(&state, &seg, &grid, None).unwrap();
        rejected += (!id.present) as usize;
        let (grid, cells, target) = synthetic_frame(&mut rng, true);
        let seg = segmentation_for(&cells);
        let id = identify(&state, &seg, &grid, None).unwrap();
        found += (id.present && id.segment_id == target.map(|t| t as u32 + 1)) as usize;
        assert!(id.conf_seg >= 1.0 || id.conf <= 0.0);
    }
    assert!(rejected >= 18, "rejected {rejected}/20 absent frames");
    assert!(found >= 18, "found {found}/20 present targets");
}

/// A label image whose segment k covers exactly the cells listed for it (one 8×8 block per cell).
fn segmentation_for(cells: &[SegmentCells]) -> Segmentation {
    let n_cells = SEGS * CELLS_PER_SEG;
    let (w, h) = (8 * n_cells as u32, 8u32);
    let mut labels = vec![0u32; (w * h) as usize];
    for s in cells {
        for &(c, _) in &s.cells {
            for v in 0..8 {
                for u in 0..8 {
                    labels[(v * w + c * 8 + u) as usize] = s.segment_id;
                }
            }
        }
    }
    Segmentation::from_labels(w, h, labels, None, None).unwrap()
}

#[test]
fn state_round_trips_through_json() {
    let refs = synthetic_refs(6, 9);
    for state in [
        adapt(&refs, &AdaptConfig::default()).unwrap(),
        frozen(&refs).unwrap(),
    ] {
        let text = state.to_json().unwrap();
        let mut back = AdaptedState::from_json(&text).unwrap();
        // serde_json's default f64 parsing may differ in the last bit; the f32 weights do not.
        assert!((back.stats.elapsed_ms - state.stats.elapsed_ms).abs() < 1e-9);
        back.stats.elapsed_ms = state.stats.elapsed_ms;
        assert_eq!(back, state);
        let (g, c) = (&refs[0].features, &refs[0].segments);
        assert_eq!(
            back.represent(g, c).unwrap(),
            state.represent(g, c).unwrap()
        );
        let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
        v["version"] = serde_json::json!(STATE_VERSION + 1);
        assert!(AdaptedState::from_json(&v.to_string()).is_err());
        let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
        v["target"] = serde_json::json!([1.0]);
        assert!(AdaptedState::from_json(&v.to_string()).is_err());
        let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
        v["prototypes"] = serde_json::json!([[1.0]]);
        assert!(AdaptedState::from_json(&v.to_string()).is_err());
        for bad in [
            serde_json::json!({"weight": 1.5, "top_k": 3}),
            serde_json::json!({"weight": 0.5, "top_k": 0}),
        ] {
            let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
            v["prototype_mix"] = bad;
            assert!(AdaptedState::from_json(&v.to_string()).is_err());
        }
    }
    assert!(AdaptedState::from_json("{").is_err());
}

#[test]
fn bad_inputs_are_errors() {
    assert!(matches!(
        adapt(&[], &AdaptConfig::default()),
        Err(Error::InvalidInput { .. })
    ));
    let mut refs = synthetic_refs(3, 10);
    refs[1].positive = Some(SEGS + 3);
    assert!(matches!(
        adapt(&refs, &AdaptConfig::default()),
        Err(Error::InvalidInput { .. })
    ));
    let mut refs = synthetic_refs(3, 10);
    refs[2].features = FeatureGrid::new(60, 1, 8, 3, vec![0.0; 180]).unwrap();
    assert!(matches!(frozen(&refs), Err(Error::InvalidInput { .. })));
    let mut refs = synthetic_refs(3, 10);
    refs.iter_mut().for_each(|r| r.positive = None);
    assert!(matches!(
        adapt(&refs, &AdaptConfig::default()),
        Err(Error::FailedPrecondition(_))
    ));
    let refs = synthetic_refs(3, 10);
    let bad = AdaptConfig {
        tau: 0.0,
        ..AdaptConfig::default()
    };
    assert!(matches!(
        adapt(&refs, &bad),
        Err(Error::InvalidInput { .. })
    ));
    let state = adapt(&refs, &AdaptConfig::default()).unwrap();
    let other = FeatureGrid::new(60, 1, 8, 3, vec![0.0; 180]).unwrap();
    assert!(state.represent(&other, &refs[0].segments).is_err());
    assert!(FeatureGrid::new(2, 2, 8, 1, vec![f32::NAN; 4]).is_err());
}

#[test]
fn positive_is_the_segment_under_the_projected_centre() {
    let (w, h) = (64u32, 48u32);
    let mut labels = vec![0u32; (w * h) as usize];
    for v in 10..30 {
        for u in 30..50 {
            labels[(v * w + u) as usize] = 5;
        }
        for u in 5..20 {
            labels[(v * w + u) as usize] = 9;
        }
    }
    let seg = Segmentation::from_labels(w, h, labels, None, None).unwrap();
    let grid = FeatureGrid::new(8, 6, 8, 2, vec![0.5; 96]).unwrap();
    let k = Intrinsics {
        fx: 100.0,
        fy: 100.0,
        cx: 32.0,
        cy: 24.0,
    };
    // Ids are renumbered by first appearance: label 9 (u 5..20) became 1, label 5 became 2.
    // The centre projects to pixel (40, 20), inside segment 2 (index 1).
    let pose = Iso3::translation(8.0, -4.0, 100.0);
    let r = Reference::from_segmentation(&seg, grid.clone(), &pose, &k, 3).unwrap();
    assert_eq!(r.positive, Some(1));
    // A centre on a gap two pixels from segment 1's edge snaps to it; far away gives none.
    let near = Iso3::translation(-10.0, 0.0, 100.0); // pixel (22, 24)
    let r = Reference::from_segmentation(&seg, grid.clone(), &near, &k, 3).unwrap();
    assert_eq!(r.positive, Some(0));
    let far = Iso3::translation(0.0, 20.0, 100.0); // pixel (32, 44)
    let r = Reference::from_segmentation(&seg, grid.clone(), &far, &k, 3).unwrap();
    assert_eq!(r.positive, None);
    let nan = Iso3::translation(f32::NAN, 0.0, 100.0);
    assert!(Reference::from_segmentation(&seg, grid, &nan, &k, 3).is_err());
}

#[test]
fn depth_check_sets_aside_positives_on_an_occluder() {
    let mut refs = synthetic_refs(12, 8);
    for (i, r) in refs.iter_mut().enumerate() {
        // The object's surface lies 30–40 mm in front of its centre; two centres hit something
        // 150 mm further forward.
        r.centre_gap_mm = Some(30.0 + (i % 5) as f32 * 2.5);
    }
    refs[3].centre_gap_mm = Some(180.0);
    refs[8].centre_gap_mm = Some(200.0);
    let mut d = super::depth_suspects(&refs, 25.0);
    d.sort_unstable();
    assert_eq!(d, vec![3, 8]);
    assert!(
        super::depth_suspects(&refs, 0.0).is_empty(),
        "0 turns it off"
    );
    let state = adapt(&refs, &AdaptConfig::default()).unwrap();
    for r in [3, 8] {
        assert!(state.stats.dropped_references.contains(&r));
    }
}

#[test]
fn occlusion_augmentation_keeps_adaptation_working() {
    let refs = synthetic_refs(16, 9);
    let cfg = AdaptConfig {
        augment_occlusion: 0.5,
        ..AdaptConfig::default()
    };
    let state = adapt(&refs, &cfg).unwrap();
    assert!(state.stats.final_loss < state.stats.initial_loss);
    assert!(
        hit_rate(&state, 12) >= 0.9,
        "hit rate {}",
        hit_rate(&state, 12)
    );
}

#[test]
fn prototype_mix_blends_the_target_with_the_nearest_views() {
    let mut near = [0.1, 0.9, 0.5, 0.7];
    let mix = PrototypeMix {
        weight: 0.5,
        top_k: 2,
    };
    // (0.9 + 0.7) / 2 = 0.8, blended half and half with 0.2.
    assert!((mix.blend(0.2, &mut near) - 0.5).abs() < 1e-6);
    assert_eq!(PrototypeMix::OFF.blend(0.2, &mut [0.9]), 0.2);
    assert_eq!(mix.blend(0.2, &mut []), 0.2);
    // More neighbours asked for than there are: all of them.
    let all = PrototypeMix {
        weight: 1.0,
        top_k: 9,
    };
    assert!((all.blend(0.0, &mut [0.2, 0.4]) - 0.3).abs() < 1e-6);
}

#[test]
fn nearest_views_find_a_view_that_the_mean_target_misses() {
    // Two kinds of reference view (one side, the other side): r* points between them, so a
    // segment that looks like their mean (a distractor) beats one that shows one side under
    // r* alone, and loses to it when the nearest view decides.
    let grid = FeatureGrid::new(
        3,
        1,
        8,
        3,
        vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
    )
    .unwrap();
    let seg = |id: u32, c: u32| SegmentCells {
        segment_id: id,
        cells: vec![(c, 1.0)],
        area_mm2: 0.0,
    };
    let view = |side: u32| Reference {
        features: grid.clone(),
        segments: vec![seg(1, side), seg(2, 2)],
        positive: Some(0),
        centre_gap_mm: None,
    };
    let mut state = frozen(&[view(0), view(1), view(0), view(1)]).unwrap();
    assert_eq!(state.prototypes.len(), 4);
    assert_eq!(state.prototype_mix, PrototypeMix::OFF);
    let one_side = state.prototypes[0].clone();
    let mean_like = state.target.clone();
    assert!(state.similarity(&mean_like) > state.similarity(&one_side) + 0.1);
    state.prototype_mix = PrototypeMix {
        weight: 1.0,
        top_k: 1,
    };
    assert!((state.similarity(&one_side) - 1.0).abs() < 1e-5);
    assert!(state.similarity(&one_side) > state.similarity(&mean_like) + 0.1);
}
