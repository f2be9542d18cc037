//! Adaptive correlation aggregation (ACA, paper §III-D, SPEC §4 item 5).

pub mod position_encoding;

pub use position_encoding::position_encoding;
