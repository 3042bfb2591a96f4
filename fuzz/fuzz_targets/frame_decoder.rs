//! The frame decoder on arbitrary bytes: the first byte picks the input kind (encoded colour,
//! 16-bit PNG depth, or raw colour and depth behind a header of four u32 LE sides), the rest is
//! the payload. Any panic, or an allocation sized by a header, is a finding.
#![no_main]

use libfuzzer_sys::fuzz_target;
use sa6d::math::Intrinsics;
use sa6d::service::{ColorInput, DepthInput, FrameInput};

fn intrinsics() -> Intrinsics {
    Intrinsics {
        fx: 100.0,
        fy: 100.0,
        cx: 8.0,
        cy: 6.0,
    }
}

fuzz_target!(|data: &[u8]| {
    let Some((&kind, rest)) = data.split_first() else {
        return;
    };
    let raw_rgb = ColorInput::Raw {
        width: 16,
        height: 12,
        rgb8: vec![128; 16 * 12 * 3],
    };
    let raw_depth = DepthInput::Raw {
        width: 16,
        height: 12,
        values: vec![1000; 16 * 12],
    };
    let (rgb, depth) = match kind % 3 {
        0 => (ColorInput::Encoded(rest.to_vec()), raw_depth),
        1 => (raw_rgb, DepthInput::Png16(rest.to_vec())),
        _ => {
            if rest.len() < 16 {
                return;
            }
            let side = |k: usize| u32::from_le_bytes(rest[4 * k..4 * k + 4].try_into().unwrap());
            let body = &rest[16..];
            let (rgb8, depth) = body.split_at(body.len() / 2);
            (
                ColorInput::Raw {
                    width: side(0),
                    height: side(1),
                    rgb8: rgb8.to_vec(),
                },
                DepthInput::Raw {
                    width: side(2),
                    height: side(3),
                    values: depth
                        .chunks_exact(2)
                        .map(|b| u16::from_le_bytes([b[0], b[1]]))
                        .collect(),
                },
            )
        }
    };
    let frame = FrameInput {
        rgb,
        depth,
        depth_scale_mm: 1.0,
        intrinsics: intrinsics(),
    };
    let _ = frame.decode("frame");
});
