//! Gated cross-modal fusion (GCMF, paper §III-E; docs/design.md, "GCMF"): linear self-attention
//! over the 2D tokens, cross-attention from each pixel to its aggregated 3D features, and a
//! ConvGRU gate; and the plain fusion of Table 5's "+3D" row at stages without GCMF.

pub mod attention_layer;
pub mod attention_step;
mod chunk_terms;
pub mod conv_gru;
pub mod gcmf;
pub mod linear_attention;
pub mod plain;
pub mod start;
pub mod tail_step;

pub use attention_layer::AttentionLayer;
pub use conv_gru::ConvGru;
pub use gcmf::{Gcmf, GcmfConfig, StageGeometry};
pub use linear_attention::linear_attention;
pub use plain::PlainFusion;
pub use start::{FusionStart, GATE_CLOSED_BIAS};
