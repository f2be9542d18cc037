//! One layer of a shared MLP over rows, trained with batch statistics: `relu(BN(x·Wᵀ + b))`,
//! forward and backward. PMP-Net's set abstractions apply such a layer to every (centre,
//! neighbour) pair (PointNet++'s `Conv2d(1×1) → BatchNorm → ReLU`, docs/performance.md, "PMP-Net's
//! set abstraction on the host"): with the pairs as rows `[M, C]` the 1×1 convolution is a
//! matrix product and the norm's statistics are column sums, so the layer needs no change of
//! layout and one pass per block of rows for each of its parts, where Burn's ops take about
//! ten passes over the whole tensor and four transposing copies (`batch_norm_train` and its
//! backward reshape `[B, C, …]` to `[C, B·…]`).
//!
//! Batch norm in training (Ioffe & Szegedy 2015, Burn's `batch_norm_train`): per column `c`,
//! `μ_c = mean(y_c)`, `σ²_c = mean((y_c − μ_c)²)` (biased, as Burn's, which its running variance
//! also takes), `ŷ = (y − μ)/√(σ² + ε)`, `z = γ·ŷ + β`. Backward with `a = dz·[z > 0]`:
//! `dγ = Σ a·ŷ`, `dβ = Σ a`, `dy = γ/√(σ² + ε)·(a − mean(a) − ŷ·mean(a·ŷ))`, then the product's
//! `dW = dyᵀ·x`, `db = Σ dy`, `dx = dy·W`.
//!
//! Rows run in blocks of [`BLOCK`] side by side; the column sums are taken per block in `f64` and
//! added in block order, so the result does not depend on the number of threads.

use rayon::prelude::*;

use crate::math::matmul_t;
use crate::simd::with_avx2;

/// Rows per task. Fixed, so the sums' order (and the result, bit for bit) is the same on every
/// machine.
pub const BLOCK: usize = 2048;

/// A layer's parameters: `w: [cout × cin]` (a 1×1 convolution's weight), the optional bias
/// `[cout]`, the norm's `gamma`, `beta` `[cout]` and `eps`.
#[derive(Clone, Copy, Debug)]
pub struct Layer<'a> {
    pub w: &'a [f32],
    pub b: Option<&'a [f32]>,
    pub gamma: &'a [f32],
    pub beta: &'a [f32],
    pub cin: usize,
    pub cout: usize,
    pub eps: f32,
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

    /// `x: [M × cin]` → `relu(BN(x·Wᵀ + b)): [M × cout]` with the batch's statistics, and what
    /// the backward pass needs.
    pub fn forward(&self, x: &[f32]) -> (Vec<f32>, Saved) {
        let m = self.check(x);
        let (cin, cout) = (self.cin, self.cout);
        let mut y = vec![0.0f32; m * cout];
        // The product per block, and the block's column sums while it is in cache.
        let sums: Vec<Vec<f64>> = y
            .par_chunks_mut(BLOCK * cout)
            .zip(x.par_chunks(BLOCK * cin))
            .map(|(yb, xb)| {
                let rows = xb.len() / cin;
                matmul_t(yb, xb, false, self.w, true, rows, cin, cout, false);
                self.bias_and_sums(yb)
            })
            .collect();
        let mean: Vec<f32> = add_in_order(sums, cout).iter().map(|s| (s / m as f64) as f32).collect();
        let squares: Vec<Vec<f64>> = y.par_chunks(BLOCK * cout).map(|yb| self.squared_deviations(yb, &mean)).collect();
        let var: Vec<f32> = add_in_order(squares, cout).iter().map(|s| (s / m as f64) as f32).collect();
        let inv = self.inv_std(&var);
        let mut out = vec![0.0f32; m * cout];
        y.par_chunks_mut(BLOCK * cout)
            .zip(out.par_chunks_mut(BLOCK * cout))
            .for_each(|(yb, ob)| self.normalise(yb, ob, &mean, &inv));
        (out, Saved { xhat: y, mean, var })
    }

    /// The gradients for the output gradient `dout: [M × cout]`, from the forward's input `x`
    /// and what it saved; `dx` only when `need_dx`. The output is not needed: its ReLU mask is
    /// `γ·ŷ + β > 0`, recomputed from `ŷ` exactly as the forward computed it.
    pub fn backward(&self, x: &[f32], saved: &Saved, dout: &[f32], need_dx: bool) -> Grads {
        let m = self.check(x);
        let (cin, cout) = (self.cin, self.cout);
        assert!(dout.len() == m * cout && saved.xhat.len() == m * cout, "linear_bn: sizes");
        // a = dz·[z > 0] (Burn's ReLU passes no gradient where its output is 0), and per block
        // its column sums Σ a (dβ) and Σ a·ŷ (dγ), in one pass.
        let mut a = vec![0.0f32; m * cout];
        let parts: Vec<(Vec<f64>, Vec<f64>)> = a
            .par_chunks_mut(BLOCK * cout)
            .zip(dout.par_chunks(BLOCK * cout))
            .zip(saved.xhat.par_chunks(BLOCK * cout))
            .map(|((ab, gb), hb)| self.relu_mask(ab, gb, hb))
            .collect();
        let (dbeta, dgamma): (Vec<_>, Vec<_>) = parts.into_iter().unzip();
        let (dbeta, dgamma) = (add_in_order(dbeta, cout), add_in_order(dgamma, cout));
        let inv = self.inv_std(&saved.var);
        let mean_a: Vec<f32> = dbeta.iter().map(|s| (s / m as f64) as f32).collect();
        let mean_ah: Vec<f32> = dgamma.iter().map(|s| (s / m as f64) as f32).collect();
        let scale: Vec<f32> = self.gamma.iter().zip(&inv).map(|(g, i)| g * i).collect();
        let means = Means { a: &mean_a, ah: &mean_ah, scale: &scale };
        // dy in place of a, and per block its part of dW and db.
        let parts: Vec<(Vec<f32>, Vec<f64>)> = a
            .par_chunks_mut(BLOCK * cout)
            .zip(saved.xhat.par_chunks(BLOCK * cout))
            .zip(x.par_chunks(BLOCK * cin))
            .map(|((ab, hb), xb)| {
                let rows = xb.len() / cin;
                let db = self.norm_backward(ab, hb, &means);
                let mut dw = vec![0.0f32; cout * cin];
                matmul_t(&mut dw, ab, true, xb, false, cout, rows, cin, false);
                (dw, db)
            })
            .collect();
        let mut dw = vec![0.0f32; cout * cin];
        let mut db = vec![0.0f64; cout];
        for (pw, pb) in &parts {
            dw.iter_mut().zip(pw).for_each(|(d, p)| *d += p);
            db.iter_mut().zip(pb).for_each(|(d, p)| *d += p);
        }
        let dx = need_dx.then(|| {
            let mut dx = vec![0.0f32; m * cin];
            dx.par_chunks_mut(BLOCK * cin).zip(a.par_chunks(BLOCK * cout)).for_each(|(xb, ab)| {
                let rows = ab.len() / cout;
                matmul_t(xb, ab, false, self.w, false, rows, cout, cin, false);
            });
            dx
        });
        let f = |v: Vec<f64>| v.into_iter().map(|s| s as f32).collect();
        Grads { dx, dw, db: f(db), dgamma: f(dgamma), dbeta: f(dbeta) }
    }

    // The passes over one block of rows `[rows × cout]`. Each row's loop runs over the columns,
    // so it is vectorised across them (eight lanes with AVX2); a column's sum still adds its
    // rows one at a time in order, in f64, so the sums are the same whatever the lane count.
    with_avx2!(bias_and_sums, bias_and_sums_avx2, (yb: &mut [f32]) -> Vec<f64>, bias_and_sums_body);
    with_avx2!(squared_deviations, squared_deviations_avx2, (yb: &[f32], mean: &[f32]) -> Vec<f64>, squared_deviations_body);
    with_avx2!(normalise, normalise_avx2, (yb: &mut [f32], ob: &mut [f32], mean: &[f32], inv: &[f32]) -> (), normalise_body);
    with_avx2!(relu_mask, relu_mask_avx2, (ab: &mut [f32], gb: &[f32], hb: &[f32]) -> (Vec<f64>, Vec<f64>), relu_mask_body);
    with_avx2!(norm_backward, norm_backward_avx2, (ab: &mut [f32], hb: &[f32], means: &Means) -> Vec<f64>, norm_backward_body);

    /// `y += b` per row (when the layer has a bias); returns `Σ_rows y` per column.
    #[inline(always)]
    fn bias_and_sums_body(&self, yb: &mut [f32]) -> Vec<f64> {
        let mut s = vec![0.0f64; self.cout];
        for row in yb.chunks_exact_mut(self.cout) {
            if let Some(b) = self.b {
                row.iter_mut().zip(b).for_each(|(v, b)| *v += b);
            }
            s.iter_mut().zip(row.iter()).for_each(|(s, &v)| *s += v as f64);
        }
        s
    }

    /// `Σ_rows (y − μ)²` per column, each square in f32.
    #[inline(always)]
    fn squared_deviations_body(&self, yb: &[f32], mean: &[f32]) -> Vec<f64> {
        let mut s = vec![0.0f64; self.cout];
        for row in yb.chunks_exact(self.cout) {
            s.iter_mut().zip(row).zip(mean).for_each(|((s, &v), &mu)| {
                let d = v - mu;
                *s += (d * d) as f64;
            });
        }
        s
    }

    /// `ŷ = (y − μ)·inv` in place of `y`, and `out = max(γ·ŷ + β, 0)`.
    #[inline(always)]
    fn normalise_body(&self, yb: &mut [f32], ob: &mut [f32], mean: &[f32], inv: &[f32]) {
        let per_column = || mean.iter().zip(inv).zip(self.gamma.iter().zip(self.beta));
        for (yr, or) in yb.chunks_exact_mut(self.cout).zip(ob.chunks_exact_mut(self.cout)) {
            yr.iter_mut().zip(or.iter_mut()).zip(per_column()).for_each(|((y, o), ((&mu, &inv), (&g, &b)))| {
                let h = (*y - mu) * inv;
                *y = h;
                *o = (g * h + b).max(0.0);
            });
        }
    }

    /// `a = dz·[γ·ŷ + β > 0]` in place (`ab`, from `dz` in `gb`); returns `(Σ a, Σ a·ŷ)` per
    /// column.
    #[inline(always)]
    fn relu_mask_body(&self, ab: &mut [f32], gb: &[f32], hb: &[f32]) -> (Vec<f64>, Vec<f64>) {
        let cout = self.cout;
        let (mut sa, mut sah) = (vec![0.0f64; cout], vec![0.0f64; cout]);
        for ((ar, gr), hr) in ab.chunks_exact_mut(cout).zip(gb.chunks_exact(cout)).zip(hb.chunks_exact(cout)) {
            let per_column = self.gamma.iter().zip(self.beta).zip(sa.iter_mut().zip(sah.iter_mut()));
            ar.iter_mut().zip(gr).zip(hr).zip(per_column).for_each(|(((a, &g), &h), ((&gm, &bt), (sa, sah)))| {
                let v = if gm * h + bt > 0.0 { g } else { 0.0 };
                *a = v;
                *sa += v as f64;
                *sah += (v * h) as f64;
            });
        }
        (sa, sah)
    }

    /// `dy = γ/√(σ² + ε)·(a − mean(a) − ŷ·mean(a·ŷ))` in place of `a`; returns `Σ dy` per
    /// column.
    #[inline(always)]
    fn norm_backward_body(&self, ab: &mut [f32], hb: &[f32], means: &Means) -> Vec<f64> {
        let mut db = vec![0.0f64; self.cout];
        for (ar, hr) in ab.chunks_exact_mut(self.cout).zip(hb.chunks_exact(self.cout)) {
            let per_column = means.a.iter().zip(means.ah).zip(means.scale.iter().zip(db.iter_mut()));
            ar.iter_mut().zip(hr).zip(per_column).for_each(|((a, &h), ((&ma, &mah), (&sc, db)))| {
                let d = sc * (*a - ma - h * mah);
                *a = d;
                *db += d as f64;
            });
        }
        db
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
            (0..m * cout).map(|i| (l.gamma[i % cout] as f64 * xhat[i] + l.beta[i % cout] as f64).max(0.0)).collect();
        (out, xhat, mean, var)
    }

    /// Over more rows than a block (so the blocks' sums are added), with and without a bias: the
    /// output, `ŷ` and the statistics equal the layer written out in f64, and every gradient
    /// equals the central difference of `L = Σ out·g` in f64 (the reference is smooth away from
    /// the ReLU's kink; the test's rows stay at least 1e-3 from it).
    #[test]
    fn forward_and_gradients_equal_the_definition() {
        let (m, cin, cout) = (BLOCK + 357, 5, 4);
        let x = values(m * cin, 1, 1.0);
        let w = values(cout * cin, 2, 0.7);
        let b = values(cout, 3, 0.3);
        let gamma: Vec<f32> = values(cout, 4, 0.5).iter().map(|v| v + 1.0).collect();
        let beta = values(cout, 5, 0.4);
        let g = values(m * cout, 6, 1.0);
        for bias in [Some(b.as_slice()), None] {
            let l = Layer { w: &w, b: bias, gamma: &gamma, beta: &beta, cin, cout, eps: 1e-5 };
            let (out, saved) = l.forward(&x);
            let x64: Vec<f64> = x.iter().map(|&v| v as f64).collect();
            let (want, xhat, mean, var) = reference(&l, &x64, m);
            let close = |a: &[f32], b: &[f64], tol: f64, what: &str| {
                let worst = a.iter().zip(b).map(|(a, b)| (*a as f64 - b).abs()).fold(0.0, f64::max);
                assert!(worst <= tol, "{what}: worst difference {worst:e}");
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
                            .map(|r| (gm[c] * (y[r * coutu + c] - mu) * is + bt[c]).max(0.0) * g[r * coutu + c] as f64)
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
                        "{what}[{i}]: {} against {want}",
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

    /// The result is the same bit for bit whatever the number of threads.
    #[test]
    fn the_result_does_not_depend_on_the_threads() {
        let (m, cin, cout) = (3 * BLOCK + 11, 6, 16);
        let x = values(m * cin, 7, 1.0);
        let w = values(cout * cin, 8, 0.5);
        let gamma = vec![1.0; cout];
        let beta = values(cout, 9, 0.2);
        let g = values(m * cout, 10, 1.0);
        let l = Layer { w: &w, b: None, gamma: &gamma, beta: &beta, cin, cout, eps: 1e-5 };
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
