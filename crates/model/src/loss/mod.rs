//! Losses of SPEC §5. Each equation lives in one file.

pub mod masked_mse;

pub use masked_mse::masked_mse;
