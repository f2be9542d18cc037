//! Training, evaluation and inference for GAA-TSO. The binaries (`gaa-train`, `gaa-eval`,
//! `gaa-infer`) are thin: they parse arguments, pick a [`device::DeviceSpec`] and call in here.

pub mod ablation;
pub mod ablation_report;
pub mod checkpoint;
pub mod config;
pub mod device;
pub mod error;
pub mod eval;
pub mod history;
pub mod infer;
pub mod loader;
pub mod metrics;
pub mod overrides;
pub mod predict;
pub mod progress;
pub mod report_html;
pub mod run_lock;
pub mod run_record;
pub mod schedule;
pub mod signals;
pub mod step;
pub mod train;
pub mod weights;

pub use device::{DEVICE_NAMES, DeviceArg, DeviceError, DeviceSpec, ndarray_device, parse_device_list};
pub use error::TrainError;
