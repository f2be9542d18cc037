//! How the fusion paths start (`[model] fusion_start`; docs/design.md, "Starts that are the
//! Baseline"). The paper does not say how GCMF or the point features are initialised. With
//! Burn's default initialisation, plain fusion adds an O(1) random term to the decoder feature
//! from the first step, and GCMF's update gate `z = σ(·)` starts near ½, replacing half of it: a
//! fused network does not start where the image-only network does. The identity starts make
//! every fusion path return the decoder feature unchanged at initialisation, so that a fused
//! row starts as its control and any difference is learnt.

use serde::{Deserialize, Serialize};

/// The initial state of plain fusion and GCMF.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FusionStart {
    /// Burn's default initialisation everywhere (the releases before the choice existed).
    #[default]
    Random,
    /// Plain fusion's output convolution at zero; GCMF's output is `h + α·(GRU(h, x) − h)`
    /// with a learnt scalar `α` starting at 0 (ReZero): both are exactly the identity at
    /// initialisation, and the gradient of `α` (and of the convolution) is not zero.
    Rezero,
    /// Plain fusion's output convolution at zero; GCMF's update-gate bias at
    /// [`GATE_CLOSED_BIAS`], so `z ≈ 0.0067` and the GRU passes `h` through almost unchanged.
    GateBias,
}

/// The update-gate bias of [`FusionStart::GateBias`]: `σ(−5) ≈ 0.0067`.
pub const GATE_CLOSED_BIAS: f32 = -5.0;
