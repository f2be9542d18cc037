//! A training run: the loop behind `gaa-train` ([`train`]), one optimiser step ([`step`]), the
//! deterministic loader ([`loader`]), the paper's schedule ([`schedule`]), what a run records
//! (per epoch [`history`], per invocation and step [`record`]), the lock on its folder
//! ([`lock`]), Ctrl-C and SIGTERM ([`signals`]), progress on a terminal or in a log
//! ([`progress`]) and TensorBoard event files ([`tensorboard`]).

pub mod history;
pub mod loader;
pub mod lock;
pub mod progress;
pub mod record;
pub mod schedule;
pub mod signals;
pub mod step;
pub mod tensorboard;
pub mod train;
