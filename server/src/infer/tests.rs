//! Unit tests of the queue, padding, post-processing and batching, on the fake backend.

use std::sync::mpsc;
use std::time::Duration;

use image::{Rgb, RgbImage};

use super::fake::FakeBackend;
use super::*;
use crate::Error;

fn start_fake(backend: FakeBackend, capacity: usize) -> Inference {
    Inference::spawn(move || Ok(backend), Box::new(warm_up), capacity).unwrap()
}

fn gradient(width: u32, height: u32) -> RgbImage {
    RgbImage::from_fn(width, height, |x, y| {
        Rgb([
            (x * 255 / width.max(1)) as u8,
            (y * 255 / height.max(1)) as u8,
            7,
        ])
    })
}

#[test]
fn full_queue_is_a_typed_overload_and_queued_work_still_finishes() {
    let (started_tx, started_rx) = mpsc::sync_channel(8);
    let (release_tx, release_rx) = mpsc::sync_channel(8);
    let backend = FakeBackend {
        gate: Some((started_tx, release_rx)),
        ..Default::default()
    };
    // Warm-up passes the gate twice (xfeat + efficientnet).
    release_tx.send(()).unwrap();
    release_tx.send(()).unwrap();
    let inference = start_fake(backend, 1);
    started_rx.recv().unwrap();
    started_rx.recv().unwrap();

    let input = || xfeat_input(&gradient(64, 32)).unwrap().tensor;
    let running = inference.submit_xfeat(input()).unwrap();
    started_rx.recv_timeout(Duration::from_secs(5)).unwrap(); // the thread is now busy
    let queued = inference.submit_xfeat(input()).unwrap();
    match inference.submit_xfeat(input()) {
        Err(Error::Overloaded { retry_after_ms }) => assert!(retry_after_ms >= 1),
        Err(e) => panic!("expected Overloaded, got {e}"),
        Ok(_) => panic!("expected Overloaded, the queue of 1 was full"),
    }
    let crops = vec![gradient(10, 10)];
    assert!(matches!(
        inference.embed_crops(&crops),
        Err(Error::Overloaded { .. })
    ));
    release_tx.send(()).unwrap();
    release_tx.send(()).unwrap();
    assert_eq!(running.wait().unwrap().descriptors.shape(), [1, 64, 4, 8]);
    assert_eq!(queued.wait().unwrap().reliability.shape(), [1, 1, 4, 8]);
}

/// Drops its sender when the backend is dropped, i.e. when the thread ends.
struct DropSignal(#[allow(dead_code)] mpsc::SyncSender<()>);

#[test]
fn thread_exits_when_every_handle_is_dropped() {
    let (tx, rx) = mpsc::sync_channel::<()>(1);
    let signal = DropSignal(tx);
    let inference = Inference::spawn(
        move || {
            let _keep = &signal;
            Ok((FakeBackend::default(), signal))
        },
        Box::new(|_| Ok(())),
        4,
    )
    .unwrap();
    let clone = inference.clone();
    assert!(clone.is_ready());
    drop(inference);
    // One clone left: the thread must still be there.
    assert_eq!(
        rx.recv_timeout(Duration::from_millis(50)),
        Err(mpsc::RecvTimeoutError::Timeout)
    );
    drop(clone);
    assert_eq!(
        rx.recv_timeout(Duration::from_secs(5)),
        Err(mpsc::RecvTimeoutError::Disconnected)
    );
}

impl<B: Backend> Backend for (B, DropSignal) {
    fn xfeat(&mut self, image: &Tensor) -> crate::Result<XfeatOutput> {
        self.0.xfeat(image)
    }
    fn efficientnet(&mut self, batch: &Tensor) -> crate::Result<Tensor> {
        self.0.efficientnet(batch)
    }
    fn describe(&self) -> String {
        self.0.describe()
    }
}

#[test]
fn start_up_errors_come_back_to_the_caller() {
    let err = Inference::spawn(
        || -> crate::Result<FakeBackend> { Err(Error::NotReady("models missing".into())) },
        Box::new(|_| Ok(())),
        4,
    )
    .err()
    .unwrap();
    assert!(matches!(err, Error::NotReady(ref s) if s == "models missing"));
    let err = Inference::spawn(|| Ok(FakeBackend::default()), Box::new(|_| Ok(())), 0).err();
    assert!(matches!(err, Some(Error::InvalidInput { .. })));
}

#[test]
fn padding_replicates_edges_and_outputs_are_cropped_back() {
    let img = gradient(100, 70);
    let input = xfeat_input(&img).unwrap();
    assert_eq!(input.tensor.shape(), [1, 3, 96, 128]);
    let d = input.tensor.data();
    let (wp, plane) = (128, 96 * 128);
    // Red at padded column 120 equals the last real column (99) on row 5.
    assert_eq!(d[5 * wp + 120], img.get_pixel(99, 5)[0] as f32 / 255.0);
    // Green on padded row 90 equals the last real row (69).
    assert_eq!(
        d[plane + 90 * wp + 3],
        img.get_pixel(3, 69)[1] as f32 / 255.0
    );

    let inference = start_fake(FakeBackend::default(), 4);
    let map = inference.dense_features(&img).unwrap();
    assert_eq!((map.width8, map.height8), (13, 9));
    assert_eq!(map.heatmap.len(), 100 * 70);
    assert_eq!(map.reliability.len(), 13 * 9);
    assert_eq!(map.descriptors.len(), 13 * 9 * DESCRIPTOR_DIM);
    for cell in map.descriptors.chunks(DESCRIPTOR_DIM) {
        let norm: f32 = cell.iter().map(|v| v * v).sum::<f32>().sqrt();
        assert!((norm - 1.0).abs() < 1e-5);
    }
    // Several images of different sizes come back in order, each cropped to its own size.
    let images = [gradient(64, 32), gradient(100, 70), gradient(9, 17)];
    let maps = inference.dense_features_all(&images).unwrap();
    let sizes: Vec<_> = maps
        .iter()
        .map(|m| (m.width, m.height, m.width8, m.height8))
        .collect();
    assert_eq!(sizes, [(64, 32, 8, 4), (100, 70, 13, 9), (9, 17, 2, 3)]);
    assert_eq!(maps[1].descriptors, map.descriptors);
    // Exact multiples of 32 are not padded.
    assert_eq!(
        xfeat_input(&gradient(64, 32)).unwrap().tensor.shape(),
        [1, 3, 32, 64]
    );
    assert!(matches!(
        xfeat_input(&RgbImage::new(0, 5)),
        Err(Error::InvalidInput { ref field, .. }) if field == "rgb"
    ));
}

/// A hand-made XFeat output of `h8 × w8` cells where cell (x, y) puts logit `big` on channel
/// `channel(x, y)` and 0 elsewhere.
fn handmade(
    h8: usize,
    w8: usize,
    big: f32,
    channel: impl Fn(usize, usize) -> usize,
) -> XfeatOutput {
    let cells = h8 * w8;
    let mut logits = vec![0.0; KEYPOINT_CHANNELS * cells];
    for y in 0..h8 {
        for x in 0..w8 {
            logits[channel(x, y) * cells + y * w8 + x] = big;
        }
    }
    let desc: Vec<f32> = (0..DESCRIPTOR_DIM * cells)
        .map(|i| (i % 7) as f32 + 1.0)
        .collect();
    XfeatOutput {
        descriptors: Tensor::new(vec![1, DESCRIPTOR_DIM, h8, w8], desc).unwrap(),
        keypoint_logits: Tensor::new(vec![1, KEYPOINT_CHANNELS, h8, w8], logits).unwrap(),
        reliability: Tensor::new(vec![1, 1, h8, w8], vec![0.5; cells]).unwrap(),
    }
}

#[test]
fn heatmap_is_softmax_without_dustbin_unshuffled_8x8() {
    // 2×3 cells; cell (x, y) peaks at sub-pixel channel 9 * (y * 3 + x) + 2.
    let channel = |x: usize, y: usize| 9 * (y * 3 + x) + 2;
    let out = handmade(2, 3, 5.0, channel);
    let map = FeatureMap::from_xfeat(&out, 0, 24, 16).unwrap();
    let peak = 5f32.exp() / (5f32.exp() + 64.0);
    let rest = 1.0 / (5f32.exp() + 64.0);
    for y in 0..16 {
        for x in 0..24 {
            let c = channel(x / 8, y / 8);
            let expected = if (y % 8, x % 8) == (c / 8, c % 8) {
                peak
            } else {
                rest
            };
            assert!((map.heatmap_at(x, y) - expected).abs() < 1e-6, "({x}, {y})");
        }
    }
    // A peak on the dustbin leaves nothing in the heatmap of that cell.
    let out = handmade(1, 1, 30.0, |_, _| 64);
    let map = FeatureMap::from_xfeat(&out, 0, 8, 8).unwrap();
    assert!(map.heatmap.iter().all(|&v| v < 1e-9));
    // Cropping: a 20×12 image keeps the first 20 columns and 12 rows of the unshuffled map.
    let out = handmade(2, 3, 5.0, channel);
    let map = FeatureMap::from_xfeat(&out, 0, 20, 12).unwrap();
    assert_eq!((map.width8, map.height8, map.heatmap.len()), (3, 2, 240));
    let c = channel(2, 1);
    assert_eq!((c / 8, c % 8), (5, 7)); // row 13, column 23: outside, so dropped
    assert!((map.heatmap_at(19, 11) - rest).abs() < 1e-6);
    let c = channel(1, 0);
    assert!((map.heatmap_at(8 + c % 8, c / 8) - peak).abs() < 1e-6);
}

#[test]
fn descriptor_sampling_is_bilinear_and_unit_length() {
    let out = handmade(2, 3, 0.0, |_, _| 0);
    let map = FeatureMap::from_xfeat(&out, 0, 24, 16).unwrap();
    // At a cell centre it is the cell's own descriptor.
    let at = map.descriptor_at(8.0 + 3.5, 3.5).unwrap();
    for (a, b) in at.iter().zip(map.cell_descriptor(1, 0)) {
        assert!((a - b).abs() < 1e-6);
    }
    // Half-way between two cells it is their normalised mean.
    let mid = map.descriptor_at(7.5, 3.5).unwrap();
    let mut mean: Vec<f32> = map
        .cell_descriptor(0, 0)
        .iter()
        .zip(map.cell_descriptor(1, 0))
        .map(|(a, b)| 0.5 * (a + b))
        .collect();
    features::normalise(&mut mean);
    for (a, b) in mid.iter().zip(&mean) {
        assert!((a - b).abs() < 1e-6);
    }
    assert!(map.descriptor_at(-3.0, 2.0).is_none());
    assert!(map.descriptor_at(2.0, f32::NAN).is_none());
    assert!(map.descriptor_at(24.0, 2.0).is_none());
    assert!((map.reliability_at(10.0, 10.0).unwrap() - 0.5).abs() < 1e-6);
}

fn map_with_peaks(width: usize, height: usize, peaks: &[(usize, usize, f32)]) -> FeatureMap {
    let (w8, h8) = (width.div_ceil(8), height.div_ceil(8));
    let mut heatmap = vec![0.01; width * height];
    for &(x, y, v) in peaks {
        heatmap[y * width + x] = v;
    }
    let mut descriptors = vec![0.0; w8 * h8 * DESCRIPTOR_DIM];
    descriptors
        .chunks_mut(DESCRIPTOR_DIM)
        .for_each(|d| d[0] = 1.0);
    FeatureMap {
        width,
        height,
        width8: w8,
        height8: h8,
        descriptors,
        heatmap,
        reliability: vec![1.0; w8 * h8],
    }
}

#[test]
fn keypoints_suppress_non_maxima_rank_by_score_and_cap_count() {
    let peaks = [
        (10, 10, 0.9),
        (12, 11, 0.5), // within radius 2 of (10, 10): suppressed
        (20, 5, 0.7),
        (30, 20, 0.3),
        (33, 20, 0.3), // 3 px from the previous one: kept at radius 2
        (5, 25, 0.04), // below the threshold
    ];
    let map = map_with_peaks(40, 30, &peaks);
    let kps = keypoints(&map, 10, 2);
    let got: Vec<(f32, f32)> = kps.iter().map(|k| (k.x, k.y)).collect();
    assert_eq!(
        got,
        vec![(10.0, 10.0), (20.0, 5.0), (30.0, 20.0), (33.0, 20.0)]
    );
    assert!((kps[0].score - 0.9).abs() < 1e-6);
    assert_eq!(kps[0].descriptor[0], 1.0);
    assert_eq!(keypoints(&map, 2, 2).len(), 2);
    assert!(keypoints(&map, 0, 2).is_empty());
    // A larger radius swallows the pair.
    assert_eq!(keypoints(&map, 10, 4).len(), 3);
    // A plateau of equal values yields one keypoint, not four.
    let plateau = map_with_peaks(
        16,
        16,
        &[(4, 4, 0.6), (5, 4, 0.6), (4, 5, 0.6), (5, 5, 0.6)],
    );
    assert_eq!(keypoints(&plateau, 10, 2).len(), 1);
}

#[test]
fn keypoint_scores_weight_the_heatmap_by_reliability() {
    let mut map = map_with_peaks(32, 16, &[(3, 3, 0.8), (27, 11, 0.6)]);
    // Left cells unreliable, right ones reliable.
    for y in 0..map.height8 {
        for x in 0..map.width8 {
            map.reliability[y * map.width8 + x] = if x < 2 { 0.1 } else { 1.0 };
        }
    }
    let kps = keypoints(&map, 10, 2);
    assert_eq!((kps[0].x, kps[0].y), (27.0, 11.0));
    assert!((kps[1].score - 0.08).abs() < 1e-6);
}

#[test]
fn embeddings_are_batched_ordered_and_unit_length() {
    let backend = FakeBackend::default();
    let seen = backend.embed_batches.clone();
    let inference = start_fake(backend, 4);
    let crops: Vec<RgbImage> = (0..70)
        .map(|i| RgbImage::from_pixel(30 + i, 224, Rgb([i as u8 * 3, 0, 255 - i as u8])))
        .collect();
    let emb = inference.embed_crops(&crops).unwrap();
    assert_eq!(emb.len(), 70);
    assert_eq!(&seen.lock().unwrap()[1..], [32, 32, 6]); // [0] is the warm-up batch
    for e in &emb {
        assert_eq!(e.as_slice().len(), EMBEDDING_DIM);
        assert!((e.cosine(e) - 1.0).abs() < 1e-5);
        assert!(e.as_slice().iter().all(|v| v.is_finite()));
    }
    // Order kept: a single-crop call gives the same embedding as its place in the batch.
    let single = inference.embed_crops(&crops[41..42]).unwrap();
    assert_eq!(single[0], emb[41]);
    assert!(emb[0].cosine(&emb[69]) < 0.999_999);

    let small = inference.with_embed_batch(8);
    small.embed_crops(&crops[..20]).unwrap();
    assert_eq!(&seen.lock().unwrap()[5..], [8, 8, 4]);
    let bad = vec![crops[0].clone(), RgbImage::new(5, 0)];
    assert!(matches!(
        small.embed_crops(&bad),
        Err(Error::InvalidInput { ref field, .. }) if field == "crops[1]"
    ));
    assert!(small.embed_crops(&[]).unwrap().is_empty());
}

#[test]
fn embed_input_normalises_to_minus_one_one() {
    let crops = vec![RgbImage::from_pixel(224, 224, Rgb([0, 255, 51]))];
    let t = embed_input(&crops).unwrap();
    assert_eq!(t.shape(), [1, 3, 224, 224]);
    let plane = 224 * 224;
    assert_eq!(t.data()[0], -1.0);
    assert_eq!(t.data()[plane], 1.0);
    assert!((t.data()[2 * plane] - (-0.6)).abs() < 1e-6);
}

#[test]
fn malformed_tensors_and_outputs_are_errors_not_panics() {
    assert!(matches!(
        Tensor::new(vec![1, 3, 4], vec![0.0; 11]),
        Err(Error::InvalidInput { .. })
    ));
    let out = handmade(2, 3, 0.0, |_, _| 0);
    assert!(FeatureMap::from_xfeat(&out, 1, 24, 16).is_err());
    assert!(FeatureMap::from_xfeat(&out, 0, 32, 16).is_err());
    let wrong = Tensor::zeros(vec![2, 1280]);
    assert!(matches!(
        embeddings_from(&wrong, 3),
        Err(Error::Internal(_))
    ));
}

/// Panics on every XFeat run, to show a crashed thread turns into errors, not hangs.
struct Panicky;

impl Backend for Panicky {
    fn xfeat(&mut self, _: &Tensor) -> crate::Result<XfeatOutput> {
        panic!("backend bug (expected by the test)")
    }
    fn efficientnet(&mut self, batch: &Tensor) -> crate::Result<Tensor> {
        FakeBackend::default().efficientnet(batch)
    }
    fn describe(&self) -> String {
        "panicky".into()
    }
}

#[test]
fn a_crashed_backend_answers_not_ready_instead_of_hanging() {
    let inference = Inference::spawn(|| Ok(Panicky), Box::new(|_| Ok(())), 2).unwrap();
    assert!(inference.is_ready());
    let err = inference.dense_features(&gradient(32, 32)).unwrap_err();
    assert!(matches!(err, Error::NotReady(_)), "{err}");
    let deadline = std::time::Instant::now() + Duration::from_secs(5);
    while inference.is_ready() && std::time::Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(!inference.is_ready());
    assert!(matches!(
        inference.embed_crops(&[gradient(8, 8)]),
        Err(Error::NotReady(_))
    ));
}
