//! PMP-Net's `Unit` (`models/model.py`): the recurrent cell that carries each level's feature
//! from one step to the next. Identity at step 1; for steps ≥ 2, with `x` the current feature
//! and `s` the previous state:
//! `z = σ(BN(W_z[x, s]))`, `r = σ(BN(W_r[x, s]))`, `ĥ = ReLU(BN(W_h[x, r ⊙ s]))`,
//! `h = (1 − z) ⊙ x + z ⊙ ĥ` — the gate mixes the current input and the candidate.
//!
//! The points are rows throughout (`[B·N, C]`), so each gate is one `crate::linear_bn` layer:
//! in training on flex one host step for the product, the norm and the activation, forward and
//! backward (docs/performance.md, "PMP-Net's recurrent units as rows, and the set abstractions'
//! pooling").

use burn::module::Module;
use burn::nn::conv::{Conv1d, Conv1dConfig};
use burn::nn::{BatchNorm, BatchNormConfig};
use burn::tensor::{Device, Tensor};
use kernels::linear_bn::Activation;

#[derive(Module, Debug)]
pub struct Gate {
    pub conv: Conv1d,
    pub bn: BatchNorm,
}

impl Gate {
    fn new(c: usize, device: &Device) -> Self {
        Self { conv: Conv1dConfig::new(2 * c, c, 1).init(device), bn: BatchNormConfig::new(c).init(device) }
    }

    /// Rows `[M, 2C]` → `act(BN(W·x + b)): [M, C]`.
    fn forward(&self, rows: Tensor<2>, act: Activation) -> Tensor<2> {
        crate::linear_bn::layer_1d_with(&self.conv, &self.bn, rows, act)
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
        let [b, c, n] = x.dims();
        let rows = |t: Tensor<3>| t.swap_dims(1, 2).reshape([b * n, c]); // [B·N, C]
        let (x, s) = (rows(x), rows(state));
        let xs = Tensor::cat(vec![x.clone(), s.clone()], 1); // [B·N, 2C]
        let z = wz.forward(xs.clone(), Activation::Sigmoid);
        let r = wr.forward(xs, Activation::Sigmoid);
        let h = wh.forward(Tensor::cat(vec![x.clone(), r * s], 1), Activation::Relu);
        let out = (z.clone().neg() + 1.0) * x + z * h; // [B·N, C]
        out.reshape([b, n, c]).swap_dims(1, 2)
    }
}

#[cfg(test)]
mod tests {
    use burn::tensor::Distribution;
    use burn::tensor::activation::{relu, sigmoid};
    use kernels::testing::{assert_bias_gradient_vanishes, assert_close, assert_close_scaled};

    use super::*;
    use crate::ops::values;

    /// The unit as PMP-Net writes it: `[B, C, N]` throughout, Burn's norm and activations.
    fn reference(unit: &Unit, x: Tensor<3>, state: Tensor<3>) -> Tensor<3> {
        let [wz, wr, wh] = unit.gates.as_ref().expect("a unit of step ≥ 2");
        let gate = |g: &Gate, t: Tensor<3>| g.bn.forward(g.conv.forward(t));
        let xs = Tensor::cat(vec![x.clone(), state.clone()], 1);
        let z = sigmoid(gate(wz, xs.clone()));
        let r = sigmoid(gate(wr, xs));
        let h = relu(gate(wh, Tensor::cat(vec![x.clone(), r * state], 1)));
        (z.clone().neg() + 1.0) * x + z * h
    }

    /// In training (the host steps) and in evaluation (the folded layers, after the training
    /// pass moved the running statistics): the output, the gradients of both inputs and of every
    /// gate's weight, γ and β equal the `[B, C, N]` formulation with Burn's ops and tape; each
    /// gate's bias gradient is zero up to rounding on both (batch norm follows the gate).
    #[test]
    fn rows_equal_pmp_nets_layout_in_training_and_evaluation() {
        let ad = Device::flex().autodiff();
        // Seeded: on unseeded inputs a CI run once compared the gates' bias gradients, which
        // are rounding residue, to each other and failed (1.13e-5 against 1e-5).
        ad.seed(0x0417);
        let (b, c, n) = (2, 16, 300);
        let unit = Unit::new(2, c, &ad);
        let twin = unit.clone();
        let x = Tensor::<3>::random([b, c, n], Distribution::Normal(0.0, 1.0), &ad).require_grad();
        let s = Tensor::<3>::random([b, c, n], Distribution::Normal(0.0, 1.0), &ad).require_grad();
        let before = crate::linear_bn::steps_on_this_thread();
        let got = unit.forward(x.clone(), s.clone());
        assert_eq!(crate::linear_bn::steps_on_this_thread() - before, 3, "the three gates' host steps");
        let want = reference(&twin, x.clone(), s.clone());
        assert_close(&values(got.clone()), &values(want.clone()), "output");
        let r = Tensor::<3>::random([b, c, n], Distribution::Uniform(-1.0, 1.0), &ad);
        let (gg, gw) = ((got * r.clone()).sum().backward(), (want * r).sum().backward());
        assert_close(&values(x.grad(&gg).unwrap()), &values(x.grad(&gw).unwrap()), "dx");
        assert_close(&values(s.grad(&gg).unwrap()), &values(s.grad(&gw).unwrap()), "d state");
        let (ours, theirs) = (unit.gates.as_ref().unwrap(), twin.gates.as_ref().unwrap());
        for (k, (o, t)) in ours.iter().zip(theirs).enumerate() {
            let w = |g: &Gate, grads| values(g.conv.weight.grad(grads).unwrap());
            assert_close_scaled(&w(o, &gg), &w(t, &gw), &format!("gate {k}: dW"));
            let bias = |g: &Gate, grads| values(g.conv.bias.as_ref().unwrap().grad(grads).unwrap());
            assert_bias_gradient_vanishes(&bias(o, &gg), &bias(t, &gw), b * n, &format!("gate {k}: db"));
            assert_close_scaled(&values(o.bn.gamma.grad(&gg).unwrap()), &values(t.bn.gamma.grad(&gw).unwrap()), "dγ");
            assert_close_scaled(&values(o.bn.beta.grad(&gg).unwrap()), &values(t.bn.beta.grad(&gw).unwrap()), "dβ");
            let stats = |g: &Gate| [values(g.bn.running_mean.value()), values(g.bn.running_var.value())];
            let ([om, ov], [tm, tv]) = (stats(o), stats(t));
            assert_close(&om, &tm, &format!("gate {k}: running mean"));
            assert_close(&ov, &tv, &format!("gate {k}: running variance"));
        }
        let flex = Device::flex();
        let (unit, twin) = (unit.valid(), twin.valid());
        let x = Tensor::<3>::random([b, c, n], Distribution::Normal(0.0, 1.0), &flex);
        let s = Tensor::<3>::random([b, c, n], Distribution::Normal(0.0, 1.0), &flex);
        let (got, want) = (unit.forward(x.clone(), s.clone()), reference(&twin, x, s));
        assert_close(&values(got), &values(want), "evaluation output");
    }
}
