//! Burn modules of GAA-TSO (image branch, point branch, ACA, GCMF) and their losses. Modules
//! are defined without a backend: tensors are `Tensor<D>`, the device is chosen at run time.

pub mod aca;
pub mod activation;
pub mod config_error;
pub mod conv_backward;
pub mod error;
pub mod fusion;
pub mod gaa_tso;
pub mod host;
pub mod host_step;
pub mod image;
pub mod linear_bn;
pub mod loss;
pub mod ops;
pub mod point;
pub mod recompute;
pub mod row_linear;
pub mod weight_check;

#[cfg(test)]
mod parity_fixtures;
#[cfg(test)]
#[path = "../tests/common/ndarray.rs"]
mod test_ndarray;

pub use config_error::ConfigError;
pub use error::ModelError;
pub use gaa_tso::{FullLoss, GaaTso, GaaTsoConfig, GaaTsoOutput, InputCloud, Scale, full_loss};
