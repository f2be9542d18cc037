//! Labelled picture panels: tiles side by side, each with its name above it, scaled up by a
//! whole factor to a readable height (network-sized tiles of 96×64 become 288×192, their pixels
//! kept crisp), and colour bars with their ranges under chosen tiles. Used by `gaa-eval`'s
//! panels (RGB | raw | GT | prediction | error) and `gaa-infer`'s (RGB | raw | completed |
//! confidence).

use std::path::Path;

use image::Rgb;

use super::canvas::{BLACK, Canvas};
use super::colour::{Tile, ramp};
use crate::error::DataError;
use crate::io::atomic::write_atomic;

const GAP: i64 = 4;
const LABEL_H: i64 = 12;
const BAR_H: i64 = 12;
/// Tiles are scaled up by the smallest whole factor that makes them at least this tall.
pub const MIN_TILE_HEIGHT: usize = 180;

/// A colour bar under tiles `first..=last`, labelled with the values at its ends.
pub struct Bar {
    pub first: usize,
    pub last: usize,
    pub low: String,
    pub high: String,
}

/// The whole factor that brings a tile of `height` to at least [`MIN_TILE_HEIGHT`].
pub fn scale_for(height: usize) -> usize {
    MIN_TILE_HEIGHT.div_ceil(height.max(1)).max(1)
}

/// Writes the panel of `tiles` (all of one size), named by `labels`, with `bars`.
pub fn write_figure(path: &Path, tiles: &[Tile], labels: &[&str], bars: &[Bar]) -> Result<(), DataError> {
    let (tw, th) = tiles.first().map_or((1, 1), |t| (t.width, t.height));
    let k = scale_for(th);
    let (w, h) = ((tw * k) as i64, (th * k) as i64);
    let n = tiles.len() as i64;
    let bars_h = if bars.is_empty() { 0 } else { GAP + BAR_H + 12 };
    let mut c = Canvas::new((n * w + (n - 1) * GAP).max(1) as u32, (LABEL_H + h + bars_h + 4) as u32, Rgb([255; 3]));
    for (t, (tile, label)) in tiles.iter().zip(labels.iter().chain(std::iter::repeat(&""))).enumerate() {
        let x0 = t as i64 * (w + GAP);
        c.text(x0, 2, label, BLACK);
        for y in 0..h {
            let row = (y as usize / k) * tw;
            for x in 0..w {
                c.put(x0 + x, LABEL_H + y, Rgb(tile.pixels[row + x as usize / k]));
            }
        }
    }
    let y0 = LABEL_H + h + GAP;
    for b in bars {
        let x0 = b.first as i64 * (w + GAP);
        let width = (b.last - b.first + 1) as i64 * (w + GAP) - GAP;
        for x in 0..width {
            c.fill(x0 + x, y0, 1, BAR_H, Rgb(ramp(x as f32 / (width - 1).max(1) as f32)));
        }
        c.text(x0, y0 + BAR_H + 2, &b.low, BLACK);
        c.text(x0 + width - Canvas::text_width(&b.high), y0 + BAR_H + 2, &b.high, BLACK);
    }
    write_atomic(path, |wr| c.img.write_to(wr, image::ImageFormat::Png).map_err(std::io::Error::other))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn small_tiles_are_scaled_up_labelled_and_barred() {
        assert_eq!((scale_for(64), scale_for(240), scale_for(1)), (3, 1, 180));
        let dir = tempfile::tempdir().unwrap();
        let tile = || Tile::scalar(&[0.0, 0.5, 1.0, 0.25, 0.75, 1.0], 3, 2);
        let path = dir.path().join("p.png");
        let bar = Bar { first: 0, last: 1, low: "0 m".into(), high: "1 m".into() };
        write_figure(&path, &[tile(), tile()], &["a", "b"], &[bar]).unwrap();
        let img = image::open(&path).unwrap().to_rgb8();
        assert_eq!(img.width() as i64, 2 * 3 * 90 + GAP);
        assert_eq!(img.height() as i64, LABEL_H + 180 + GAP + BAR_H + 12 + 4);
        // A source pixel is a 90×90 block of one colour.
        let p = |x, y| *img.get_pixel(x, (LABEL_H + y) as u32);
        assert_eq!(p(0, 0), p(89, 89));
        assert_ne!(p(89, 0), p(90, 0));
    }
}
