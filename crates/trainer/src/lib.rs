//! Training, evaluation and the ablation benchmark of GAA-TSO, and the binaries (`gaa-train`,
//! `gaa-eval`, `gaa-infer`, `gaa-export`, `gaa-synth`, `gaa-ablation`). The binaries are thin:
//! they parse arguments, pick a [`device::DeviceSpec`] and call in here. Loading a model and
//! completing frames is the inference library's (`crates/infer`), which this crate builds on.
//!
//! - [`run`]: a training run (the loop, the step, the loader, the schedule, its records,
//!   signals and progress);
//! - [`checkpoint`]: writing checkpoints and reading back the training state, and the export
//!   of a trained network ([`checkpoint::export`]);
//! - [`eval`]: scoring a model or saved predictions, and its report;
//! - [`ablation`]: the paper's Tables 5 and 6 on synthetic scenes, and their report;
//! - [`device`]: the `--device` names and the backends behind them;
//! - [`chart`]: the loss curves and the ablation chart (PNG and SVG);
//! - [`logging`]: the binaries' log subscriber (`RUST_LOG`), which also hears the `log` crate;
//! - [`heap`]: the allocator's thresholds the binaries set for a training step's tensors.

pub mod ablation;
pub mod chart;
pub mod checkpoint;
pub mod device;
pub mod error;
pub mod eval;
pub mod heap;
pub mod logging;
pub mod run;
pub mod threads;

// The run config, the metrics and prediction are the inference library's (`crates/infer`).
pub use infer::{config, metrics, overrides, predict};

pub use device::{DEVICE_NAMES, DeviceArg, DeviceError, DeviceSpec, ndarray_device, parse_device_list};
pub use error::TrainError;
