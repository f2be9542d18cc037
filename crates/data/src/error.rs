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
    /// Reading a sample panicked (a bug in a decoder or reader, met on this file): caught and
    /// handled like an unreadable sample.
    #[error("sample `{id}`: reading it panicked ({message}); please report this with the file")]
    Panicked { id: String, message: String },
    /// The loader's thread ended before it delivered every batch of the epoch.
    #[error("the data loader stopped before batch {batch} of the epoch: {message}")]
    LoaderStopped { batch: usize, message: String },
}

/// The message of a caught panic's payload (`panic!` gives a `&str` or a `String`).
pub fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    match (payload.downcast_ref::<&str>(), payload.downcast_ref::<String>()) {
        (Some(s), _) => (*s).to_string(),
        (_, Some(s)) => s.clone(),
        _ => "no message".to_string(),
    }
}

impl DataError {
    /// A [`DataError::Config`] for `field`.
    pub fn config(field: &str, message: impl std::fmt::Display) -> Self {
        Self::Config { field: field.to_string(), message: message.to_string() }
    }
}
