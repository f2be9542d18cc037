//! A small raster canvas for the loss curve and the inference picture's colour bar: lines,
//! filled rectangles and text in the public-domain 8×8 bitmap font of the `font8x8` crate.

use font8x8::UnicodeFonts;
use image::{Rgb, RgbImage};

pub const WHITE: Rgb<u8> = Rgb([255, 255, 255]);
pub const BLACK: Rgb<u8> = Rgb([0, 0, 0]);
pub const GREY: Rgb<u8> = Rgb([200, 200, 200]);

/// An RGB canvas with clipped drawing.
pub struct Canvas {
    pub img: RgbImage,
}

impl Canvas {
    pub fn new(width: u32, height: u32, background: Rgb<u8>) -> Self {
        Self { img: RgbImage::from_pixel(width, height, background) }
    }

    pub fn put(&mut self, x: i64, y: i64, c: Rgb<u8>) {
        if x >= 0 && y >= 0 && (x as u32) < self.img.width() && (y as u32) < self.img.height() {
            self.img.put_pixel(x as u32, y as u32, c);
        }
    }

    pub fn fill(&mut self, x0: i64, y0: i64, w: i64, h: i64, c: Rgb<u8>) {
        for y in y0..y0 + h {
            for x in x0..x0 + w {
                self.put(x, y, c);
            }
        }
    }

    /// A 2-pixel-wide line (Bresenham).
    pub fn line(&mut self, (x0, y0): (i64, i64), (x1, y1): (i64, i64), c: Rgb<u8>) {
        let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
        let (sx, sy) = (if x0 < x1 { 1 } else { -1 }, if y0 < y1 { 1 } else { -1 });
        let (mut x, mut y, mut err) = (x0, y0, dx + dy);
        loop {
            self.put(x, y, c);
            self.put(x, y + 1, c);
            if x == x1 && y == y1 {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x += sx;
            }
            if e2 <= dx {
                err += dx;
                y += sy;
            }
        }
    }

    /// Text with its top-left corner at (x, y); characters the font lacks are drawn as '?'.
    pub fn text(&mut self, x: i64, y: i64, s: &str, c: Rgb<u8>) {
        for (i, ch) in s.chars().enumerate() {
            let glyph = font8x8::BASIC_FONTS
                .get(ch)
                .or_else(|| font8x8::GREEK_FONTS.get(ch))
                .or_else(|| font8x8::BASIC_FONTS.get('?'))
                .unwrap_or([0; 8]);
            for (row, bits) in glyph.iter().enumerate() {
                for col in 0..8 {
                    if bits & (1 << col) != 0 {
                        self.put(x + 8 * i as i64 + col, y + row as i64, c);
                    }
                }
            }
        }
    }

    /// Width in pixels of `s` in the 8×8 font.
    pub fn text_width(s: &str) -> i64 {
        8 * s.chars().count() as i64
    }
}

/// A compact number for axis labels: 3 significant digits, scientific outside 1e-3..1e4.
pub fn label(v: f64) -> String {
    let a = v.abs();
    if a != 0.0 && !(1e-3..1e4).contains(&a) { format!("{v:.2e}") } else { format!("{v:.4}") }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_and_lines_mark_pixels_inside_only() {
        let mut c = Canvas::new(40, 20, WHITE);
        c.text(2, 2, "1.5", BLACK);
        assert!(c.img.pixels().any(|p| *p == BLACK));
        c.line((-10, -10), (100, 50), BLACK); // clipped, no panic
        c.fill(35, 15, 20, 20, GREY);
        assert_eq!(*c.img.get_pixel(39, 19), GREY);
        assert_eq!(label(0.01234), "0.0123");
        assert_eq!(label(1.5e-5), "1.50e-5");
    }
}
