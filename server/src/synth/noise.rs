//! Sensor effects: depth noise growing with z², dropouts along depth discontinuities, small
//! holes, quantisation to the raw u16 unit; mild Gaussian RGB noise. All from a seeded RNG.

use image::RgbImage;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// Parameters of the simulated RGB-D sensor.
#[derive(Debug, Clone, Copy)]
pub struct SensorNoise {
    /// Depth noise σ at 1 m, mm (σ(z) = `sigma_floor_mm` + this × (z / 1 m)²).
    pub sigma_at_1m_mm: f32,
    /// Depth noise floor, mm.
    pub sigma_floor_mm: f32,
    /// A neighbour jump above this (mm) makes a pixel an edge pixel.
    pub edge_jump_mm: f32,
    /// Probability that an edge pixel loses its reading.
    pub edge_dropout: f64,
    /// Small holes per frame (range).
    pub holes: (u32, u32),
    /// RGB noise σ in 8-bit steps.
    pub rgb_sigma: f32,
}

impl Default for SensorNoise {
    fn default() -> Self {
        Self {
            sigma_at_1m_mm: 1.6,
            sigma_floor_mm: 0.4,
            edge_jump_mm: 20.0,
            edge_dropout: 0.55,
            holes: (3, 10),
            rgb_sigma: 2.0,
        }
    }
}

/// A standard normal sample (Box–Muller).
pub fn gauss(rng: &mut ChaCha8Rng) -> f32 {
    let u1: f32 = rng.gen_range(f32::EPSILON..1.0);
    let u2: f32 = rng.gen_range(0.0..1.0);
    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}

/// Noisy depth (mm, 0 = missing) from clean depth.
pub fn noisy_depth(
    clean_mm: &[f32],
    width: u32,
    height: u32,
    p: &SensorNoise,
    rng: &mut ChaCha8Rng,
) -> Vec<f32> {
    let (w, h) = (width as i64, height as i64);
    let mut out = clean_mm.to_vec();
    let at = |x: i64, y: i64| clean_mm[(y * w + x) as usize];
    for y in 0..h {
        for x in 0..w {
            let i = (y * w + x) as usize;
            let z = clean_mm[i];
            if z <= 0.0 {
                continue;
            }
            let mut edge = false;
            for (dx, dy) in [(1, 0), (-1, 0), (0, 1), (0, -1)] {
                let (nx, ny) = (x + dx, y + dy);
                if nx < 0 || ny < 0 || nx >= w || ny >= h {
                    continue;
                }
                let nz = at(nx, ny);
                if nz <= 0.0 || (nz - z).abs() > p.edge_jump_mm {
                    edge = true;
                }
            }
            if edge && rng.gen_bool(p.edge_dropout) {
                out[i] = 0.0;
                continue;
            }
            let zm = z / 1000.0;
            let sigma = p.sigma_floor_mm + p.sigma_at_1m_mm * zm * zm;
            out[i] = (z + sigma * gauss(rng)).max(1.0);
        }
    }
    let n_holes = rng.gen_range(p.holes.0..=p.holes.1.max(p.holes.0));
    for _ in 0..n_holes {
        let (cx, cy) = (rng.gen_range(0..w), rng.gen_range(0..h));
        let (rx, ry) = (rng.gen_range(1.0f32..4.5), rng.gen_range(1.0f32..4.5));
        for y in (cy - 5).max(0)..(cy + 6).min(h) {
            for x in (cx - 5).max(0)..(cx + 6).min(w) {
                let (dx, dy) = ((x - cx) as f32 / rx, (y - cy) as f32 / ry);
                if dx * dx + dy * dy <= 1.0 {
                    out[(y * w + x) as usize] = 0.0;
                }
            }
        }
    }
    out
}

/// Quantises depth (mm) to raw sensor units (raw × `depth_scale_mm` = mm), 0 = missing.
pub fn quantise(depth_mm: &[f32], depth_scale_mm: f64) -> Vec<u16> {
    depth_mm
        .iter()
        .map(|&z| {
            if z <= 0.0 {
                0
            } else {
                (z as f64 / depth_scale_mm)
                    .round()
                    .clamp(1.0, u16::MAX as f64) as u16
            }
        })
        .collect()
}

/// Adds Gaussian noise to every channel.
pub fn noisy_rgb(img: &mut RgbImage, sigma: f32, rng: &mut ChaCha8Rng) {
    for px in img.pixels_mut() {
        for c in px.0.iter_mut() {
            *c = (*c as f32 + sigma * gauss(rng)).round().clamp(0.0, 255.0) as u8;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn noise_grows_with_depth_and_edges_drop() {
        let (w, h) = (64u32, 64u32);
        // Left half at 500 mm, right half at 1000 mm.
        let clean: Vec<f32> = (0..w * h)
            .map(|i| if i % w < 32 { 500.0 } else { 1000.0 })
            .collect();
        let p = SensorNoise {
            holes: (0, 0),
            ..Default::default()
        };
        let d = noisy_depth(&clean, w, h, &p, &mut ChaCha8Rng::seed_from_u64(1));
        let sd = |x0: u32, x1: u32, z: f32| {
            let v: Vec<f32> = (0..h)
                .flat_map(|y| (x0..x1).map(move |x| (y * w + x) as usize))
                .map(|i| d[i] - z)
                .collect();
            (v.iter().map(|e| e * e).sum::<f32>() / v.len() as f32).sqrt()
        };
        let (near, far) = (sd(2, 28, 500.0), sd(36, 62, 1000.0));
        assert!((near - 0.8).abs() < 0.2, "{near}");
        assert!((far - 2.0).abs() < 0.3, "{far}");
        let dropped = (0..h)
            .filter(|y| d[(y * w + 31) as usize] == 0.0 || d[(y * w + 32) as usize] == 0.0)
            .count();
        assert!(dropped > 30, "{dropped}");
        let raw = quantise(&[0.0, 612.34, 1e9], 0.1);
        assert_eq!(raw, vec![0, 6123, u16::MAX]);
    }
}
