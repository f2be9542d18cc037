//! Object masks stored as images (ClearGrasp 0/255 PNG, TransCG `depth{c}-gt-mask.png`).

use std::path::Path;

use super::{Raster, open_image};
use crate::error::DataError;

/// Reads a mask image: a pixel is in the mask when its luma is non-zero.
pub fn read_mask(path: &Path) -> Result<Raster<bool>, DataError> {
    let img = open_image(path)?.into_luma16();
    let (width, height) = (img.width() as usize, img.height() as usize);
    let data = img.into_raw().into_iter().map(|v| v != 0).collect();
    Ok(Raster { width, height, data })
}
