//! The error of the model's fallible computations: the loss, whose Chamfer term searches the
//! predicted clouds on the host and so meets a diverged network's non-finite points.

use std::fmt;

/// What went wrong inside the network or its loss.
#[derive(Clone, Debug, PartialEq)]
pub enum ModelError {
    /// Non-finite values where `at` needed finite ones (a diverged training step); `detail`
    /// says which value, from the neighbour search that refused it.
    NonFinite { at: &'static str, detail: String },
}

impl fmt::Display for ModelError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::NonFinite { at, detail } => write!(f, "non-finite values in {at} ({detail})"),
        }
    }
}

impl std::error::Error for ModelError {}
