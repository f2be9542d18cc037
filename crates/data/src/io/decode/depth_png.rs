//! Depth from 16-bit PNG (TransCG: millimetres for the D435, 1/4000 m for the L515).

use std::path::Path;

use image::DynamicImage;

use super::{Raster, file_error, open_image};
use crate::error::DataError;

/// Reads a single-channel 16-bit PNG and multiplies by `metres_per_unit` (1e-3 for mm).
/// 0 stays 0 (missing). An 8-bit or colour image is rejected: it cannot hold depth in these
/// units, and silently rescaling it would be garbage.
pub fn read_png_depth(path: &Path, metres_per_unit: f32) -> Result<Raster<f32>, DataError> {
    match open_image(path)? {
        DynamicImage::ImageLuma16(img) => {
            let (width, height) = (img.width() as usize, img.height() as usize);
            let data = img.into_raw().into_iter().map(|v| v as f32 * metres_per_unit).collect();
            Ok(Raster { width, height, data })
        }
        other => {
            Err(file_error(path, format!("a depth PNG must be 16-bit single-channel, this one is {:?}", other.color())))
        }
    }
}
