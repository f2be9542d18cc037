//! The tail of GCMF's attention layers, `x + LN₂(MLP([x, LN₁(merge(message))]))`, a block of
//! rows at a time, blocks side by side (docs/performance.md, "ConvGRU, tails and up-sampling
//! on the host").
//!
//! Per block: the merge product, the first LayerNorm, `[x, m]` side by side in one buffer, the
//! two MLP products with the relu between, the second LayerNorm and the residual, all while the
//! block's rows are in the cache.

use rayon::prelude::*;

use crate::attention::Dense;
use crate::math::{column_sums, matmul, matmul_t};
use crate::rows::{add_in_block_order, block_rows};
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
#[derive(Clone, Debug)]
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
        let hidden = self.hidden(&xm);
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

/// The tail's gradients for an output gradient ([`AttentionTail::backward`]): the inputs'
/// (`[rows, C]` each) and each layer's, in the layers' layout.
pub struct TailGrads {
    pub dx: Vec<f32>,
    pub dmessage: Vec<f32>,
    /// `merge`'s `(dW [C, C], db [C])`.
    pub merge: (Vec<f32>, Vec<f32>),
    /// `mlp1`'s `(dW [2C, 2C], db [2C])`.
    pub mlp1: (Vec<f32>, Vec<f32>),
    /// `mlp2`'s `(dW [2C, C], db [C])`.
    pub mlp2: (Vec<f32>, Vec<f32>),
    /// The norms' `(dγ, dβ)`, `[C]` each.
    pub norm1: (Vec<f32>, Vec<f32>),
    pub norm2: (Vec<f32>, Vec<f32>),
}

impl AttentionTail {
    /// The gradients of [`AttentionTail::finish`] at `x, message: [rows, C]` for the output
    /// gradient `dout: [rows, C]`. Each block of rows computes its forward again (the
    /// activations stay in the cache, none is kept between the passes), then goes back through
    /// it; the blocks' parts of the layers' gradients are added in block order, so the result
    /// does not depend on the number of threads.
    pub fn backward(&self, x: &[f32], message: &[f32], dout: &[f32]) -> TailGrads {
        let c = self.c;
        assert!(
            x.len() == message.len() && x.len() == dout.len() && x.len().is_multiple_of(c),
            "AttentionTail: inputs are not [rows, C]"
        );
        let rows = x.len() / c;
        let block = block_rows(rows).min(ROWS) * c;
        let (mut dx, mut dmessage) = (vec![0.0; x.len()], vec![0.0; x.len()]);
        let parts: Vec<(Vec<f32>, Vec<f64>)> = (dx.par_chunks_mut(block).zip(dmessage.par_chunks_mut(block)))
            .zip(x.par_chunks(block).zip(message.par_chunks(block)).zip(dout.par_chunks(block)))
            .map(|((dxb, dmb), ((xb, mb), gb))| self.rows_back(xb, mb, gb, dxb, dmb))
            .collect();
        let (w, sums) = add_in_block_order(&parts, 7 * c * c, 8 * c);
        let sums: Vec<f32> = sums.into_iter().map(|s| s as f32).collect();
        let (wm, rest) = w.split_at(c * c);
        let (w1, w2) = rest.split_at(4 * c * c);
        let s = |from: usize, len: usize| sums[from * c..(from + len) * c].to_vec();
        TailGrads {
            dx,
            dmessage,
            merge: (wm.to_vec(), s(0, 1)),
            mlp1: (w1.to_vec(), s(1, 2)),
            mlp2: (w2.to_vec(), s(3, 1)),
            norm1: (s(4, 1), s(5, 1)),
            norm2: (s(6, 1), s(7, 1)),
        }
    }

    with_simd_paths!(
        rows_back, rows_back_avx2, rows_back_avx512,
        (x: &[f32], message: &[f32], dout: &[f32], dx: &mut [f32], dmessage: &mut [f32]) -> (Vec<f32>, Vec<f64>),
        rows_back_body
    );

    /// One block's way back: `x, message, dout, dx, dmessage: [rows, C]`. Returns the block's
    /// parts of the layers' gradients: `[dW_merge | dW_mlp1 | dW_mlp2]` and, in f64, the sums
    /// `[db_merge | db_mlp1 | db_mlp2 | dγ₁ | dβ₁ | dγ₂ | dβ₂]`.
    #[inline(always)]
    fn rows_back_body(
        &self,
        x: &[f32],
        message: &[f32],
        dout: &[f32],
        dx: &mut [f32],
        dmessage: &mut [f32],
    ) -> (Vec<f32>, Vec<f64>) {
        let (c, c2) = (self.c, 2 * self.c);
        let r = x.len() / c;
        // The forward again: â₁ (merge's output normalised, before γ₁), [x, m], relu(h), ẑ₂.
        let mut a_hat = vec![0.0; r * c];
        matmul(&mut a_hat, message, &self.merge.0, r, c, c);
        let mut inv1 = vec![0.0; r];
        let mut xm = vec![0.0; r * c2];
        for (((row, xr), ar), inv) in
            xm.chunks_exact_mut(c2).zip(x.chunks_exact(c)).zip(a_hat.chunks_exact_mut(c)).zip(&mut inv1)
        {
            add(ar, &self.merge.1);
            *inv = normalize(ar, self.epsilon);
            row[..c].copy_from_slice(xr);
            for ((m, a), (g, b)) in row[c..].iter_mut().zip(ar.iter()).zip(self.norm1.0.iter().zip(&self.norm1.1)) {
                *m = a * g + b;
            }
        }
        let hidden = self.hidden(&xm);
        let mut z_hat = vec![0.0; r * c];
        matmul(&mut z_hat, &hidden, &self.mlp2.0, r, c2, c);
        let mut inv2 = vec![0.0; r];
        for (zr, inv) in z_hat.chunks_exact_mut(c).zip(&mut inv2) {
            add(zr, &self.mlp2.1);
            *inv = normalize(zr, self.epsilon);
        }
        let mut w = vec![0.0f32; 7 * c * c];
        let mut sums = vec![0.0f64; 8 * c];
        let (dwm, rest) = w.split_at_mut(c * c);
        let (dw1, dw2) = rest.split_at_mut(4 * c * c);
        let (dbm, rest) = sums.split_at_mut(c);
        let (db1, rest) = rest.split_at_mut(c2);
        let (db2, rest) = rest.split_at_mut(c);
        let (dg1, rest) = rest.split_at_mut(c);
        let (dbe1, rest) = rest.split_at_mut(c);
        let (dg2, dbe2) = rest.split_at_mut(c);
        // Back through LN₂: dz = dout·γ₂ through the normalisation; the residual passes dout to dx.
        let mut dz = vec![0.0; r * c];
        for (((dzr, gr), zr), &inv) in
            dz.chunks_exact_mut(c).zip(dout.chunks_exact(c)).zip(z_hat.chunks_exact(c)).zip(&inv2)
        {
            norm_back(dzr, gr, zr, inv, &self.norm2.0, dg2, dbe2);
        }
        column_sums(db2, &dz, c);
        // mlp2 and the relu.
        matmul_t(dw2, &hidden, true, &dz, false, c2, r, c, false);
        let mut dh = vec![0.0; r * c2];
        matmul_t(&mut dh, &dz, false, &self.mlp2.0, true, r, c, c2, false);
        for (d, h) in dh.iter_mut().zip(&hidden) {
            if *h <= 0.0 {
                *d = 0.0;
            }
        }
        column_sums(db1, &dh, c2);
        // mlp1: [x, m] takes dxm = dh·W₁ᵀ; x's half joins the residual's dout.
        matmul_t(dw1, &xm, true, &dh, false, c2, r, c2, false);
        let mut dxm = vec![0.0; r * c2];
        matmul_t(&mut dxm, &dh, false, &self.mlp1.0, true, r, c2, c2, false);
        let mut da = vec![0.0; r * c];
        for ((((dxr, gr), dxmr), dar), (ar, &inv)) in dx
            .chunks_exact_mut(c)
            .zip(dout.chunks_exact(c))
            .zip(dxm.chunks_exact(c2))
            .zip(da.chunks_exact_mut(c))
            .zip(a_hat.chunks_exact(c).zip(&inv1))
        {
            for ((d, g), e) in dxr.iter_mut().zip(gr).zip(&dxmr[..c]) {
                *d = g + e;
            }
            norm_back(dar, &dxmr[c..], ar, inv, &self.norm1.0, dg1, dbe1);
        }
        column_sums(dbm, &da, c);
        // merge.
        matmul_t(dwm, message, true, &da, false, c, r, c, false);
        matmul_t(dmessage, &da, false, &self.merge.0, true, r, c, c, false);
        (w, sums)
    }
}

impl AttentionTail {
    /// The MLP's hidden layer, `relu(xm·W₁ + b₁)`, of a block's `xm = [x, m]`: `[rows, 2C]`.
    #[inline(always)]
    fn hidden(&self, xm: &[f32]) -> Vec<f32> {
        let c2 = 2 * self.c;
        let r = xm.len() / c2;
        let mut hidden = vec![0.0; r * c2];
        matmul(&mut hidden, xm, &self.mlp1.0, r, c2, c2);
        for row in hidden.chunks_exact_mut(c2) {
            for (v, b) in row.iter_mut().zip(&self.mlp1.1) {
                *v = (*v + b).max(0.0);
            }
        }
        hidden
    }
}

/// A LayerNorm's normalisation in place, `v ← (v − mean)/√(var + ε)` (the variance biased, over
/// the row); returns `1/√(var + ε)`.
#[inline(always)]
fn normalize(row: &mut [f32], epsilon: f32) -> f32 {
    let n = row.len() as f32;
    let mean = row.iter().sum::<f32>() / n;
    let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
    let inv = 1.0 / (var + epsilon).sqrt();
    row.iter_mut().for_each(|v| *v = (*v - mean) * inv);
    inv
}

/// One row back through `y = v̂·γ + β` with `v̂` the normalised row (`inv = 1/√(var + ε)`):
/// `dγ += dy·v̂`, `dβ += dy`, and `dv = inv·(d̂ − mean(d̂) − v̂·mean(d̂·v̂))` with `d̂ = dy·γ`.
#[inline(always)]
fn norm_back(dv: &mut [f32], dy: &[f32], v_hat: &[f32], inv: f32, gamma: &[f32], dg: &mut [f64], db: &mut [f64]) {
    let n = dv.len() as f32;
    let (mut mean_d, mut mean_dv) = (0.0f32, 0.0f32);
    for ((((d, &g), &v), &gm), (sg, sb)) in
        dv.iter_mut().zip(dy).zip(v_hat).zip(gamma).zip(dg.iter_mut().zip(db.iter_mut()))
    {
        *sg += (g * v) as f64;
        *sb += g as f64;
        *d = g * gm;
        mean_d += *d;
        mean_dv += *d * v;
    }
    let (mean_d, mean_dv) = (mean_d / n, mean_dv / n);
    for (d, &v) in dv.iter_mut().zip(v_hat) {
        *d = inv * (*d - mean_d - v * mean_dv);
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
    normalize(row, epsilon);
    for ((v, g), b) in row.iter_mut().zip(gamma).zip(beta) {
        *v = *v * g + b;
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

    /// `Σ out·dout` of the tail in f64, from `[x, message, W_m, b_m, W₁, b₁, W₂, b₂, γ₁, β₁, γ₂,
    /// β₂]`.
    fn loss(p: &[Vec<f64>], dout: &[f64], c: usize, epsilon: f64) -> f64 {
        let dense = |v: &[f64], w: &[f64], b: &[f64]| -> Vec<f64> {
            (0..b.len())
                .map(|o| b[o] + v.iter().enumerate().map(|(i, x)| x * w[i * b.len() + o]).sum::<f64>())
                .collect()
        };
        let norm = |v: Vec<f64>, g: &[f64], b: &[f64]| -> Vec<f64> {
            let n = v.len() as f64;
            let mean = v.iter().sum::<f64>() / n;
            let var = v.iter().map(|a| (a - mean).powi(2)).sum::<f64>() / n;
            v.iter().enumerate().map(|(i, a)| (a - mean) / (var + epsilon).sqrt() * g[i] + b[i]).collect()
        };
        let rows = p[0].len() / c;
        (0..rows)
            .map(|r| {
                let (xr, mr) = (&p[0][r * c..(r + 1) * c], &p[1][r * c..(r + 1) * c]);
                let merged = norm(dense(mr, &p[2], &p[3]), &p[8], &p[9]);
                let hidden: Vec<f64> =
                    dense(&[xr, &merged[..]].concat(), &p[4], &p[5]).into_iter().map(|v| v.max(0.0)).collect();
                let y = norm(dense(&hidden, &p[6], &p[7]), &p[10], &p[11]);
                y.iter().zip(xr).zip(&dout[r * c..]).map(|((a, b), g)| (a + b) * g).sum::<f64>()
            })
            .sum()
    }

    /// Every gradient equals central differences of the tail in f64, on every vector path, for
    /// one row and for a block and a ragged part; the threads do not change a bit.
    #[test]
    fn gradients_equal_the_tails_differences() {
        for (i, (rows, c)) in [(1, 4), (300, 6)].into_iter().enumerate() {
            let seed = 29 * i as u64 + 3;
            let w = |n: usize, j: u64| values(n, seed + j);
            let sizes = [rows * c, rows * c, c * c, c, 4 * c * c, 2 * c, 2 * c * c, c, c, c, c, c];
            let p: Vec<Vec<f32>> = sizes.iter().zip(0..).map(|(&n, j)| w(n, j)).collect();
            let dout = w(rows * c, 20);
            let d = |k: usize| Dense { weight: &p[k], bias: Some(&p[k + 1]) };
            let norms = [Norm { gamma: &p[8], beta: Some(&p[9]) }, Norm { gamma: &p[10], beta: Some(&p[11]) }];
            let tail = AttentionTail::new(d(2), d(4), d(6), norms, c, 1e-5);
            // Central differences, in f64, of every input and parameter.
            let p64: Vec<Vec<f64>> = p.iter().map(|v| v.iter().map(|&a| a as f64).collect()).collect();
            let g64: Vec<f64> = dout.iter().map(|&a| a as f64).collect();
            let want = crate::testing::central_differences(&p64, |q| loss(q, &g64, c, 1e-5));
            at_every_simd_level(|level| {
                let g = tail.backward(&p[0], &p[1], &dout);
                let got = [
                    &g.dx,
                    &g.dmessage,
                    &g.merge.0,
                    &g.merge.1,
                    &g.mlp1.0,
                    &g.mlp1.1,
                    &g.mlp2.0,
                    &g.mlp2.1,
                    &g.norm1.0,
                    &g.norm1.1,
                    &g.norm2.0,
                    &g.norm2.1,
                ];
                for (k, (got, want)) in got.into_iter().zip(&want).enumerate() {
                    crate::testing::assert_close_scaled(got, want, &format!("gradient {k}, {rows} rows, {level:?}"));
                }
            });
            let run = || {
                let g = tail.backward(&p[0], &p[1], &dout);
                [g.dx, g.dmessage, g.merge.0, g.mlp1.0, g.mlp2.0, g.norm1.0, g.norm2.1]
            };
            let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap().install(run);
            let three = rayon::ThreadPoolBuilder::new().num_threads(3).build().unwrap().install(run);
            assert!(one == three, "one thread and three differ");
        }
    }
}
