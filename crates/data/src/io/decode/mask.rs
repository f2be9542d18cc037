//! Object masks stored as images (ClearGrasp 0/255 PNG, TransCG `depth{c}-gt-mask.png`) and
//! instance-label images (STD `*_mask.png`).

use std::path::Path;

use super::{Raster, open_image};
use crate::error::DataError;

/// Reads a mask image: a pixel is in the mask when its luma is non-zero.
pub fn read_mask(path: &Path) -> Result<Raster<bool>, DataError> {
    let labels = read_labels(path)?;
    Ok(Raster { width: labels.width, height: labels.height, data: labels.data.into_iter().map(|v| v != 0).collect() })
}

/// Reads a label image (8- or 16-bit grey; colour is converted to luma) as integer labels.
pub fn read_labels(path: &Path) -> Result<Raster<u16>, DataError> {
    let img = open_image(path)?;
    let (width, height) = (img.width() as usize, img.height() as usize);
    let data = match img {
        image::DynamicImage::ImageLuma8(g) => g.into_raw().into_iter().map(u16::from).collect(),
        other => other.into_luma16().into_raw(),
    };
    Ok(Raster { width, height, data })
}
