//! Decoding of the file formats the datasets use, each to a [`Raster`] or to intrinsics. Every
//! error names the file (and field); nothing panics on corrupt, truncated or mislabelled files.

mod depth_exr;
mod depth_png;
mod intrinsics_npy;
mod intrinsics_yaml;
mod mask;
mod raster;
mod rgb;

pub use depth_exr::read_exr_depth;
pub use depth_png::read_png_depth;
pub use intrinsics_npy::read_npy_intrinsics;
pub use intrinsics_yaml::{CameraYaml, read_yaml_intrinsics};
pub use mask::{read_labels, read_mask};
pub use raster::Raster;
pub use rgb::read_rgb;

use std::path::Path;

use crate::error::DataError;

/// A [`DataError::File`] for `path`.
pub fn file_error(path: &Path, message: impl std::fmt::Display) -> DataError {
    DataError::File { path: path.to_path_buf(), message: message.to_string() }
}

/// Opens and decodes an image with `image`, detecting the format from the content (so a PNG
/// saved as `.jpg` still reads, and a file that is no image is an error naming it).
pub(crate) fn open_image(path: &Path) -> Result<image::DynamicImage, DataError> {
    image::ImageReader::open(path)
        .map_err(|e| file_error(path, e))?
        .with_guessed_format()
        .map_err(|e| file_error(path, e))?
        .decode()
        .map_err(|e| file_error(path, format!("cannot decode image: {e}")))
}
