//! Domain randomisation of the training frames: the artefacts by which a real RGB-D camera's
//! frames differ from rendered ones, each drawn per frame from a seeded generator, so that the
//! pair model does not learn the renderer's clean edges, white noise and perfect registration.

use anyhow::Result;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use sa6d::frame::RgbdFrame;

/// Largest colour-to-depth shift, pixels.
const MAX_MISALIGN_PX: i64 = 2;
/// Relative depth step that makes a pixel a depth edge (its depth is then lost).
const EDGE_STEP_REL: f32 = 0.03;
/// Range of focal length × baseline (px·mm) of the simulated disparity quantisation: about 1.5
/// to 3 mm depth steps at 1 m with 1/8-pixel disparity.
const DISPARITY_FB: (f32, f32) = (40_000.0, 80_000.0);
/// Disparity sub-pixel steps per pixel.
const DISPARITY_SUBPIXEL: f32 = 8.0;
/// Range of the smooth depth-noise amplitude at 1 m, mm (grows with z²).
const SMOOTH_NOISE_MM: (f32, f32) = (0.5, 2.5);
/// Cells of the smooth noise grid across the image width.
const SMOOTH_NOISE_CELLS: usize = 12;
/// Range of the extra per-pixel depth noise σ at 1 m, mm (grows with z²).
const WHITE_NOISE_MM: (f32, f32) = (0.5, 3.0);
/// Largest number of large depth holes (dark or shiny patches a sensor cannot read) per frame.
const MAX_LARGE_HOLES: u32 = 6;
/// Range of a large hole's radii, pixels.
const LARGE_HOLE_RADIUS_PX: (f32, f32) = (4.0, 24.0);

/// The frame with a random draw of the artefacts (each with probability one half): depth lost
/// or mixed along depth edges, large holes, depth quantised as a disparity sensor does, smooth
/// spatially correlated and extra per-pixel depth noise, colour shifted against depth, colour
/// gain and gamma, colour blur.
pub fn randomise(frame: &RgbdFrame, rng: &mut ChaCha8Rng) -> Result<RgbdFrame> {
    let (w, h) = (frame.width() as usize, frame.height() as usize);
    let mut depth = frame.depth_mm.clone();
    let z = &mut depth.data;
    if rng.gen_bool(0.5) {
        edges(z, w, h, rng.gen_bool(0.5));
    }
    if rng.gen_bool(0.5) {
        large_holes(z, w, h, rng);
    }
    if rng.gen_bool(0.5) {
        let sigma = rng.gen_range(WHITE_NOISE_MM.0..WHITE_NOISE_MM.1);
        for v in z.iter_mut().filter(|v| **v > 0.0) {
            let zm = *v / 1000.0;
            *v = (*v + sigma * zm * zm * sa6d::synth::noise::gauss(rng)).max(1.0);
        }
    }
    if rng.gen_bool(0.5) {
        let fb = rng.gen_range(DISPARITY_FB.0..DISPARITY_FB.1);
        for v in z.iter_mut().filter(|v| **v > 0.0) {
            let d = (fb / *v * DISPARITY_SUBPIXEL).round().max(1.0) / DISPARITY_SUBPIXEL;
            *v = fb / d;
        }
    }
    if rng.gen_bool(0.5) {
        smooth_noise(z, w, h, rng);
    }
    let (dx, dy) = if rng.gen_bool(0.5) {
        (
            rng.gen_range(-MAX_MISALIGN_PX..=MAX_MISALIGN_PX),
            rng.gen_range(-MAX_MISALIGN_PX..=MAX_MISALIGN_PX),
        )
    } else {
        (0, 0)
    };
    let (gain, gamma) = if rng.gen_bool(0.5) {
        (rng.gen_range(0.7f32..1.3), rng.gen_range(0.8f32..1.25))
    } else {
        (1.0, 1.0)
    };
    let blur = rng.gen_bool(0.5);
    let src = &frame.rgb;
    let (wi, hi) = (w as i64, h as i64);
    let at = |u: i64, v: i64| {
        src.get_pixel(u.clamp(0, wi - 1) as u32, v.clamp(0, hi - 1) as u32)
            .0
    };
    let rgb = image::RgbImage::from_fn(w as u32, h as u32, |u, v| {
        let (su, sv) = (u as i64 + dx, v as i64 + dy);
        let mut c = [0f32; 3];
        if blur {
            for oy in -1..=1 {
                for ox in -1..=1 {
                    let p = at(su + ox, sv + oy);
                    for k in 0..3 {
                        c[k] += p[k] as f32 / 9.0;
                    }
                }
            }
        } else {
            let p = at(su, sv);
            c = p.map(|x| x as f32);
        }
        image::Rgb(
            c.map(|x| (255.0 * (gain * x / 255.0).clamp(0.0, 1.0).powf(gamma)).round() as u8),
        )
    });
    Ok(RgbdFrame::new(rgb, depth, frame.intrinsics)?)
}

/// At depth edges, either no depth on both sides (the shadow a sensor loses) or, when `mix`,
/// both sides at the mean of the two (the flying pixels between foreground and background).
fn edges(z: &mut [f32], w: usize, h: usize, mix: bool) {
    let src = z.to_vec();
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            for j in [(x + 1 < w).then(|| i + 1), (y + 1 < h).then(|| i + w)]
                .into_iter()
                .flatten()
            {
                let (a, b) = (src[i], src[j]);
                if a > 0.0 && b > 0.0 && (a - b).abs() > EDGE_STEP_REL * a.min(b) {
                    let v = if mix { 0.5 * (a + b) } else { 0.0 };
                    z[i] = v;
                    z[j] = v;
                }
            }
        }
    }
}

/// Up to [`MAX_LARGE_HOLES`] elliptical patches without depth.
fn large_holes(z: &mut [f32], w: usize, h: usize, rng: &mut ChaCha8Rng) {
    for _ in 0..rng.gen_range(1..=MAX_LARGE_HOLES) {
        let (cx, cy) = (rng.gen_range(0..w) as f32, rng.gen_range(0..h) as f32);
        let rx = rng.gen_range(LARGE_HOLE_RADIUS_PX.0..LARGE_HOLE_RADIUS_PX.1);
        let ry = rng.gen_range(LARGE_HOLE_RADIUS_PX.0..LARGE_HOLE_RADIUS_PX.1);
        let (y0, y1) = ((cy - ry).max(0.0) as usize, ((cy + ry) as usize + 1).min(h));
        let (x0, x1) = ((cx - rx).max(0.0) as usize, ((cx + rx) as usize + 1).min(w));
        for y in y0..y1 {
            for x in x0..x1 {
                let (dx, dy) = ((x as f32 - cx) / rx, (y as f32 - cy) / ry);
                if dx * dx + dy * dy <= 1.0 {
                    z[y * w + x] = 0.0;
                }
            }
        }
    }
}

/// Adds a smooth random depth field (a coarse grid of normal draws, bilinearly interpolated),
/// its amplitude growing with z² as a real sensor's does.
fn smooth_noise(z: &mut [f32], w: usize, h: usize, rng: &mut ChaCha8Rng) {
    let amp = rng.gen_range(SMOOTH_NOISE_MM.0..SMOOTH_NOISE_MM.1);
    let cell = (w / SMOOTH_NOISE_CELLS).max(1);
    let (gw, gh) = (w / cell + 2, h / cell + 2);
    let grid: Vec<f32> = (0..gw * gh)
        .map(|_| sa6d::synth::noise::gauss(rng))
        .collect();
    for y in 0..h {
        let (gy, fy) = (y / cell, (y % cell) as f32 / cell as f32);
        for x in 0..w {
            let i = y * w + x;
            if z[i] <= 0.0 {
                continue;
            }
            let (gx, fx) = (x / cell, (x % cell) as f32 / cell as f32);
            let g = |xx: usize, yy: usize| grid[yy * gw + xx];
            let n = (1.0 - fy) * ((1.0 - fx) * g(gx, gy) + fx * g(gx + 1, gy))
                + fy * ((1.0 - fx) * g(gx, gy + 1) + fx * g(gx + 1, gy + 1));
            let zm = z[i] / 1000.0;
            z[i] = (z[i] + amp * zm * zm * n).max(1.0);
        }
    }
}
