//! The logistic function, `tanh` and the attention's feature map `φ` over a whole tensor's
//! values, and their gradients from the output: blocks side by side, each compiled for AVX2
//! where the CPU has it.
//!
//! flex evaluates `sigmoid` and `tanh` one element at a time on one core with libm, and Burn's
//! autodiff evaluates them again in the backward pass (docs/performance.md, "Element-wise
//! functions on one core"). GCMF's ConvGRU applies both to every gate of every pixel in
//! training, GCMF's attention `φ` to its queries and keys. These take one pass forward
//! (`crate::math`'s `logistic`, `tanh` and `feature_map`) and one backward from the saved output:
//! `dx = dy·y·(1 − y)` for `y = σ(x)`, `dx = dy·(1 − y²)` for `y = tanh x`, and for
//! `y = φ(x) = e^min(x, 0) + max(x, 0)` `dx = dy·min(y, 1)` (`crate::math::feature_map_slope`).

use std::mem::MaybeUninit;

use rayon::prelude::*;

use crate::fresh;
use crate::math::{feature_map, feature_map_slope, logistic, tanh};
use crate::simd::with_simd_paths;

/// Values per task.
const BLOCK: usize = 16_384;

/// The function.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Function {
    /// `σ(x) = 1 / (1 + e^−x)`.
    Logistic,
    /// `tanh x`.
    Tanh,
    /// `φ(x) = elu(x) + 1 = e^min(x, 0) + max(x, 0)`, linear attention's feature map.
    Phi,
}

impl Function {
    /// `f(x)` for every value of `x`.
    pub fn forward(self, x: &[f32]) -> Vec<f32> {
        let write = |y: &mut [MaybeUninit<f32>]| {
            (y.par_chunks_mut(BLOCK).zip(x.par_chunks(BLOCK))).for_each(|(yb, xb)| self.values(yb, xb));
        };
        // SAFETY: the blocks cover `y` and `values` writes each whole.
        unsafe { fresh::filled(x.len(), write) }
    }

    /// The input gradient for the output gradient `dy`, from the output `y` (`y` and `dy` the
    /// same length).
    pub fn backward(self, y: &[f32], dy: &[f32]) -> Vec<f32> {
        assert_eq!(y.len(), dy.len(), "activation: the output and its gradient differ in length");
        let write = |dx: &mut [MaybeUninit<f32>]| {
            (dx.par_chunks_mut(BLOCK).zip(y.par_chunks(BLOCK).zip(dy.par_chunks(BLOCK))))
                .for_each(|(db, (yb, gb))| self.gradients(db, yb, gb));
        };
        // SAFETY: the blocks cover `dx` and `gradients` writes each whole.
        unsafe { fresh::filled(y.len(), write) }
    }

    with_simd_paths!(values, values_avx2, values_avx512, (y: &mut [MaybeUninit<f32>], x: &[f32]) -> (), values_body);
    with_simd_paths!(gradients, gradients_avx2, gradients_avx512, (dx: &mut [MaybeUninit<f32>], y: &[f32], dy: &[f32]) -> (), gradients_body);

    #[inline(always)]
    fn values_body(&self, y: &mut [MaybeUninit<f32>], x: &[f32]) {
        match self {
            Function::Logistic => y.iter_mut().zip(x).for_each(|(y, &x)| _ = y.write(logistic(x))),
            Function::Tanh => y.iter_mut().zip(x).for_each(|(y, &x)| _ = y.write(tanh(x))),
            Function::Phi => y.iter_mut().zip(x).for_each(|(y, &x)| _ = y.write(feature_map(x))),
        }
    }

    #[inline(always)]
    fn gradients_body(&self, dx: &mut [MaybeUninit<f32>], y: &[f32], dy: &[f32]) {
        let pairs = dx.iter_mut().zip(y.iter().zip(dy));
        match self {
            Function::Logistic => pairs.for_each(|(d, (&y, &g))| _ = d.write(g * (y * (1.0 - y)))),
            Function::Tanh => pairs.for_each(|(d, (&y, &g))| _ = d.write(g * (1.0 - y * y))),
            Function::Phi => pairs.for_each(|(d, (&y, &g))| _ = d.write(g * feature_map_slope(y))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{at_every_simd_level, values};

    /// Both functions and their gradients against f64, across several blocks and a ragged tail,
    /// at every vector level; NaN stays NaN.
    #[test]
    fn values_and_gradients_follow_the_definitions() {
        let n = 2 * BLOCK + 37;
        let mut x = values(n, 5, 12.0);
        x[3] = f32::NAN;
        let dy = values(n, 6, 1.0);
        at_every_simd_level(|level| {
            for f in [Function::Logistic, Function::Tanh, Function::Phi] {
                let y = f.forward(&x);
                let dx = f.backward(&y, &dy);
                assert!(y[3].is_nan() && dx[3].is_nan(), "{f:?} at {level:?}: NaN");
                for i in (0..n).filter(|&i| i != 3) {
                    let v = x[i] as f64;
                    let (want, slope) = match f {
                        Function::Logistic => {
                            let s = 1.0 / (1.0 + (-v).exp());
                            (s, s * (1.0 - s))
                        }
                        Function::Tanh => (v.tanh(), 1.0 - v.tanh() * v.tanh()),
                        Function::Phi if v < 0.0 => (v.exp(), v.exp()),
                        Function::Phi => (v + 1.0, 1.0),
                    };
                    assert!((y[i] as f64 - want).abs() < 1e-6, "{f:?} at {level:?}: y[{i}] = {} vs {want}", y[i]);
                    let dwant = dy[i] as f64 * slope;
                    assert!((dx[i] as f64 - dwant).abs() < 1e-6, "{f:?} at {level:?}: dx[{i}] = {} vs {dwant}", dx[i]);
                }
            }
        });
    }
}
