//! Adaptive correlation aggregation (ACA, paper §III-D, docs/design.md, "ACA").

pub mod aggregation;
pub mod position_encoding;

pub use aggregation::{
    Aca, AcaConfig, AcaGate, Aggregation, PixelNeighbours, adaptive_radius, aggregate_rows, back_project, search,
};
pub use position_encoding::position_encoding;
