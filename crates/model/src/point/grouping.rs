//! A set abstraction's (centre, neighbour) rows `[x_j − x_c, f_j]`, `[B·S·K, 3 + C]`: in
//! training on flex one custom autodiff step whose forward is `kernels::grouping::forward` and
//! whose backward its adjoint, and in evaluation on flex the same forward; elsewhere Burn's ops
//! (two `select`s, a subtraction and a concatenation, whose backward passes scatter each gather
//! back and split the concatenation).
//! docs/performance.md, "The set abstractions' grouping as one step". Equal to the tape to
//! rounding (tested).

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::{BalancedCheckpointing, CheckpointStrategy, NoCheckpointing};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops};
use burn::backend::{Autodiff, Backend, DispatchKindConversion, DispatchTensor, Flex};
use burn::tensor::Tensor;
use kernels::grouping::Groups;

use crate::host::{gather_rows, global_index};
use crate::ops::{Policy, finish_step, host_path, primitive, step_input, tensor, values, with_values};

/// `xyz: [B, N, 3]`, `features: [B, C, N]`, per cloud its `S` centres and `S·K` neighbours (local
/// indices) → the rows `[B·S·K, 3 + C]`, neighbour `j` of centre `i` of cloud `b` at row
/// `(b·S + i)·K + j`, and the centres' positions `[B, S, 3]`.
pub fn group(
    xyz: Tensor<3>,
    features: Tensor<3>,
    centres: &[Vec<u32>],
    neighbours: &[Vec<u32>],
    k: usize,
) -> (Tensor<2>, Tensor<3>) {
    let [b, n, _] = xyz.dims();
    let c = features.dims()[1];
    let s = centres.first().map_or(0, Vec::len);
    let device = xyz.device();
    let new_xyz = gather_rows(xyz.clone(), global_index(centres, n, &device)).reshape([b, s, 3]);
    let g = Groups { clouds: b, n, s, k, c };
    let xyz_rows = xyz.reshape([b * n, 3]);
    let feat_rows = features.swap_dims(1, 2).reshape([b * n, c]); // [B·N, C]
    if (xyz_rows.is_autodiff() || feat_rows.is_autodiff())
        && let Some(rows) = run::<Flex, NoCheckpointing>(&xyz_rows, &feat_rows, centres, neighbours, g)
            .or_else(|| run::<Flex, BalancedCheckpointing>(&xyz_rows, &feat_rows, centres, neighbours, g))
    {
        return (rows, new_xyz);
    }
    if host_path(Policy::Host, &[&xyz_rows, &feat_rows], &[]) {
        // Evaluation on flex: the step's forward.
        let rows = with_values(&xyz_rows, |x| {
            with_values(&feat_rows, |f| kernels::grouping::forward(x, f, centres, neighbours, g))
        });
        return (tensor(rows, [b * s * k, g.width()], &device), new_xyz);
    }
    let idx = global_index(neighbours, n, &device);
    let grouped_xyz = xyz_rows.select(0, idx.clone()).reshape([b * s, k, 3]) - new_xyz.clone().reshape([b * s, 1, 3]);
    let grouped_feat = feat_rows.select(0, idx); // [B·S·K, C]
    (Tensor::cat(vec![grouped_xyz.reshape([b * s * k, 3]), grouped_feat], 1), new_xyz)
}

/// The step's backward pass.
#[derive(Debug)]
struct GroupingStep;

/// The indices and the groups' shape.
#[derive(Clone, Debug)]
struct State {
    centres: Vec<Vec<u32>>,
    neighbours: Vec<Vec<u32>>,
    groups: Groups,
}

impl<B> Backward<B, 2> for GroupingStep
where
    B: Backend,
    DispatchTensor: DispatchKindConversion<B>,
{
    type State = State;

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let grad = Tensor::<2>::from_primitive::<B>(grads.consume::<B>(&ops.node)); // [B·S·K, 3 + C]
        let device = grad.device();
        let State { centres, neighbours, groups: g } = &ops.state;
        let (dxyz, dfeat) = kernels::grouping::backward(&values(grad), centres, neighbours, *g);
        if let Some(p) = &ops.parents[0] {
            grads.register::<B>(p.id, primitive::<B, 2>(dxyz, [g.clouds * g.n, 3], &device));
        }
        if let Some(p) = &ops.parents[1] {
            grads.register::<B>(p.id, primitive::<B, 2>(dfeat, [g.clouds * g.n, g.c], &device));
        }
    }
}

fn run<B, C>(
    xyz: &Tensor<2>,
    feat: &Tensor<2>,
    centres: &[Vec<u32>],
    neighbours: &[Vec<u32>],
    g: Groups,
) -> Option<Tensor<2>>
where
    B: Backend,
    C: CheckpointStrategy,
    DispatchTensor: DispatchKindConversion<B> + DispatchKindConversion<Autodiff<B, C>>,
{
    let ((px, xi), (pf, fi)) = (step_input::<B, C, 2>(xyz)?, step_input::<B, C, 2>(feat)?);
    let device = xi.device();
    let rows = with_values(&xi, |x| with_values(&fi, |f| kernels::grouping::forward(x, f, centres, neighbours, g)));
    let rows = primitive::<B, 2>(rows, [g.clouds * g.s * g.k, g.width()], &device);
    let state = State { centres: centres.to_vec(), neighbours: neighbours.to_vec(), groups: g };
    Some(finish_step(GroupingStep, [&px, &pf], state, rows))
}

#[cfg(test)]
mod tests {
    use burn::tensor::{Device, Distribution};
    use kernels::testing::assert_close;

    use super::*;

    /// Output and both inputs' gradients equal Burn's ops and tape, with and without gradient
    /// checkpointing, the features channels-first as PMP-Net holds them (a swapped view), with
    /// repeated neighbours; and the same rows without autodiff on flex (the host) and ndarray.
    #[test]
    fn the_step_equals_burns_tape() {
        let (b, n, s, k, c) = (2, 40, 6, 5, 7);
        let centres: Vec<Vec<u32>> = (0..b).map(|q| (0..s).map(|i| ((i * 7 + q * 3) % n) as u32).collect()).collect();
        let neighbours: Vec<Vec<u32>> =
            (0..b).map(|q| (0..s * k).map(|i| ((i * 11 + q) % n / 2 * 2) as u32).collect()).collect();
        for device in [Device::flex().autodiff(), Device::flex().autodiff().gradient_checkpointing()] {
            let xyz = Tensor::<3>::random([b, n, 3], Distribution::Uniform(-1.0, 1.0), &device).require_grad();
            let feat = Tensor::<3>::random([b, n, c], Distribution::Uniform(-1.0, 1.0), &device).require_grad();
            let features = || feat.clone().swap_dims(1, 2); // [B, C, N], as a swapped view
            let (got, got_xyz) = group(xyz.clone() * 1.0, features(), &centres, &neighbours, k);
            // The same rows from Burn's ops.
            let idx = global_index(&neighbours, n, &device);
            let want_xyz = gather_rows(xyz.clone(), global_index(&centres, n, &device)).reshape([b, s, 3]);
            let rel =
                gather_rows(xyz.clone(), idx.clone()).reshape([b * s, k, 3]) - want_xyz.clone().reshape([b * s, 1, 3]);
            let want = Tensor::cat(vec![rel.reshape([b * s * k, 3]), gather_rows(feat.clone(), idx)], 1);
            assert_close(&values(got.clone()), &values(want.clone()), "rows");
            assert_close(&values(got_xyz.clone()), &values(want_xyz.clone()), "centres");
            let r = Tensor::<2>::random(got.dims(), Distribution::Uniform(-1.0, 1.0), &device);
            let rc = Tensor::<3>::random([b, s, 3], Distribution::Uniform(-1.0, 1.0), &device);
            let gg = ((got * r.clone()).sum() + (got_xyz * rc.clone()).sum()).backward();
            let gw = ((want * r).sum() + (want_xyz * rc).sum()).backward();
            assert_close(&values(xyz.grad(&gg).unwrap()), &values(xyz.grad(&gw).unwrap()), "d xyz");
            assert_close(&values(feat.grad(&gg).unwrap()), &values(feat.grad(&gw).unwrap()), "d features");
        }
        // Without autodiff: the host kernel on flex, Burn's ops on ndarray, the rows above's.
        #[allow(deprecated)] // ndarray is a backend our users name
        let devices = [Device::flex(), Device::ndarray()];
        for device in devices {
            device.seed(0x5CB3); // the same draws in every run
            let xyz = Tensor::<3>::random([b, n, 3], Distribution::Uniform(-1.0, 1.0), &device);
            let feat = Tensor::<3>::random([b, n, c], Distribution::Uniform(-1.0, 1.0), &device);
            let (rows, centres_xyz) = group(xyz.clone(), feat.clone().swap_dims(1, 2), &centres, &neighbours, k);
            let idx = global_index(&neighbours, n, &device);
            let want_xyz = gather_rows(xyz.clone(), global_index(&centres, n, &device)).reshape([b, s, 3]);
            let rel = gather_rows(xyz, idx.clone()).reshape([b * s, k, 3]) - want_xyz.clone().reshape([b * s, 1, 3]);
            let want = Tensor::cat(vec![rel.reshape([b * s * k, 3]), gather_rows(feat, idx)], 1);
            assert_close(&values(rows), &values(want), &format!("{device:?}: rows without autodiff"));
            assert_close(&values(centres_xyz), &values(want_xyz), &format!("{device:?}: centres without autodiff"));
        }
    }
}
