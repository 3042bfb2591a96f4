//! Contact sheets: a few frames of a generated (or any BOP) dataset side by side — RGB, depth
//! colour-mapped, visible instance masks, full silhouette of the first instance — at half size.

use std::path::Path;

use image::{Rgb, RgbImage};

use crate::dataset::Dataset;
use crate::error::Result;
use crate::synth::textures::hsv;

/// Depth to a colour ramp (near = warm, far = cold); missing depth is black.
pub fn colour_depth(depth_mm: &[f32], width: u32, height: u32) -> RgbImage {
    let valid: Vec<f32> = depth_mm.iter().copied().filter(|&d| d > 0.0).collect();
    let lo = valid.iter().copied().fold(f32::MAX, f32::min);
    let hi = valid.iter().copied().fold(0.0f32, f32::max).max(lo + 1.0);
    RgbImage::from_fn(width, height, |x, y| {
        let d = depth_mm[(y * width + x) as usize];
        if d <= 0.0 {
            return Rgb([0, 0, 0]);
        }
        let t = (d - lo) / (hi - lo);
        let c = hsv(4.0 * t, 0.85, 0.95);
        Rgb(c.map(|v| (v * 255.0) as u8))
    })
}

fn half(img: &RgbImage) -> RgbImage {
    RgbImage::from_fn(img.width() / 2, img.height() / 2, |x, y| {
        let mut acc = [0u32; 3];
        for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
            let p = img.get_pixel(2 * x + dx, 2 * y + dy).0;
            for c in 0..3 {
                acc[c] += p[c] as u32;
            }
        }
        Rgb(acc.map(|v| (v / 4) as u8))
    })
}

/// Builds a sheet with one row per `(split, scene_id, im_id)`.
pub fn contact_sheet(root: &Path, picks: &[(&str, u32, u32)]) -> Result<RgbImage> {
    let ds = Dataset::open(root)?;
    let mut rows = Vec::new();
    for &(split, scene_id, im_id) in picks {
        let scene = ds.scene(split, scene_id)?;
        let f = scene.load_frame(im_id)?;
        let (w, h) = (f.width(), f.height());
        let depth = colour_depth(&f.depth_mm.data, w, h);
        let mut masks = RgbImage::new(w, h);
        let n = scene.gt_of(im_id).len();
        for k in 0..n {
            if let Some(m) = scene.load_mask_visib(im_id, k)? {
                let c = hsv((k as f32 * 1.7) % 6.0, 0.8, 0.95).map(|v| (v * 255.0) as u8);
                for (p, q) in masks.pixels_mut().zip(m.pixels()) {
                    if q.0[0] > 0 {
                        *p = Rgb(c);
                    }
                }
            }
        }
        let mut full = RgbImage::new(w, h);
        if let (Some(mf), Some(mv)) = (
            scene.load_mask_full(im_id, 0)?,
            scene.load_mask_visib(im_id, 0)?,
        ) {
            for ((p, a), b) in full.pixels_mut().zip(mf.pixels()).zip(mv.pixels()) {
                *p = match (a.0[0] > 0, b.0[0] > 0) {
                    (_, true) => Rgb([60, 220, 80]),
                    (true, false) => Rgb([220, 60, 60]),
                    _ => Rgb([0, 0, 0]),
                };
            }
        }
        rows.push([half(&f.rgb), half(&depth), half(&masks), half(&full)]);
    }
    let (cw, ch) = rows
        .first()
        .map(|r| (r[0].width(), r[0].height()))
        .unwrap_or((1, 1));
    let mut sheet = RgbImage::from_pixel(
        cw * 4 + 6,
        (ch + 2) * rows.len().max(1) as u32,
        Rgb([255, 255, 255]),
    );
    for (r, row) in rows.iter().enumerate() {
        for (c, img) in row.iter().enumerate() {
            image::imageops::replace(
                &mut sheet,
                img,
                (c as u32 * (cw + 2)) as i64,
                (r as u32 * (ch + 2)) as i64,
            );
        }
    }
    Ok(sheet)
}
