//! GCMF's self-attention without autodiff on the CPU backends: the projections and the linear
//! attention of [`AttentionLayer::attend`] for `L > 1` evaluated on the host in two passes over
//! row blocks, side by side (docs/performance.md, "Attention on the host").
//!
//! The same sum as `super::linear_attention` (`out_l = φ(q_l)·KV / (φ(q_l)·Σ_s φ(k_s) + 1e-6)`
//! per head, `KV = Σ_s φ(k_s) ⊗ v_s`): pass one projects a block of source rows to keys and
//! values (one `gemm` against `[W_k | W_v]`), maps the keys, and adds the block's `KV` and
//! `Σ φ(k)`; pass two projects a block of query rows, maps them and divides. Burn's CPU
//! backends take the same work as about twenty passes over `[B, h·w, C]` tensors, several
//! with exp on one core. Tested against the Burn-op layer on flex and ndarray (`tests` below).
//! Autodiff tensors, other backends and single queries (the cross-attention, whose host path
//! is `super::host_chunk`) take Burn ops.

use burn::tensor::{Tensor, TensorData};
use rayon::prelude::*;

use super::attention_layer::AttentionLayer;
use super::host_math::{bias, matmul, phi, values, with_avx2};
use crate::recompute::{has_tracked_params, is_cpu};

/// Rows per block (64 KB of rows at C = 32, 192 KB of projections).
const ROWS: usize = 512;

/// The message `attn(W_q x, W_k s, W_v s)` with the heads joined, `x: [N, L, C]`,
/// `source: [N, S, C]` → `[N, L, C]`, or `None` where this path does not apply.
pub(crate) fn attend(layer: &AttentionLayer, x: &Tensor<3>, source: &Tensor<3>) -> Option<Tensor<3>> {
    let [n, l, c] = x.dims();
    if l < 2 || x.is_autodiff() || source.is_autodiff() || has_tracked_params(layer) || !is_cpu(x) {
        return None;
    }
    let s = source.dims()[1];
    let w = Weights {
        q: values(layer.q.weight.val()),
        q_b: bias(layer.q.bias.as_ref().map(|b| b.val()), c),
        kv: values(Tensor::cat(vec![layer.k.weight.val(), layer.v.weight.val()], 1)),
        kv_b: [&layer.k, &layer.v].map(|m| bias(m.bias.as_ref().map(|b| b.val()), c)).concat(),
        c,
        heads: layer.heads,
    };
    let (xs, src) = (values(x.clone()), values(source.clone()));
    let mut out = vec![0.0; n * l * c];
    for b in 0..n {
        let sums = src[b * s * c..(b + 1) * s * c]
            .par_chunks(ROWS * c)
            .map(|rows| w.key_sums(rows))
            .reduce(|| Sums::zero(&w), Sums::add);
        let xb = &xs[b * l * c..(b + 1) * l * c];
        out[b * l * c..(b + 1) * l * c]
            .par_chunks_mut(ROWS * c)
            .zip(xb.par_chunks(ROWS * c))
            .for_each(|(o, rows)| w.queries(rows, &sums, o));
    }
    Some(Tensor::from_data(TensorData::new(out, [n, l, c]), &x.device()))
}

/// The layer's projections on the host (row-major; biases zero where the layer has none).
struct Weights {
    /// `[C, C]`, `[C]`.
    q: Vec<f32>,
    q_b: Vec<f32>,
    /// `[C, 2C]` = `[W_k | W_v]`, `[2C]`.
    kv: Vec<f32>,
    kv_b: Vec<f32>,
    c: usize,
    heads: usize,
}

/// Per head, `KV = Σ_s φ(k_s) ⊗ v_s` (`[H, D, D]`) and `Σ_s φ(k_s)` (`[H, D]`).
struct Sums {
    kv: Vec<f32>,
    k: Vec<f32>,
}

impl Sums {
    fn zero(w: &Weights) -> Self {
        let d = w.c / w.heads;
        Sums { kv: vec![0.0; w.heads * d * d], k: vec![0.0; w.c] }
    }

    fn add(mut self, other: Sums) -> Sums {
        self.kv.iter_mut().zip(&other.kv).for_each(|(a, b)| *a += b);
        self.k.iter_mut().zip(&other.k).for_each(|(a, b)| *a += b);
        self
    }
}

impl Weights {
    // One block of source rows `[rows, C]` → its [`Sums`].
    with_avx2!(key_sums, key_sums_avx2, (rows: &[f32]) -> Sums, key_sums_body);

    #[inline(always)]
    fn key_sums_body(&self, rows: &[f32]) -> Sums {
        let (c, d) = (self.c, self.c / self.heads);
        let m = rows.len() / c;
        let mut kv = vec![0.0; m * 2 * c];
        matmul(&mut kv, rows, &self.kv, m, c, 2 * c);
        let mut sums = Sums::zero(self);
        for row in kv.chunks_exact_mut(2 * c) {
            row.iter_mut().zip(&self.kv_b).for_each(|(o, b)| *o += b);
            let (key, value) = row.split_at_mut(c);
            phi(key);
            sums.k.iter_mut().zip(key.iter()).for_each(|(a, k)| *a += k);
            for h in 0..self.heads {
                let (kh, vh) = (&key[h * d..(h + 1) * d], &value[h * d..(h + 1) * d]);
                for (i, &k) in kh.iter().enumerate() {
                    let acc = &mut sums.kv[(h * d + i) * d..(h * d + i + 1) * d];
                    acc.iter_mut().zip(vh).for_each(|(a, v)| *a += k * v);
                }
            }
        }
        sums
    }

    // One block of query rows `[rows, C]` → their rows of the message, `out: [rows, C]`.
    with_avx2!(queries, queries_avx2, (rows: &[f32], sums: &Sums, out: &mut [f32]) -> (), queries_body);

    #[inline(always)]
    fn queries_body(&self, rows: &[f32], sums: &Sums, out: &mut [f32]) {
        let (c, d) = (self.c, self.c / self.heads);
        let m = rows.len() / c;
        let mut q = vec![0.0; m * c];
        matmul(&mut q, rows, &self.q, m, c, c);
        for (qrow, o) in q.chunks_exact_mut(c).zip(out.chunks_exact_mut(c)) {
            qrow.iter_mut().zip(&self.q_b).for_each(|(x, b)| *x += b);
            phi(qrow);
            o.fill(0.0);
            for h in 0..self.heads {
                let qh = &qrow[h * d..(h + 1) * d];
                let oh = &mut o[h * d..(h + 1) * d];
                let mut z = 0.0;
                for (i, &qi) in qh.iter().enumerate() {
                    z += qi * sums.k[h * d + i]; // φ(q)·Σ φ(k)
                    let kv = &sums.kv[(h * d + i) * d..(h * d + i + 1) * d];
                    oh.iter_mut().zip(kv).for_each(|(a, v)| *a += qi * v); // φ(q)·KV
                }
                let z = 1.0 / (z + 1e-6);
                oh.iter_mut().for_each(|a| *a *= z);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use burn::tensor::{Device, Distribution};

    use super::*;
    use crate::fusion::host_math::{assert_close, at_every_simd_level};

    /// Against the Burn-op layer (`AttentionLayer::attend_ops`), self- and cross-attention, on every vector path of this CPU; `L`
    /// and `S` not multiples of the block, a width not a multiple of eight.
    fn equals_the_op_layer(device: Device) {
        for (n, l, s, c, heads) in [(2, 1100, 1100, 32, 4), (1, 37, 600, 12, 3), (3, 2, 5, 8, 1)] {
            let layer = AttentionLayer::new(c, heads, &device);
            let x = Tensor::<3>::random([n, l, c], Distribution::Default, &device);
            let src = Tensor::<3>::random([n, s, c], Distribution::Default, &device);
            let want = values(layer.attend_ops(x.clone(), src.clone()));
            at_every_simd_level(|level| {
                let got = values(attend(&layer, &x, &src).expect("the host path applies"));
                assert_close(&got, &want, &format!("{level:?}, L = {l}"));
            });
        }
    }

    #[test]
    fn equals_the_op_layer_on_flex() {
        equals_the_op_layer(Device::flex());
    }

    #[test]
    fn equals_the_op_layer_on_ndarray() {
        equals_the_op_layer(crate::test_ndarray::ndarray_device());
    }

    #[test]
    fn single_queries_and_autodiff_take_burn_ops() {
        let device = Device::flex();
        let layer = AttentionLayer::new(8, 2, &device);
        let t = |l| Tensor::<3>::random([2, l, 8], Distribution::Default, &device);
        assert!(attend(&layer, &t(1), &t(16)).is_none());
        let ad = Device::flex().autodiff();
        let layer = AttentionLayer::new(8, 2, &ad);
        let x = Tensor::<3>::random([2, 4, 8], Distribution::Default, &ad);
        assert!(attend(&layer, &x, &x).is_none());
    }
}
