//! Errors of the data crate: each names the file or field at fault.

use std::path::PathBuf;

use thiserror::Error;

#[derive(Debug, Error)]
pub enum DataError {
    /// A buffer of a sample does not have `width × height × channels` values.
    #[error("sample `{id}`: field `{field}` holds {len} values, expected {expected} ({width}×{height}×{channels})")]
    FieldSize {
        id: String,
        field: &'static str,
        len: usize,
        expected: usize,
        width: usize,
        height: usize,
        channels: usize,
    },
    /// A sample has a zero width or height.
    #[error("sample `{id}`: empty image ({width}×{height})")]
    EmptyImage { id: String, width: usize, height: usize },
    /// Camera parameters (or, after editing, buffer sizes) are unusable for geometry.
    #[error("sample `{id}`: {source}")]
    Camera { id: String, source: geom::GeomError },
    /// A file could not be read or decoded.
    #[error("{path}: {message}")]
    File { path: PathBuf, message: String },
}
