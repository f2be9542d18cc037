//! Decoding of the file formats the datasets use, each to a [`Raster`] or to intrinsics. Every
//! error names the file (and field); nothing panics on corrupt, truncated or mislabelled files.

mod depth_exr;
mod depth_npy;
mod depth_png;
mod intrinsics_npy;
mod intrinsics_yaml;
mod mask;
mod raster;
mod rgb;

pub use depth_exr::read_exr_depth;
pub use depth_npy::read_npy_depth;
pub use depth_png::read_png_depth;
pub use intrinsics_npy::read_npy_intrinsics;
pub use intrinsics_yaml::{CameraYaml, read_yaml_intrinsics};
pub use mask::{read_labels, read_mask};
pub use raster::Raster;
pub use rgb::read_rgb;

use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};

use crate::error::DataError;

/// A [`DataError::File`] for `path`.
pub fn file_error(path: &Path, message: impl std::fmt::Display) -> DataError {
    DataError::File { path: path.to_path_buf(), message: message.to_string() }
}

/// The most pixels (width × height) an image may declare before it is decoded: 64 MP, four
/// times a 16 MP sensor frame, unless the environment variable `GAA_MAX_PIXELS` or
/// [`set_max_pixels`] says otherwise. A few hundred bytes of PNG or EXR header can declare
/// billions of pixels; the header is read first and such a file is refused before anything is
/// allocated for it.
pub const DEFAULT_MAX_PIXELS: u64 = 64 << 20;

/// 0 until first read.
static MAX_PIXELS: AtomicU64 = AtomicU64::new(0);

/// The pixel limit in force (see [`DEFAULT_MAX_PIXELS`]).
pub fn max_pixels() -> u64 {
    match MAX_PIXELS.load(Ordering::Relaxed) {
        0 => {
            let from_env = std::env::var("GAA_MAX_PIXELS").ok().and_then(|v| v.trim().parse::<u64>().ok());
            let limit = from_env.filter(|&n| n > 0).unwrap_or(DEFAULT_MAX_PIXELS);
            MAX_PIXELS.store(limit, Ordering::Relaxed);
            limit
        }
        limit => limit,
    }
}

/// Sets the pixel limit for the rest of the process (at least 1).
pub fn set_max_pixels(limit: u64) {
    MAX_PIXELS.store(limit.max(1), Ordering::Relaxed);
}

/// Refuses an empty image (a side of 0 pixels, as a NumPy array of shape `(0, 320)` has) and a
/// `width × height` image above [`max_pixels`], naming the file and both sizes. Every decoder
/// calls it before reading the values.
pub(crate) fn check_pixels(path: &Path, width: u64, height: u64) -> Result<(), DataError> {
    if width == 0 || height == 0 {
        return Err(file_error(path, format!("the image is empty: {width}×{height} pixels")));
    }
    let (pixels, limit) = (width.saturating_mul(height), max_pixels());
    if pixels > limit {
        return Err(file_error(
            path,
            format!(
                "the image declares {width}×{height} = {pixels} pixels, above the limit of {limit} \
                 (set GAA_MAX_PIXELS to allow larger images)"
            ),
        ));
    }
    Ok(())
}

/// Opens and decodes an image with `image`, detecting the format from the content (so a PNG
/// saved as `.jpg` still reads, and a file that is no image is an error naming it). The header
/// is read first and checked against [`max_pixels`]; the decoder is then held to the size the
/// header declared.
pub(crate) fn open_image(path: &Path) -> Result<image::DynamicImage, DataError> {
    let reader = || {
        image::ImageReader::open(path)
            .map_err(|e| file_error(path, e))?
            .with_guessed_format()
            .map_err(|e| file_error(path, e))
    };
    let (width, height) =
        reader()?.into_dimensions().map_err(|e| file_error(path, format!("cannot decode image: {e}")))?;
    check_pixels(path, width.into(), height.into())?;
    let mut decoder = reader()?;
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(width);
    limits.max_image_height = Some(height);
    // The decoded buffer (at most 16 bytes a pixel: RGBA of f32) and the decoder's own state.
    limits.max_alloc = Some((u64::from(width) * u64::from(height) * 16).max(64 << 20));
    decoder.limits(limits);
    decoder.decode().map_err(|e| file_error(path, format!("cannot decode image: {e}")))
}
