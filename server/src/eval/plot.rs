//! PNG line plots drawn directly with `image`: axes, ticks, tick labels and one or more series,
//! with a tiny built-in 5×7 bitmap font (upper-case letters, digits, a few signs).

use std::path::Path;

use image::{Rgb, RgbImage};

use crate::error::{Error, Result};

/// 5×7 glyphs, one string of 7 rows × 5 columns per character ('#' = ink).
fn glyph(c: char) -> [&'static str; 7] {
    match c.to_ascii_uppercase() {
        '0' => [
            " ### ", "#   #", "#  ##", "# # #", "##  #", "#   #", " ### ",
        ],
        '1' => [
            "  #  ", " ##  ", "  #  ", "  #  ", "  #  ", "  #  ", " ### ",
        ],
        '2' => [
            " ### ", "#   #", "    #", "   # ", "  #  ", " #   ", "#####",
        ],
        '3' => [
            "#####", "   # ", "  #  ", "   # ", "    #", "#   #", " ### ",
        ],
        '4' => [
            "   # ", "  ## ", " # # ", "#  # ", "#####", "   # ", "   # ",
        ],
        '5' => [
            "#####", "#    ", "#### ", "    #", "    #", "#   #", " ### ",
        ],
        '6' => [
            "  ## ", " #   ", "#    ", "#### ", "#   #", "#   #", " ### ",
        ],
        '7' => [
            "#####", "    #", "   # ", "  #  ", " #   ", " #   ", " #   ",
        ],
        '8' => [
            " ### ", "#   #", "#   #", " ### ", "#   #", "#   #", " ### ",
        ],
        '9' => [
            " ### ", "#   #", "#   #", " ####", "    #", "   # ", " ##  ",
        ],
        'A' => [
            " ### ", "#   #", "#   #", "#####", "#   #", "#   #", "#   #",
        ],
        'B' => [
            "#### ", "#   #", "#   #", "#### ", "#   #", "#   #", "#### ",
        ],
        'C' => [
            " ### ", "#   #", "#    ", "#    ", "#    ", "#   #", " ### ",
        ],
        'D' => [
            "#### ", "#   #", "#   #", "#   #", "#   #", "#   #", "#### ",
        ],
        'E' => [
            "#####", "#    ", "#    ", "#### ", "#    ", "#    ", "#####",
        ],
        'F' => [
            "#####", "#    ", "#    ", "#### ", "#    ", "#    ", "#    ",
        ],
        'G' => [
            " ### ", "#   #", "#    ", "# ###", "#   #", "#   #", " ####",
        ],
        'H' => [
            "#   #", "#   #", "#   #", "#####", "#   #", "#   #", "#   #",
        ],
        'I' => [
            " ### ", "  #  ", "  #  ", "  #  ", "  #  ", "  #  ", " ### ",
        ],
        'K' => [
            "#   #", "#  # ", "# #  ", "##   ", "# #  ", "#  # ", "#   #",
        ],
        'L' => [
            "#    ", "#    ", "#    ", "#    ", "#    ", "#    ", "#####",
        ],
        'M' => [
            "#   #", "## ##", "# # #", "# # #", "#   #", "#   #", "#   #",
        ],
        'N' => [
            "#   #", "#   #", "##  #", "# # #", "#  ##", "#   #", "#   #",
        ],
        'O' => [
            " ### ", "#   #", "#   #", "#   #", "#   #", "#   #", " ### ",
        ],
        'P' => [
            "#### ", "#   #", "#   #", "#### ", "#    ", "#    ", "#    ",
        ],
        'R' => [
            "#### ", "#   #", "#   #", "#### ", "# #  ", "#  # ", "#   #",
        ],
        'S' => [
            " ####", "#    ", "#    ", " ### ", "    #", "    #", "#### ",
        ],
        'T' => [
            "#####", "  #  ", "  #  ", "  #  ", "  #  ", "  #  ", "  #  ",
        ],
        'U' => [
            "#   #", "#   #", "#   #", "#   #", "#   #", "#   #", " ### ",
        ],
        'V' => [
            "#   #", "#   #", "#   #", "#   #", "#   #", " # # ", "  #  ",
        ],
        'W' => [
            "#   #", "#   #", "#   #", "# # #", "# # #", "# # #", " # # ",
        ],
        'X' => [
            "#   #", "#   #", " # # ", "  #  ", " # # ", "#   #", "#   #",
        ],
        'Y' => [
            "#   #", "#   #", " # # ", "  #  ", "  #  ", "  #  ", "  #  ",
        ],
        'Z' => [
            "#####", "    #", "   # ", "  #  ", " #   ", "#    ", "#####",
        ],
        '.' => [
            "     ", "     ", "     ", "     ", "     ", " ##  ", " ##  ",
        ],
        '-' => [
            "     ", "     ", "     ", " ### ", "     ", "     ", "     ",
        ],
        '=' => [
            "     ", "     ", "#####", "     ", "#####", "     ", "     ",
        ],
        '(' => [
            "   # ", "  #  ", " #   ", " #   ", " #   ", "  #  ", "   # ",
        ],
        ')' => [
            " #   ", "  #  ", "   # ", "   # ", "   # ", "  #  ", " #   ",
        ],
        '/' => [
            "    #", "    #", "   # ", "  #  ", " #   ", "#    ", "#    ",
        ],
        ':' => [
            "     ", " ##  ", " ##  ", "     ", " ##  ", " ##  ", "     ",
        ],
        ' ' => ["     "; 7],
        _ => [
            "#####", "#   #", "#   #", "#   #", "#   #", "#   #", "#####",
        ],
    }
}

/// Draws `text` with its top-left corner at (x, y), each font pixel `scale` image pixels.
pub fn draw_text(img: &mut RgbImage, x: i64, y: i64, text: &str, scale: i64, colour: [u8; 3]) {
    for (i, c) in text.chars().enumerate() {
        let g = glyph(c);
        for (row, line) in g.iter().enumerate() {
            for (col, ch) in line.chars().enumerate() {
                if ch != '#' {
                    continue;
                }
                for dy in 0..scale {
                    for dx in 0..scale {
                        put(
                            img,
                            x + (i as i64 * 6 + col as i64) * scale + dx,
                            y + row as i64 * scale + dy,
                            colour,
                        );
                    }
                }
            }
        }
    }
}

/// Width in pixels of `text` drawn at `scale`.
pub fn text_width(text: &str, scale: i64) -> i64 {
    text.chars().count() as i64 * 6 * scale
}

fn put(img: &mut RgbImage, x: i64, y: i64, c: [u8; 3]) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, Rgb(c));
    }
}

/// Draws a line `thickness` pixels wide (Bresenham, square brush).
pub fn draw_line(img: &mut RgbImage, p0: (f64, f64), p1: (f64, f64), thickness: i64, c: [u8; 3]) {
    if !(p0.0.is_finite() && p0.1.is_finite() && p1.0.is_finite() && p1.1.is_finite()) {
        return;
    }
    let lim = 1e5;
    let (mut x0, mut y0) = (
        p0.0.clamp(-lim, lim).round() as i64,
        p0.1.clamp(-lim, lim).round() as i64,
    );
    let (x1, y1) = (
        p1.0.clamp(-lim, lim).round() as i64,
        p1.1.clamp(-lim, lim).round() as i64,
    );
    let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
    let (sx, sy) = (if x0 < x1 { 1 } else { -1 }, if y0 < y1 { 1 } else { -1 });
    let mut err = dx + dy;
    let r = thickness / 2;
    loop {
        for ox in -r..thickness - r {
            for oy in -r..thickness - r {
                put(img, x0 + ox, y0 + oy, c);
            }
        }
        if x0 == x1 && y0 == y1 {
            break;
        }
        let e2 = 2 * err;
        if e2 >= dy {
            err += dy;
            x0 += sx;
        }
        if e2 <= dx {
            err += dx;
            y0 += sy;
        }
    }
}

/// One curve of a plot.
#[derive(Debug, Clone)]
pub struct Series {
    /// Legend label.
    pub label: String,
    /// (x, y) points, drawn in order.
    pub points: Vec<(f64, f64)>,
    /// Line colour.
    pub colour: [u8; 3],
}

/// Draws a line plot (y in 0..1, x from the data, log-like spacing avoided: x is linear).
pub fn line_plot(title: &str, x_label: &str, y_label: &str, series: &[Series]) -> RgbImage {
    let (w, h) = (720u32, 460u32);
    let mut img = RgbImage::from_pixel(w, h, Rgb([255, 255, 255]));
    let (left, right, top, bottom) = (80.0, 690.0, 50.0, 390.0);
    let xs: Vec<f64> = series
        .iter()
        .flat_map(|s| s.points.iter().map(|p| p.0))
        .collect();
    let x_max = xs.iter().cloned().fold(1.0, f64::max);
    let x_min = xs.iter().cloned().fold(x_max, f64::min).min(0.0);
    let to_px = |x: f64, y: f64| {
        (
            left + (x - x_min) / (x_max - x_min).max(1e-9) * (right - left),
            bottom - y.clamp(0.0, 1.0) * (bottom - top),
        )
    };
    let black = [0, 0, 0];
    let grey = [215, 215, 215];
    // Grid and y ticks.
    for i in 0..=5 {
        let y = i as f64 / 5.0;
        let (_, py) = to_px(x_min, y);
        draw_line(&mut img, (left, py), (right, py), 1, grey);
        let label = format!("{y:.1}");
        draw_text(
            &mut img,
            left as i64 - 10 - text_width(&label, 2),
            py as i64 - 7,
            &label,
            2,
            black,
        );
    }
    // X ticks at the data's x values.
    let mut ticks: Vec<f64> = xs.clone();
    ticks.sort_by(|a, b| a.total_cmp(b));
    ticks.dedup();
    for x in ticks {
        let (px, _) = to_px(x, 0.0);
        draw_line(&mut img, (px, bottom), (px, bottom + 6.0), 2, black);
        let label = format!("{x}");
        draw_text(
            &mut img,
            px as i64 - text_width(&label, 2) / 2,
            bottom as i64 + 12,
            &label,
            2,
            black,
        );
    }
    draw_line(&mut img, (left, top), (left, bottom), 2, black);
    draw_line(&mut img, (left, bottom), (right, bottom), 2, black);
    for (k, s) in series.iter().enumerate() {
        for pair in s.points.windows(2) {
            draw_line(
                &mut img,
                to_px(pair[0].0, pair[0].1),
                to_px(pair[1].0, pair[1].1),
                3,
                s.colour,
            );
        }
        for &(x, y) in &s.points {
            let (px, py) = to_px(x, y);
            for dx in -4..=4 {
                for dy in -4..=4 {
                    put(&mut img, px as i64 + dx, py as i64 + dy, s.colour);
                }
            }
        }
        let ly = top as i64 + 10 + k as i64 * 20;
        draw_line(
            &mut img,
            (right - 200.0, ly as f64 + 6.0),
            (right - 170.0, ly as f64 + 6.0),
            3,
            s.colour,
        );
        draw_text(&mut img, right as i64 - 162, ly, &s.label, 2, black);
    }
    draw_text(
        &mut img,
        (w as i64 - text_width(title, 2)) / 2,
        15,
        title,
        2,
        black,
    );
    draw_text(
        &mut img,
        (w as i64 - text_width(x_label, 2)) / 2,
        h as i64 - 35,
        x_label,
        2,
        black,
    );
    draw_text(&mut img, 10, 15, y_label, 2, black);
    img
}

/// Writes the ADD-0.1d-versus-references plot as PNG.
pub fn write_accuracy_vs_refs(path: &Path, series: &[Series]) -> Result<()> {
    let img = line_plot(
        "ADD-0.1D VS NUMBER OF REFERENCES",
        "REFERENCES",
        "ADD-0.1D",
        series,
    );
    img.save(path)
        .map_err(|e| Error::Internal(format!("write {}: {e}", path.display())))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plot_puts_the_line_where_the_data_is() {
        let s = Series {
            label: "SA6D".into(),
            points: vec![(1.0, 0.2), (5.0, 0.5), (10.0, 0.6), (20.0, 0.8)],
            colour: [200, 30, 30],
        };
        let img = line_plot("T", "X", "Y", std::slice::from_ref(&s));
        // The marker of (20, 0.8) sits at x = right edge, y = bottom − 0.8 × height.
        let (px, py) = (690u32, (390.0 - 0.8 * 340.0) as u32);
        assert_eq!(img.get_pixel(px, py).0, [200, 30, 30]);
        // Nothing red near the bottom-right corner (y = 0.1 there).
        assert_ne!(img.get_pixel(680, 380).0, [200, 30, 30]);
    }
}
