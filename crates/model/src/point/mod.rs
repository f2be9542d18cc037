//! The point-cloud branch: PMP-Net (paper §III-C), one file per block type.

pub mod feature_propagation;
pub mod group_max;
pub mod grouping;
pub mod interpolation;
pub mod pmp;
pub mod set_abstraction;
pub mod shared_mlp;
pub mod unit;

pub use pmp::{PmpConfig, PmpNet, PmpStepOutput, REFERENCE_WIDTH};
