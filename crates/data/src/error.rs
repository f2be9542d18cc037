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
    /// A file could not be read or decoded (or a file a sample needs is missing).
    #[error("{path}: {message}")]
    File { path: PathBuf, message: String },
    /// A configuration value is out of range or inconsistent.
    #[error("config field `{field}`: {message}")]
    Config { field: String, message: String },
}

impl DataError {
    /// A [`DataError::Config`] for `field`.
    pub fn config(field: &str, message: impl std::fmt::Display) -> Self {
        Self::Config { field: field.to_string(), message: message.to_string() }
    }
}
