//! A feature propagation's interpolation as rows, `[B·N, C]`: each dense point's feature the
//! inverse-distance-weighted sum of its three nearest sparse points' (PointNet++'s
//! `three_interpolate`). In training on flex one custom autodiff step whose forward is
//! `kernels::interpolation::forward` and whose backward its adjoint, and in evaluation on flex
//! the same forward; elsewhere Burn's ops (a transposed copy, a `select`, a product and a sum,
//! whose backward scatters the gather back).
//! docs/performance.md, "The feature propagations' interpolation as one step". Equal to the tape
//! to rounding (tested).

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::{BalancedCheckpointing, CheckpointStrategy, NoCheckpointing};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops};
use burn::backend::{Autodiff, Backend, DispatchKindConversion, DispatchTensor, Flex};
use burn::tensor::{Tensor, TensorData};
use kernels::interpolation::Taps;

use crate::host::global_index;
use crate::ops::{Policy, finish_step, host_path, primitive, step_input, tensor, values, with_values};

/// `sparse: [B, C, S]`, per cloud the `3·N` indices of each dense point's three nearest (local)
/// and the weights `[B·N·3]` (constants) → the dense points' features as rows `[B·N, C]`.
pub fn interpolate(sparse: Tensor<3>, idx: &[Vec<u32>], weights: Vec<f32>) -> Tensor<2> {
    let [b, c, s] = sparse.dims();
    let n = weights.len() / (3 * b.max(1));
    let rows = sparse.swap_dims(1, 2).reshape([b * s, c]); // [B·S, C]
    let t = Taps { clouds: b, n, s, c };
    if rows.is_autodiff()
        && let Some(y) = run::<Flex, NoCheckpointing>(&rows, idx, &weights, t)
            .or_else(|| run::<Flex, BalancedCheckpointing>(&rows, idx, &weights, t))
    {
        return y;
    }
    let device = rows.device();
    if host_path(Policy::Host, &[&rows], &[]) {
        // Evaluation on flex: the step's forward.
        let y = with_values(&rows, |x| kernels::interpolation::forward(x, idx, &weights, t));
        return tensor(y, [b * n, c], &device);
    }
    let w = Tensor::<3>::from_data(TensorData::new(weights, [b, n, 3]), &device).reshape([b, n, 3, 1]);
    let picked = rows.select(0, global_index(idx, s, &device)).reshape([b, n, 3, c]);
    (picked * w).sum_dim(2).reshape([b * n, c])
}

/// The step's backward pass.
#[derive(Debug)]
struct InterpolationStep;

/// The indices, the weights and the shape.
#[derive(Clone, Debug)]
struct State {
    idx: Vec<Vec<u32>>,
    weights: Vec<f32>,
    taps: Taps,
}

impl<B> Backward<B, 1> for InterpolationStep
where
    B: Backend,
    DispatchTensor: DispatchKindConversion<B>,
{
    type State = State;

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let grad = Tensor::<2>::from_primitive::<B>(grads.consume::<B>(&ops.node)); // [B·N, C]
        let Some(parent) = &ops.parents[0] else { return };
        let device = grad.device();
        let State { idx, weights, taps: t } = &ops.state;
        let ds = kernels::interpolation::backward(&values(grad), idx, weights, *t);
        grads.register::<B>(parent.id, primitive::<B, 2>(ds, [t.clouds * t.s, t.c], &device));
    }
}

fn run<B, C>(rows: &Tensor<2>, idx: &[Vec<u32>], weights: &[f32], t: Taps) -> Option<Tensor<2>>
where
    B: Backend,
    C: CheckpointStrategy,
    DispatchTensor: DispatchKindConversion<B> + DispatchKindConversion<Autodiff<B, C>>,
{
    let (tracked, inner) = step_input::<B, C, 2>(rows)?;
    let device = inner.device();
    let y = with_values(&inner, |x| kernels::interpolation::forward(x, idx, weights, t));
    let y = primitive::<B, 2>(y, [t.clouds * t.n, t.c], &device);
    let state = State { idx: idx.to_vec(), weights: weights.to_vec(), taps: t };
    Some(finish_step(InterpolationStep, [&tracked], state, y))
}

#[cfg(test)]
mod tests {
    use burn::tensor::{Device, Distribution};
    use kernels::testing::assert_close;

    use super::*;
    use crate::host::gather_rows;

    /// Output and the sparse features' gradient equal Burn's ops and tape, with and without
    /// gradient checkpointing, the features channels-first as PMP-Net holds them; without
    /// autodiff the same values on flex (the host) and ndarray.
    #[test]
    fn the_step_equals_burns_tape() {
        let (b, c, s, n) = (2, 6, 9, 20);
        let idx: Vec<Vec<u32>> = (0..b).map(|q| (0..3 * n).map(|i| ((i * 7 + q) % s) as u32).collect()).collect();
        let weights: Vec<f32> = (0..b * n * 3).map(|i| 0.1 + (i % 5) as f32 * 0.2).collect();
        let reference = |sparse: Tensor<3>| {
            let device = sparse.device();
            let w = Tensor::<3>::from_data(TensorData::new(weights.clone(), [b, n, 3]), &device).reshape([b, n, 3, 1]);
            let picked = gather_rows(sparse.swap_dims(1, 2), global_index(&idx, s, &device)).reshape([b, n, 3, c]);
            (picked * w).sum_dim(2).reshape([b * n, c])
        };
        for device in [Device::flex().autodiff(), Device::flex().autodiff().gradient_checkpointing()] {
            let sparse = Tensor::<3>::random([b, c, s], Distribution::Uniform(-1.0, 1.0), &device).require_grad();
            let got = interpolate(sparse.clone() * 1.0, &idx, weights.clone());
            let want = reference(sparse.clone() * 1.0);
            assert_close(&values(got.clone()), &values(want.clone()), "rows");
            let r = Tensor::<2>::random([b * n, c], Distribution::Uniform(-1.0, 1.0), &device);
            let (gg, gw) = ((got * r.clone()).sum().backward(), (want * r).sum().backward());
            assert_close(&values(sparse.grad(&gg).unwrap()), &values(sparse.grad(&gw).unwrap()), "d sparse");
        }
        // Without autodiff: the host kernel on flex, Burn's ops on ndarray.
        #[allow(deprecated)] // ndarray is a backend our users name
        let devices = [Device::flex(), Device::ndarray()];
        for device in devices {
            device.seed(0x5CB3); // the same draws in every run
            let sparse = Tensor::<3>::random([b, c, s], Distribution::Uniform(-1.0, 1.0), &device);
            assert_close(
                &values(interpolate(sparse.clone(), &idx, weights.clone())),
                &values(reference(sparse)),
                &format!("{device:?}: without autodiff"),
            );
        }
    }
}
