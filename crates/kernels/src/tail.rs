//! The tail of GCMF's attention layers, `x + LN₂(MLP([x, LN₁(merge(message))]))`, a block of
//! rows at a time, blocks side by side (docs/performance.md, "ConvGRU, tails and up-sampling
//! on the host").
//!
//! Per block: the merge product, the first LayerNorm, `[x, m]` side by side in one buffer, the
//! two MLP products with the relu between, the second LayerNorm and the residual, all while the
//! block's rows are in the cache.

use rayon::prelude::*;

use crate::attention::Dense;
use crate::math::matmul;
use crate::simd::with_simd_paths;

/// Rows per block (64 KB of rows at C = 32, 256 KB for the MLP's hidden layer).
const ROWS: usize = 512;

/// A LayerNorm's `γ` and `β` (`[C]`; `β` `None` for none).
#[derive(Clone, Copy)]
pub struct Norm<'a> {
    pub gamma: &'a [f32],
    pub beta: Option<&'a [f32]>,
}

impl AttentionTail {
    /// The layer's `merge` (`[C, C]`), `mlp1` (`[2C, 2C]`), `mlp2` (`[2C, C]`), its two norms and
    /// their `ε`.
    pub fn new(merge: Dense, mlp1: Dense, mlp2: Dense, norms: [Norm; 2], c: usize, epsilon: f32) -> Self {
        assert!(
            merge.weight.len() == c * c && mlp1.weight.len() == 4 * c * c && mlp2.weight.len() == 2 * c * c,
            "AttentionTail: layers are not [C, C], [2C, 2C], [2C, C]"
        );
        let norm = |n: &Norm| (n.gamma.to_vec(), n.beta.map_or_else(|| vec![0.0; c], <[f32]>::to_vec));
        AttentionTail {
            merge: (merge.weight.to_vec(), merge.bias_or_zeros(c)),
            mlp1: (mlp1.weight.to_vec(), mlp1.bias_or_zeros(2 * c)),
            mlp2: (mlp2.weight.to_vec(), mlp2.bias_or_zeros(c)),
            norm1: norm(&norms[0]),
            norm2: norm(&norms[1]),
            c,
            epsilon,
        }
    }

    /// `x, message: [rows, C]` (any number of rows) → the layer's output `[rows, C]`.
    pub fn finish(&self, x: &[f32], message: &[f32]) -> Vec<f32> {
        let c = self.c;
        assert!(x.len() == message.len() && x.len().is_multiple_of(c), "AttentionTail: inputs are not [rows, C]");
        let mut out = vec![0.0; x.len()];
        out.par_chunks_mut(ROWS * c)
            .zip(x.par_chunks(ROWS * c).zip(message.par_chunks(ROWS * c)))
            .for_each(|(o, (xb, mb))| self.rows(xb, mb, o));
        out
    }
}

/// The tail's layers on the host, row-major: `(weight [d_in, d_out], bias [d_out])` of each
/// product (zeros where it has none), `(γ, β)` of each norm.
pub struct AttentionTail {
    merge: (Vec<f32>, Vec<f32>),
    mlp1: (Vec<f32>, Vec<f32>),
    mlp2: (Vec<f32>, Vec<f32>),
    norm1: (Vec<f32>, Vec<f32>),
    norm2: (Vec<f32>, Vec<f32>),
    c: usize,
    epsilon: f32,
}

impl AttentionTail {
    with_simd_paths!(rows, rows_avx2, rows_avx512, (x: &[f32], message: &[f32], out: &mut [f32]) -> (), rows_body);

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
            layer_norm(mr, &self.norm1, self.epsilon);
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
            layer_norm(o, &self.norm2, self.epsilon);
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
/// biased (over the row's `C` values).
#[inline(always)]
fn layer_norm(row: &mut [f32], (gamma, beta): &(Vec<f32>, Vec<f32>), epsilon: f32) {
    let n = row.len() as f32;
    let mean = row.iter().sum::<f32>() / n;
    let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
    let inv = 1.0 / (var + epsilon).sqrt();
    for ((v, g), b) in row.iter_mut().zip(gamma).zip(beta) {
        *v = (*v - mean) * inv * g + b;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv3x3::tests::values;
    use crate::testing::{assert_close, at_every_simd_level};

    /// The tail as written, row by row, in f64.
    fn reference(t: &AttentionTail, x: &[f32], m: &[f32]) -> Vec<f32> {
        let c = t.c;
        let dense = |v: &[f64], (w, b): &(Vec<f32>, Vec<f32>)| -> Vec<f64> {
            (0..b.len())
                .map(|o| b[o] as f64 + v.iter().enumerate().map(|(i, &x)| x * w[i * b.len() + o] as f64).sum::<f64>())
                .collect()
        };
        let norm = |v: Vec<f64>, (g, b): &(Vec<f32>, Vec<f32>)| -> Vec<f64> {
            let n = v.len() as f64;
            let mean = v.iter().sum::<f64>() / n;
            let var = v.iter().map(|a| (a - mean).powi(2)).sum::<f64>() / n;
            v.iter()
                .enumerate()
                .map(|(i, a)| (a - mean) / (var + t.epsilon as f64).sqrt() * g[i] as f64 + b[i] as f64)
                .collect()
        };
        x.chunks_exact(c)
            .zip(m.chunks_exact(c))
            .flat_map(|(xr, mr)| {
                let xr: Vec<f64> = xr.iter().map(|&v| v as f64).collect();
                let mr: Vec<f64> = mr.iter().map(|&v| v as f64).collect();
                let merged = norm(dense(&mr, &t.merge), &t.norm1);
                let hidden: Vec<f64> =
                    dense(&[xr.clone(), merged].concat(), &t.mlp1).into_iter().map(|v| v.max(0.0)).collect();
                let y = norm(dense(&hidden, &t.mlp2), &t.norm2);
                y.iter().zip(&xr).map(|(a, b)| (a + b) as f32).collect::<Vec<_>>()
            })
            .collect()
    }

    /// Non-trivial norms, row counts that fill no block evenly and a single row.
    #[test]
    fn equals_the_tail_as_written() {
        for (i, (rows, c)) in [(1, 8), (37, 16), (1100, 12)].into_iter().enumerate() {
            let seed = 13 * i as u64;
            let w = |n: usize, j: u64| values(n, seed + j);
            let (mw, mb, w1, b1, w2, b2) =
                (w(c * c, 0), w(c, 1), w(4 * c * c, 2), w(2 * c, 3), w(2 * c * c, 4), w(c, 5));
            let (g1, be1, g2, be2) = (w(c, 6), w(c, 7), w(c, 8), w(c, 9));
            fn d<'a>(weight: &'a [f32], bias: &'a [f32]) -> Dense<'a> {
                Dense { weight, bias: Some(bias) }
            }
            let norms = [Norm { gamma: &g1, beta: Some(&be1) }, Norm { gamma: &g2, beta: Some(&be2) }];
            let tail = AttentionTail::new(d(&mw, &mb), d(&w1, &b1), d(&w2, &b2), norms, c, 1e-5);
            let (x, m) = (w(rows * c, 10), w(rows * c, 11));
            let want = reference(&tail, &x, &m);
            at_every_simd_level(|level| assert_close(&tail.finish(&x, &m), &want, &format!("{rows} rows, {level:?}")));
        }
    }
}
