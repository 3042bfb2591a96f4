//! Procedural textures (stripes, checks, labels with text-like blocks, value noise, wood,
//! near-plain), each drawn from a seeded RNG so that datasets are reproducible.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::synth::mesh::Texture;

/// A random saturated-ish colour (linear 0..1).
pub fn random_colour(rng: &mut ChaCha8Rng) -> [f32; 3] {
    let h: f32 = rng.gen_range(0.0..6.0);
    let s: f32 = rng.gen_range(0.35..0.95);
    let v: f32 = rng.gen_range(0.35..0.95);
    hsv(h, s, v)
}

/// HSV (h in 0..6) to RGB.
pub fn hsv(h: f32, s: f32, v: f32) -> [f32; 3] {
    let c = v * s;
    let x = c * (1.0 - ((h % 2.0) - 1.0).abs());
    let (r, g, b) = match h as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    let m = v - c;
    [r + m, g + m, b + m]
}

fn blank(w: u32, h: u32, c: [f32; 3]) -> Texture {
    Texture {
        width: w,
        height: h,
        texels: vec![c; (w * h) as usize],
    }
}

fn fill_rect(t: &mut Texture, x0: i64, y0: i64, x1: i64, y1: i64, c: [f32; 3]) {
    for y in y0.max(0)..y1.min(t.height as i64) {
        for x in x0.max(0)..x1.min(t.width as i64) {
            t.texels[(y * t.width as i64 + x) as usize] = c;
        }
    }
}

fn fill_disc(t: &mut Texture, cx: f32, cy: f32, r: f32, c: [f32; 3]) {
    let (x0, x1) = ((cx - r).floor() as i64, (cx + r).ceil() as i64);
    let (y0, y1) = ((cy - r).floor() as i64, (cy + r).ceil() as i64);
    for y in y0.max(0)..y1.min(t.height as i64) {
        for x in x0.max(0)..x1.min(t.width as i64) {
            let (dx, dy) = (x as f32 + 0.5 - cx, y as f32 + 0.5 - cy);
            if dx * dx + dy * dy <= r * r {
                t.texels[(y * t.width as i64 + x) as usize] = c;
            }
        }
    }
}

/// Smooth value noise in 0..1 with `octaves` layers, on a lattice of `cells` per side.
fn value_noise(rng: &mut ChaCha8Rng, w: u32, h: u32, cells: u32, octaves: u32) -> Vec<f32> {
    let mut out = vec![0f32; (w * h) as usize];
    let mut amp = 1.0;
    let mut total = 0.0;
    let mut n = cells.max(1);
    for _ in 0..octaves {
        let lattice: Vec<f32> = (0..(n * n)).map(|_| rng.gen()).collect();
        for y in 0..h {
            for x in 0..w {
                let fx = x as f32 / w as f32 * n as f32;
                let fy = y as f32 / h as f32 * n as f32;
                let (ix, iy) = (fx.floor() as u32, fy.floor() as u32);
                let (tx, ty) = (fx - ix as f32, fy - iy as f32);
                let (sx, sy) = (tx * tx * (3.0 - 2.0 * tx), ty * ty * (3.0 - 2.0 * ty));
                let l = |a: u32, b: u32| lattice[((b % n) * n + (a % n)) as usize];
                let v = (l(ix, iy) * (1.0 - sx) + l(ix + 1, iy) * sx) * (1.0 - sy)
                    + (l(ix, iy + 1) * (1.0 - sx) + l(ix + 1, iy + 1) * sx) * sy;
                out[(y * w + x) as usize] += amp * v;
            }
        }
        total += amp;
        amp *= 0.5;
        n *= 2;
    }
    out.iter_mut().for_each(|v| *v /= total);
    out
}

fn mix(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    std::array::from_fn(|i| a[i] * (1.0 - t) + b[i] * t)
}

/// Parallel stripes of 2–3 colours at a random angle.
pub fn stripes(rng: &mut ChaCha8Rng, size: u32) -> Texture {
    let cols = [random_colour(rng), random_colour(rng), random_colour(rng)];
    let ncol = rng.gen_range(2..=3);
    let angle: f32 = rng.gen_range(0.0..std::f32::consts::PI);
    let period: f32 = rng.gen_range(12.0..48.0);
    let (ca, sa) = (angle.cos(), angle.sin());
    let mut t = blank(size, size, cols[0]);
    for y in 0..size {
        for x in 0..size {
            let s = (x as f32 * ca + y as f32 * sa) / period;
            let k = (s.floor() as i64).rem_euclid(ncol) as usize;
            t.texels[(y * size + x) as usize] = cols[k];
        }
    }
    t
}

/// A checkerboard with a random cell size.
pub fn checks(rng: &mut ChaCha8Rng, size: u32) -> Texture {
    let (a, b) = (random_colour(rng), random_colour(rng));
    let cell = rng.gen_range(10..40);
    let mut t = blank(size, size, a);
    for y in 0..size {
        for x in 0..size {
            if ((x / cell) + (y / cell)) % 2 == 1 {
                t.texels[(y * size + x) as usize] = b;
            }
        }
    }
    t
}

/// Rows of dark "words" (text-like blocks) inside a rectangle.
fn text_blocks(
    rng: &mut ChaCha8Rng,
    t: &mut Texture,
    x0: i64,
    y0: i64,
    x1: i64,
    y1: i64,
    ink: [f32; 3],
) {
    let line_h = rng.gen_range(6..14) as i64;
    let mut y = y0 + 2;
    while y + line_h < y1 {
        let mut x = x0 + rng.gen_range(2..8);
        while x < x1 - 4 {
            let wlen = rng.gen_range(4..(4 * line_h).max(5));
            fill_rect(t, x, y, (x + wlen).min(x1), y + line_h * 2 / 3, ink);
            x += wlen + rng.gen_range(3..8);
        }
        y += line_h + rng.gen_range(2..6);
    }
}

/// A product label: background colour, a contrasting band with text-like blocks, a logo disc
/// and a barcode-like patch, placed asymmetrically so that the texture fixes rotation.
pub fn label(rng: &mut ChaCha8Rng, size: u32) -> Texture {
    let bg = random_colour(rng);
    let band = random_colour(rng);
    let ink = if rng.gen_bool(0.5) {
        [0.05; 3]
    } else {
        [0.95; 3]
    };
    let mut t = blank(size, size, bg);
    let s = size as i64;
    let (by0, by1) = (
        s * rng.gen_range(20..40) / 100,
        s * rng.gen_range(60..80) / 100,
    );
    let bx1 = s * rng.gen_range(45..70) / 100;
    fill_rect(&mut t, 0, by0, bx1, by1, band);
    text_blocks(rng, &mut t, 4, by0 + 4, bx1 - 4, by1 - 4, ink);
    let logo = random_colour(rng);
    let r = size as f32 * rng.gen_range(0.08..0.15);
    fill_disc(
        &mut t,
        size as f32 * rng.gen_range(0.72..0.88),
        size as f32 * rng.gen_range(0.2..0.8),
        r,
        logo,
    );
    // Barcode-like vertical bars in one corner.
    let (bx, byy) = (s * 3 / 4, s * 85 / 100);
    let mut x = bx;
    while x < bx + s / 5 {
        let wbar = rng.gen_range(1..4);
        fill_rect(&mut t, x, byy, x + wbar, byy + s / 10, [0.02; 3]);
        x += wbar + rng.gen_range(1..3);
    }
    text_blocks(rng, &mut t, 4, 4, s - 4, by0 - 2, mix(ink, bg, 0.3));
    t
}

/// Two colours blended by fractal value noise (stone, plastic with blotches).
pub fn noise(rng: &mut ChaCha8Rng, size: u32) -> Texture {
    let (a, b) = (random_colour(rng), random_colour(rng));
    let cells = rng.gen_range(3..8);
    let n = value_noise(rng, size, size, cells, 4);
    Texture {
        width: size,
        height: size,
        texels: n.iter().map(|&v| mix(a, b, v)).collect(),
    }
}

/// Wood-like grain for the table top.
pub fn wood(rng: &mut ChaCha8Rng, size: u32) -> Texture {
    let base = hsv(
        rng.gen_range(0.2..0.7),
        rng.gen_range(0.3..0.7),
        rng.gen_range(0.45..0.8),
    );
    let dark = base.map(|c| c * 0.6);
    let n = value_noise(rng, size, size, 4, 3);
    let period: f32 = rng.gen_range(10.0..25.0);
    let mut texels = Vec::with_capacity((size * size) as usize);
    for y in 0..size {
        for x in 0..size {
            let warp = n[(y * size + x) as usize] * 30.0;
            let g = ((x as f32 + warp) / period * std::f32::consts::TAU).sin() * 0.5 + 0.5;
            texels.push(mix(base, dark, g * g));
        }
    }
    Texture {
        width: size,
        height: size,
        texels,
    }
}

/// Tiles with grout (another table top).
pub fn tiles(rng: &mut ChaCha8Rng, size: u32) -> Texture {
    let mut t = checks(rng, size);
    let grout = [0.8, 0.8, 0.78];
    let cell = rng.gen_range(32..64);
    for y in 0..size {
        for x in 0..size {
            if x % cell < 2 || y % cell < 2 {
                t.texels[(y * size + x) as usize] = grout;
            }
        }
    }
    t
}

/// An almost uniform colour with faint noise: the near-textureless case.
pub fn plain(rng: &mut ChaCha8Rng, size: u32) -> Texture {
    let c = random_colour(rng);
    let n = value_noise(rng, size, size, 6, 2);
    Texture {
        width: size,
        height: size,
        texels: n
            .iter()
            .map(|&v| c.map(|x| x * (0.95 + 0.05 * v)))
            .collect(),
    }
}

/// One of the object textures, chosen at random (labels most often).
pub fn any_object_texture(rng: &mut ChaCha8Rng, size: u32) -> Texture {
    match rng.gen_range(0..6) {
        0 => stripes(rng, size),
        1 => checks(rng, size),
        2 => noise(rng, size),
        _ => label(rng, size),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn textures_are_deterministic_and_not_flat() {
        let a = label(&mut ChaCha8Rng::seed_from_u64(7), 128);
        let b = label(&mut ChaCha8Rng::seed_from_u64(7), 128);
        assert_eq!(a.texels, b.texels);
        for t in [
            a,
            stripes(&mut ChaCha8Rng::seed_from_u64(1), 64),
            wood(&mut ChaCha8Rng::seed_from_u64(2), 64),
        ] {
            let mean: f32 =
                t.texels.iter().map(|c| c[0] + c[1] + c[2]).sum::<f32>() / t.texels.len() as f32;
            let var: f32 = t
                .texels
                .iter()
                .map(|c| (c[0] + c[1] + c[2] - mean).powi(2))
                .sum::<f32>()
                / t.texels.len() as f32;
            assert!(var > 1e-3, "texture is flat: {var}");
        }
    }
}
