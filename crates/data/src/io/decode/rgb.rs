//! Colour images (JPEG or PNG, any bit depth) to RGB in 0..1.

use std::path::Path;

use super::{Raster, open_image};
use crate::error::DataError;

/// Reads an image and converts it to RGB `[f32; 3]` per pixel in 0..1 (alpha dropped, grey
/// replicated, 16-bit scaled by 1/65535).
pub fn read_rgb(path: &Path) -> Result<Raster<[f32; 3]>, DataError> {
    let img = open_image(path)?.into_rgb32f();
    let (width, height) = (img.width() as usize, img.height() as usize);
    let data = img.pixels().map(|p| p.0).collect();
    Ok(Raster { width, height, data })
}
