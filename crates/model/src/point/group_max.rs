//! The set abstractions' pooling, PointNet++'s max over each centre's neighbours, with the
//! (centre, neighbour) pairs as rows: `[G·K, C] → [G, C]`. Trained on flex it is a custom
//! autodiff step whose forward is `kernels::group_max::forward` and whose backward its adjoint,
//! keeping only the row each maximum came from; in evaluation on flex the same forward;
//! elsewhere Burn's `max_dim`. On Burn's tape the pooling is a `max_dim` with indices and,
//! backward, a scatter into a zeroed tensor of the input's shape (docs/performance.md,
//! "PMP-Net's recurrent units as rows, and the set abstractions' pooling"; "PMP-Net's
//! evaluation on the host"). Equal to the tape (tested).

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::{BalancedCheckpointing, CheckpointStrategy, NoCheckpointing};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops};
use burn::backend::{Autodiff, Backend, DispatchKindConversion, DispatchTensor, Flex};
use burn::tensor::Tensor;

use crate::ops::{Policy, finish_step, host_path, primitive, step_input, tensor, values, with_values};

/// `rows: [G·K, C]`, each group's `K` rows consecutive → the maximum of each group per column,
/// `[G, C]`.
pub fn group_max(rows: Tensor<2>, k: usize) -> Tensor<2> {
    let [m, c] = rows.dims();
    assert!(k > 0 && m.is_multiple_of(k), "group_max: {m} rows are not groups of {k}");
    if rows.is_autodiff()
        && let Some(y) = run::<Flex, NoCheckpointing>(&rows, k).or_else(|| run::<Flex, BalancedCheckpointing>(&rows, k))
    {
        return y;
    }
    if host_path(Policy::Host, &[&rows], &[]) {
        let (max, _) = with_values(&rows, |x| kernels::group_max::forward(x, m / k, k, c));
        return tensor(max, [m / k, c], &rows.device());
    }
    rows.reshape([m / k, k, c]).max_dim(1).reshape([m / k, c])
}

/// The step's backward pass.
#[derive(Debug)]
struct GroupMaxStep;

/// Each maximum's row within its group, and the groups' shape.
#[derive(Clone, Debug)]
struct State {
    arg: Vec<u32>,
    groups: usize,
    k: usize,
    c: usize,
}

impl<B> Backward<B, 1> for GroupMaxStep
where
    B: Backend,
    DispatchTensor: DispatchKindConversion<B>,
{
    type State = State;

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let grad = grads.consume::<B>(&ops.node); // [G, C]
        let Some(parent) = &ops.parents[0] else { return };
        let State { arg, groups, k, c } = &ops.state;
        let grad = Tensor::<2>::from_primitive::<B>(grad);
        let device = grad.device();
        let dx = kernels::group_max::backward(&values(grad), arg, *groups, *k, *c);
        grads.register::<B>(parent.id, primitive::<B, 2>(dx, [groups * k, *c], &device));
    }
}

fn run<B, C>(rows: &Tensor<2>, k: usize) -> Option<Tensor<2>>
where
    B: Backend,
    C: CheckpointStrategy,
    DispatchTensor: DispatchKindConversion<B> + DispatchKindConversion<Autodiff<B, C>>,
{
    let (tracked, inner) = step_input::<B, C, 2>(rows)?;
    let [m, c] = inner.dims();
    let groups = m / k;
    let device = inner.device();
    let (max, arg) = with_values(&inner, |x| kernels::group_max::forward(x, groups, k, c));
    let y = primitive::<B, 2>(max, [groups, c], &device);
    Some(finish_step(GroupMaxStep, [&tracked], State { arg, groups, k, c }, y))
}

#[cfg(test)]
mod tests {
    use burn::tensor::{Device, Distribution};
    use kernels::testing::assert_close;

    use super::*;

    /// Output and input gradient equal Burn's `max_dim` and tape, with and without gradient
    /// checkpointing, at the set abstractions' shapes (SA1 at the benchmark's size, SA3's one
    /// group of all points) and a small odd one; without autodiff it is Burn's `max_dim`.
    #[test]
    fn the_step_equals_burns_tape() {
        for device in [Device::flex().autodiff(), Device::flex().autodiff().gradient_checkpointing()] {
            device.seed(0xBC26); // the same draws in every run
            for (groups, k, c) in [(4 * 512, 32, 32), (4, 128, 64), (5, 3, 7)] {
                let x = Tensor::<2>::random([groups * k, c], Distribution::Uniform(-1.0, 1.0), &device).require_grad();
                let what = format!("[{groups}·{k}, {c}]");
                // Something before the step, so its input is a node of the graph.
                let got = group_max(x.clone() * 1.5, k);
                let want = (x.clone() * 1.5).reshape([groups, k, c]).max_dim(1).reshape([groups, c]);
                assert_close(&values(got.clone()), &values(want.clone()), &format!("{what} forward"));
                let r = Tensor::<2>::random([groups, c], Distribution::Uniform(-1.0, 1.0), &device);
                let gh = x.grad(&(got * r.clone()).sum().backward()).expect("a gradient");
                let gr = x.grad(&(want * r).sum().backward()).expect("a gradient");
                assert_close(&values(gh), &values(gr), &format!("{what} input gradient"));
            }
        }
        // Without autodiff: the host kernel on flex, Burn's `max_dim` on ndarray, the same values.
        #[allow(deprecated)] // ndarray is a backend our users name
        let devices = [Device::flex(), Device::ndarray()];
        for device in devices {
            for (groups, k, c) in [(512, 32, 32), (2, 3, 2)] {
                let plain = Tensor::<2>::random([groups * k, c], Distribution::Uniform(-1.0, 1.0), &device);
                let want = plain.clone().reshape([groups, k, c]).max_dim(1).reshape([groups, c]);
                assert_eq!(
                    values(group_max(plain, k)),
                    values(want),
                    "{device:?}, [{groups}·{k}, {c}]: Burn's max_dim"
                );
            }
        }
    }
}
