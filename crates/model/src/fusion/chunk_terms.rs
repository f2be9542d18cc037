//! GCMF's chunk (ACA's gated aggregation, Eqs. (5)–(7), and the cross-attention's kernel) on
//! the host: the terms the kernel `kernels::chunk` starts from, computed from the layers with
//! Burn ops, and the way back (docs/design.md, "Fusion cost").
//!
//! The same function as [`crate::aca::aggregate_rows`] followed by the cross-attention's
//! [`AttentionLayer::attend`], term for term: the per-pixel and per-point terms come from
//! [`FirstLayerTerms`] and [`AcaGate::hidden_terms`] (Burn ops, once per chunk; see [`Terms`]);
//! what the kernel takes is the `[len, K, w]` part.
//!
//! - [`message`]: forward passes without autodiff (evaluation, and the forward of the
//!   recomputed step in training, `crate::recompute`); [`message_keeping`] also keeps the
//!   kernel's activations for the backward pass (the chunks within GCMF's memory budget).
//! - [`backward`]: a chunk's gradients inside the recomputed step's backward pass. The terms
//!   are computed again with Burn ops on the chunk's local graph; the kernel computes the
//!   message again, keeping its activations (`kernels::chunk::Chunk::forward`), unless the
//!   forward pass kept them, and takes the message's gradient back to the terms' from them
//!   (`kernels::chunk::Chunk::grads`); Burn's autodiff takes those on to the layers and inputs
//!   (through [`Terms::surrogate`]).
//!
//! Tested against the Burn-op chunk on flex, values and every gradient (`tests` below; the
//! whole stage against Burn's tape in `tests/full_model.rs`). Where [`ops::host_path`] (or, in
//! the backward pass, [`ops::host_backward`]) does not allow the host, the Burn-op chunk runs.

use std::ops::Range;

use burn::tensor::{Tensor, TensorData};
use kernels::chunk::{Activations, Chunk, Gate, Grads};

use super::attention_layer::AttentionLayer;
use crate::aca::position_encoding::FirstLayerTerms;
use crate::aca::{AcaGate, PixelNeighbours};
use crate::ops::{self, Policy, values};
use crate::recompute::Kept;
use crate::row_linear::forward_rows;

/// A layer's bias values, or zeros without one.
fn bias(b: Option<Tensor<1>>, c: usize) -> Vec<f32> {
    b.map(values).unwrap_or_else(|| vec![0.0; c])
}

/// The attention's message for the chunk of pixels `range`, or `None` where
/// [`ops::host_path`] does not allow the host: `inputs = [query, xp, points, projected]` with
/// `query: [len, C]` (the self-attended tokens), `xp: [len, 3]`, `points: [B·N, 3]`,
/// `projected: [B·N, C]` → `[len, C]`, what `attn.attend(query, aggregate_rows(..),
/// Policy::Reference)` gives.
pub(crate) fn message(
    gate: Option<&AcaGate>,
    attn: &AttentionLayer,
    inputs: [&Tensor<2>; 4],
    nbrs: &PixelNeighbours,
    range: Range<usize>,
    policy: Policy,
) -> Option<Tensor<2>> {
    let (len, device) = (range.len(), inputs[0].device());
    let (message, c) = on_host(gate, attn, inputs, nbrs, range, policy, |ch| (ch.message(), ch.c))?;
    Some(Tensor::from_data(TensorData::new(message, [len, c]), &device))
}

/// What [`message_keeping`] keeps of a chunk for [`backward`].
struct KeptChunk {
    message: Vec<f32>,
    activations: Activations,
}

/// [`message`], and the kernel's activations kept for the chunk's [`backward`] (the same
/// message, `kernels::chunk::Chunk::forward`).
pub(crate) fn message_keeping(
    gate: Option<&AcaGate>,
    attn: &AttentionLayer,
    inputs: [&Tensor<2>; 4],
    nbrs: &PixelNeighbours,
    range: Range<usize>,
    policy: Policy,
) -> Option<(Tensor<2>, Kept)> {
    let (len, device) = (range.len(), inputs[0].device());
    let ((message, activations), c) = on_host(gate, attn, inputs, nbrs, range, policy, |ch| (ch.forward(), ch.c))?;
    let out = Tensor::from_data(TensorData::new(message.clone(), [len, c]), &device);
    Some((out, Box::new(KeptChunk { message, activations })))
}

/// `run` on the chunk's host terms, or `None` where [`ops::host_path`] does not allow the host
/// (or an index is out of range).
fn on_host<T>(
    gate: Option<&AcaGate>,
    attn: &AttentionLayer,
    [query, xp, points, projected]: [&Tensor<2>; 4],
    nbrs: &PixelNeighbours,
    range: Range<usize>,
    policy: Policy,
    run: impl FnOnce(&Chunk) -> T,
) -> Option<T> {
    let layers: Vec<&dyn ops::Tracked> = match gate {
        Some(g) => vec![attn, g],
        None => vec![attn],
    };
    if !ops::host_path(policy, &[query, xp, points, projected], &layers) {
        return None;
    }
    let idx = checked_indices(nbrs, &range, projected.dims()[0])?;
    let terms = Terms::new(gate, attn, query, xp, points, projected);
    Some(run(&terms.host(&idx, nbrs.slots, attn.heads)))
}

/// The gradients of one chunk of the recomputed step (`crate::recompute::ChunkBackward`):
/// `rows = [query, xp]` and `whole = [points, projected]` are the chunk's leaves on its local
/// graph and `layers` its layers (autodiff), `grad_out: [len, C]` the gradient of the chunk's
/// output, the attention layer's `finish` of the message, `kept` what [`message_keeping`] kept
/// of this chunk in the forward pass, if it ran. Each surrogate loss handed to `backward` adds
/// its gradients to the chunk's. Returns `false` (nothing done) where [`ops::host_backward`]
/// does not allow the host.
#[allow(clippy::too_many_arguments)]
pub(crate) fn backward(
    gate: Option<&AcaGate>,
    attn: &AttentionLayer,
    rows: &[Tensor<2>],
    whole: &[Tensor<2>],
    nbrs: &PixelNeighbours,
    range: Range<usize>,
    grad_out: Tensor<2>,
    kept: Option<Kept>,
    backward: &mut dyn FnMut(Tensor<1>) -> burn::tensor::Gradients,
    policy: Policy,
) -> bool {
    let (query, xp, points, projected) = (&rows[0], &rows[1], &whole[0], &whole[1]);
    if !ops::host_backward(policy, query) {
        return false;
    }
    let Some(idx) = checked_indices(nbrs, &range, projected.dims()[0]) else {
        return false;
    };
    let (len, device) = (range.len(), query.device());
    let terms = Terms::new(gate, attn, query, xp, points, projected);
    let chunk = terms.host(&idx, nbrs.slots, attn.heads);
    let c = chunk.c;
    // The layer's tail on the chunk's local graph (its host step, `super::tail_step`), from the
    // message as a leaf.
    let (message, activations) = match kept.and_then(|k| k.downcast::<KeptChunk>().ok()) {
        Some(k) => (k.message, k.activations),
        None => chunk.forward(),
    };
    let message = Tensor::<2>::from_data(TensorData::new(message, [len, c]), &device).require_grad();
    let out = attn.finish(query.clone().reshape([len, 1, c]), message.clone().reshape([len, 1, c]), policy);
    let out = out.reshape([len, c]);
    let grads = backward((out * grad_out).sum());
    let Some(d_message) = message.grad(&grads) else {
        return true; // the output does not depend on the message: nothing more to add
    };
    let host = chunk.grads(&activations, &values(d_message));
    backward(terms.surrogate(&host));
    true
}

/// The chunk's neighbour indices, checked against the `n` points (`None` if one is out of
/// range: an invariant broken; the Burn-op path's `select` then reports it).
fn checked_indices(nbrs: &PixelNeighbours, range: &Range<usize>, n: usize) -> Option<Vec<usize>> {
    let k = nbrs.slots;
    nbrs.indices[range.start * k..range.end * k].iter().map(|&j| usize::try_from(j).ok().filter(|&j| j < n)).collect()
}

/// The chunk's inputs as Burn tensors, computed from the layers with Burn ops: under autodiff
/// they carry the gradients on to the layers and the chunk's inputs.
struct Terms {
    gate: Option<GateTerms>,
    /// `[P, C]`: the projected point features `F`.
    features: Tensor<2>,
    /// `[len, C]`: `x·W_q` (+ bias), before the feature map.
    query: Tensor<2>,
    /// `[C, 2C]`: `[W_k | W_v]`.
    kv_w: Tensor<2>,
    /// `[2C]`, where the layers have biases.
    kv_b: Option<Tensor<1>>,
}

/// ACA's gate: its terms ([`FirstLayerTerms`], [`AcaGate::hidden_terms`]) and its last layer.
struct GateTerms {
    /// `[len, C]`: `pe1`'s `X_p` term and bias.
    per_pixel: Tensor<2>,
    /// `[P, C]`: `pe1`'s `X_pk` term.
    pe_point: Tensor<2>,
    /// `[C]`: `pe1`'s weight of `‖X_p − X_pk‖`.
    dist: Tensor<1>,
    /// `[len, 3]` and `[P, 3]`: `X_p` and the cloud.
    xp: Tensor<2>,
    points: Tensor<2>,
    /// `[C, C]`: `W_pe2·W_b`.
    folded: Tensor<2>,
    /// `[P, C]`: `gate1`'s `F_pk` term and biases.
    gate_point: Tensor<2>,
    /// `[C, C]` and `[C]`.
    gate2_w: Tensor<2>,
    gate2_b: Option<Tensor<1>>,
}

impl Terms {
    fn new(
        gate: Option<&AcaGate>,
        attn: &AttentionLayer,
        query: &Tensor<2>,
        xp: &Tensor<2>,
        points: &Tensor<2>,
        projected: &Tensor<2>,
    ) -> Self {
        let gate = gate.map(|g| {
            let pe = FirstLayerTerms::new(&g.pe1, xp.clone(), points);
            let (gate_point, folded) = g.hidden_terms(projected);
            GateTerms {
                per_pixel: pe.per_pixel,
                pe_point: pe.per_point,
                dist: pe.dist,
                xp: xp.clone(),
                points: points.clone(),
                folded,
                gate_point,
                gate2_w: g.gate2.weight.val(),
                gate2_b: g.gate2.bias.as_ref().map(|b| b.val()),
            }
        });
        let kv_b = match (&attn.k.bias, &attn.v.bias) {
            (None, None) => None,
            (kb, vb) => {
                let c = attn.k.weight.dims()[1];
                let b = |p: &Option<burn::module::Param<Tensor<1>>>| {
                    p.as_ref().map(|b| b.val()).unwrap_or_else(|| Tensor::zeros([c], &query.device()))
                };
                Some(Tensor::cat(vec![b(kb), b(vb)], 0))
            }
        };
        Terms {
            gate,
            features: projected.clone(),
            query: forward_rows(&attn.q, query.clone()),
            kv_w: Tensor::cat(vec![attn.k.weight.val(), attn.v.weight.val()], 1),
            kv_b,
        }
    }

    /// Host copies of the terms.
    fn host<'a>(&self, idx: &'a [usize], k: usize, heads: usize) -> Chunk<'a> {
        let [_, c] = self.features.dims();
        Chunk {
            idx,
            k,
            c,
            heads,
            features: values(self.features.clone()),
            gate: self.gate.as_ref().map(|g| Gate {
                per_pixel: values(g.per_pixel.clone()),
                pe_point: values(g.pe_point.clone()),
                dist: values(g.dist.clone()),
                xp: values(g.xp.clone()),
                points: values(g.points.clone()),
                folded: values(g.folded.clone()),
                gate_point: values(g.gate_point.clone()),
                gate2_w: values(g.gate2_w.clone()),
                gate2_b: bias(g.gate2_b.clone(), c),
            }),
            query: values(self.query.clone()),
            kv_w: values(self.kv_w.clone()),
            kv_b: bias(self.kv_b.clone(), 2 * c),
        }
    }

    /// `Σ_t Σ(t ⊙ ∂L/∂t)` over the terms `t`, with the host's gradients as constants: taken
    /// backward on the chunk's graph it gives every layer and input the gradient the chain rule
    /// passes on through the terms.
    fn surrogate(&self, g: &Grads) -> Tensor<1> {
        let device = self.features.device();
        let dot2 = |t: &Tensor<2>, v: &[f32]| {
            let grad = Tensor::<2>::from_data(TensorData::new(v.to_vec(), t.dims()), &device);
            (t.clone() * grad).sum()
        };
        let dot1 = |t: &Tensor<1>, v: &[f32]| {
            let grad = Tensor::<1>::from_data(TensorData::new(v.to_vec(), t.dims()), &device);
            (t.clone() * grad).sum()
        };
        let mut parts = vec![dot2(&self.features, &g.features), dot2(&self.query, &g.query), dot2(&self.kv_w, &g.kv_w)];
        if let Some(b) = &self.kv_b {
            parts.push(dot1(b, &g.kv_b));
        }
        if let (Some(t), Some(g)) = (&self.gate, &g.gate) {
            parts.extend([
                dot2(&t.per_pixel, &g.per_pixel),
                dot2(&t.pe_point, &g.pe_point),
                dot1(&t.dist, &g.dist),
                dot2(&t.xp, &g.xp),
                dot2(&t.points, &g.points),
                dot2(&t.folded, &g.folded),
                dot2(&t.gate_point, &g.gate_point),
                dot2(&t.gate2_w, &g.gate2_w),
            ]);
            if let Some(b) = &t.gate2_b {
                parts.push(dot1(b, &g.gate2_b));
            }
        }
        Tensor::cat(parts, 0).sum()
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use burn::tensor::{Device, Distribution};
    use geom::Intrinsics;

    use super::*;
    use crate::aca::{AcaConfig, Aggregation, aggregate_rows, back_project};
    use kernels::testing::{assert_close, at_every_simd_level};

    /// Against the Burn-op chunk, `attn.attend(query, aggregate_rows(..), Reference)`, on a stage with
    /// empty balls, repeated neighbours and a width that is not a multiple of eight, on the
    /// portable and the AVX2 path.
    fn equals_the_op_chunk(device: Device) {
        device.seed(0x20BF); // the same draws in every run
        let (b, h, w, n) = (2, 5, 7, 60);
        let depth = Tensor::<4>::random([b, 1, h, w], Distribution::Uniform(0.7, 1.2), &device);
        let cams = vec![Intrinsics { fx: 6.0, fy: 6.0, cx: 3.0, cy: 2.0 }; b];
        let pixels = back_project(depth, &cams);
        let points = Tensor::<3>::random([b, n, 3], Distribution::Uniform(-0.4, 1.1), &device);
        let conf = Tensor::<4>::random([b, 1, h, w], Distribution::Uniform(0.0, 1.0), &device);
        for (aggregation, gated, c, heads) in [
            (Aggregation::Aca, None, 12, 3),
            (Aggregation::Aca, None, 32, 4),
            (Aggregation::Knn, None, 16, 2),
            (Aggregation::Ball, Some(true), 8, 1),
            (Aggregation::None, None, 16, 4),
        ] {
            let aca = AcaConfig { aggregation, gated, ..Default::default() }.init(9, c, &device);
            let nbrs = Arc::new(aca.search(&pixels, &conf, &points, w));
            let projected = aca.project_points(Tensor::random([b, 9, n], Distribution::Default, &device));
            let attn = AttentionLayer::new(c, heads, &device);
            let flat_px = pixels.clone().reshape([b * h * w, 3]);
            let flat_pts = points.clone().reshape([b * n, 3]);
            let query = Tensor::<2>::random([b * h * w, c], Distribution::Default, &device);
            for range in [0..b * h * w, 3..41, 69..70] {
                let len = range.len();
                let q = query.clone().slice([range.clone(), 0..c]);
                let xp = flat_px.clone().slice([range.clone(), 0..3]);
                let kv = aggregate_rows(aca.gate.as_ref(), xp.clone(), &flat_pts, &projected, &nbrs, range.clone());
                let want = values(attn.attend(q.clone().reshape([len, 1, c]), kv, Policy::Reference).reshape([len, c]));
                at_every_simd_level(|level| {
                    let got = message(
                        aca.gate.as_ref(),
                        &attn,
                        [&q, &xp, &flat_pts, &projected],
                        &nbrs,
                        range.clone(),
                        Policy::Host,
                    )
                    .expect("a CPU backend without autodiff takes the host path");
                    assert_close(&values(got), &want, &format!("{aggregation:?} c = {c}, {level:?}"));
                });
            }
        }
    }

    #[test]
    fn equals_the_op_chunk_on_flex() {
        equals_the_op_chunk(Device::flex());
    }

    #[test]
    fn autodiff_tensors_take_the_op_chunk() {
        let device = Device::flex().autodiff();
        device.seed(0xDAC8); // the same draws in every run
        let aca = AcaConfig::default().init(4, 8, &device);
        let attn = AttentionLayer::new(8, 2, &device);
        let t = |r, c| Tensor::<2>::random([r, c], Distribution::Default, &device);
        let nbrs = PixelNeighbours { indices: vec![0; 16], counts: vec![1], slots: 16 };
        let got =
            message(aca.gate.as_ref(), &attn, [&t(1, 8), &t(1, 3), &t(2, 3), &t(2, 8)], &nbrs, 0..1, Policy::Host);
        assert!(got.is_none());
    }
}
