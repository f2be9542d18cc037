//! Adaptive correlation aggregation (ACA, paper §III-D, SPEC §4 item 5).

pub mod aggregation;
pub mod position_encoding;

pub use aggregation::{Aca, AcaConfig, AcaGate, Aggregation, PixelNeighbours, adaptive_radius, back_project, search};
pub use position_encoding::position_encoding;
