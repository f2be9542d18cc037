//! GAA-TSO as a library, with no command-line dependencies: what a robot node, a service or a
//! language binding links to complete depth.
//!
//! - [`Completer`]: a trained model loaded once (a run folder, a checkpoint folder, or a
//!   `gaa-export`ed `.safetensors` with its `.toml`), then [`Completer::complete`] per frame
//!   held in memory: completed depth and confidence at the frame's resolution and the point
//!   cloud ([`complete`]).
//! - [`frames`]: frames read from files (RGB, 16-bit PNG or EXR depth, intrinsics as values,
//!   ClearGrasp YAML, TransCG NumPy or JSON) and completions written to them (PNG, EXR, NumPy,
//!   binary PLY, a picture), never over an input.
//! - [`latency`]: median and p95 time per frame after a warm-up frame.
//! - [`Predictor`]: the network on batches of preprocessed samples ([`predict`]).
//! - [`checkpoint`], [`exported`]: loading a model, every file checked.
//! - [`config`]: the run config a model was trained with; [`metrics`]: the papers' metrics
//!   and protocols; [`device`]: the device names (`flex`, `wgpu`, `cuda:1`, `auto`, …).
//!
//! The binaries of `trainer` (`gaa-infer`, `gaa-eval`, training's validation) use it.

pub mod checkpoint;
pub mod complete;
pub mod config;
pub mod device;
pub mod error;
pub mod exported;
pub mod frames;
pub mod latency;
pub mod metrics;
pub mod overrides;
pub mod predict;

pub use complete::{CompleteOptions, Completer, Completion};
pub use config::RunConfig;
pub use error::InferError;
pub use predict::{Prediction, Predictor};
