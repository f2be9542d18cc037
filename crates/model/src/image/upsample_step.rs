//! The bilinear up-sampling ([`super::resample::upsample`]) trained on flex: a custom autodiff
//! step whose forward is `kernels::resample::upsample` and whose backward is its adjoint,
//! `kernels::resample::upsample_adjoint`. It keeps no tensor for the backward pass, only the
//! shape.
//!
//! Why: on Burn's tape the up-sampling is two `select`s and four element-wise ops per axis, and
//! the backward of a `select` along the last axis scatters one element at a time on one core
//! (`select_add`, 7.7% of the Baseline's training step at the benchmark's size;
//! docs/performance.md, "The Baseline's training step on the host"). Equal to the tape to
//! rounding (tested).

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::{BalancedCheckpointing, CheckpointStrategy, NoCheckpointing};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops};
use burn::backend::{Autodiff, Backend, DispatchKindConversion, DispatchTensor, Flex};
use burn::tensor::Tensor;

use crate::ops::{finish_step, primitive, step_input, values};

/// The step's backward pass.
#[derive(Debug)]
struct UpsampleStep;

/// The input's shape `[B, C, h, w]` and the factor.
#[derive(Clone, Debug)]
struct State {
    shape: [usize; 4],
    factor: usize,
}

impl<B> Backward<B, 1> for UpsampleStep
where
    B: Backend,
    DispatchTensor: DispatchKindConversion<B>,
{
    type State = State;

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let grad = grads.consume::<B>(&ops.node); // [B, C, f·h, f·w]
        let Some(parent) = &ops.parents[0] else { return };
        let ([b, c, h, w], f) = (ops.state.shape, ops.state.factor);
        let grad = Tensor::<4>::from_primitive::<B>(grad);
        let device = grad.device();
        let dx = kernels::resample::upsample_adjoint(&values(grad), b * c, h, w, f);
        grads.register::<B>(parent.id, primitive::<B, 4>(dx, [b, c, h, w], &device));
    }
}

/// `x: [B, C, h, w]` (tracked, on flex with autodiff) → `[B, C, f·h, f·w]` through the step;
/// `None` where it does not apply (another backend, `x` not tracked).
pub fn upsample(x: &Tensor<4>, factor: usize) -> Option<Tensor<4>> {
    if !x.is_autodiff() {
        return None;
    }
    run::<Flex, NoCheckpointing>(x, factor).or_else(|| run::<Flex, BalancedCheckpointing>(x, factor))
}

fn run<B, C>(x: &Tensor<4>, factor: usize) -> Option<Tensor<4>>
where
    B: Backend,
    C: CheckpointStrategy,
    DispatchTensor: DispatchKindConversion<B> + DispatchKindConversion<Autodiff<B, C>>,
{
    let (tracked, inner) = step_input::<B, C, 4>(x)?;
    let shape @ [b, c, h, w] = inner.dims();
    let device = inner.device();
    let y = kernels::resample::upsample(&values(inner), b * c, h, w, factor);
    let y = primitive::<B, 4>(y, [b, c, h * factor, w * factor], &device);
    Some(finish_step(UpsampleStep, [&tracked], State { shape, factor }, y))
}

#[cfg(test)]
mod tests {
    use burn::tensor::{Device, Distribution};
    use kernels::testing::assert_close;

    use super::super::resample;
    use super::*;
    use crate::ops::Policy;

    /// Output and input gradient equal Burn's tape through the `select` form, with and without
    /// gradient checkpointing, at MSG-CHN's shapes (×2 and ×4, the benchmark's batch), and the
    /// step is the one that ran.
    #[test]
    fn the_step_equals_burns_tape() {
        for device in [Device::flex().autodiff(), Device::flex().autodiff().gradient_checkpointing()] {
            device.seed(0x3392); // the same draws in every run
            for (shape, f) in [([4, 16, 16, 24], 2), ([4, 1, 8, 12], 4), ([2, 3, 1, 5], 2)] {
                let x = Tensor::<4>::random(shape, Distribution::Uniform(-1.0, 1.0), &device).require_grad();
                // Something after the step, so its gradient is not all ones.
                let host = resample::upsample(x.clone() * 1.5, f, Policy::Host);
                let reference = resample::upsample(x.clone() * 1.5, f, Policy::Reference);
                assert!(upsample(&(x.clone() * 1.0), f).is_some(), "{shape:?}: the step applies");
                assert_close(&values(host.clone()), &values(reference.clone()), &format!("{shape:?} forward"));
                let r = Tensor::<4>::random(host.dims(), Distribution::Uniform(-1.0, 1.0), &device);
                let gh = x.grad(&(host * r.clone()).sum().backward()).expect("a gradient");
                let gr = x.grad(&(reference * r).sum().backward()).expect("a gradient");
                assert_close(&values(gh), &values(gr), &format!("{shape:?} input gradient"));
            }
        }
        let plain = Tensor::<4>::zeros([1, 1, 2, 2], &Device::flex());
        assert!(upsample(&plain, 2).is_none(), "an untracked input keeps the other paths");
    }
}
