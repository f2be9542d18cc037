//! Training, evaluation and inference for GAA-TSO. The binaries (`gaa-train`, `gaa-eval`,
//! `gaa-infer`) are thin: they parse arguments, pick a [`device::DeviceSpec`] and call in here.

pub mod config;
pub mod device;
pub mod eval;
pub mod metrics;

pub use device::{DeviceError, DeviceSpec, parse_device_list};
