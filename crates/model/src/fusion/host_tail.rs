//! The tail of GCMF's attention layers without autodiff on the CPU backends:
//! [`AttentionLayer::finish`], `x + LN₂(MLP([x, LN₁(merge(message))]))`, evaluated on the host a
//! block of rows at a time, blocks side by side (docs/performance.md, "ConvGRU, tails and up-sampling on the host").
//!
//! Per block: the merge product, the first LayerNorm, `[x, m]` side by side in one buffer, the
//! two MLP products with the relu between, the second LayerNorm and the residual, all while the
//! block's rows are in the cache. Burn's CPU backends take the same work as about a dozen
//! passes over the whole `[N, L, C]` tensors (each product, the concatenation, each norm's
//! reductions and scalings, relu, the sum). Tested against the Burn-op tail on flex and ndarray
//! (`tests` below); autodiff tensors and other backends take Burn ops.

use burn::nn::{LayerNorm, Linear};
use burn::tensor::{Tensor, TensorData};
use rayon::prelude::*;

use super::attention_layer::{AttentionLayer, LAYER_NORM_EPSILON};
use super::host_math::{bias, matmul, values, with_avx2};
use crate::recompute::{has_tracked_params, is_cpu};

/// Rows per block (64 KB of rows at C = 32, 256 KB for the MLP's hidden layer).
const ROWS: usize = 512;

/// `x, message: [N, L, C]` → `x + LN₂(MLP([x, LN₁(merge(message))]))` `[N, L, C]`, or `None`
/// where this path does not apply.
pub(crate) fn finish(layer: &AttentionLayer, x: &Tensor<3>, message: &Tensor<3>) -> Option<Tensor<3>> {
    if x.is_autodiff() || message.is_autodiff() || has_tracked_params(layer) || !is_cpu(x) {
        return None;
    }
    let [n, l, c] = x.dims();
    let dense = |m: &Linear| {
        let d_out = m.weight.val().dims()[1];
        (values(m.weight.val()), bias(m.bias.as_ref().map(|b| b.val()), d_out))
    };
    let norm = |ln: &LayerNorm| (values(ln.gamma.val()), bias(ln.beta.as_ref().map(|b| b.val()), c));
    let tail = Tail {
        merge: dense(&layer.merge),
        mlp1: dense(&layer.mlp1),
        mlp2: dense(&layer.mlp2),
        norm1: norm(&layer.norm1),
        norm2: norm(&layer.norm2),
        c,
    };
    let (xs, ms) = (values(x.clone()), values(message.clone()));
    let mut out = vec![0.0; n * l * c];
    out.par_chunks_mut(ROWS * c)
        .zip(xs.par_chunks(ROWS * c).zip(ms.par_chunks(ROWS * c)))
        .for_each(|(o, (xb, mb))| tail.rows(xb, mb, o));
    Some(Tensor::from_data(TensorData::new(out, [n, l, c]), &x.device()))
}

/// The tail's layers on the host, row-major: `(weight [d_in, d_out], bias [d_out])` of each
/// product (zeros where it has none), `(γ, β)` of each norm.
struct Tail {
    merge: (Vec<f32>, Vec<f32>),
    mlp1: (Vec<f32>, Vec<f32>),
    mlp2: (Vec<f32>, Vec<f32>),
    norm1: (Vec<f32>, Vec<f32>),
    norm2: (Vec<f32>, Vec<f32>),
    c: usize,
}

impl Tail {
    with_avx2!(rows, rows_avx2, (x: &[f32], message: &[f32], out: &mut [f32]) -> (), rows_body);

    /// One block: `x, message, out: [rows, C]`.
    #[inline(always)]
    fn rows_body(&self, x: &[f32], message: &[f32], out: &mut [f32]) {
        let c = self.c;
        let r = x.len() / c;
        // m = LN₁(merge(message)), written beside x: xm = [x, m] as [rows, 2C].
        let mut m = vec![0.0; r * c];
        matmul(&mut m, message, &self.merge.0, r, c, c);
        let mut xm = vec![0.0; r * 2 * c];
        for ((row, xr), mr) in xm.chunks_exact_mut(2 * c).zip(x.chunks_exact(c)).zip(m.chunks_exact_mut(c)) {
            add(mr, &self.merge.1);
            layer_norm(mr, &self.norm1);
            row[..c].copy_from_slice(xr);
            row[c..].copy_from_slice(mr);
        }
        // relu(mlp1(xm)), then mlp2.
        let mut hidden = vec![0.0; r * 2 * c];
        matmul(&mut hidden, &xm, &self.mlp1.0, r, 2 * c, 2 * c);
        for row in hidden.chunks_exact_mut(2 * c) {
            for (v, b) in row.iter_mut().zip(&self.mlp1.1) {
                *v = (*v + b).max(0.0);
            }
        }
        matmul(out, &hidden, &self.mlp2.0, r, 2 * c, c);
        for (o, xr) in out.chunks_exact_mut(c).zip(x.chunks_exact(c)) {
            add(o, &self.mlp2.1);
            layer_norm(o, &self.norm2);
            for (v, xv) in o.iter_mut().zip(xr) {
                *v += xv;
            }
        }
    }
}

/// `row += b`.
#[inline(always)]
fn add(row: &mut [f32], b: &[f32]) {
    for (v, b) in row.iter_mut().zip(b) {
        *v += b;
    }
}

/// Burn's LayerNorm over one row in place: `(v − mean) / √(var + ε) · γ + β`, the variance
/// biased (over the row's `C` values), ε the layers' [`LAYER_NORM_EPSILON`].
#[inline(always)]
fn layer_norm(row: &mut [f32], (gamma, beta): &(Vec<f32>, Vec<f32>)) {
    let n = row.len() as f32;
    let mean = row.iter().sum::<f32>() / n;
    let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
    let inv = 1.0 / (var + LAYER_NORM_EPSILON as f32).sqrt();
    for ((v, g), b) in row.iter_mut().zip(gamma).zip(beta) {
        *v = (*v - mean) * inv * g + b;
    }
}

#[cfg(test)]
mod tests {
    use burn::module::Param;
    use burn::tensor::{Device, Distribution};

    use super::*;
    use crate::fusion::host_math::{assert_close, at_every_simd_level};

    /// Against the Burn-op tail, with non-trivial norms (γ, β drawn at random), row counts that
    /// fill no block evenly, and one row per batch element (the cross-attention's shape), on
    /// every vector path this CPU has.
    fn equals_the_op_tail(device: Device) {
        for (n, l, c, heads) in [(2, 700, 8, 2), (1300, 1, 12, 3), (1, 1, 32, 4)] {
            let mut layer = AttentionLayer::new(c, heads, &device);
            for ln in [&mut layer.norm1, &mut layer.norm2] {
                ln.gamma = Param::from_tensor(Tensor::random([c], Distribution::Uniform(0.5, 1.5), &device));
                ln.beta = Some(Param::from_tensor(Tensor::random([c], Distribution::Default, &device)));
            }
            let x = Tensor::<3>::random([n, l, c], Distribution::Default, &device);
            let message = Tensor::<3>::random([n, l, c], Distribution::Uniform(-2.0, 2.0), &device);
            let want = values(layer.finish_ops(x.clone(), message.clone()));
            at_every_simd_level(|level| {
                let got = finish(&layer, &x, &message).expect("a CPU backend without autodiff takes the host path");
                assert_eq!(got.dims(), [n, l, c]);
                assert_close(&values(got), &want, &format!("[{n}, {l}, {c}], {level:?}"));
            });
        }
    }

    #[test]
    fn equals_the_op_tail_on_flex() {
        equals_the_op_tail(Device::flex());
    }

    #[test]
    fn equals_the_op_tail_on_ndarray() {
        equals_the_op_tail(crate::test_ndarray::ndarray_device());
    }

    #[test]
    fn autodiff_tensors_take_burn_ops() {
        let device = Device::flex().autodiff();
        let layer = AttentionLayer::new(4, 2, &device);
        let t = Tensor::<3>::random([1, 3, 4], Distribution::Default, &device);
        assert!(finish(&layer, &t, &t).is_none());
    }
}
