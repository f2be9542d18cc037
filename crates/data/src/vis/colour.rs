//! Picture panels for looking at data and predictions: depth colourised with a fixed range
//! (missing depth black), masks in white, tiles side by side in one PNG.

use std::path::Path;

use image::{ImageBuffer, Rgb, RgbImage};

use crate::error::DataError;
use crate::io::atomic::write_atomic;

/// The colour of `t ∈ [0, 1]` on viridis, a perceptually uniform map that stays readable in
/// grey and to colour-blind eyes (dark purple → blue → green → yellow); missing depth is drawn
/// black beside it.
pub fn ramp(t: f32) -> [u8; 3] {
    let t = if t.is_finite() { t.clamp(0.0, 1.0) } else { 0.0 };
    colorous::VIRIDIS.eval_continuous(f64::from(t)).as_array()
}

/// One image of a panel.
pub struct Tile {
    pub width: usize,
    pub height: usize,
    pub pixels: Vec<[u8; 3]>,
}

impl Tile {
    /// RGB in 0..1, `[H, W, 3]`.
    pub fn rgb(rgb: &[f32], width: usize, height: usize) -> Self {
        let pixels = rgb.chunks_exact(3).map(|p| std::array::from_fn(|c| (p[c].clamp(0.0, 1.0) * 255.0).round() as u8));
        Self { width, height, pixels: pixels.collect() }
    }

    /// Depth in metres mapped from `[lo, hi]` onto the ramp; 0 (missing) is black.
    pub fn depth(depth: &[f32], width: usize, height: usize, lo: f32, hi: f32) -> Self {
        let span = (hi - lo).max(1e-6);
        let pixels = depth.iter().map(|&z| if z > 0.0 && z.is_finite() { ramp((z - lo) / span) } else { [0, 0, 0] });
        Self { width, height, pixels: pixels.collect() }
    }

    /// Values in 0..1 (confidence, error) on the ramp.
    pub fn scalar(values: &[f32], width: usize, height: usize) -> Self {
        Self { width, height, pixels: values.iter().map(|&v| ramp(v)).collect() }
    }

    pub fn mask(mask: &[bool], width: usize, height: usize) -> Self {
        Self { width, height, pixels: mask.iter().map(|&m| if m { [255; 3] } else { [0; 3] }).collect() }
    }
}

/// A colour range for a depth map: the 1st to 99th percentile of its valid values, so a far
/// background does not wash out the objects ((0, 1) when nothing is valid).
pub fn depth_range(depth: &[f32]) -> (f32, f32) {
    let mut v: Vec<f32> = depth.iter().copied().filter(|z| *z > 0.0 && z.is_finite()).collect();
    if v.is_empty() {
        return (0.0, 1.0);
    }
    v.sort_by(f32::total_cmp);
    let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
    (at(0.01), at(0.99).max(at(0.01) + 1e-3))
}

/// Tiles left to right with a 4-pixel gap, written atomically as PNG.
pub fn save_panel(tiles: &[Tile], path: &Path) -> Result<(), DataError> {
    const GAP: usize = 4;
    let h = tiles.iter().map(|t| t.height).max().unwrap_or(1);
    let w = tiles.iter().map(|t| t.width).sum::<usize>() + GAP * tiles.len().saturating_sub(1);
    let mut img: RgbImage = ImageBuffer::from_pixel(w as u32, h as u32, Rgb([255, 255, 255]));
    let mut x0 = 0;
    for t in tiles {
        for (i, p) in t.pixels.iter().enumerate() {
            img.put_pixel((x0 + i % t.width) as u32, (i / t.width) as u32, Rgb(*p));
        }
        x0 += t.width + GAP;
    }
    write_atomic(path, |w| img.write_to(w, image::ImageFormat::Png).map_err(std::io::Error::other))
}
