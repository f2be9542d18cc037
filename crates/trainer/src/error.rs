//! Errors of the training, evaluation and inference commands. Each names the file, field,
//! epoch or batch it is about.

use std::path::PathBuf;

use thiserror::Error;

#[derive(Debug, Error)]
pub enum TrainError {
    #[error(transparent)]
    Data(#[from] data::DataError),
    #[error(transparent)]
    Device(#[from] crate::DeviceError),
    /// Loading a model or completing a frame (`crates/infer`).
    #[error(transparent)]
    Infer(#[from] infer::InferError),
    /// A config file that cannot be read, parsed or used; names the file and the field.
    #[error(transparent)]
    Config(#[from] crate::config::ConfigFileError),
    /// A command line, or a `--resume`, that cannot work; the message says what to change.
    #[error("{0}")]
    Usage(String),
    /// A run folder that another `gaa-train` holds.
    #[error("{} is in use by another gaa-train ({holder}): wait for it to finish, or choose another --out", run.display())]
    RunInUse { run: PathBuf, holder: String },
    /// A tensor could not be read back from its device.
    #[error("reading {what} back from the device: {message}")]
    Readback { what: &'static str, message: String },
    /// A device worker thread of a multi-device training step panicked.
    #[error("a device worker panicked: {0}")]
    WorkerPanicked(String),
    #[error("checkpoint {path}: {message}")]
    Checkpoint { path: PathBuf, message: String },
    /// The ImageNet weights of `model.image.pretrained` cannot be read or do not fit.
    #[error("model.image.pretrained = {0}")]
    Pretrained(#[from] model::image::pretrained::PretrainedError),
    #[error("{0}")]
    Geometry(#[from] geom::GeomError),
    /// The network or its loss met values it cannot use (a diverged step).
    #[error("{0}")]
    Model(#[from] model::ModelError),
    /// Training diverged: a NaN or infinite loss, or non-finite values met inside the network
    /// (PMP-Net's moved points, say) before the loss.
    #[error("{what} at epoch {epoch}, batch {batch}: training stopped; the last good checkpoint is {last}")]
    NonFinite { what: String, epoch: usize, batch: usize, last: String },
    #[error("interrupted; checkpoint saved to {0} (continue with --resume)")]
    Interrupted(PathBuf),
    /// An evaluation ended early because its stop flag was set (see `EvalOptions::stop`).
    #[error("stopped before the evaluation finished")]
    Stopped,
}

/// The exit status of a binary: 0 on success, 130 after an interruption (as a shell reports
/// Ctrl-C), 1 on an error, which is printed.
pub fn exit_code(result: Result<(), TrainError>) -> std::process::ExitCode {
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e @ TrainError::Interrupted(_)) => {
            eprintln!("{e}");
            std::process::ExitCode::from(130)
        }
        Err(e) => {
            eprintln!("error: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}

impl From<model::ConfigError> for TrainError {
    fn from(e: model::ConfigError) -> Self {
        Self::Config(e.into())
    }
}

impl TrainError {
    pub fn checkpoint(path: impl Into<PathBuf>, message: impl std::fmt::Display) -> Self {
        Self::Checkpoint { path: path.into(), message: message.to_string() }
    }
}
