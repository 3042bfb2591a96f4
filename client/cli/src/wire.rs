//! Building wire messages from files on disk or from engine types.

use std::path::Path;

use anyhow::Context;
use sa6d::engine::contract::Track;
use sa6d::frame::RgbdFrame;
use sa6d::math::{Intrinsics, Iso3};
use sa6d_proto::v1 as pb;

/// Intrinsics on the wire.
pub fn intrinsics(k: &Intrinsics) -> pb::Intrinsics {
    pb::Intrinsics {
        fx: k.fx,
        fy: k.fy,
        cx: k.cx,
        cy: k.cy,
    }
}

/// A transform on the wire (row-major rotation, translation in mm).
pub fn pose(p: &Iso3) -> pb::Pose {
    sa6d::api::convert::pose_to_pb(p)
}

/// A BOP-style pose (row-major `cam_R_m2c`, `cam_t_m2c` in mm) on the wire.
pub fn pose_from_bop(r: &[f64; 9], t_mm: &[f64; 3]) -> pb::Pose {
    pb::Pose {
        rotation: r.to_vec(),
        translation_mm: t_mm.to_vec(),
    }
}

/// Reads a wire pose back; `None` if it does not have 9 + 3 values.
pub fn pose_from_pb(p: &pb::Pose) -> Option<Iso3> {
    let r: [f64; 9] = p.rotation.as_slice().try_into().ok()?;
    let t: [f64; 3] = p.translation_mm.as_slice().try_into().ok()?;
    sa6d::engine::contract::pose_from_rotation_matrix("pose", &r, &t).ok()
}

/// An answer's track state read back (an unknown value as `Unspecified`, as prost decodes it).
pub fn track_from_pb(track: i32) -> Track {
    match pb::TrackState::try_from(track).unwrap_or_default() {
        pb::TrackState::Unspecified => Track::Unspecified,
        pb::TrackState::Tracking => Track::Tracking,
        pb::TrackState::Redetected => Track::Redetected,
        pb::TrackState::Lost => Track::Lost,
    }
}

/// A frame from image files as they are (PNG/JPEG colour, 16-bit PNG depth): no re-encoding.
pub fn frame_from_files(
    rgb: &Path,
    depth: &Path,
    depth_scale_mm: f64,
    k: &Intrinsics,
) -> anyhow::Result<pb::Frame> {
    let rgb_bytes = std::fs::read(rgb).with_context(|| format!("reading {}", rgb.display()))?;
    let depth_bytes =
        std::fs::read(depth).with_context(|| format!("reading {}", depth.display()))?;
    Ok(pb::Frame {
        rgb: Some(pb::ColorImage {
            data: Some(pb::color_image::Data::Encoded(rgb_bytes)),
        }),
        depth: Some(pb::DepthImage {
            data: Some(pb::depth_image::Data::Png16(depth_bytes)),
            depth_scale_mm,
        }),
        intrinsics: Some(intrinsics(k)),
    })
}

/// An engine frame as raw buffers; depth is quantised to 0.1 mm (1 mm beyond 6.5 m).
pub fn frame_from_rgbd(f: &RgbdFrame) -> pb::Frame {
    let max_mm = f.depth_mm.data.iter().copied().fold(0f32, f32::max);
    let scale = if max_mm < 6500.0 { 0.1 } else { 1.0 };
    let raw: Vec<u8> = f
        .depth_mm
        .data
        .iter()
        .flat_map(|d| ((d / scale as f32).round().min(u16::MAX as f32) as u16).to_le_bytes())
        .collect();
    pb::Frame {
        rgb: Some(pb::ColorImage {
            data: Some(pb::color_image::Data::Raw(pb::RawRgb {
                width: f.width(),
                height: f.height(),
                rgb8: f.rgb.as_raw().clone(),
            })),
        }),
        depth: Some(pb::DepthImage {
            data: Some(pb::depth_image::Data::Raw(pb::RawDepth {
                width: f.width(),
                height: f.height(),
                u16_le: raw,
            })),
            depth_scale_mm: scale,
        }),
        intrinsics: Some(intrinsics(&f.intrinsics)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pose_round_trips() {
        let p = Iso3::new(
            sa6d::math::Vec3::new(1.0, 2.0, 300.0),
            sa6d::math::Vec3::new(0.1, -0.2, 0.3),
        );
        let back = pose_from_pb(&pose(&p)).unwrap();
        assert!((back.translation.vector - p.translation.vector).norm() < 1e-4);
        assert!(back.rotation.angle_to(&p.rotation) < 1e-5);
    }

    #[test]
    fn track_states_read_back() {
        for (wire, track) in [
            (pb::TrackState::Unspecified, Track::Unspecified),
            (pb::TrackState::Tracking, Track::Tracking),
            (pb::TrackState::Redetected, Track::Redetected),
            (pb::TrackState::Lost, Track::Lost),
        ] {
            assert_eq!(track_from_pb(wire as i32), track);
        }
        assert_eq!(track_from_pb(99), Track::Unspecified);
    }
}
