//! Deterministic generated fixtures: a coloured sphere over a grey backdrop, ray-cast exactly, and
//! the wire messages that carry it (raw and PNG encodings).

use image::RgbImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sa6d_proto::v1 as pb;

/// Image width of every fixture, pixels.
pub const WIDTH: u32 = 128;
/// Image height, pixels.
pub const HEIGHT: u32 = 96;
/// Sphere radius, mm.
pub const RADIUS_MM: f64 = 40.0;
/// Depth of the backdrop plane, mm.
pub const BACKDROP_MM: f64 = 1000.0;
/// mm per raw depth unit (exercises the scale).
pub const DEPTH_SCALE_MM: f64 = 0.1;

/// Colour of the sphere.
pub const SPHERE_RGB: [u8; 3] = [200, 40, 40];

/// Intrinsics of every fixture.
pub fn intrinsics() -> pb::Intrinsics {
    pb::Intrinsics {
        fx: 120.0,
        fy: 120.0,
        cx: 64.0,
        cy: 48.0,
    }
}

/// A rendered scene: colour and raw depth (raw × `DEPTH_SCALE_MM` = mm).
pub struct Scene {
    /// Colour.
    pub rgb: RgbImage,
    /// Raw depth, row-major.
    pub depth_raw: Vec<u16>,
}

/// Ray-casts a sphere centred at `centre_mm` (camera frame), optionally leaving it out.
pub fn render(centre_mm: [f64; 3], with_sphere: bool) -> Scene {
    let k = intrinsics();
    let mut rgb = RgbImage::new(WIDTH, HEIGHT);
    let mut depth_raw = vec![0u16; (WIDTH * HEIGHT) as usize];
    for v in 0..HEIGHT {
        for u in 0..WIDTH {
            let dir = [(u as f64 - k.cx) / k.fx, (v as f64 - k.cy) / k.fy, 1.0];
            let mut z = BACKDROP_MM;
            // Checker backdrop, so the background is not flat colour.
            let grey = if (u / 8 + v / 8) % 2 == 0 { 80 } else { 110 };
            let mut colour = [grey, grey, grey];
            if with_sphere {
                // |s·dir − c|² = r², s is the depth (dir.z = 1).
                let a = dir.iter().map(|d| d * d).sum::<f64>();
                let b = -2.0 * (0..3).map(|i| dir[i] * centre_mm[i]).sum::<f64>();
                let c = centre_mm.iter().map(|x| x * x).sum::<f64>() - RADIUS_MM * RADIUS_MM;
                let disc = b * b - 4.0 * a * c;
                if disc >= 0.0 {
                    let s = (-b - disc.sqrt()) / (2.0 * a);
                    if s > 0.0 && s < z {
                        z = s;
                        colour = SPHERE_RGB;
                    }
                }
            }
            rgb.put_pixel(u, v, image::Rgb(colour));
            depth_raw[(v * WIDTH + u) as usize] = (z / DEPTH_SCALE_MM).round() as u16;
        }
    }
    Scene { rgb, depth_raw }
}

/// The scene as a frame with raw buffers.
pub fn raw_frame(s: &Scene) -> pb::Frame {
    pb::Frame {
        rgb: Some(pb::ColorImage {
            data: Some(pb::color_image::Data::Raw(pb::RawRgb {
                width: WIDTH,
                height: HEIGHT,
                rgb8: s.rgb.as_raw().clone(),
            })),
        }),
        depth: Some(pb::DepthImage {
            data: Some(pb::depth_image::Data::Raw(pb::RawDepth {
                width: WIDTH,
                height: HEIGHT,
                u16_le: s.depth_raw.iter().flat_map(|d| d.to_le_bytes()).collect(),
            })),
            depth_scale_mm: DEPTH_SCALE_MM,
        }),
        intrinsics: Some(intrinsics()),
    }
}

/// The scene as a frame with a PNG colour image and a 16-bit PNG depth image.
pub fn png_frame(s: &Scene) -> pb::Frame {
    let mut rgb_png = Vec::new();
    s.rgb
        .write_to(
            &mut std::io::Cursor::new(&mut rgb_png),
            image::ImageFormat::Png,
        )
        .expect("png encode");
    let depth = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(
        WIDTH,
        HEIGHT,
        s.depth_raw.clone(),
    )
    .expect("size");
    let mut depth_png = Vec::new();
    depth
        .write_to(
            &mut std::io::Cursor::new(&mut depth_png),
            image::ImageFormat::Png,
        )
        .expect("png16 encode");
    pb::Frame {
        rgb: Some(pb::ColorImage {
            data: Some(pb::color_image::Data::Encoded(rgb_png)),
        }),
        depth: Some(pb::DepthImage {
            data: Some(pb::depth_image::Data::Png16(depth_png)),
            depth_scale_mm: DEPTH_SCALE_MM,
        }),
        intrinsics: Some(intrinsics()),
    }
}

/// A rotation about an axis, row-major.
fn rotation(axis: [f64; 3], angle: f64) -> Vec<f64> {
    let r = nalgebra::Rotation3::from_axis_angle(
        &nalgebra::Unit::new_normalize(nalgebra::Vector3::from(axis)),
        angle,
    );
    let m = r.matrix();
    (0..3)
        .flat_map(|i| (0..3).map(move |j| m[(i, j)]))
        .collect()
}

/// `n` posed references of the sphere at seeded positions, PNG-encoded when `png`.
pub fn references(n: usize, seed: u64, png: bool) -> Vec<pb::ReferenceFrame> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            let t = [
                rng.gen_range(-60.0..60.0),
                rng.gen_range(-40.0..40.0),
                rng.gen_range(500.0..700.0),
            ];
            let axis = [rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0), 1.0];
            let scene = render(t, true);
            pb::ReferenceFrame {
                frame: Some(if png {
                    png_frame(&scene)
                } else {
                    raw_frame(&scene)
                }),
                camera_from_object: Some(pb::Pose {
                    rotation: rotation(axis, rng.gen_range(-3.0..3.0)),
                    translation_mm: t.to_vec(),
                }),
            }
        })
        .collect()
}

/// Where the query sphere sits, mm.
pub const QUERY_CENTRE_MM: [f64; 3] = [25.0, -15.0, 620.0];

/// The query frame (raw encoding).
pub fn query_frame() -> pb::Frame {
    raw_frame(&render(QUERY_CENTRE_MM, true))
}
