//! Errors of loading a model and completing frames. Each names the file or field it is about.

use std::path::PathBuf;

use thiserror::Error;

#[derive(Debug, Error)]
pub enum InferError {
    #[error(transparent)]
    Data(#[from] data::DataError),
    /// A config file that cannot be read, parsed or used; names the file and the field.
    #[error(transparent)]
    Config(#[from] crate::config::ConfigFileError),
    /// A checkpoint or exported model that cannot be read or does not fit.
    #[error("checkpoint {path}: {message}")]
    Checkpoint { path: PathBuf, message: String },
    /// A tensor could not be read back from its device.
    #[error("reading {what} back from the device: {message}")]
    Readback { what: &'static str, message: String },
    #[error("{0}")]
    Geometry(#[from] geom::GeomError),
}

impl From<model::ConfigError> for InferError {
    fn from(e: model::ConfigError) -> Self {
        Self::Config(e.into())
    }
}

impl InferError {
    pub fn checkpoint(path: impl Into<PathBuf>, message: impl std::fmt::Display) -> Self {
        Self::Checkpoint { path: path.into(), message: message.to_string() }
    }
}
