//! PMP-Net's `Unit` (`models/model.py`): the recurrent cell that carries each level's feature
//! from one step to the next. Identity at step 1; for steps ≥ 2, with `x` the current feature
//! and `s` the previous state:
//! `z = σ(BN(W_z[x, s]))`, `r = σ(BN(W_r[x, s]))`, `ĥ = ReLU(BN(W_h[x, r ⊙ s]))`,
//! `h = (1 − z) ⊙ x + z ⊙ ĥ` — the gate mixes the current input and the candidate.

use burn::module::Module;
use burn::nn::conv::{Conv1d, Conv1dConfig};
use burn::nn::{BatchNorm, BatchNormConfig};
use burn::tensor::activation::{relu, sigmoid};
use burn::tensor::{Device, Tensor};

#[derive(Module, Debug)]
pub struct Gate {
    pub conv: Conv1d,
    pub bn: BatchNorm,
}

impl Gate {
    fn new(c: usize, device: &Device) -> Self {
        Self { conv: Conv1dConfig::new(2 * c, c, 1).init(device), bn: BatchNormConfig::new(c).init(device) }
    }

    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        self.bn.forward(crate::conv_backward::pointwise(&self.conv, x))
    }
}

/// `None` inside = step 1 (identity).
#[derive(Module, Debug)]
pub struct Unit {
    pub gates: Option<[Gate; 3]>,
}

impl Unit {
    pub fn new(step: usize, c: usize, device: &Device) -> Self {
        Self { gates: (step > 1).then(|| [Gate::new(c, device), Gate::new(c, device), Gate::new(c, device)]) }
    }

    /// `x, state: [B, C, N]` → the new feature, which is also the new state.
    pub fn forward(&self, x: Tensor<3>, state: Tensor<3>) -> Tensor<3> {
        let Some([wz, wr, wh]) = &self.gates else { return x };
        let xs = Tensor::cat(vec![x.clone(), state.clone()], 1);
        let z = sigmoid(wz.forward(xs.clone()));
        let r = sigmoid(wr.forward(xs));
        let h = relu(wh.forward(Tensor::cat(vec![x.clone(), r * state], 1)));
        (z.clone().neg() + 1.0) * x + z * h
    }
}
