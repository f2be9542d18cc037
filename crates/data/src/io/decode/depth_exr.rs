//! Depth from OpenEXR (ClearGrasp, STD): metres in channel `R` (ClearGrasp writes the same HALF
//! value to R, G and B), or the only channel of a single-channel file (`Y`, `Z`, `depth`).

use std::path::Path;

use exr::prelude::{ReadChannels, ReadLayers};

use super::{Raster, check_pixels, file_error};
use crate::error::DataError;

/// Reads the depth channel of the first layer as f32 metres. HALF and UINT samples are
/// converted; NaN and inf are kept as they are (`Sample::validated` turns them into 0). A file
/// whose header declares more pixels than [`max_pixels`](super::max_pixels) is refused unread.
pub fn read_exr_depth(path: &Path) -> Result<Raster<f32>, DataError> {
    // The header first: every layer's declared size against the pixel limit, before the
    // decoder allocates its channels.
    let meta = exr::meta::MetaData::read_from_file(path, false)
        .map_err(|e| file_error(path, format!("cannot read EXR: {e}")))?;
    for header in &meta.headers {
        let size = header.layer_size;
        check_pixels(path, size.width() as u64, size.height() as u64)?;
    }
    let image = exr::prelude::read()
        .no_deep_data()
        .largest_resolution_level()
        .all_channels()
        .first_valid_layer()
        .all_attributes()
        .from_file(path)
        .map_err(|e| file_error(path, format!("cannot read EXR: {e}")))?;
    let layer = image.layer_data;
    let channels = &layer.channel_data.list;
    let channel = channels
        .iter()
        .find(|c| c.name.eq("R"))
        .or_else(|| if channels.len() == 1 { channels.first() } else { None })
        .ok_or_else(|| {
            let names: Vec<String> = channels.iter().map(|c| c.name.to_string()).collect();
            file_error(path, format!("no depth channel: expected `R` or a single channel, found {names:?}"))
        })?;
    let (width, height) = (layer.size.width(), layer.size.height());
    let data: Vec<f32> = channel.sample_data.values_as_f32().collect();
    if data.len() != width * height {
        return Err(file_error(path, format!("{} samples for a {width}×{height} image", data.len())));
    }
    Ok(Raster { width, height, data })
}
