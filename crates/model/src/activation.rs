//! The logistic function, `tanh` and linear attention's `φ` in training on flex: a custom
//! autodiff step whose forward is `kernels::activation` (both cores, vector lanes) and whose
//! backward takes the gradient from the saved output, where Burn's `sigmoid`, `tanh` and `exp`
//! run on one core with libm and evaluate the function again in their backward pass
//! (docs/performance.md, "Element-wise functions on one core"). Elsewhere, and under
//! [`Policy::Reference`], Burn's. Equal to Burn's tape to rounding (tested).

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::{BalancedCheckpointing, CheckpointStrategy, NoCheckpointing};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Backend, DispatchKindConversion, DispatchTensor, Flex};
use burn::tensor::Tensor;
use kernels::activation::Function;

use crate::ops::{Policy, finish_step, primitive, step_input, values, with_values};

/// `σ(x) = 1 / (1 + e^−x)`, any shape.
pub fn sigmoid<const D: usize>(x: Tensor<D>, policy: Policy) -> Tensor<D> {
    host(Function::Logistic, &x, policy).unwrap_or_else(|| burn::tensor::activation::sigmoid(x))
}

/// `tanh x`, any shape.
pub fn tanh<const D: usize>(x: Tensor<D>, policy: Policy) -> Tensor<D> {
    host(Function::Tanh, &x, policy).unwrap_or_else(|| burn::tensor::activation::tanh(x))
}

/// `φ(x) = elu(x) + 1`, any shape; Burn's ops take it as `exp(min(x, 0)) + max(x, 0)`.
pub fn phi<const D: usize>(x: Tensor<D>, policy: Policy) -> Tensor<D> {
    host(Function::Phi, &x, policy)
        .unwrap_or_else(|| x.clone().clamp_max(0.0).exp() + burn::tensor::activation::relu(x))
}

/// The step where it applies (tracked on flex, [`Policy::Host`]).
fn host<const D: usize>(f: Function, x: &Tensor<D>, policy: Policy) -> Option<Tensor<D>> {
    if policy != Policy::Host || !x.is_autodiff() {
        return None;
    }
    run::<Flex, NoCheckpointing, D>(f, x).or_else(|| run::<Flex, BalancedCheckpointing, D>(f, x))
}

/// The step's backward pass.
#[derive(Debug)]
struct ActivationStep<const D: usize>;

/// The function and its output (the buffer the forward returned, shared).
#[derive(Clone, Debug)]
struct State<B: Backend> {
    f: Function,
    y: FloatTensor<B>,
}

impl<B, const D: usize> Backward<B, 1> for ActivationStep<D>
where
    B: Backend,
    DispatchTensor: DispatchKindConversion<B>,
{
    type State = State<B>;

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let grad = grads.consume::<B>(&ops.node);
        let Some(parent) = &ops.parents[0] else { return };
        let State { f, y } = &ops.state;
        let y = Tensor::<D>::from_primitive::<B>(y.clone());
        let (shape, device) = (y.dims(), y.device());
        let dx = with_values(&y, |y| f.backward(y, &values(Tensor::<D>::from_primitive::<B>(grad))));
        grads.register::<B>(parent.id, primitive::<B, D>(dx, shape, &device));
    }
}

/// The step on `Autodiff<B, C>`, or `None` when `x` is not of it.
fn run<B, C, const D: usize>(f: Function, x: &Tensor<D>) -> Option<Tensor<D>>
where
    B: Backend,
    C: CheckpointStrategy,
    DispatchTensor: DispatchKindConversion<B> + DispatchKindConversion<burn::backend::Autodiff<B, C>>,
{
    let (tracked, inner) = step_input::<B, C, D>(x)?;
    let (shape, device) = (inner.dims(), inner.device());
    let y = primitive::<B, D>(with_values(&inner, |x| f.forward(x)), shape, &device);
    Some(finish_step(ActivationStep::<D>, [&tracked], State { f, y: y.clone() }, y))
}

#[cfg(test)]
mod tests {
    use burn::tensor::{Device, Distribution};
    use kernels::testing::assert_close;

    use super::*;

    /// Output and input gradient against Burn's ops and tape, with and without gradient
    /// checkpointing, for both functions; the step is taken on autodiff and not without it.
    #[test]
    fn the_step_equals_burns_tape() {
        for device in [Device::flex().autodiff(), Device::flex().autodiff().gradient_checkpointing()] {
            device.seed(0xFD12); // the same draws in every run
            for f in [Function::Logistic, Function::Tanh, Function::Phi] {
                let ours = |x: Tensor<3>| match f {
                    Function::Logistic => sigmoid(x, Policy::Host),
                    Function::Tanh => tanh(x, Policy::Host),
                    Function::Phi => phi(x, Policy::Host),
                };
                let burns = |x: Tensor<3>| match f {
                    Function::Logistic => burn::tensor::activation::sigmoid(x),
                    Function::Tanh => burn::tensor::activation::tanh(x),
                    Function::Phi => phi(x, Policy::Reference),
                };
                let x = Tensor::<3>::random([3, 70, 129], Distribution::Normal(0.0, 4.0), &device).require_grad();
                // Something before the step, so its input is a node of the graph, and after it,
                // so the gradient reaching it is not all ones.
                let (got, want) = (ours(x.clone() * 1.5), burns(x.clone() * 1.5));
                assert_close(&values(got.clone()), &values(want.clone()), &format!("{f:?}: output"));
                let r = Tensor::<3>::random([3, 70, 129], Distribution::Uniform(-1.0, 1.0), &device);
                let gh = x.grad(&(got * r.clone()).sum().backward()).expect("a gradient");
                let gr = x.grad(&(want * r).sum().backward()).expect("a gradient");
                assert_close(&values(gh), &values(gr), &format!("{f:?}: input gradient"));
                assert!(host(f, &x, Policy::Host).is_some(), "{f:?}: the step on autodiff");
                assert!(host(f, &x.clone().inner(), Policy::Host).is_none(), "{f:?}: Burn's op without autodiff");
                assert!(host(f, &x, Policy::Reference).is_none(), "{f:?}: Burn's op under the reference policy");
            }
        }
    }
}
