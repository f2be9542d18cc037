//! A linear layer over rows, `y = x·W + b` (`x: [M, C_in]`, `W: [C_in, C_out]`, Burn's `Linear`
//! layout), forward and backward: `dx = dy·Wᵀ`, `dW = xᵀ·dy`, `db = Σ dy` over the rows.
//!
//! GCMF's attention layers apply their projections and MLPs to every pixel's row (`model`'s
//! `row_linear`). At the synthetic benchmark's size a layer is 1,536 to 24,576 rows of 16 or
//! 32 channels, and flex runs a product below 192³ multiply-adds on one core, its backward's
//! two products and the bias's column sum as well. Here the rows run in blocks
//! ([`crate::rows::block_rows`]) side by side: each block's product is a `gemm` call, the
//! bias is added while the block is in cache, and the backward pass takes a block's `dx`, its
//! part of `dW` and its column sums together. The blocks' parts are added in block order, so
//! the result does not depend on the number of threads.

use std::mem::MaybeUninit;

use rayon::prelude::*;

use crate::fresh;
use crate::math::matmul_t_fresh;
use crate::rows::{add_in_block_order, block_rows, blocks_or_empty};

/// A layer's parameters: `w: [C_in × C_out]`, the optional bias `[C_out]`.
#[derive(Clone, Copy, Debug)]
pub struct Linear<'a> {
    pub w: &'a [f32],
    pub b: Option<&'a [f32]>,
    pub cin: usize,
    pub cout: usize,
}

/// The gradients of a layer: `dx` (when asked for) `[M × C_in]`, `dw [C_in × C_out]`, `db
/// [C_out]` (with a bias).
#[derive(Clone, Debug)]
pub struct Grads {
    pub dx: Option<Vec<f32>>,
    pub dw: Vec<f32>,
    pub db: Option<Vec<f32>>,
}

impl Linear<'_> {
    fn check(&self, x: &[f32]) -> usize {
        assert!(self.cin > 0 && self.cout > 0, "linear: empty layer");
        assert_eq!(self.w.len(), self.cin * self.cout, "linear: weight is not [cin × cout]");
        assert!(self.b.is_none_or(|b| b.len() == self.cout), "linear: bias not [cout]");
        assert!(x.len().is_multiple_of(self.cin) && !x.is_empty(), "linear: x is not [M × cin], M ≥ 1");
        x.len() / self.cin
    }

    /// `x: [M × C_in]` → `x·W + b: [M × C_out]`.
    pub fn forward(&self, x: &[f32]) -> Vec<f32> {
        let m = self.check(x);
        let (cin, cout, block) = (self.cin, self.cout, block_rows(m));
        let blocks = |y: &mut [MaybeUninit<f32>]| {
            (y.par_chunks_mut(block * cout).zip(x.par_chunks(block * cin))).for_each(|(yb, xb)| {
                let yb = matmul_t_fresh(yb, xb, false, self.w, false, xb.len() / cin, cin, cout);
                if let Some(b) = self.b {
                    for row in yb.chunks_exact_mut(cout) {
                        row.iter_mut().zip(b).for_each(|(y, b)| *y += b);
                    }
                }
            })
        };
        // SAFETY: the blocks cover `y`, and `matmul_t_fresh` writes each whole.
        unsafe { fresh::filled(m * cout, blocks) }
    }

    /// The gradients for the output gradient `dy: [M × C_out]` at the forward's input `x`; `dx`
    /// only when `need_dx`.
    pub fn backward(&self, x: &[f32], dy: &[f32], need_dx: bool) -> Grads {
        let m = self.check(x);
        let (cin, cout, block) = (self.cin, self.cout, block_rows(m));
        assert_eq!(dy.len(), m * cout, "linear: dy is not [M × cout]");
        let mut parts: Vec<(Vec<f32>, Vec<f64>)> = Vec::new();
        let blocks = |dx: &mut [MaybeUninit<f32>]| {
            let dx_blocks = blocks_or_empty(dx, block * cin, m.div_ceil(block));
            parts = (dy.par_chunks(block * cout).zip(x.par_chunks(block * cin)).zip(dx_blocks.into_par_iter()))
                .map(|((gb, xb), dxb)| {
                    let rows = xb.len() / cin;
                    // SAFETY: `matmul_t_fresh` writes `dw` whole.
                    let dw = unsafe {
                        fresh::filled(cin * cout, |dw| {
                            matmul_t_fresh(dw, xb, true, gb, false, cin, rows, cout);
                        })
                    };
                    if !dxb.is_empty() {
                        matmul_t_fresh(dxb, gb, false, self.w, true, rows, cout, cin);
                    }
                    // With a bias, the block's column sums; without, none.
                    let mut db = Vec::new();
                    if self.b.is_some() {
                        db.resize(cout, 0.0f64);
                        for row in gb.chunks_exact(cout) {
                            db.iter_mut().zip(row).for_each(|(s, &g)| *s += g as f64);
                        }
                    }
                    (dw, db)
                })
                .collect();
        };
        // SAFETY: with `need_dx` the blocks cover `dx` and `matmul_t_fresh` writes each whole;
        // without it `dx` is empty.
        let dx = unsafe { fresh::filled(if need_dx { m * cin } else { 0 }, blocks) };
        let (dw, db) = add_in_block_order(&parts, cin * cout, cout);
        let db = self.b.map(|_| db.into_iter().map(|s| s as f32).collect());
        Grads { dx: need_dx.then_some(dx), dw, db }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{assert_close, assert_close_scaled, values};

    /// The layer and its gradients written out in f64: `(y, dx, dw, db)`.
    fn reference(l: &Linear, x: &[f32], dy: &[f32]) -> [Vec<f32>; 4] {
        let (cin, cout, m) = (l.cin, l.cout, x.len() / l.cin);
        let (x, w) = (|r: usize, k: usize| x[r * cin + k] as f64, |k: usize, c: usize| l.w[k * cout + c] as f64);
        let g = |r: usize, c: usize| dy[r * cout + c] as f64;
        let bias = |c: usize| l.b.map_or(0.0, |b| b[c] as f64);
        let f32s = |v: Vec<f64>| v.into_iter().map(|v| v as f32).collect::<Vec<f32>>();
        let y = (0..m * cout).map(|i| bias(i % cout) + (0..cin).map(|k| x(i / cout, k) * w(k, i % cout)).sum::<f64>());
        let dx = (0..m * cin).map(|i| (0..cout).map(|c| g(i / cin, c) * w(i % cin, c)).sum::<f64>());
        let dw = (0..cin * cout).map(|i| (0..m).map(|r| x(r, i / cout) * g(r, i % cout)).sum::<f64>());
        let db = (0..cout).map(|c| (0..m).map(|r| g(r, c)).sum::<f64>());
        [f32s(y.collect()), f32s(dx.collect()), f32s(dw.collect()), f32s(db.collect())]
    }

    /// Forward and gradients equal the layer written out, with and without a bias, for a layer
    /// of one block and of several (the attention layers' widths, a ragged last block).
    #[test]
    fn forward_and_gradients_equal_the_definition() {
        for (m, cin, cout, bias) in
            [(7, 3, 5, true), (1_537, 16, 16, true), (5_000, 32, 16, false), (300, 64, 32, true)]
        {
            let x = values(m * cin, 1, 1.0);
            let w = values(cin * cout, 2, 0.5);
            let b = values(cout, 3, 0.2);
            let dy = values(m * cout, 4, 1.0);
            let l = Linear { w: &w, b: bias.then_some(&b[..]), cin, cout };
            let [y, dx, dw, db] = reference(&l, &x, &dy);
            let what = |s: &str| format!("{s}, {m} rows, {cin} → {cout}, bias {bias}");
            assert_close(&l.forward(&x), &y, &what("y"));
            let g = l.backward(&x, &dy, true);
            assert_close(g.dx.as_deref().unwrap(), &dx, &what("dx"));
            assert_close_scaled(&g.dw, &dw, &what("dw"));
            match g.db {
                Some(got) => assert_close_scaled(&got, &db, &what("db")),
                None => assert!(!bias, "{}", what("db missing")),
            }
            assert!(l.backward(&x, &dy, false).dx.is_none());
        }
    }

    /// The result is the same bit for bit whatever the number of threads.
    #[test]
    fn the_result_does_not_depend_on_the_threads() {
        let (m, cin, cout) = (3_001, 16, 32);
        let (x, w, b, dy) =
            (values(m * cin, 5, 1.0), values(cin * cout, 6, 0.5), values(cout, 7, 0.1), values(m * cout, 8, 1.0));
        let l = Linear { w: &w, b: Some(&b), cin, cout };
        let run = || {
            let g = l.backward(&x, &dy, true);
            (l.forward(&x), g.dx.unwrap(), g.dw, g.db.unwrap())
        };
        let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap().install(run);
        let three = rayon::ThreadPoolBuilder::new().num_threads(3).build().unwrap().install(run);
        assert!(one == three, "one thread and three differ");
    }
}
