//! GCMF's chunk on the CPU backends: ACA's gated aggregation (Eqs. (5)–(7)) and the
//! cross-attention's linear-attention kernel evaluated on the host, a block of pixels at a time,
//! in one pass over each pixel's K neighbours, forward and backward (docs/design.md, "Fusion
//! cost"; docs/performance.md, "Attention on the host").
//!
//! The same function as [`crate::aca::aggregate_rows`] followed by
//! [`AttentionLayer::attend_ops`], term for term: the per-pixel and per-point terms still come
//! from [`FirstLayerTerms`] and [`AcaGate::hidden_terms`] (Burn ops, once per chunk; see
//! [`Terms`]); what moves to the host is the `[len, K, w]` part. Burn's CPU backends take each
//! element-wise op of that part as a pass of its own over a tensor of several MB (about twenty
//! per chunk forward, more backward, and exp and sigmoid on one core); here a block of 32
//! pixels (512 rows) is gathered, encoded, gated and attended while its rows are in the cache,
//! the `w`-wide products are `gemm` calls on the block, and the rest is plain loops that the
//! compiler vectorises (eight lanes where the CPU has AVX2, the exp included:
//! `super::host_math`).
//!
//! - [`message`]: forward passes without autodiff (evaluation, and the forward of the
//!   recomputed step in training, `crate::recompute`).
//! - [`backward`]: a chunk's gradients inside the recomputed step's backward pass. The terms
//!   are computed again with Burn ops on the chunk's local graph; the host takes the message's
//!   gradient back to the terms' (the chain rule written out, [`Chunk::grads`]), and Burn's
//!   autodiff takes those on to the layers and inputs (through [`Terms::surrogate`]).
//!
//! Tested against the Burn-op chunk on flex and ndarray, values and every gradient (`tests`
//! below; the whole stage against Burn's tape in `tests/full_model.rs`). Tensors of any other
//! backend (wgpu, CUDA) take the Burn-op chunk.

use std::ops::Range;

use burn::tensor::{Tensor, TensorData};

use super::attention_layer::AttentionLayer;
use super::host_math::{bias, matmul, matmul_t, phi, sigmoid, values, with_avx2};
use crate::aca::position_encoding::FirstLayerTerms;
use crate::aca::{AcaGate, PixelNeighbours};
use crate::recompute::{has_tracked_params, is_cpu};
use crate::row_linear::forward_rows;

/// Pixels per pass: with K = 16 and w = 32 each of the block's buffers is 64 KB.
const BLOCK: usize = 32;

/// The attention's message for the chunk of pixels `range`, or `None` where this path does not
/// apply (autodiff or a backend other than flex and ndarray): `query: [len, C]` (the
/// self-attended tokens), `xp: [len, 3]`, `points: [B·N, 3]`, `projected: [B·N, C]` →
/// `[len, C]`, what `attn.attend_ops(query, aggregate_rows(..))` gives.
#[allow(clippy::too_many_arguments)]
pub(crate) fn message(
    gate: Option<&AcaGate>,
    attn: &AttentionLayer,
    query: &Tensor<2>,
    xp: &Tensor<2>,
    points: &Tensor<2>,
    projected: &Tensor<2>,
    nbrs: &PixelNeighbours,
    range: Range<usize>,
) -> Option<Tensor<2>> {
    let tracked = [query, xp, points, projected].iter().any(|t| t.is_autodiff())
        || has_tracked_params(attn)
        || gate.is_some_and(has_tracked_params);
    if tracked || !is_cpu(query) {
        return None;
    }
    let idx = checked_indices(nbrs, &range, projected.dims()[0])?;
    let terms = Terms::new(gate, attn, query, xp, points, projected);
    let chunk = terms.host(&idx, nbrs.slots, attn.heads);
    Some(Tensor::from_data(TensorData::new(chunk.message(), [range.len(), chunk.c]), &query.device()))
}

/// The gradients of one chunk of the recomputed step (`crate::recompute::ChunkBackward`):
/// `rows = [query, xp]` and `whole = [points, projected]` are the chunk's leaves on its local
/// graph and `layers` its layers (autodiff), `grad_out: [len, C]` the gradient of the chunk's
/// output, the attention layer's `finish` of the message. Each surrogate loss handed to
/// `backward` adds its gradients to the chunk's. Returns `false` (nothing done) where this path
/// does not apply.
#[allow(clippy::too_many_arguments)]
pub(crate) fn backward(
    gate: Option<&AcaGate>,
    attn: &AttentionLayer,
    rows: &[Tensor<2>],
    whole: &[Tensor<2>],
    nbrs: &PixelNeighbours,
    range: Range<usize>,
    grad_out: Tensor<2>,
    backward: &mut dyn FnMut(Tensor<1>) -> burn::tensor::Gradients,
) -> bool {
    let (query, xp, points, projected) = (&rows[0], &rows[1], &whole[0], &whole[1]);
    if !is_cpu(query) {
        return false;
    }
    let Some(idx) = checked_indices(nbrs, &range, projected.dims()[0]) else {
        return false;
    };
    let (len, device) = (range.len(), query.device());
    let terms = Terms::new(gate, attn, query, xp, points, projected);
    let chunk = terms.host(&idx, nbrs.slots, attn.heads);
    let c = chunk.c;
    // The tail of the layer on Burn's autodiff, from the message as a leaf.
    let message = Tensor::<2>::from_data(TensorData::new(chunk.message(), [len, c]), &device).require_grad();
    let out = attn.finish(query.clone().reshape([len, 1, c]), message.clone().reshape([len, 1, c])).reshape([len, c]);
    let grads = backward((out * grad_out).sum());
    let Some(d_message) = message.grad(&grads) else {
        return true; // the output does not depend on the message: nothing more to add
    };
    let host = chunk.grads(&values(d_message));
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

/// ACA's gate terms on the host (row-major, the layouts of [`GateTerms`]; the bias zero where
/// the layer has none). Its gradients have the same layout.
struct Gate {
    per_pixel: Vec<f32>,
    pe_point: Vec<f32>,
    dist: Vec<f32>,
    xp: Vec<f32>,
    points: Vec<f32>,
    folded: Vec<f32>,
    gate_point: Vec<f32>,
    gate2_w: Vec<f32>,
    gate2_b: Vec<f32>,
}

impl Gate {
    fn zeros_like(&self) -> Gate {
        let z = |v: &Vec<f32>| vec![0.0; v.len()];
        Gate {
            per_pixel: z(&self.per_pixel),
            pe_point: z(&self.pe_point),
            dist: z(&self.dist),
            xp: z(&self.xp),
            points: z(&self.points),
            folded: z(&self.folded),
            gate_point: z(&self.gate_point),
            gate2_w: z(&self.gate2_w),
            gate2_b: z(&self.gate2_b),
        }
    }
}

/// One chunk's inputs on the host (the layouts of [`Terms`]).
struct Chunk<'a> {
    /// `[len·K]` rows of `features` (and `points`), checked in range.
    idx: &'a [usize],
    k: usize,
    c: usize,
    heads: usize,
    features: Vec<f32>,
    gate: Option<Gate>,
    query: Vec<f32>,
    kv_w: Vec<f32>,
    kv_b: Vec<f32>,
}

/// The gradients of a chunk's message with respect to its host inputs (the same layouts).
struct Grads {
    features: Vec<f32>,
    gate: Option<Gate>,
    query: Vec<f32>,
    kv_w: Vec<f32>,
    kv_b: Vec<f32>,
}

/// A block's activations: what the forward computes and the backward reads again.
struct Block {
    /// `[rows, C]`: `F_pk`.
    feats: Vec<f32>,
    /// `[rows, C]`: `ρ = relu(pe1(PI_k))`.
    rho: Vec<f32>,
    /// `[rows, C]`: the gate's hidden layer, after its relu.
    hidden: Vec<f32>,
    /// `[rows, C]`: the gate `w_k = σ(·)`.
    gate: Vec<f32>,
    /// `[rows, C]`: the attention's input, `A_p = w_k ⊙ F_pk` (`F_pk` ungated).
    input: Vec<f32>,
    /// `[rows, 2C]`: `φ(k)` and `v`.
    kv: Vec<f32>,
    /// `[rows]`: `‖X_p − X_pk‖`.
    dist: Vec<f32>,
}

impl Block {
    fn new(rows: usize, c: usize) -> Self {
        let z = |n| vec![0.0; n];
        Block {
            feats: z(rows * c),
            rho: z(rows * c),
            hidden: z(rows * c),
            gate: z(rows * c),
            input: z(rows * c),
            kv: z(rows * 2 * c),
            dist: z(rows),
        }
    }
}

/// `φ'(x)` from `y = φ(x)`: `e^x = y` for `x < 0` (where `y < 1`), else 1.
#[inline(always)]
fn phi_grad(y: f32) -> f32 {
    if y < 1.0 { y } else { 1.0 }
}

impl Chunk<'_> {
    fn len(&self) -> usize {
        self.query.len() / self.c
    }

    /// → `[len, C]`.
    fn message(&self) -> Vec<f32> {
        let c = self.c;
        let mut out = vec![0.0; self.len() * c];
        let mut block = Block::new(BLOCK.min(self.len()) * self.k, c);
        for (n, part) in out.chunks_mut(BLOCK * c).enumerate() {
            let start = n * BLOCK;
            self.block_message(start..start + part.len() / c, &mut block, part);
        }
        out
    }

    /// The gradients of the message against `d_message: [len, C]`.
    fn grads(&self, d_message: &[f32]) -> Grads {
        let c = self.c;
        let mut g = Grads {
            features: vec![0.0; self.features.len()],
            gate: self.gate.as_ref().map(Gate::zeros_like),
            query: vec![0.0; self.query.len()],
            kv_w: vec![0.0; self.kv_w.len()],
            kv_b: vec![0.0; self.kv_b.len()],
        };
        let mut block = Block::new(BLOCK.min(self.len()) * self.k, c);
        let mut scratch = Block::new(BLOCK.min(self.len()) * self.k, c);
        for (n, part) in d_message.chunks(BLOCK * c).enumerate() {
            let start = n * BLOCK;
            self.block_grads(start..start + part.len() / c, &mut block, &mut scratch, part, &mut g);
        }
        g
    }

    with_avx2!(block_message, block_message_avx2, (px: Range<usize>, b: &mut Block, out: &mut [f32]) -> (), block_message_body);
    with_avx2!(
        block_grads,
        block_grads_avx2,
        (px: Range<usize>, b: &mut Block, d: &mut Block, d_message: &[f32], g: &mut Grads) -> (),
        block_grads_body
    );

    #[inline(always)]
    fn block_message_body(&self, px: Range<usize>, b: &mut Block, out: &mut [f32]) {
        self.block_forward(&px, b);
        let (k, c) = (self.k, self.c);
        let dh = c / self.heads;
        let mut q = vec![0.0; c];
        let mut den = vec![0.0f32; self.heads];
        for (p, o) in out.chunks_exact_mut(c).enumerate() {
            self.query_features(px.start + p, &mut q);
            o.fill(0.0);
            den.fill(0.0);
            for row in b.kv[p * k * 2 * c..(p + 1) * k * 2 * c].chunks_exact(2 * c) {
                let (key, value) = row.split_at(c);
                for (h, den) in den.iter_mut().enumerate() {
                    let hd = h * dh..(h + 1) * dh;
                    let a: f32 = q[hd.clone()].iter().zip(&key[hd.clone()]).map(|(x, y)| x * y).sum();
                    *den += a; // Σ_s a_s
                    for (o, &v) in o[hd.clone()].iter_mut().zip(&value[hd]) {
                        *o += a * v; // Σ_s a_s v_s
                    }
                }
            }
            for (h, &z) in den.iter().enumerate() {
                for o in &mut o[h * dh..(h + 1) * dh] {
                    *o /= z + 1e-6;
                }
            }
        }
    }

    /// `φ(q)` of pixel `i`.
    #[inline(always)]
    fn query_features(&self, i: usize, q: &mut [f32]) {
        q.copy_from_slice(&self.query[i * self.c..(i + 1) * self.c]);
        phi(q);
    }

    /// The block's activations up to keys and values.
    #[inline(always)]
    fn block_forward(&self, px: &Range<usize>, b: &mut Block) {
        let (k, c) = (self.k, self.c);
        let rows = px.len() * k;
        let idx = &self.idx[px.start * k..px.end * k];
        for (row, &j) in b.feats[..rows * c].chunks_exact_mut(c).zip(idx) {
            row.copy_from_slice(&self.features[j * c..(j + 1) * c]); // F_pk
        }
        if let Some(g) = &self.gate {
            for (r, (row, &j)) in b.rho[..rows * c].chunks_exact_mut(c).zip(idx).enumerate() {
                let i = px.start + r / k;
                let (p, q) = (&g.xp[i * 3..i * 3 + 3], &g.points[j * 3..j * 3 + 3]);
                let d2 = (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2);
                let dist = (d2 + 1e-12).sqrt(); // as in `position_encoding`
                b.dist[r] = dist;
                let (pix, pt) = (&g.per_pixel[i * c..(i + 1) * c], &g.pe_point[j * c..(j + 1) * c]);
                for (((o, &a), &e), &w) in row.iter_mut().zip(pix).zip(pt).zip(&g.dist) {
                    *o = (a + e + dist * w).max(0.0); // relu(pe1(PI_k))
                }
            }
            matmul(&mut b.hidden[..rows * c], &b.rho[..rows * c], &g.folded, rows, c, c);
            for (row, &j) in b.hidden[..rows * c].chunks_exact_mut(c).zip(idx) {
                for (o, &a) in row.iter_mut().zip(&g.gate_point[j * c..(j + 1) * c]) {
                    *o = (*o + a).max(0.0); // relu(gate1([F_pk, MLP(PI_k)]))
                }
            }
            matmul(&mut b.gate[..rows * c], &b.hidden[..rows * c], &g.gate2_w, rows, c, c);
            for ((w, f), x) in b.gate[..rows * c]
                .chunks_exact_mut(c)
                .zip(b.feats[..rows * c].chunks_exact(c))
                .zip(b.input[..rows * c].chunks_exact_mut(c))
            {
                w.iter_mut().zip(&g.gate2_b).for_each(|(l, &bias)| *l += bias);
                sigmoid(w);
                for ((x, &w), &f) in x.iter_mut().zip(w.iter()).zip(f) {
                    *x = w * f; // w_k ⊙ F_pk
                }
            }
        } else {
            b.input[..rows * c].copy_from_slice(&b.feats[..rows * c]);
        }
        matmul(&mut b.kv[..rows * 2 * c], &b.input[..rows * c], &self.kv_w, rows, c, 2 * c);
        for row in b.kv[..rows * 2 * c].chunks_exact_mut(2 * c) {
            row.iter_mut().zip(&self.kv_b).for_each(|(o, &bias)| *o += bias);
            phi(&mut row[..c]); // φ(k)
        }
    }

    /// The block's share of the gradients: its activations again (`b`), then the chain rule
    /// back from `d_message: [px.len(), C]` (`d` holds the activations' gradients).
    #[inline(always)]
    fn block_grads_body(&self, px: Range<usize>, b: &mut Block, d: &mut Block, d_message: &[f32], g: &mut Grads) {
        self.block_forward(&px, b);
        let (k, c, heads) = (self.k, self.c, self.heads);
        let dh = c / heads;
        let rows = px.len() * k;
        let idx = &self.idx[px.start * k..px.end * k];
        // The attention: m_h = Σ_s a_s v_s / (Σ_s a_s + ε), a_s = φ(q)_h·φ(k_s)_h.
        let (mut q, mut dq) = (vec![0.0; c], vec![0.0; c]);
        let (mut num, mut den, mut d_num) = (vec![0.0; c], vec![0.0f32; heads], vec![0.0; c]);
        let mut a = vec![0.0f32; k * heads];
        for (p, dm) in d_message.chunks_exact(c).enumerate() {
            let i = px.start + p;
            self.query_features(i, &mut q);
            num.fill(0.0);
            den.fill(0.0);
            let kv = &b.kv[p * k * 2 * c..(p + 1) * k * 2 * c];
            for (s, row) in kv.chunks_exact(2 * c).enumerate() {
                let (key, value) = row.split_at(c);
                for h in 0..heads {
                    let hd = h * dh..(h + 1) * dh;
                    let w: f32 = q[hd.clone()].iter().zip(&key[hd.clone()]).map(|(x, y)| x * y).sum();
                    a[s * heads + h] = w;
                    den[h] += w;
                    num[hd.clone()].iter_mut().zip(&value[hd]).for_each(|(n, &v)| *n += w * v);
                }
            }
            // d_num = dm / z; d_z = −Σ_d dm·num / z² = −Σ_d d_num·m.
            let mut d_den = vec![0.0f32; heads];
            for h in 0..heads {
                let z = den[h] + 1e-6;
                for e in h * dh..(h + 1) * dh {
                    d_num[e] = dm[e] / z;
                    d_den[h] -= d_num[e] * num[e] / z;
                }
            }
            dq.fill(0.0);
            let d_kv = &mut d.kv[p * k * 2 * c..(p + 1) * k * 2 * c];
            for (s, (row, drow)) in kv.chunks_exact(2 * c).zip(d_kv.chunks_exact_mut(2 * c)).enumerate() {
                let (key, value) = row.split_at(c);
                let (d_key, d_value) = drow.split_at_mut(c);
                for h in 0..heads {
                    let hd = h * dh..(h + 1) * dh;
                    let w = a[s * heads + h];
                    let da: f32 =
                        d_num[hd.clone()].iter().zip(&value[hd.clone()]).map(|(x, y)| x * y).sum::<f32>() + d_den[h];
                    for e in hd {
                        d_value[e] = w * d_num[e];
                        d_key[e] = da * q[e] * phi_grad(key[e]); // through φ(k)
                        dq[e] += da * key[e];
                    }
                }
            }
            for (e, gq) in g.query[i * c..(i + 1) * c].iter_mut().enumerate() {
                *gq += dq[e] * phi_grad(q[e]); // through φ(q)
            }
        }
        // Keys and values: [k | v] = A·[W_k | W_v] + b.
        for drow in d.kv[..rows * 2 * c].chunks_exact(2 * c) {
            g.kv_b.iter_mut().zip(drow).for_each(|(gb, &x)| *gb += x);
        }
        matmul_t(&mut g.kv_w, &b.input[..rows * c], true, &d.kv[..rows * 2 * c], false, c, rows, 2 * c, true);
        matmul_t(&mut d.input[..rows * c], &d.kv[..rows * 2 * c], false, &self.kv_w, true, rows, 2 * c, c, false);
        let Some(gt) = &self.gate else {
            for (drow, &j) in d.input[..rows * c].chunks_exact(c).zip(idx) {
                g.features[j * c..(j + 1) * c].iter_mut().zip(drow).for_each(|(gf, &x)| *gf += x);
            }
            return;
        };
        let gg = g.gate.as_mut().expect("gated terms have gated gradients");
        // A = w ⊙ F, w = σ(z): dF = dA ⊙ w, dz = dA ⊙ F ⊙ w(1 − w) (into d.gate).
        for (r, &j) in idx.iter().enumerate() {
            let span = r * c..(r + 1) * c;
            let (da, w, f) = (&d.input[span.clone()], &b.gate[span.clone()], &b.feats[span.clone()]);
            let gf = &mut g.features[j * c..(j + 1) * c];
            for e in 0..c {
                gf[e] += da[e] * w[e];
            }
            for (e, dz) in d.gate[span].iter_mut().enumerate() {
                *dz = da[e] * f[e] * w[e] * (1.0 - w[e]);
            }
        }
        for dz in d.gate[..rows * c].chunks_exact(c) {
            gg.gate2_b.iter_mut().zip(dz).for_each(|(gb, &x)| *gb += x);
        }
        // z = H·W_2 + b_2, H = relu(ρ·W_f + G[j]).
        matmul_t(&mut gg.gate2_w, &b.hidden[..rows * c], true, &d.gate[..rows * c], false, c, rows, c, true);
        matmul_t(&mut d.hidden[..rows * c], &d.gate[..rows * c], false, &gt.gate2_w, true, rows, c, c, false);
        for (r, &j) in idx.iter().enumerate() {
            let span = r * c..(r + 1) * c;
            let (dh_row, h_row) = (&mut d.hidden[span.clone()], &b.hidden[span]);
            for (x, &h) in dh_row.iter_mut().zip(h_row) {
                if h <= 0.0 {
                    *x = 0.0; // relu
                }
            }
            gg.gate_point[j * c..(j + 1) * c].iter_mut().zip(dh_row.iter()).for_each(|(a, &x)| *a += x);
        }
        matmul_t(&mut gg.folded, &b.rho[..rows * c], true, &d.hidden[..rows * c], false, c, rows, c, true);
        matmul_t(&mut d.rho[..rows * c], &d.hidden[..rows * c], false, &gt.folded, true, rows, c, c, false);
        // ρ = relu(P[i] + Q[j] + ‖X_p − X_pk‖·a_4).
        for (r, &j) in idx.iter().enumerate() {
            let i = px.start + r / k;
            let span = r * c..(r + 1) * c;
            let (dr, rho) = (&mut d.rho[span.clone()], &b.rho[span]);
            let mut d_dist = 0.0;
            for e in 0..c {
                if rho[e] <= 0.0 {
                    dr[e] = 0.0; // relu
                }
                d_dist += dr[e] * gt.dist[e];
                gg.dist[e] += dr[e] * b.dist[r];
                gg.per_pixel[i * c + e] += dr[e];
                gg.pe_point[j * c + e] += dr[e];
            }
            // ‖·‖ = √(Σ rel² + 1e-12): ∂/∂X_p = rel / ‖·‖, ∂/∂X_pk = −rel / ‖·‖.
            let scale = d_dist / b.dist[r];
            for e in 0..3 {
                let rel = gt.xp[i * 3 + e] - gt.points[j * 3 + e];
                gg.xp[i * 3 + e] += scale * rel;
                gg.points[j * 3 + e] -= scale * rel;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use burn::tensor::{Device, Distribution};
    use geom::Intrinsics;

    use super::*;
    use crate::aca::{AcaConfig, Aggregation, aggregate_rows, back_project};
    use crate::fusion::host_math::{assert_close, at_every_simd_level};

    /// Against the Burn-op chunk, `attn.attend(query, aggregate_rows(..))`, on a stage with
    /// empty balls, repeated neighbours and a width that is not a multiple of eight, on the
    /// portable and the AVX2 path.
    fn equals_the_op_chunk(device: Device) {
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
                let want = values(attn.attend(q.clone().reshape([len, 1, c]), kv).reshape([len, c]));
                at_every_simd_level(|level| {
                    let got = message(aca.gate.as_ref(), &attn, &q, &xp, &flat_pts, &projected, &nbrs, range.clone())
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
    fn equals_the_op_chunk_on_ndarray() {
        equals_the_op_chunk(crate::test_ndarray::ndarray_device());
    }

    #[test]
    fn autodiff_tensors_take_the_op_chunk() {
        let device = Device::flex().autodiff();
        let aca = AcaConfig::default().init(4, 8, &device);
        let attn = AttentionLayer::new(8, 2, &device);
        let t = |r, c| Tensor::<2>::random([r, c], Distribution::Default, &device);
        let nbrs = PixelNeighbours { indices: vec![0; 16], counts: vec![1], slots: 16 };
        let got = message(aca.gate.as_ref(), &attn, &t(1, 8), &t(1, 3), &t(2, 3), &t(2, 8), &nbrs, 0..1);
        assert!(got.is_none());
    }
}
