//! Wire-independent inputs: what both edges turn requests into after the cheap structural checks,
//! and the (blocking) decoding that turns them into validated engine types.
//!
//! Decoding is kept apart from `api::convert` so that it runs on the blocking pool, after
//! admission, and so that stored references decode through exactly the same code.

use std::io::Cursor;

use image::{ImageFormat, ImageReader, RgbImage};

use crate::engine::contract::ReferenceFrame;
use crate::error::{Error, Result};
use crate::frame::{DepthMm, RgbdFrame};
use crate::math::{Intrinsics, Iso3};
use crate::store::ReferenceRecord;

/// Largest image side accepted, pixels (guards against decompression bombs).
pub const MAX_IMAGE_SIDE: u32 = 8192;

/// Most bytes a PNG/JPEG decoder may allocate: a largest-side frame at 8 bytes per pixel (RGBA16).
pub const MAX_DECODE_BYTES: u64 = MAX_IMAGE_SIDE as u64 * MAX_IMAGE_SIDE as u64 * 8;

/// A colour image as received.
#[derive(Debug, Clone)]
pub enum ColorInput {
    /// PNG or JPEG bytes.
    Encoded(Vec<u8>),
    /// Raw RGB8, already checked to hold `width * height * 3` bytes.
    Raw {
        /// Pixels per row.
        width: u32,
        /// Rows.
        height: u32,
        /// Row-major RGB bytes.
        rgb8: Vec<u8>,
    },
}

/// A depth image as received (raw sensor units).
#[derive(Debug, Clone)]
pub enum DepthInput {
    /// A 16-bit greyscale PNG.
    Png16(Vec<u8>),
    /// Raw values, already checked to number `width * height`.
    Raw {
        /// Pixels per row.
        width: u32,
        /// Rows.
        height: u32,
        /// Row-major raw depth.
        values: Vec<u16>,
    },
}

/// A frame that passed the structural checks but is not decoded yet.
#[derive(Debug, Clone)]
pub struct FrameInput {
    /// Colour.
    pub rgb: ColorInput,
    /// Depth in raw units.
    pub depth: DepthInput,
    /// Millimetres per raw depth unit, already checked finite and > 0.
    pub depth_scale_mm: f64,
    /// Intrinsics, already checked finite with positive focal lengths.
    pub intrinsics: Intrinsics,
}

/// A reference that passed the structural checks (its pose is already validated).
#[derive(Debug, Clone)]
pub struct ReferenceInput {
    /// The frame.
    pub frame: FrameInput,
    /// Validated pose, translation in mm.
    pub camera_from_object: Iso3,
}

impl FrameInput {
    /// Decodes and validates into an engine frame; errors name the field under `prefix`.
    pub fn decode(&self, prefix: &str) -> Result<RgbdFrame> {
        let rgb = decode_rgb(&self.rgb, prefix)?;
        let (w, h, raw) = decode_depth_raw(&self.depth, prefix)?;
        let depth = DepthMm::from_raw_u16(w, h, &raw, self.depth_scale_mm)
            .map_err(|e| prefixed(e, prefix))?;
        RgbdFrame::new(rgb, depth, self.intrinsics).map_err(|e| prefixed(e, prefix))
    }
}

impl ReferenceInput {
    /// Decodes (validating everything) and builds the record to persist; `prefix` names the
    /// reference in errors (e.g. `"references[3]"`).
    pub fn into_record(self, prefix: &str) -> Result<ReferenceRecord> {
        let frame = self.frame.decode(&format!("{prefix}.frame"))?;
        // Validates the pose against the frame (object in front of the camera).
        let reference =
            ReferenceFrame::new(frame, self.camera_from_object).map_err(|e| match e {
                // The wire names the translation field `translation_mm`.
                Error::InvalidInput { field, reason } if field.ends_with(".translation") => {
                    Error::invalid(format!("{prefix}.{field}_mm"), reason)
                }
                other => prefixed(other, prefix),
            })?;
        let rgb_encoded = match self.frame.rgb {
            ColorInput::Encoded(bytes) => bytes,
            ColorInput::Raw { .. } => encode_png_rgb(&reference.frame.rgb)?,
        };
        let depth_png16 = match self.frame.depth {
            DepthInput::Png16(bytes) => bytes,
            DepthInput::Raw {
                width,
                height,
                values,
            } => encode_png16(width, height, &values)?,
        };
        let (rotation_ijkw, translation_mm) =
            ReferenceRecord::pose_fields(&reference.camera_from_object);
        Ok(ReferenceRecord {
            rgb_encoded,
            depth_png16,
            depth_scale_mm: self.frame.depth_scale_mm,
            intrinsics: self.frame.intrinsics,
            rotation_ijkw,
            translation_mm,
        })
    }
}

/// Decodes a stored reference for registration.
pub fn decode_record(record: &ReferenceRecord, prefix: &str) -> Result<ReferenceFrame> {
    let input = FrameInput {
        rgb: ColorInput::Encoded(record.rgb_encoded.clone()),
        depth: DepthInput::Png16(record.depth_png16.clone()),
        depth_scale_mm: record.depth_scale_mm,
        intrinsics: record.intrinsics,
    };
    let frame = input.decode(prefix)?;
    ReferenceFrame::new(frame, record.camera_from_object())
}

/// Puts `prefix.` in front of an invalid-input field; other errors pass through.
pub fn prefixed(e: Error, prefix: &str) -> Error {
    match e {
        Error::InvalidInput { field, reason } if !prefix.is_empty() => Error::InvalidInput {
            field: format!("{prefix}.{field}"),
            reason,
        },
        other => other,
    }
}

fn reader<'a>(bytes: &'a [u8], field: &str) -> Result<ImageReader<Cursor<&'a [u8]>>> {
    let mut r = ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| Error::invalid(field, format!("unreadable: {e}")))?;
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_IMAGE_SIDE);
    limits.max_image_height = Some(MAX_IMAGE_SIDE);
    limits.max_alloc = Some(MAX_DECODE_BYTES);
    r.limits(limits);
    Ok(r)
}

/// Checks a raw image's header against its buffer before anything is allocated: each side in
/// 1..=`MAX_IMAGE_SIDE` (else `field` is named) and exactly `width × height × channels` elements
/// (else `field.data` is named).
fn check_raw(
    field: &str,
    data: &str,
    width: u32,
    height: u32,
    channels: usize,
    len: usize,
) -> Result<()> {
    if width == 0 || height == 0 || width > MAX_IMAGE_SIDE || height > MAX_IMAGE_SIDE {
        return Err(Error::invalid(
            field,
            format!("size {width}×{height} must be between 1 and {MAX_IMAGE_SIDE} per side"),
        ));
    }
    let expected = (width as usize)
        .checked_mul(height as usize)
        .and_then(|n| n.checked_mul(channels));
    if expected != Some(len) {
        return Err(Error::invalid(
            format!("{field}.{data}"),
            format!("{len} values, expected {width}×{height}×{channels}"),
        ));
    }
    Ok(())
}

fn decode_rgb(input: &ColorInput, prefix: &str) -> Result<RgbImage> {
    match input {
        ColorInput::Encoded(bytes) => {
            let field = join(prefix, "rgb.encoded");
            let r = reader(bytes, &field)?;
            match r.format() {
                Some(ImageFormat::Png | ImageFormat::Jpeg) => {}
                other => {
                    return Err(Error::invalid(
                        field,
                        format!("must be PNG or JPEG, detected {other:?}"),
                    ))
                }
            }
            let img = r
                .decode()
                .map_err(|e| Error::invalid(&field, format!("does not decode: {e}")))?;
            Ok(img.into_rgb8())
        }
        ColorInput::Raw {
            width,
            height,
            rgb8,
        } => {
            let field = join(prefix, "rgb.raw");
            check_raw(&field, "rgb8", *width, *height, 3, rgb8.len())?;
            RgbImage::from_raw(*width, *height, rgb8.clone()).ok_or_else(|| {
                Error::invalid(format!("{field}.rgb8"), "length is not width × height × 3")
            })
        }
    }
}

fn decode_depth_raw(input: &DepthInput, prefix: &str) -> Result<(u32, u32, Vec<u16>)> {
    match input {
        DepthInput::Png16(bytes) => {
            let field = join(prefix, "depth.png16");
            let r = reader(bytes, &field)?;
            if r.format() != Some(ImageFormat::Png) {
                return Err(Error::invalid(field, "must be a PNG"));
            }
            let img = r
                .decode()
                .map_err(|e| Error::invalid(&field, format!("does not decode: {e}")))?;
            match img {
                image::DynamicImage::ImageLuma16(g) => {
                    let (w, h) = g.dimensions();
                    Ok((w, h, g.into_raw()))
                }
                other => Err(Error::invalid(
                    field,
                    format!("must be 16-bit greyscale, got {:?}", other.color()),
                )),
            }
        }
        DepthInput::Raw {
            width,
            height,
            values,
        } => {
            let field = join(prefix, "depth.raw");
            check_raw(&field, "u16_le", *width, *height, 1, values.len())?;
            Ok((*width, *height, values.clone()))
        }
    }
}

fn join(prefix: &str, field: &str) -> String {
    if prefix.is_empty() {
        field.to_owned()
    } else {
        format!("{prefix}.{field}")
    }
}

/// PNG-encodes an RGB image (fast compression: references are written once, read rarely).
pub fn encode_png_rgb(img: &RgbImage) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    let enc = image::codecs::png::PngEncoder::new_with_quality(
        &mut out,
        image::codecs::png::CompressionType::Fast,
        image::codecs::png::FilterType::Sub,
    );
    image::ImageEncoder::write_image(
        enc,
        img.as_raw(),
        img.width(),
        img.height(),
        image::ExtendedColorType::Rgb8,
    )
    .map_err(|e| Error::Internal(format!("png encode: {e}")))?;
    Ok(out)
}

/// PNG-encodes raw 16-bit depth.
pub fn encode_png16(width: u32, height: u32, values: &[u16]) -> Result<Vec<u8>> {
    let img =
        image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(width, height, values.to_vec())
            .ok_or_else(|| Error::Internal("depth buffer size".into()))?;
    let mut out = Vec::new();
    img.write_to(&mut Cursor::new(&mut out), ImageFormat::Png)
        .map_err(|e| Error::Internal(format!("png16 encode: {e}")))?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn k() -> Intrinsics {
        Intrinsics {
            fx: 100.0,
            fy: 100.0,
            cx: 4.0,
            cy: 3.0,
        }
    }

    #[test]
    fn raw_and_png_inputs_decode_to_the_same_frame() {
        let rgb = RgbImage::from_fn(8, 6, |x, y| image::Rgb([x as u8 * 20, y as u8 * 30, 7]));
        let depth: Vec<u16> = (0..48).map(|i| 1000 + i as u16).collect();
        let raw = FrameInput {
            rgb: ColorInput::Raw {
                width: 8,
                height: 6,
                rgb8: rgb.as_raw().clone(),
            },
            depth: DepthInput::Raw {
                width: 8,
                height: 6,
                values: depth.clone(),
            },
            depth_scale_mm: 0.5,
            intrinsics: k(),
        };
        let png = FrameInput {
            rgb: ColorInput::Encoded(encode_png_rgb(&rgb).unwrap()),
            depth: DepthInput::Png16(encode_png16(8, 6, &depth).unwrap()),
            ..raw.clone()
        };
        let a = raw.decode("").unwrap();
        let b = png.decode("").unwrap();
        assert_eq!(a.rgb, b.rgb);
        assert_eq!(a.depth_mm, b.depth_mm);
        assert_eq!(a.depth_mm.at(1, 0), 500.5);
    }

    #[test]
    fn mismatched_sizes_and_bad_bytes_name_the_field() {
        let frame = FrameInput {
            rgb: ColorInput::Raw {
                width: 8,
                height: 6,
                rgb8: vec![0; 8 * 6 * 3],
            },
            depth: DepthInput::Raw {
                width: 4,
                height: 6,
                values: vec![0; 24],
            },
            depth_scale_mm: 1.0,
            intrinsics: k(),
        };
        let e = frame.decode("frame").unwrap_err();
        assert!(
            matches!(e, Error::InvalidInput { ref field, .. } if field == "frame.depth"),
            "{e}"
        );
        let garbage = FrameInput {
            rgb: ColorInput::Encoded(b"GIF89a........".to_vec()),
            ..frame
        };
        let e = garbage.decode("frame").unwrap_err();
        assert!(
            matches!(e, Error::InvalidInput { ref field, .. } if field == "frame.rgb.encoded"),
            "{e}"
        );
    }

    fn field_of(e: Error) -> String {
        match e {
            Error::InvalidInput { field, .. } => field,
            other => panic!("expected InvalidInput, got {other}"),
        }
    }

    #[test]
    fn a_huge_raw_header_is_refused_before_allocating() {
        let frame = FrameInput {
            rgb: ColorInput::Raw {
                width: 100_000,
                height: 100_000,
                rgb8: vec![0; 12],
            },
            depth: DepthInput::Raw {
                width: 2,
                height: 2,
                values: vec![0; 4],
            },
            depth_scale_mm: 1.0,
            intrinsics: k(),
        };
        assert_eq!(
            field_of(frame.decode("frame").unwrap_err()),
            "frame.rgb.raw"
        );
        let depth = FrameInput {
            rgb: ColorInput::Raw {
                width: 2,
                height: 2,
                rgb8: vec![0; 12],
            },
            depth: DepthInput::Raw {
                width: 100_000,
                height: 100_000,
                values: vec![0; 4],
            },
            ..frame.clone()
        };
        assert_eq!(
            field_of(depth.decode("frame").unwrap_err()),
            "frame.depth.raw"
        );
        let short = FrameInput {
            rgb: ColorInput::Raw {
                width: 2,
                height: 2,
                rgb8: vec![0; 11],
            },
            ..depth
        };
        assert_eq!(
            field_of(short.decode("frame").unwrap_err()),
            "frame.rgb.raw.rgb8"
        );
    }

    #[test]
    fn a_png_claiming_huge_dimensions_is_refused() {
        let rgb = RgbImage::from_fn(8, 6, |x, _| image::Rgb([x as u8, 0, 0]));
        let mut png = encode_png_rgb(&rgb).unwrap();
        // IHDR data (width, height) starts at byte 16; its CRC covers bytes 12..29.
        png[16..20].copy_from_slice(&100_000u32.to_be_bytes());
        png[20..24].copy_from_slice(&100_000u32.to_be_bytes());
        let crc = crc32fast::hash(&png[12..29]);
        png[29..33].copy_from_slice(&crc.to_be_bytes());
        let frame = FrameInput {
            rgb: ColorInput::Encoded(png.clone()),
            depth: DepthInput::Png16(png),
            depth_scale_mm: 1.0,
            intrinsics: k(),
        };
        assert_eq!(
            field_of(frame.decode("frame").unwrap_err()),
            "frame.rgb.encoded"
        );
    }
}
