//! Fuzz tests of every decoder of outside bytes, on the stable toolchain: frames (raw RGB, raw u16
//! depth, PNG, JPEG, 16-bit PNG depth), PLY meshes and clouds, the HTTP edge's proto3-JSON
//! bodies (through the same conversions the edge runs) and the store's object files.
//!
//! Each family draws from a seeded generator (ChaCha8, the seed is printed) a mix of random bytes
//! and mutations of valid inputs built here: bit flips, truncations, splices, deletions,
//! duplications and header fields set to extremes (sides of 0, 8193 or 100000, `u32::MAX`
//! lengths). Every input must come back as `Ok` or `Err`: a panic fails the test with the
//! family, seed, iteration and a hex prefix of the input, and so does an input that takes longer
//! than [`MAX_INPUT_TIME`] (the "no hang" check). Allocations sized by a header are refused by
//! the decoders themselves; a header claiming 100000 × 100000 that reached an allocation would
//! abort the whole test binary.
//!
//! Each family runs for [`DEFAULT_SECONDS`]; the one knob is `SA6D_FUZZ_SECONDS`, the budget per
//! family in seconds, for a long local run: `SA6D_FUZZ_SECONDS=600 cargo test --workspace --test
//! fuzz_decoders --release`. The libFuzzer targets in `fuzz/` cover the frame and PLY decoders
//! with coverage guidance (nightly).

use std::collections::HashMap;
use std::io::Cursor;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::time::{Duration, Instant};

use image::{ImageFormat, RgbImage};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sa6d::api::convert;
use sa6d::dataset::ply::{parse_ply, ModelMesh};
use sa6d::engine::contract::{RegisterReport, SymmetryReport};
use sa6d::geometry::cloud::PointCloud;
use sa6d::geometry::ply::{read_ply_from, write_ply_to, PlyFormat};
use sa6d::math::{Intrinsics, Point3, Vec3};
use sa6d::service::input::{encode_png16, encode_png_rgb, MAX_IMAGE_SIDE};
use sa6d::service::{ColorInput, DepthInput, FrameInput};
use sa6d::store::format::{self, ObjectMeta, ReferenceRecord, Registration, StoredObject};
use sa6d_proto::v1 as pb;

/// Time budget per family when `SA6D_FUZZ_SECONDS` is unset: seven families stay under ~20 s.
const DEFAULT_SECONDS: f64 = 2.5;

/// Longest one input may take before it counts as a hang.
const MAX_INPUT_TIME: Duration = Duration::from_secs(1);

/// Integers that break size arithmetic: zero, one past the side limit, 100000, wrap-arounds.
const EXTREME_INTS: [u64; 12] = [
    0,
    1,
    2,
    255,
    8192,
    8193,
    65_535,
    100_000,
    i32::MAX as u64,
    u32::MAX as u64,
    i64::MAX as u64,
    u64::MAX,
];

/// Integer tokens that break text headers and JSON numbers.
const EXTREME_TOKENS: [&str; 16] = [
    "0",
    "-1",
    "1",
    "8193",
    "100000",
    "4294967295",
    "4294967296",
    "18446744073709551615",
    "99999999999999999999999",
    "1e309",
    "-0",
    "NaN",
    "\"NaN\"",
    "\"Infinity\"",
    "\"100000\"",
    "nan",
];

/// Budget per family: `SA6D_FUZZ_SECONDS` or [`DEFAULT_SECONDS`].
fn budget() -> Duration {
    let secs = std::env::var("SA6D_FUZZ_SECONDS")
        .ok()
        .and_then(|s| s.parse::<f64>().ok())
        .filter(|s| s.is_finite() && *s > 0.0)
        .unwrap_or(DEFAULT_SECONDS);
    Duration::from_secs_f64(secs)
}

/// A fixed seed per family, so that a failure reproduces from the printed seed and iteration.
fn family_seed(name: &str) -> u64 {
    name.bytes().fold(0x5a6d_f022_0000_0007, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

fn hex_prefix(bytes: &[u8]) -> String {
    let shown: String = bytes.iter().take(64).map(|b| format!("{b:02x}")).collect();
    if bytes.len() > 64 {
        format!("{shown}… ({} bytes)", bytes.len())
    } else {
        format!("{shown} ({} bytes)", bytes.len())
    }
}

/// One decoder family: its valid seeds and how to mutate and repair them.
struct Family<'a> {
    name: &'static str,
    /// Valid inputs built by the test.
    seeds: Vec<Vec<u8>>,
    /// A structure-aware mutation (header fields set to extremes), applied now and then.
    structured: &'a dyn Fn(&mut ChaCha8Rng, &mut Vec<u8>),
    /// Repairs checksums after a mutation so that it reaches the code behind them.
    repair: &'a dyn Fn(&mut [u8]),
}

fn no_repair(_: &mut [u8]) {}

/// Runs `target` on generated inputs for the budget; panics (failing the test) on the first input
/// that panics or takes longer than [`MAX_INPUT_TIME`]. Returns how many inputs ran.
fn fuzz(family: &Family, target: &dyn Fn(&[u8])) -> u64 {
    let seed = family_seed(family.name);
    let budget = budget();
    eprintln!(
        "fuzz {}: seed {seed:#018x}, budget {budget:?}, {} valid seeds",
        family.name,
        family.seeds.len()
    );
    for (k, s) in family.seeds.iter().enumerate() {
        // The seeds themselves must decode without trouble too.
        run_one(family.name, &format!("valid seed {k}"), s, target);
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let started = Instant::now();
    let mut iteration = 0u64;
    while started.elapsed() < budget {
        let input = generate(&mut rng, family);
        let at = format!("seed {seed:#018x}, iteration {iteration}");
        run_one(family.name, &at, &input, target);
        iteration += 1;
    }
    eprintln!(
        "fuzz {}: {iteration} inputs, no panic, no hang",
        family.name
    );
    assert!(iteration > 0, "fuzz {}: no input ran", family.name);
    iteration
}

/// Runs one input; `at` says where it came from (seed and iteration) for the failure message.
fn run_one(name: &str, at: &str, input: &[u8], target: &dyn Fn(&[u8])) {
    let started = Instant::now();
    let outcome = catch_unwind(AssertUnwindSafe(|| target(input)));
    let took = started.elapsed();
    if outcome.is_err() {
        panic!(
            "fuzz {name}: decoder panicked ({at}), input {}",
            hex_prefix(input)
        );
    }
    assert!(
        took < MAX_INPUT_TIME,
        "fuzz {name}: one input took {took:?} ({at}), input {}",
        hex_prefix(input)
    );
}

/// Random bytes (sometimes behind a seed's magic) or a mutated seed.
fn generate(rng: &mut ChaCha8Rng, family: &Family) -> Vec<u8> {
    let pick = |rng: &mut ChaCha8Rng| family.seeds[rng.gen_range(0..family.seeds.len())].clone();
    if rng.gen_bool(0.1) {
        let len = rng.gen_range(0..1024);
        let mut out: Vec<u8> = (0..len).map(|_| rng.gen()).collect();
        if rng.gen_bool(0.5) {
            let magic = pick(rng);
            let n = magic.len().min(rng.gen_range(1..32));
            out.splice(0..0, magic[..n].iter().copied());
        }
        return out;
    }
    let mut input = pick(rng);
    for _ in 0..rng.gen_range(1..=4) {
        if rng.gen_bool(0.3) {
            (family.structured)(rng, &mut input);
        } else {
            let other = pick(rng);
            mutate(rng, &mut input, &other);
        }
    }
    if rng.gen_bool(0.7) {
        (family.repair)(&mut input);
    }
    input
}

/// One generic byte-level mutation of `input`; `other` is a seed to splice from.
fn mutate(rng: &mut ChaCha8Rng, input: &mut Vec<u8>, other: &[u8]) {
    let len = input.len();
    let at = |rng: &mut ChaCha8Rng| if len == 0 { 0 } else { rng.gen_range(0..len) };
    match rng.gen_range(0..9) {
        0 => {
            for _ in 0..rng.gen_range(1..=8) {
                if len > 0 {
                    let i = at(rng);
                    input[i] ^= 1 << rng.gen_range(0..8);
                }
            }
        }
        1 => {
            if len > 0 {
                let i = at(rng);
                input[i] = [0u8, 1, 0x7f, 0x80, 0xff][rng.gen_range(0..5)];
            }
        }
        2 => input.truncate(at(rng)),
        3 => {
            let i = at(rng);
            let n = rng.gen_range(0..=(len - i).min(64));
            input.drain(i..i + n);
        }
        4 => {
            let i = at(rng);
            let n = rng.gen_range(1..64);
            let bytes: Vec<u8> = (0..n).map(|_| rng.gen()).collect();
            input.splice(i..i, bytes);
        }
        5 => {
            if !other.is_empty() {
                let i = at(rng);
                let j = rng.gen_range(0..other.len());
                input.truncate(i);
                input.extend_from_slice(&other[j..]);
            }
        }
        6 => {
            if len > 0 {
                let i = at(rng);
                let n = rng.gen_range(1..=(len - i).min(256));
                let chunk = input[i..i + n].to_vec();
                let k = at(rng);
                input.splice(k..k, chunk);
            }
        }
        7 => {
            let width = [2usize, 4, 8][rng.gen_range(0..3)];
            if len >= width {
                let i = rng.gen_range(0..=len - width);
                let v = EXTREME_INTS[rng.gen_range(0..EXTREME_INTS.len())];
                let bytes = if rng.gen_bool(0.5) {
                    v.to_le_bytes()
                } else {
                    v.to_be_bytes()
                };
                let bytes = if rng.gen_bool(0.5) {
                    &bytes[..width]
                } else {
                    &bytes[8 - width..]
                };
                input[i..i + width].copy_from_slice(bytes);
            }
        }
        _ => {
            let i = at(rng);
            let n = rng.gen_range(0..=(len - i).min(16));
            let tok = EXTREME_TOKENS[rng.gen_range(0..EXTREME_TOKENS.len())];
            input.splice(i..i + n, tok.bytes());
        }
    }
}

/// Replaces the decimal number at or after a random position with an extreme token.
fn replace_number(rng: &mut ChaCha8Rng, text: &mut Vec<u8>) {
    let starts: Vec<usize> = (0..text.len())
        .filter(|&i| text[i].is_ascii_digit() && (i == 0 || !text[i - 1].is_ascii_digit()))
        .collect();
    if starts.is_empty() {
        return;
    }
    let s = starts[rng.gen_range(0..starts.len())];
    let e = (s..text.len())
        .find(|&i| !(text[i].is_ascii_digit() || text[i] == b'.'))
        .unwrap_or(text.len());
    let tok = EXTREME_TOKENS[rng.gen_range(0..EXTREME_TOKENS.len())];
    text.splice(s..e, tok.bytes());
}

// ---- images ----

fn test_rgb(w: u32, h: u32) -> RgbImage {
    RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([(x * 17) as u8, (y * 29) as u8, (x ^ y) as u8])
    })
}

fn encode(img: image::DynamicImage, format: ImageFormat) -> Vec<u8> {
    let mut out = Vec::new();
    img.write_to(&mut Cursor::new(&mut out), format).unwrap();
    out
}

/// Valid colour images: PNG in several colour types and bit depths, and JPEG.
fn colour_seeds() -> Vec<Vec<u8>> {
    let rgb = test_rgb(16, 12);
    let dynamic = image::DynamicImage::ImageRgb8(rgb.clone());
    vec![
        encode_png_rgb(&rgb).unwrap(),
        encode(dynamic.clone(), ImageFormat::Jpeg),
        encode(
            image::DynamicImage::ImageRgba8(dynamic.to_rgba8()),
            ImageFormat::Png,
        ),
        encode(
            image::DynamicImage::ImageLuma8(dynamic.to_luma8()),
            ImageFormat::Png,
        ),
        encode(
            image::DynamicImage::ImageRgb16(dynamic.to_rgb16()),
            ImageFormat::Png,
        ),
        encode(
            image::DynamicImage::ImageLuma8(dynamic.to_luma8()),
            ImageFormat::Jpeg,
        ),
    ]
}

fn depth_values(w: u32, h: u32) -> Vec<u16> {
    (0..w * h).map(|i| 500 + (i * 7 % 3000) as u16).collect()
}

/// Valid depth images: 16-bit grey PNG (the accepted kind) and other PNGs and a JPEG.
fn depth_seeds() -> Vec<Vec<u8>> {
    let mut seeds = vec![
        encode_png16(16, 12, &depth_values(16, 12)).unwrap(),
        encode_png16(1, 1, &[1000]).unwrap(),
    ];
    seeds.extend(colour_seeds().into_iter().step_by(2));
    seeds
}

const PNG_SIGNATURE: &[u8; 8] = b"\x89PNG\r\n\x1a\n";

/// Sets the PNG's IHDR width or height, or a JPEG's SOF height or width, to an extreme.
fn image_header_extremes(rng: &mut ChaCha8Rng, img: &mut [u8]) {
    if img.starts_with(PNG_SIGNATURE) && img.len() >= 24 {
        let v = [0u32, 1, 8192, 8193, 65_535, 100_000, 1 << 31, u32::MAX][rng.gen_range(0..8)];
        let at = [16usize, 20][rng.gen_range(0..2)];
        img[at..at + 4].copy_from_slice(&v.to_be_bytes());
        if rng.gen_bool(0.5) && img.len() >= 26 {
            // Bit depth and colour type.
            img[24] = [1u8, 2, 4, 8, 16, 0, 255][rng.gen_range(0..7)];
            img[25] = [0u8, 2, 3, 4, 6, 7][rng.gen_range(0..6)];
        }
    } else if img.starts_with(&[0xff, 0xd8]) {
        let sof = (2..img.len().saturating_sub(9))
            .find(|&i| img[i] == 0xff && (0xc0..=0xc2).contains(&img[i + 1]));
        if let Some(i) = sof {
            let v = [0u16, 1, 8193, 65_535][rng.gen_range(0..4)];
            let at = i + [5, 7][rng.gen_range(0..2)];
            img[at..at + 2].copy_from_slice(&v.to_be_bytes());
        }
    }
}

/// Recomputes every PNG chunk's CRC, so that mutations inside chunks reach the decoder.
fn repair_png(img: &mut [u8]) {
    if !img.starts_with(PNG_SIGNATURE) {
        return;
    }
    let mut at = 8;
    while at + 12 <= img.len() {
        let len = u32::from_be_bytes(img[at..at + 4].try_into().unwrap()) as usize;
        let Some(end) = (at + 8).checked_add(len).filter(|&e| e + 4 <= img.len()) else {
            break;
        };
        let crc = crc32fast::hash(&img[at + 4..end]);
        img[end..end + 4].copy_from_slice(&crc.to_be_bytes());
        at = end + 4;
    }
}

fn intrinsics() -> Intrinsics {
    Intrinsics {
        fx: 100.0,
        fy: 100.0,
        cx: 8.0,
        cy: 6.0,
    }
}

/// Decodes a frame and checks what an accepted one promises.
fn decode_frame(frame: &FrameInput) {
    if let Ok(f) = frame.decode("frame") {
        assert!(f.width() <= MAX_IMAGE_SIDE && f.height() <= MAX_IMAGE_SIDE);
        assert_eq!(f.depth_mm.data.len(), (f.width() * f.height()) as usize);
    }
}

#[test]
fn colour_png_and_jpeg_frames() {
    let family = Family {
        name: "colour_png_jpeg",
        seeds: colour_seeds(),
        structured: &|rng, img| image_header_extremes(rng, img),
        repair: &repair_png,
    };
    let depth = DepthInput::Raw {
        width: 16,
        height: 12,
        values: depth_values(16, 12),
    };
    fuzz(&family, &|bytes| {
        decode_frame(&FrameInput {
            rgb: ColorInput::Encoded(bytes.to_vec()),
            depth: depth.clone(),
            depth_scale_mm: 1.0,
            intrinsics: intrinsics(),
        })
    });
}

#[test]
fn depth_png16_frames() {
    let family = Family {
        name: "depth_png16",
        seeds: depth_seeds(),
        structured: &|rng, img| image_header_extremes(rng, img),
        repair: &repair_png,
    };
    let rgb = ColorInput::Raw {
        width: 16,
        height: 12,
        rgb8: test_rgb(16, 12).into_raw(),
    };
    fuzz(&family, &|bytes| {
        decode_frame(&FrameInput {
            rgb: rgb.clone(),
            depth: DepthInput::Png16(bytes.to_vec()),
            depth_scale_mm: 0.25,
            intrinsics: intrinsics(),
        })
    });
}

/// Header of a raw-frame fuzz input: colour width, height, depth width, height (u32 LE), then
/// the colour byte count (u32 LE); the colour bytes follow, the rest is little-endian depth.
const RAW_HEADER_LEN: usize = 20;

fn raw_seed(w: u32, h: u32) -> Vec<u8> {
    let rgb = test_rgb(w, h).into_raw();
    let mut out = Vec::new();
    for v in [w, h, w, h, rgb.len() as u32] {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out.extend_from_slice(&rgb);
    for d in depth_values(w, h) {
        out.extend_from_slice(&d.to_le_bytes());
    }
    out
}

/// Splits a raw-frame fuzz input into its header fields and buffers.
fn split_raw(bytes: &[u8]) -> Option<([u32; 4], &[u8], &[u8])> {
    let header = bytes.get(..RAW_HEADER_LEN)?;
    let f = |k: usize| u32::from_le_bytes(header[4 * k..4 * k + 4].try_into().unwrap());
    let body = &bytes[RAW_HEADER_LEN..];
    let n = (f(4) as usize).min(body.len());
    Some(([f(0), f(1), f(2), f(3)], &body[..n], &body[n..]))
}

fn raw_header_extremes(rng: &mut ChaCha8Rng, input: &mut [u8]) {
    if input.len() < RAW_HEADER_LEN {
        return;
    }
    let k = rng.gen_range(0..5);
    let v = [0u32, 1, 8192, 8193, 100_000, 1 << 16, 1 << 31, u32::MAX][rng.gen_range(0..8)];
    input[4 * k..4 * k + 4].copy_from_slice(&v.to_le_bytes());
}

#[test]
fn raw_rgb_and_depth_frames() {
    let family = Family {
        name: "raw_frames",
        seeds: vec![raw_seed(16, 12), raw_seed(1, 1), raw_seed(3, 7)],
        structured: &|rng, input| raw_header_extremes(rng, input),
        repair: &no_repair,
    };
    fuzz(&family, &|bytes| {
        let Some(([w, h, dw, dh], rgb8, depth)) = split_raw(bytes) else {
            return;
        };
        // Straight into the wire-independent inputs, as a stored or in-process caller would.
        let values: Vec<u16> = depth
            .chunks_exact(2)
            .map(|b| u16::from_le_bytes([b[0], b[1]]))
            .collect();
        decode_frame(&FrameInput {
            rgb: ColorInput::Raw {
                width: w,
                height: h,
                rgb8: rgb8.to_vec(),
            },
            depth: DepthInput::Raw {
                width: dw,
                height: dh,
                values,
            },
            depth_scale_mm: 1.0,
            intrinsics: intrinsics(),
        });
        // And through the wire edge's structural checks first.
        let wire = raw_pb_frame(w, h, rgb8.to_vec(), dw, dh, depth.to_vec());
        if let Ok(frame) = convert::frame("frame", Some(wire)) {
            decode_frame(&frame);
        }
    });
}

fn raw_pb_frame(w: u32, h: u32, rgb8: Vec<u8>, dw: u32, dh: u32, u16_le: Vec<u8>) -> pb::Frame {
    pb::Frame {
        rgb: Some(pb::ColorImage {
            data: Some(pb::color_image::Data::Raw(pb::RawRgb {
                width: w,
                height: h,
                rgb8,
            })),
        }),
        depth: Some(pb::DepthImage {
            data: Some(pb::depth_image::Data::Raw(pb::RawDepth {
                width: dw,
                height: dh,
                u16_le,
            })),
            depth_scale_mm: 1.0,
        }),
        intrinsics: Some(pb::Intrinsics {
            fx: 100.0,
            fy: 100.0,
            cx: 8.0,
            cy: 6.0,
        }),
    }
}

// ---- proto3 JSON at the HTTP edge ----

/// The body of `POST /v1/objects/{id}/references`, as the HTTP edge declares it.
#[derive(Debug, Default, serde::Deserialize)]
#[serde(rename_all = "camelCase")]
struct AddReferencesBody {
    #[serde(default, alias = "object_id")]
    object_id: String,
    #[serde(default)]
    references: Vec<pb::ReferenceFrame>,
}

fn pose_pb(rng: &mut ChaCha8Rng) -> pb::Pose {
    let mut p = pb::Pose {
        rotation: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        translation_mm: vec![0.0, 0.0, 500.0],
    };
    match rng.gen_range(0..6) {
        0 => p.rotation.pop().map(drop).unwrap_or(()),
        1 => {
            p.rotation[rng.gen_range(0..9)] = [f64::NAN, f64::INFINITY, 1e300][rng.gen_range(0..3)]
        }
        2 => p.translation_mm[2] = -500.0,
        3 => p.rotation = vec![0.0; 9],
        _ => {}
    }
    p
}

/// A wire frame with random choices: raw or encoded, valid or mutated image bytes.
fn frame_pb(rng: &mut ChaCha8Rng, colour: &[Vec<u8>], depth: &[Vec<u8>]) -> pb::Frame {
    let (w, h) = [(16, 12), (1, 1), (100_000, 100_000), (0, 3)][rng.gen_range(0..4)];
    let mut f = raw_pb_frame(
        w,
        h,
        raw_seed(16, 12)[RAW_HEADER_LEN..RAW_HEADER_LEN + 16 * 12 * 3].to_vec(),
        w,
        h,
        vec![0; 16 * 12 * 2],
    );
    let mutated = |rng: &mut ChaCha8Rng, seeds: &[Vec<u8>]| {
        let mut b = seeds[rng.gen_range(0..seeds.len())].clone();
        if rng.gen_bool(0.5) {
            image_header_extremes(rng, &mut b);
        } else {
            let other = seeds[0].clone();
            mutate(rng, &mut b, &other);
        }
        repair_png(&mut b);
        b
    };
    if rng.gen_bool(0.5) {
        f.rgb = Some(pb::ColorImage {
            data: Some(pb::color_image::Data::Encoded(mutated(rng, colour))),
        });
    }
    if rng.gen_bool(0.5) {
        f.depth = Some(pb::DepthImage {
            data: Some(pb::depth_image::Data::Png16(mutated(rng, depth))),
            depth_scale_mm: [1.0, 0.0, -1.0, f64::NAN][rng.gen_range(0..4)],
        });
    }
    if rng.gen_bool(0.2) {
        f.intrinsics = Some(pb::Intrinsics {
            fx: [0.0, -1.0, f64::INFINITY, 1e308][rng.gen_range(0..4)],
            fy: 100.0,
            cx: f64::NAN,
            cy: 0.0,
        });
    }
    f
}

/// Valid and structurally odd JSON bodies of every request the HTTP edge parses.
fn json_seeds() -> Vec<Vec<u8>> {
    let mut rng = ChaCha8Rng::seed_from_u64(family_seed("json_seeds"));
    let colour = colour_seeds();
    let depth = depth_seeds();
    let mut seeds = Vec::new();
    for _ in 0..12 {
        let mut priors = HashMap::new();
        if rng.gen_bool(0.3) {
            priors.insert("mug".to_string(), pose_pb(&mut rng));
        }
        let estimate = pb::EstimateRequest {
            object_ids: vec![
                "mug".into(),
                ["box", "mug", "../x", ""][rng.gen_range(0..4)].into(),
            ],
            frame: Some(frame_pb(&mut rng, &colour, &depth)),
            min_confidence: [None, Some(0.5), Some(f32::NAN), Some(7.0)][rng.gen_range(0..4)],
            priors,
        };
        seeds.push(serde_json::to_vec(&estimate).unwrap());
        let reference = pb::ReferenceFrame {
            frame: Some(frame_pb(&mut rng, &colour, &depth)),
            camera_from_object: Some(pose_pb(&mut rng)),
        };
        let body = serde_json::json!({
            "objectId": "mug",
            "references": [serde_json::to_value(&reference).unwrap()],
        });
        seeds.push(serde_json::to_vec(&body).unwrap());
    }
    seeds.push(
        serde_json::to_vec(&pb::RegisterRequest {
            object_id: "mug".into(),
            max_adaptation_iterations: Some(20),
            loss_stop: Some(0.01),
            seed: Some(7),
        })
        .unwrap(),
    );
    seeds.push(
        serde_json::to_vec(&pb::CreateObjectRequest {
            object_id: "mug".into(),
            display_name: "a mug".into(),
            labels: [("sku".to_string(), "M-1".to_string())].into(),
        })
        .unwrap(),
    );
    seeds
}

/// Parses a body as each request type the HTTP edge accepts and runs the edge's conversions and
/// the decoding that follows them.
fn http_bodies(body: &[u8]) {
    if let Ok(req) = serde_json::from_slice::<pb::EstimateRequest>(body) {
        if let Ok(input) = convert::estimate_request(req, &[], &HashMap::new()) {
            decode_frame(&input.frame);
        }
    }
    if let Ok(req) = serde_json::from_slice::<AddReferencesBody>(body) {
        let _ = convert::object_id("object_id", &req.object_id);
        for (n, r) in req.references.into_iter().enumerate() {
            if let Ok(input) = convert::reference(n, r) {
                let _ = input.into_record(&format!("references[{n}]"));
            }
        }
    }
    if let Ok(req) = serde_json::from_slice::<pb::RegisterRequest>(body) {
        let _ = convert::object_id("object_id", &req.object_id);
        let _ = convert::register_options(&req);
    }
    if let Ok(req) = serde_json::from_slice::<pb::CreateObjectRequest>(body) {
        let _ = convert::object_id("object_id", &req.object_id);
    }
}

#[test]
fn proto_json_bodies_of_the_http_edge() {
    let family = Family {
        name: "proto_json",
        seeds: json_seeds(),
        structured: &replace_number,
        repair: &no_repair,
    };
    fuzz(&family, &http_bodies);
}

// ---- PLY ----

fn mesh_sample() -> ModelMesh {
    ModelMesh {
        vertices_mm: vec![
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(10.0, 0.0, 0.0),
            Point3::new(10.0, 10.0, 0.0),
            Point3::new(0.0, 10.0, 5.0),
        ],
        faces: vec![[0, 1, 2], [0, 2, 3]],
        colors: Some(vec![[255, 0, 0], [0, 255, 0], [0, 0, 255], [9, 9, 9]]),
        normals: Some(vec![Vec3::z(), Vec3::z(), Vec3::z(), Vec3::x()]),
        uvs: None,
    }
}

/// Valid meshes: ASCII with a quad and texture coordinates, binary little- and big-endian.
fn mesh_seeds() -> Vec<Vec<u8>> {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.ply");
    sa6d::dataset::ply::write_ply(&path, &mesh_sample()).unwrap();
    let binary_le = std::fs::read(&path).unwrap();
    let ascii = b"ply\nformat ascii 1.0\ncomment quad\nelement vertex 4\nproperty float x\n\
        property float y\nproperty float z\nproperty uchar red\nproperty uchar green\n\
        property uchar blue\nproperty float texture_u\nproperty float texture_v\n\
        element face 1\nproperty list uchar int vertex_indices\nelement edge 1\n\
        property int vertex1\nproperty int vertex2\nend_header\n\
        0 0 0 255 0 0 0 0\n1 0 0 0 255 0 1 0\n1 1 0 0 0 255 1 1\n0 1 0 9 9 9 0 1\n\
        4 0 1 2 3\n0 1\n"
        .to_vec();
    let mut binary_be = b"ply\nformat binary_big_endian 1.0\nelement vertex 3\n\
        property double x\nproperty double y\nproperty double z\nelement face 1\n\
        property list uint short vertex_indices\nend_header\n"
        .to_vec();
    for v in [0.0f64, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0] {
        binary_be.extend_from_slice(&v.to_be_bytes());
    }
    binary_be.extend_from_slice(&3u32.to_be_bytes());
    for i in [0u16, 1, 2] {
        binary_be.extend_from_slice(&i.to_be_bytes());
    }
    vec![binary_le, ascii, binary_be]
}

/// Sets a header's element count, property type or format to an extreme.
fn ply_header_extremes(rng: &mut ChaCha8Rng, ply: &mut Vec<u8>) {
    let Some(end) = ply.windows(10).position(|w| w == b"end_header") else {
        return;
    };
    let header = String::from_utf8_lossy(&ply[..end]).into_owned();
    let mut lines: Vec<String> = header.lines().map(str::to_owned).collect();
    if lines.is_empty() {
        return;
    }
    let k = rng.gen_range(0..lines.len());
    let words: Vec<&str> = lines[k].split_whitespace().collect();
    let tok = EXTREME_TOKENS[rng.gen_range(0..EXTREME_TOKENS.len())];
    let types = [
        "char", "uchar", "short", "ushort", "int", "uint", "float", "double", "int64",
    ];
    let ty = types[rng.gen_range(0..types.len())];
    lines[k] = match words.as_slice() {
        ["element", name, _] => format!("element {name} {tok}"),
        ["property", "list", _, i, name] => format!("property list {ty} {i} {name}"),
        ["property", _, name] => format!("property {ty} {name}"),
        ["format", _, v] => {
            let f = ["ascii", "binary_little_endian", "binary_big_endian", "x"];
            format!("format {} {v}", f[rng.gen_range(0..f.len())])
        }
        _ => match rng.gen_range(0..3) {
            0 => "element vertex 18446744073709551615".to_owned(),
            1 => "element nothing 4294967295".to_owned(),
            _ => "property list uint uint vertex_indices".to_owned(),
        },
    };
    let mut out = lines.join("\n").into_bytes();
    out.push(b'\n');
    out.extend_from_slice(&ply[end..]);
    *ply = out;
}

#[test]
fn ply_mesh_reader() {
    let family = Family {
        name: "ply_mesh",
        seeds: mesh_seeds(),
        structured: &ply_header_extremes,
        repair: &no_repair,
    };
    fuzz(&family, &|bytes| {
        if let Ok(m) = parse_ply(bytes) {
            let n = m.vertices_mm.len();
            assert!(m.faces.iter().flatten().all(|&i| (i as usize) < n));
            assert!(m.colors.as_ref().is_none_or(|c| c.len() == n));
            assert!(m.normals.as_ref().is_none_or(|v| v.len() == n));
            assert!(m.uvs.as_ref().is_none_or(|v| v.len() == n));
        }
    });
}

/// Valid clouds in both formats, with and without normals and colours, and one with a face
/// element after the vertices.
fn cloud_seeds() -> Vec<Vec<u8>> {
    let full = PointCloud {
        points: vec![Point3::new(0.1, -0.2, 0.3), Point3::new(1.5, 2.25, -3.0)],
        normals: Some(vec![Vec3::z(), Vec3::x()]),
        colors: Some(vec![[1, 2, 3], [250, 128, 0]]),
    };
    let bare = PointCloud {
        points: vec![Point3::new(1.0, 2.0, 3.0)],
        normals: None,
        colors: None,
    };
    let mut seeds = Vec::new();
    for cloud in [&full, &bare] {
        for f in [PlyFormat::Ascii, PlyFormat::BinaryLittleEndian] {
            let mut out = Vec::new();
            write_ply_to(&mut out, cloud, f).unwrap();
            seeds.push(out);
        }
    }
    seeds.push(
        b"ply\nformat ascii 1.0\nelement camera 1\nproperty float f\nelement vertex 2\n\
        property double x\nproperty double y\nproperty double z\nelement face 1\n\
        property list uchar int vertex_indices\nend_header\n7\n1 2 3\n4 5 6\n3 0 1 1\n"
            .to_vec(),
    );
    seeds
}

#[test]
fn ply_cloud_reader() {
    let family = Family {
        name: "ply_cloud",
        seeds: cloud_seeds(),
        structured: &ply_header_extremes,
        repair: &no_repair,
    };
    fuzz(&family, &|bytes| {
        if let Ok(c) = read_ply_from(Cursor::new(bytes)) {
            let n = c.points.len();
            assert!(c.normals.as_ref().is_none_or(|v| v.len() == n));
            assert!(c.colors.as_ref().is_none_or(|v| v.len() == n));
        }
    });
}

// ---- store files ----

fn stored_object(references: usize, registered: bool) -> StoredObject {
    let rgb = test_rgb(8, 6);
    let record = ReferenceRecord {
        rgb_encoded: encode_png_rgb(&rgb).unwrap(),
        depth_png16: encode_png16(8, 6, &depth_values(8, 6)).unwrap(),
        depth_scale_mm: 1.0,
        intrinsics: intrinsics(),
        rotation_ijkw: [0.0, 0.0, 0.0, 1.0],
        translation_mm: [0.0, 0.0, 500.0],
    };
    StoredObject {
        meta: ObjectMeta {
            object_id: "mug".into(),
            display_name: "a mug".into(),
            labels: [("sku".to_string(), "M-1".to_string())].into(),
            created_unix_ms: 1_700_000_000_000,
        },
        references: vec![record; references],
        registration: registered.then(|| Registration {
            model_version: 2,
            report: RegisterReport {
                loss: 0.1,
                iterations: 3,
                canonical_points: 100,
                diameter_mm: 90.0,
                time_ms: 12.0,
                symmetry: SymmetryReport::default(),
            },
            model: vec![1, 2, 3, 4, 5],
        }),
    }
}

/// Rewrites the header's payload length and CRC to match the payload.
fn repair_store_file(file: &mut [u8]) {
    if file.len() < format::HEADER_LEN {
        return;
    }
    let payload = &file[format::HEADER_LEN..];
    let len = (payload.len() as u64).to_le_bytes();
    let crc = crc32fast::hash(payload).to_le_bytes();
    file[16..24].copy_from_slice(&len);
    file[24..28].copy_from_slice(&crc);
}

/// Sets the header's version, payload length or a postcard length prefix to an extreme.
fn store_header_extremes(rng: &mut ChaCha8Rng, file: &mut Vec<u8>) {
    if file.len() < format::HEADER_LEN {
        return;
    }
    match rng.gen_range(0..3) {
        0 => {
            let versions = [0u32, 1, 2, format::FORMAT_VERSION + 1, u32::MAX];
            file[8..12].copy_from_slice(&versions[rng.gen_range(0..versions.len())].to_le_bytes())
        }
        1 => file[16..24]
            .copy_from_slice(&[0u64, u64::MAX, 1 << 40][rng.gen_range(0..3)].to_le_bytes()),
        _ => {
            // A maximal varint (a sequence or byte-string length) inside the payload.
            let at = rng.gen_range(format::HEADER_LEN..=file.len());
            file.splice(
                at..at,
                [0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0x01],
            );
        }
    }
}

#[test]
fn store_file_decoder() {
    let family = Family {
        name: "store_file",
        seeds: vec![
            format::encode(&stored_object(0, false), 1),
            format::encode(&stored_object(1, true), 7),
            format::encode(&stored_object(2, false), 1),
        ],
        structured: &store_header_extremes,
        repair: &repair_store_file,
    };
    fuzz(&family, &|bytes| {
        if let Ok((object, _)) = format::decode(bytes) {
            // A decoded object's references go through the frame decoder on start-up.
            for (n, r) in object.references.iter().enumerate() {
                let _ = sa6d::service::input::decode_record(r, &format!("references[{n}]"));
            }
        }
    });
}

/// The PostgreSQL store's rows: a reference's postcard bytes (`sa6d_references.record`).
#[test]
fn store_reference_rows() {
    let object = stored_object(1, false);
    let row = format::encode_reference_row(&object.references[0]);
    let family = Family {
        name: "store_reference_row",
        seeds: vec![row],
        structured: &|rng, bytes| {
            // A maximal varint where a length prefix may sit.
            let at = rng.gen_range(0..=bytes.len());
            bytes.splice(
                at..at,
                [0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0x01],
            );
        },
        repair: &no_repair,
    };
    fuzz(&family, &|bytes| {
        if let Ok(r) = format::decode_reference_row(bytes) {
            let _ = sa6d::service::input::decode_record(&r, "references[0]");
        }
    });
}
