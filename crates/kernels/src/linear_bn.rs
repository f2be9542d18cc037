//! One layer of a shared MLP over rows, trained with batch statistics: `act(BN(x·Wᵀ + b))`
//! with `act` a ReLU or the logistic function, forward and backward. PMP-Net's set abstractions
//! apply such a layer to every (centre, neighbour) pair (PointNet++'s `Conv2d(1×1) → BatchNorm →
//! ReLU`, docs/performance.md, "PMP-Net's set abstraction on the host"): with the pairs as rows `[M, C]` the 1×1 convolution is a
//! matrix product and the norm's statistics are column sums, so the layer needs no change of
//! layout and one pass per block of rows for each of its parts, where Burn's ops take about
//! ten passes over the whole tensor and four transposing copies (`batch_norm_train` and its
//! backward reshape `[B, C, …]` to `[C, B·…]`).
//!
//! Batch norm in training (Ioffe & Szegedy 2015, Burn's `batch_norm_train`): per column `c`,
//! `μ_c = mean(y_c)`, `σ²_c = mean((y_c − μ_c)²)` (biased, as Burn's, which its running variance
//! also takes), `ŷ = (y − μ)/√(σ² + ε)`, `z = γ·ŷ + β`. Backward with `a = dz·[z > 0]`:
//! `dγ = Σ a·ŷ`, `dβ = Σ a`, `dy = γ/√(σ² + ε)·(a − mean(a) − ŷ·mean(a·ŷ))`, then the product's
//! `dW = dyᵀ·x`, `db = Σ dy`, `dx = dy·W`. With the logistic function in place of the ReLU
//! (PMP-Net's recurrent units' gates, `crate`'s users in `model::point::unit`), `a = dz·s·(1 − s)`
//! with `s = σ(γ·ŷ + β)` recomputed from `ŷ`, the rest unchanged.
//!
//! Rows run in blocks of [`block_rows`] side by side, and each part makes as few passes over the whole
//! tensor as its sums allow. Forward: the product, its block's mean and squared deviations while
//! the block is in cache (in `f64`, the blocks' statistics joined in block order by Chan et al.'s
//! pairwise update), then one pass that normalises. Backward: one pass for the sums `Σ a`,
//! `Σ a·ŷ`, then one that recomputes `a` per block and takes `dy`, its part of `dW` and `db`, and
//! the block's `dx` while `dy` is in cache, so neither `a` nor `dy` is ever stored whole. The
//! blocks depend on `M` alone and are joined in order, so the result does not depend on the
//! number of threads.

use rayon::prelude::*;

use std::mem::MaybeUninit;

use crate::fresh;
use crate::math::{logistic, matmul_t_fresh};
use crate::rows::{add_in_block_order, block_rows, blocks_or_empty};
use crate::simd::{at_width, width, with_simd_paths};

/// The function after the norm.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Activation {
    /// `max(z, 0)`: the shared MLPs' layers.
    #[default]
    Relu,
    /// `σ(z) = 1 / (1 + e^−z)` (`crate::math::logistic`): the recurrent units' gates.
    Sigmoid,
}

/// A layer's parameters: `w: [cout × cin]` (a 1×1 convolution's weight), the optional bias
/// `[cout]`, the norm's `gamma`, `beta` `[cout]` and `eps`, and the activation after the norm.
#[derive(Clone, Copy, Debug)]
pub struct Layer<'a> {
    pub w: &'a [f32],
    pub b: Option<&'a [f32]>,
    pub gamma: &'a [f32],
    pub beta: &'a [f32],
    pub cin: usize,
    pub cout: usize,
    pub eps: f32,
    pub act: Activation,
}

/// What the forward pass keeps for the backward pass, and the batch statistics (for the running
/// ones).
#[derive(Clone, Debug)]
pub struct Saved {
    /// `ŷ: [M × cout]`.
    pub xhat: Vec<f32>,
    /// Column means `μ` and biased variances `σ²` of `y = x·Wᵀ + b`.
    pub mean: Vec<f32>,
    pub var: Vec<f32>,
}

/// The gradients of a layer: `dx` (when asked for) `[M × cin]`, `dw [cout × cin]`, `db`,
/// `dgamma`, `dbeta [cout]`.
#[derive(Clone, Debug)]
pub struct Grads {
    pub dx: Option<Vec<f32>>,
    pub dw: Vec<f32>,
    pub db: Vec<f32>,
    pub dgamma: Vec<f32>,
    pub dbeta: Vec<f32>,
}

impl Layer<'_> {
    fn check(&self, x: &[f32]) -> usize {
        assert!(self.cin > 0 && self.cout > 0, "linear_bn: empty layer");
        assert_eq!(self.w.len(), self.cout * self.cin, "linear_bn: weight is not [cout × cin]");
        assert!(self.gamma.len() == self.cout && self.beta.len() == self.cout, "linear_bn: gamma, beta not [cout]");
        assert!(self.b.is_none_or(|b| b.len() == self.cout), "linear_bn: bias not [cout]");
        assert!(x.len().is_multiple_of(self.cin) && !x.is_empty(), "linear_bn: x is not [M × cin], M ≥ 1");
        x.len() / self.cin
    }

    fn inv_std(&self, var: &[f32]) -> Vec<f32> {
        var.iter().map(|&v| 1.0 / (v + self.eps).sqrt()).collect()
    }

    /// `x: [M × cin]` → `act(BN(x·Wᵀ + b)): [M × cout]` with the batch's statistics, and what
    /// the backward pass needs.
    pub fn forward(&self, x: &[f32]) -> (Vec<f32>, Saved) {
        let m = self.check(x);
        let (cin, cout) = (self.cin, self.cout);
        let block = block_rows(m);
        // The product per block, and the block's statistics while it is in cache.
        let mut stats: Vec<BlockStats> = Vec::new();
        let product = |y: &mut [MaybeUninit<f32>]| {
            stats = (y.par_chunks_mut(block * cout).zip(x.par_chunks(block * cin)))
                .map(|(yb, xb)| {
                    let rows = xb.len() / cin;
                    self.block_stats(matmul_t_fresh(yb, xb, false, self.w, true, rows, cin, cout))
                })
                .collect();
        };
        // SAFETY: the blocks cover `y`, and `matmul_t_fresh` writes each whole.
        let mut y = unsafe { fresh::filled(m * cout, product) };
        let total = stats.into_iter().reduce(BlockStats::join).expect("invariant: M ≥ 1, so one block");
        let mean: Vec<f32> = total.mean.iter().map(|&v| v as f32).collect();
        let var: Vec<f32> = total.m2.iter().map(|&v| (v / m as f64) as f32).collect();
        let inv = self.inv_std(&var);
        let normalised = |out: &mut [MaybeUninit<f32>]| {
            (y.par_chunks_mut(block * cout).zip(out.par_chunks_mut(block * cout)))
                .for_each(|(yb, ob)| self.normalise(yb, ob, &mean, &inv))
        };
        // SAFETY: `normalise` writes each block of `out` whole.
        let out = unsafe { fresh::filled(m * cout, normalised) };
        (out, Saved { xhat: y, mean, var })
    }

    /// `x: [M × cin]` → `act(BN(x·Wᵀ + b)): [M × cout]` with the running statistics `mean`,
    /// `var` `[cout]` (evaluation, inference): the norm folded into the product, `W' = s·W` and
    /// `b' = s·(b − μ) + β` with `s = γ/√(σ² + ε)` per output column (the norm's arithmetic
    /// regrouped, as `model::linear_bn::burn_layer` folds it on Burn's ops), then per block of
    /// rows the product, the shift and the activation while the block is in cache.
    pub fn forward_running(&self, x: &[f32], mean: &[f32], var: &[f32]) -> Vec<f32> {
        let m = self.check(x);
        assert!(mean.len() == self.cout && var.len() == self.cout, "linear_bn: running statistics not [cout]");
        let (cin, cout, block) = (self.cin, self.cout, block_rows(m));
        let scale: Vec<f32> = self.gamma.iter().zip(var).map(|(&g, &v)| g / (v + self.eps).sqrt()).collect();
        let mut folded = vec![0.0f32; cout * cin]; // W' = s·W, [cout × cin]
        for ((dst, row), &s) in folded.chunks_exact_mut(cin).zip(self.w.chunks_exact(cin)).zip(&scale) {
            dst.iter_mut().zip(row).for_each(|(d, &w)| *d = w * s);
        }
        let shift: Vec<f32> =
            (0..cout).map(|o| (self.b.map_or(0.0, |b| b[o]) - mean[o]) * scale[o] + self.beta[o]).collect();
        let blocks = |y: &mut [MaybeUninit<f32>]| {
            (y.par_chunks_mut(block * cout).zip(x.par_chunks(block * cin))).for_each(|(yb, xb)| {
                let yb = matmul_t_fresh(yb, xb, false, &folded, true, xb.len() / cin, cin, cout);
                self.shift_and_activate(yb, &shift);
            })
        };
        // SAFETY: the blocks cover `y`, and `matmul_t_fresh` writes each whole.
        unsafe { fresh::filled(m * cout, blocks) }
    }

    fn shift_and_activate(&self, yb: &mut [f32], shift: &[f32]) {
        at_width!(self.cout, self.shift_and_activate_at(yb, shift))
    }
    with_simd_paths!(shift_and_activate_at<CO>, shift_and_activate_avx2, shift_and_activate_avx512, (yb: &mut [f32], shift: &[f32]) -> (), shift_and_activate_body);

    /// `y ← act(y + b')` per row of the block.
    #[inline(always)]
    fn shift_and_activate_body<const CO: usize>(&self, yb: &mut [f32], shift: &[f32]) {
        let cout = width::<CO>(self.cout);
        for row in yb.chunks_exact_mut(cout) {
            match self.act {
                Activation::Relu => row.iter_mut().zip(shift).for_each(|(v, &b)| *v = (*v + b).max(0.0)),
                Activation::Sigmoid => row.iter_mut().zip(shift).for_each(|(v, &b)| *v = logistic(*v + b)),
            }
        }
    }

    /// The gradients for the output gradient `dout: [M × cout]`, from the forward's input `x`
    /// and what it saved; `dx` only when `need_dx`. The output is not needed: the activation's
    /// derivative (the ReLU's mask `γ·ŷ + β > 0`, or `s·(1 − s)`) is recomputed from `ŷ` exactly as
    /// the forward computed it.
    pub fn backward(&self, x: &[f32], saved: &Saved, dout: &[f32], need_dx: bool) -> Grads {
        let m = self.check(x);
        let (cin, cout) = (self.cin, self.cout);
        let block = block_rows(m);
        assert!(dout.len() == m * cout && saved.xhat.len() == m * cout, "linear_bn: sizes");
        // a = dz·act'(z) (Burn's ReLU passes no gradient where its output is 0): per block its
        // column sums Σ a (dβ) and Σ a·ŷ (dγ), without storing a.
        let parts: Vec<(Vec<f64>, Vec<f64>)> = dout
            .par_chunks(block * cout)
            .zip(saved.xhat.par_chunks(block * cout))
            .map(|(gb, hb)| self.activation_sums(gb, hb))
            .collect();
        let (dbeta, dgamma): (Vec<_>, Vec<_>) = parts.into_iter().unzip();
        let (dbeta, dgamma) = (add_in_order(dbeta, cout), add_in_order(dgamma, cout));
        let inv = self.inv_std(&saved.var);
        let mean_a: Vec<f32> = dbeta.iter().map(|s| (s / m as f64) as f32).collect();
        let mean_ah: Vec<f32> = dgamma.iter().map(|s| (s / m as f64) as f32).collect();
        let scale: Vec<f32> = self.gamma.iter().zip(&inv).map(|(g, i)| g * i).collect();
        let means = Means { a: &mean_a, ah: &mean_ah, scale: &scale };
        // Per block: dy (a recomputed), its part of dW and db, and its rows of dx.
        // Without dx, every block gets an empty slice.
        let mut parts: Vec<(Vec<f32>, Vec<f64>)> = Vec::new();
        let blocks = |dx: &mut [MaybeUninit<f32>]| {
            let dx_blocks = blocks_or_empty(dx, block * cin, m.div_ceil(block));
            parts = (dout.par_chunks(block * cout).zip(saved.xhat.par_chunks(block * cout)))
                .zip(x.par_chunks(block * cin).zip(dx_blocks.into_par_iter()))
                .map(|((gb, hb), (xb, dxb))| {
                    let rows = xb.len() / cin;
                    let mut db = Vec::new();
                    // SAFETY: `norm_backward` writes the block's `dy` whole, `matmul_t_fresh` `dw`.
                    let dy = unsafe { fresh::filled(gb.len(), |dy| db = self.norm_backward(dy, gb, hb, &means)) };
                    let dw = unsafe {
                        fresh::filled(cout * cin, |dw| {
                            matmul_t_fresh(dw, &dy, true, xb, false, cout, rows, cin);
                        })
                    };
                    if !dxb.is_empty() {
                        matmul_t_fresh(dxb, &dy, false, self.w, false, rows, cout, cin);
                    }
                    (dw, db)
                })
                .collect();
        };
        // SAFETY: with `need_dx` the blocks cover `dx` and `matmul_t_fresh` writes each whole;
        // without it `dx` is empty.
        let dx = unsafe { fresh::filled(if need_dx { m * cin } else { 0 }, blocks) };
        let (dw, db) = add_in_block_order(&parts, cout * cin, cout);
        let f = |v: Vec<f64>| v.into_iter().map(|s| s as f32).collect();
        Grads { dx: need_dx.then_some(dx), dw, db: f(db), dgamma: f(dgamma), dbeta: f(dbeta) }
    }

    // The passes over one block of rows `[rows × cout]`. Each row's loop runs over the columns,
    // so it is vectorised across them (eight lanes with AVX2); a column's sum still adds its
    // rows one at a time in order, in f64, so the sums are the same whatever the lane count.
    // PMP-Net's widths (16, 32, 64 at the benchmark's size) are compiled apart, `CO` the width
    // (`crate::simd::at_width`); 0 reads it from the layer.
    fn block_stats(&self, yb: &mut [f32]) -> BlockStats {
        at_width!(self.cout, self.block_stats_at(yb))
    }
    fn normalise(&self, yb: &mut [f32], ob: &mut [MaybeUninit<f32>], mean: &[f32], inv: &[f32]) {
        at_width!(self.cout, self.normalise_at(yb, ob, mean, inv))
    }
    fn activation_sums(&self, gb: &[f32], hb: &[f32]) -> (Vec<f64>, Vec<f64>) {
        at_width!(self.cout, self.activation_sums_at(gb, hb))
    }
    fn norm_backward(&self, dy: &mut [MaybeUninit<f32>], gb: &[f32], hb: &[f32], means: &Means) -> Vec<f64> {
        at_width!(self.cout, self.norm_backward_at(dy, gb, hb, means))
    }
    with_simd_paths!(block_stats_at<CO>, block_stats_avx2, block_stats_avx512, (yb: &mut [f32]) -> BlockStats, block_stats_body);
    with_simd_paths!(normalise_at<CO>, normalise_avx2, normalise_avx512, (yb: &mut [f32], ob: &mut [MaybeUninit<f32>], mean: &[f32], inv: &[f32]) -> (), normalise_body);
    with_simd_paths!(activation_sums_at<CO>, activation_sums_avx2, activation_sums_avx512, (gb: &[f32], hb: &[f32]) -> (Vec<f64>, Vec<f64>), activation_sums_body);
    with_simd_paths!(norm_backward_at<CO>, norm_backward_avx2, norm_backward_avx512, (dy: &mut [MaybeUninit<f32>], gb: &[f32], hb: &[f32], means: &Means) -> Vec<f64>, norm_backward_body);

    /// `y += b` per row (when the layer has a bias), then the block's column means and sums of
    /// squared deviations from them (about the mean rounded to f32, each square in f32, the sums
    /// in f64), the block in cache.
    #[inline(always)]
    fn block_stats_body<const CO: usize>(&self, yb: &mut [f32]) -> BlockStats {
        let cout = width::<CO>(self.cout);
        let rows = yb.len() / cout;
        let mut sum = vec![0.0f64; cout];
        for row in yb.chunks_exact_mut(cout) {
            if let Some(b) = self.b {
                row.iter_mut().zip(b).for_each(|(v, b)| *v += b);
            }
            sum.iter_mut().zip(row.iter()).for_each(|(s, &v)| *s += v as f64);
        }
        let mean: Vec<f64> = sum.iter().map(|s| s / rows as f64).collect();
        let mean32: Vec<f32> = mean.iter().map(|&v| v as f32).collect();
        let mut m2 = vec![0.0f64; cout];
        for row in yb.chunks_exact(cout) {
            m2.iter_mut().zip(row).zip(&mean32).for_each(|((s, &v), &mu)| {
                let d = v - mu;
                *s += (d * d) as f64;
            });
        }
        BlockStats { rows: rows as f64, mean, m2 }
    }

    /// `ŷ = (y − μ)·inv` in place of `y`, and `out = act(γ·ŷ + β)` (every value of `ob` written).
    #[inline(always)]
    fn normalise_body<const CO: usize>(&self, yb: &mut [f32], ob: &mut [MaybeUninit<f32>], mean: &[f32], inv: &[f32]) {
        match self.act {
            Activation::Relu => self.normalise_with::<CO>(yb, ob, mean, inv, |z| z.max(0.0)),
            Activation::Sigmoid => self.normalise_with::<CO>(yb, ob, mean, inv, logistic),
        }
    }

    #[inline(always)]
    fn normalise_with<const CO: usize>(
        &self,
        yb: &mut [f32],
        ob: &mut [MaybeUninit<f32>],
        mean: &[f32],
        inv: &[f32],
        act: impl Fn(f32) -> f32,
    ) {
        let per_column = || mean.iter().zip(inv).zip(self.gamma.iter().zip(self.beta));
        let cout = width::<CO>(self.cout);
        for (yr, or) in yb.chunks_exact_mut(cout).zip(ob.chunks_exact_mut(cout)) {
            yr.iter_mut().zip(or.iter_mut()).zip(per_column()).for_each(|((y, o), ((&mu, &inv), (&g, &b)))| {
                let h = (*y - mu) * inv;
                *y = h;
                o.write(act(g * h + b));
            });
        }
    }

    /// `(Σ a, Σ a·ŷ)` per column, `a = dz·act'(γ·ŷ + β)` for `dz` in `gb` (the ReLU's mask
    /// `[z > 0]` or the logistic's `s·(1 − s)`).
    #[inline(always)]
    fn activation_sums_body<const CO: usize>(&self, gb: &[f32], hb: &[f32]) -> (Vec<f64>, Vec<f64>) {
        match self.act {
            Activation::Relu => self.activation_sums_with::<CO>(gb, hb, relu_grad),
            Activation::Sigmoid => self.activation_sums_with::<CO>(gb, hb, logistic_grad),
        }
    }

    #[inline(always)]
    fn activation_sums_with<const CO: usize>(
        &self,
        gb: &[f32],
        hb: &[f32],
        act_grad: impl Fn(f32, f32) -> f32,
    ) -> (Vec<f64>, Vec<f64>) {
        let cout = width::<CO>(self.cout);
        let (mut sa, mut sah) = (vec![0.0f64; cout], vec![0.0f64; cout]);
        for (gr, hr) in gb.chunks_exact(cout).zip(hb.chunks_exact(cout)) {
            let per_column = self.gamma.iter().zip(self.beta).zip(sa.iter_mut().zip(sah.iter_mut()));
            gr.iter().zip(hr).zip(per_column).for_each(|((&g, &h), ((&gm, &bt), (sa, sah)))| {
                let v = act_grad(g, gm * h + bt);
                *sa += v as f64;
                *sah += (v * h) as f64;
            });
        }
        (sa, sah)
    }

    /// `dy = γ/√(σ² + ε)·(a − mean(a) − ŷ·mean(a·ŷ))` into `dy` (every value written), `a`
    /// recomputed from `dz` in `gb`; returns `Σ dy` per column.
    #[inline(always)]
    fn norm_backward_body<const CO: usize>(
        &self,
        dy: &mut [MaybeUninit<f32>],
        gb: &[f32],
        hb: &[f32],
        means: &Means,
    ) -> Vec<f64> {
        match self.act {
            Activation::Relu => self.norm_backward_with::<CO>(dy, gb, hb, means, relu_grad),
            Activation::Sigmoid => self.norm_backward_with::<CO>(dy, gb, hb, means, logistic_grad),
        }
    }

    #[inline(always)]
    fn norm_backward_with<const CO: usize>(
        &self,
        dy: &mut [MaybeUninit<f32>],
        gb: &[f32],
        hb: &[f32],
        means: &Means,
        act_grad: impl Fn(f32, f32) -> f32,
    ) -> Vec<f64> {
        let cout = width::<CO>(self.cout);
        let mut db = vec![0.0f64; cout];
        for ((dr, gr), hr) in dy.chunks_exact_mut(cout).zip(gb.chunks_exact(cout)).zip(hb.chunks_exact(cout)) {
            let params = self.gamma.iter().zip(self.beta);
            let per_column = params.zip(means.a.iter().zip(means.ah)).zip(means.scale.iter().zip(db.iter_mut()));
            dr.iter_mut().zip(gr).zip(hr).zip(per_column).for_each(
                |(((d, &g), &h), (((&gm, &bt), (&ma, &mah)), (&sc, db)))| {
                    let a = act_grad(g, gm * h + bt);
                    let v = sc * (a - ma - h * mah);
                    d.write(v);
                    *db += v as f64;
                },
            );
        }
        db
    }
}

/// The ReLU's gradient for `dz = g` at `z`: Burn's, none where the output is 0.
#[inline(always)]
fn relu_grad(g: f32, z: f32) -> f32 {
    if z > 0.0 { g } else { 0.0 }
}

/// The logistic's gradient for `dz = g` at `z`: `g·s·(1 − s)`, `s = σ(z)`.
#[inline(always)]
fn logistic_grad(g: f32, z: f32) -> f32 {
    let s = logistic(z);
    g * (s * (1.0 - s))
}

/// One block's rows, column means and sums of squared deviations from them (`f64`).
struct BlockStats {
    rows: f64,
    mean: Vec<f64>,
    m2: Vec<f64>,
}

impl BlockStats {
    /// Two blocks' statistics as one (Chan, Golub and LeVeque's pairwise update): with
    /// `δ = μ_b − μ_a`, `μ = μ_a + δ·n_b/n`, `M2 = M2_a + M2_b + δ²·n_a·n_b/n`.
    fn join(self, b: BlockStats) -> BlockStats {
        let n = self.rows + b.rows;
        let wb = b.rows / n;
        let mean = self.mean.iter().zip(&b.mean).map(|(&ma, &mb)| ma + (mb - ma) * wb).collect();
        let m2 = (self.m2.iter().zip(&b.m2))
            .zip(self.mean.iter().zip(&b.mean))
            .map(|((&sa, &sb), (&ma, &mb))| sa + sb + (mb - ma) * (mb - ma) * self.rows * wb)
            .collect();
        BlockStats { rows: n, mean, m2 }
    }
}

/// The backward pass's per-column terms: `mean(a)`, `mean(a·ŷ)` and `γ/√(σ² + ε)`.
struct Means<'a> {
    a: &'a [f32],
    ah: &'a [f32],
    scale: &'a [f32],
}

fn add_in_order(parts: Vec<Vec<f64>>, cols: usize) -> Vec<f64> {
    let mut total = vec![0.0f64; cols];
    for p in parts {
        total.iter_mut().zip(p).for_each(|(t, v)| *t += v);
    }
    total
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rows::BLOCK;
    use crate::testing::values;

    /// The layer written out in f64: `(out, ŷ, μ, σ²)`.
    fn reference(l: &Layer, x: &[f64], m: usize) -> (Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>) {
        let (cin, cout) = (l.cin, l.cout);
        let y: Vec<f64> = (0..m * cout)
            .map(|i| {
                let (r, c) = (i / cout, i % cout);
                let b = l.b.map_or(0.0, |b| b[c] as f64);
                b + (0..cin).map(|k| x[r * cin + k] * l.w[c * cin + k] as f64).sum::<f64>()
            })
            .collect();
        let mean: Vec<f64> = (0..cout).map(|c| (0..m).map(|r| y[r * cout + c]).sum::<f64>() / m as f64).collect();
        let var: Vec<f64> =
            (0..cout).map(|c| (0..m).map(|r| (y[r * cout + c] - mean[c]).powi(2)).sum::<f64>() / m as f64).collect();
        let xhat: Vec<f64> =
            (0..m * cout).map(|i| (y[i] - mean[i % cout]) / (var[i % cout] + l.eps as f64).sqrt()).collect();
        let out =
            (0..m * cout).map(|i| act(l.act, l.gamma[i % cout] as f64 * xhat[i] + l.beta[i % cout] as f64)).collect();
        (out, xhat, mean, var)
    }

    fn act(a: Activation, z: f64) -> f64 {
        match a {
            Activation::Relu => z.max(0.0),
            Activation::Sigmoid => 1.0 / (1.0 + (-z).exp()),
        }
    }

    /// Over more rows than a block (so the blocks' sums are added), with and without a bias, for
    /// both activations: the output, `ŷ` and the statistics equal the layer written out in f64,
    /// and every gradient equals the central difference of `L = Σ out·g` in f64 (the reference is
    /// smooth away from the ReLU's kink; the test's rows stay at least 1e-3 from it).
    #[test]
    fn forward_and_gradients_equal_the_definition() {
        let (m, cin, cout) = (BLOCK + 357, 5, 4);
        let x = values(m * cin, 1, 1.0);
        let w = values(cout * cin, 2, 0.7);
        let b = values(cout, 3, 0.3);
        let gamma: Vec<f32> = values(cout, 4, 0.5).iter().map(|v| v + 1.0).collect();
        let beta = values(cout, 5, 0.4);
        let g = values(m * cout, 6, 1.0);
        let cases =
            [Activation::Relu, Activation::Sigmoid].into_iter().flat_map(|a| [(a, Some(b.as_slice())), (a, None)]);
        for (activation, bias) in cases {
            let l = Layer { w: &w, b: bias, gamma: &gamma, beta: &beta, cin, cout, eps: 1e-5, act: activation };
            let (out, saved) = l.forward(&x);
            let x64: Vec<f64> = x.iter().map(|&v| v as f64).collect();
            let (want, xhat, mean, var) = reference(&l, &x64, m);
            let close = |a: &[f32], b: &[f64], tol: f64, what: &str| {
                let worst = a.iter().zip(b).map(|(a, b)| (*a as f64 - b).abs()).fold(0.0, f64::max);
                assert!(worst <= tol, "{activation:?}, {what}: worst difference {worst:e}");
            };
            close(&out, &want, 2e-5, "output");
            close(&saved.xhat, &xhat, 2e-5, "ŷ");
            close(&saved.mean, &mean, 1e-6, "mean");
            close(&saved.var, &var, 1e-5, "variance");
            let grads = l.backward(&x, &saved, &g, true);
            // Central differences of L = Σ out·g in f64, with the parameters as f64 copies.
            let loss = |x: &[f64], w: &[f64], b: &[f64], gm: &[f64], bt: &[f64]| -> f64 {
                let (cinu, coutu) = (cin, cout);
                let y: Vec<f64> = (0..m * coutu)
                    .map(|i| {
                        let (r, c) = (i / coutu, i % coutu);
                        b[c] + (0..cinu).map(|k| x[r * cinu + k] * w[c * cinu + k]).sum::<f64>()
                    })
                    .collect();
                (0..coutu)
                    .map(|c| {
                        let mu = (0..m).map(|r| y[r * coutu + c]).sum::<f64>() / m as f64;
                        let v = (0..m).map(|r| (y[r * coutu + c] - mu).powi(2)).sum::<f64>() / m as f64;
                        let is = 1.0 / (v + 1e-5f32 as f64).sqrt();
                        (0..m)
                            .map(|r| {
                                act(activation, gm[c] * (y[r * coutu + c] - mu) * is + bt[c]) * g[r * coutu + c] as f64
                            })
                            .sum::<f64>()
                    })
                    .sum()
            };
            let f64s = |v: &[f32]| v.iter().map(|&v| v as f64).collect::<Vec<f64>>();
            let (w64, g64, bt64) = (f64s(&w), f64s(&gamma), f64s(&beta));
            let b64 = bias.map_or(vec![0.0; cout], f64s);
            let h = 1e-6;
            let diff = |which: usize, i: usize| {
                let mut args = [x64.clone(), w64.clone(), b64.clone(), g64.clone(), bt64.clone()];
                args[which][i] += h;
                let up = loss(&args[0], &args[1], &args[2], &args[3], &args[4]);
                args[which][i] -= 2.0 * h;
                let down = loss(&args[0], &args[1], &args[2], &args[3], &args[4]);
                (up - down) / (2.0 * h)
            };
            let check = |got: &[f32], which: usize, picks: &[usize], what: &str| {
                for &i in picks {
                    let want = diff(which, i);
                    assert!(
                        (got[i] as f64 - want).abs() <= 2e-3 * want.abs().max(1.0),
                        "{activation:?}, {what}[{i}]: {} against {want}",
                        got[i]
                    );
                }
            };
            check(grads.dx.as_ref().unwrap(), 0, &[0, 7, m * cin / 2 + 3, m * cin - 1], "dx");
            check(&grads.dw, 1, &[0, 6, cout * cin - 1], "dW");
            check(&grads.dgamma, 3, &[0, 3], "dγ");
            check(&grads.dbeta, 4, &[1, 2], "dβ");
            if bias.is_some() {
                check(&grads.db, 2, &[0, 3], "db");
            }
            assert!(grads.db.iter().all(|v| v.abs() < 1e-3), "db is Σ dy, zero up to rounding under batch norm");
            assert!(l.backward(&x, &saved, &g, false).dx.is_none(), "dx only when asked for");
        }
    }

    /// With the running statistics (evaluation), over more rows than a block, at a general width
    /// and one compiled apart, with and without a bias, both activations, at every vector level:
    /// the output equals `act(γ·(x·Wᵀ + b − μ)/√(σ² + ε) + β)` written out in f64.
    #[test]
    fn forward_running_equals_the_definition() {
        for (cout, seed) in [(4, 20), (16, 30)] {
            let (m, cin) = (BLOCK + 357, 5);
            let (x, w, b) =
                (values(m * cin, seed, 1.0), values(cout * cin, seed + 1, 0.7), values(cout, seed + 2, 0.3));
            let gamma: Vec<f32> = values(cout, seed + 3, 0.5).iter().map(|v| v + 1.0).collect();
            let (beta, mean) = (values(cout, seed + 4, 0.4), values(cout, seed + 5, 0.2));
            let var: Vec<f32> = values(cout, seed + 6, 0.5).iter().map(|v| v.abs() + 0.1).collect();
            let cases =
                [Activation::Relu, Activation::Sigmoid].into_iter().flat_map(|a| [(a, Some(b.as_slice())), (a, None)]);
            for (activation, bias) in cases {
                let l = Layer { w: &w, b: bias, gamma: &gamma, beta: &beta, cin, cout, eps: 1e-5, act: activation };
                let want: Vec<f64> = (0..m * cout)
                    .map(|i| {
                        let (r, c) = (i / cout, i % cout);
                        let y = bias.map_or(0.0, |b| b[c] as f64)
                            + (0..cin).map(|k| x[r * cin + k] as f64 * w[c * cin + k] as f64).sum::<f64>();
                        let z = (y - mean[c] as f64) / (var[c] as f64 + 1e-5f32 as f64).sqrt();
                        act(activation, gamma[c] as f64 * z + beta[c] as f64)
                    })
                    .collect();
                crate::testing::at_every_simd_level(|level| {
                    let out = l.forward_running(&x, &mean, &var);
                    assert_eq!(out.len(), m * cout);
                    let worst = out.iter().zip(&want).map(|(a, b)| (*a as f64 - b).abs()).fold(0.0, f64::max);
                    let what = format!("width {cout}, {activation:?}, bias {}, {level:?}", bias.is_some());
                    assert!(worst <= 2e-5, "{what}: worst difference {worst:e}");
                });
            }
        }
    }

    /// The bodies compiled for widths 16, 32 and 64 give the general body's bits: the output, ŷ,
    /// the statistics and every gradient, both activations, with and without a bias.
    #[test]
    fn the_widths_compiled_apart_give_the_general_bits() {
        let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
        let cases = [(16, Activation::Relu, true), (32, Activation::Sigmoid, false), (64, Activation::Relu, false)];
        for (cout, act, bias) in cases {
            let (m, cin) = (BLOCK + 37, 7);
            let (x, w, b) = (values(m * cin, 11, 1.0), values(cout * cin, 12, 0.5), values(cout, 13, 0.3));
            let gamma: Vec<f32> = values(cout, 14, 0.5).iter().map(|v| v + 1.0).collect();
            let (beta, g) = (values(cout, 15, 0.4), values(m * cout, 16, 1.0));
            let l = Layer { w: &w, b: bias.then_some(&b[..]), gamma: &gamma, beta: &beta, cin, cout, eps: 1e-5, act };
            let run = || {
                let (out, saved) = l.forward(&x);
                let gr = l.backward(&x, &saved, &g, true);
                let parts = [out, saved.xhat, saved.mean, saved.var, gr.dx.unwrap(), gr.dw, gr.db, gr.dgamma, gr.dbeta];
                parts.concat().iter().map(|v| v.to_bits()).collect::<Vec<u32>>()
            };
            crate::testing::at_every_simd_level(|level| {
                // On one worker thread, the one whose switch is set.
                let apart = one.install(run);
                let general = one.install(|| crate::simd::with_general_body(run));
                assert!(apart == general, "width {cout}, {act:?}, bias {bias}, {level:?}: the bits differ");
            });
        }
    }

    /// The result is the same bit for bit whatever the number of threads.
    #[test]
    fn the_result_does_not_depend_on_the_threads() {
        let (m, cin, cout) = (3 * BLOCK + 11, 6, 16);
        let x = values(m * cin, 7, 1.0);
        let w = values(cout * cin, 8, 0.5);
        let gamma = vec![1.0; cout];
        let beta = values(cout, 9, 0.2);
        let g = values(m * cout, 10, 1.0);
        let l = Layer { w: &w, b: None, gamma: &gamma, beta: &beta, cin, cout, eps: 1e-5, act: Activation::Sigmoid };
        let run = || {
            let (out, saved) = l.forward(&x);
            let grads = l.backward(&x, &saved, &g, true);
            (out, grads.dx.unwrap(), grads.dw, grads.dgamma)
        };
        let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap().install(run);
        let three = rayon::ThreadPoolBuilder::new().num_threads(3).build().unwrap().install(run);
        assert!(one == three, "one thread and three differ");
    }
}
