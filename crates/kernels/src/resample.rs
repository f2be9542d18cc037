//! Bilinear up-sampling by an integer factor with `align_corners = true` (as MSG-CHN, and
//! PyTorch's `F.interpolate(mode='bilinear', align_corners=True)`), planes side by side: each
//! plane's rows are interpolated along the width, then the rows are mixed
//! (docs/performance.md, "ConvGRU, tails and up-sampling on the host").

use std::mem::MaybeUninit;

use rayon::prelude::*;

use crate::fresh;

/// For each of `n_out` samples of an axis of `n`, corners aligned: the two source samples and
/// the weight of the second. Output `i` reads source position `i·(n − 1)/(n_out − 1)`.
pub fn taps(n: usize, n_out: usize) -> Vec<(usize, usize, f32)> {
    let scale = if n_out > 1 { (n - 1) as f64 / (n_out - 1) as f64 } else { 0.0 };
    (0..n_out)
        .map(|i| {
            let src = i as f64 * scale;
            let i0 = (src.floor() as usize).min(n - 1);
            (i0, (i0 + 1).min(n - 1), (src - i0 as f64) as f32)
        })
        .collect()
}

/// `x: [planes, h, w]` → `[planes, f·h, f·w]`.
pub fn upsample(x: &[f32], planes: usize, h: usize, w: usize, factor: usize) -> Vec<f32> {
    assert_eq!(x.len(), planes * h * w, "upsample: input is not [planes, h, w]");
    let (ho, wo) = (h * factor, w * factor);
    let (rows, cols) = (taps(h, ho), taps(w, wo));
    let write = |out: &mut [MaybeUninit<f32>]| {
        out.par_chunks_mut(ho * wo).zip(x.par_chunks(h * w)).for_each(|(o, plane)| {
            let mut wide = vec![0.0f32; h * wo]; // [h, wo]
            for (row, src_row) in wide.chunks_exact_mut(wo).zip(plane.chunks_exact(w)) {
                for (v, &(lo, hi, t)) in row.iter_mut().zip(&cols) {
                    let a = src_row[lo];
                    *v = a + (src_row[hi] - a) * t;
                }
            }
            for (row, &(lo, hi, t)) in o.chunks_exact_mut(wo).zip(&rows) {
                let (a, b) = (&wide[lo * wo..(lo + 1) * wo], &wide[hi * wo..(hi + 1) * wo]);
                for ((v, &a), &b) in row.iter_mut().zip(a).zip(b) {
                    v.write(a + (b - a) * t);
                }
            }
        });
    };
    if planes * ho * wo == 0 {
        return Vec::new();
    }
    // SAFETY: each of the `planes` output planes is written row by row, all `ho` rows of `wo`.
    unsafe { fresh::filled(planes * ho * wo, write) }
}

/// The adjoint of [`upsample`] (its backward pass): `g: [planes, f·h, f·w]` → `[planes, h, w]`,
/// each output-gradient value shared between its two source samples as `(1 − t, t)`, the rows
/// first, then the columns (the forward's order reversed), planes side by side.
pub fn upsample_adjoint(g: &[f32], planes: usize, h: usize, w: usize, factor: usize) -> Vec<f32> {
    let (ho, wo) = (h * factor, w * factor);
    assert_eq!(g.len(), planes * ho * wo, "upsample_adjoint: gradient is not [planes, f·h, f·w]");
    let (rows, cols) = (taps(h, ho), taps(w, wo));
    let mut out = vec![0.0f32; planes * h * w];
    out.par_chunks_mut(h * w).zip(g.par_chunks(ho * wo)).for_each(|(o, plane)| {
        let mut wide = vec![0.0f32; h * wo]; // [h, wo]
        for (row, &(lo, hi, t)) in plane.chunks_exact(wo).zip(&rows) {
            for (x, &v) in row.iter().enumerate() {
                wide[lo * wo + x] += v - v * t;
                wide[hi * wo + x] += v * t;
            }
        }
        for (dst, src_row) in o.chunks_exact_mut(w).zip(wide.chunks_exact(wo)) {
            for (&v, &(lo, hi, t)) in src_row.iter().zip(&cols) {
                dst[lo] += v - v * t;
                dst[hi] += v * t;
            }
        }
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv3x3::tests::values;
    use crate::testing::assert_close;

    /// Bilinear interpolation with aligned corners, written per output pixel.
    #[test]
    fn equals_bilinear_with_aligned_corners() {
        for (planes, h, w, f) in [(3, 4, 5, 2), (1, 1, 6, 4), (2, 7, 1, 2)] {
            let x = values(planes * h * w, (h * w) as u64);
            let (ho, wo) = (h * f, w * f);
            let at = |p: usize, y: usize, x0: usize| x[(p * h + y) * w + x0] as f64;
            let pos = |i: usize, n: usize, n_out: usize| {
                if n_out > 1 { i as f64 * (n - 1) as f64 / (n_out - 1) as f64 } else { 0.0 }
            };
            let mut want = vec![0.0f32; planes * ho * wo];
            for (p, y, x0) in (0..planes).flat_map(|p| (0..ho).flat_map(move |y| (0..wo).map(move |x0| (p, y, x0)))) {
                let (sy, sx) = (pos(y, h, ho), pos(x0, w, wo));
                let (y0, x1) = (sy.floor() as usize, sx.floor() as usize);
                let (y1, x2) = ((y0 + 1).min(h - 1), (x1 + 1).min(w - 1));
                let (ty, tx) = (sy - y0 as f64, sx - x1 as f64);
                let top = at(p, y0, x1) * (1.0 - tx) + at(p, y0, x2) * tx;
                let bottom = at(p, y1, x1) * (1.0 - tx) + at(p, y1, x2) * tx;
                want[(p * ho + y) * wo + x0] = (top * (1.0 - ty) + bottom * ty) as f32;
            }
            assert_close(&upsample(&x, planes, h, w, f), &want, &format!("{h}×{w} ×{f}"));
        }
    }

    /// `⟨upsample(x), g⟩ = ⟨x, upsample_adjoint(g)⟩`, and the adjoint of each basis vector is
    /// the matching column of the up-sampling written as a matrix.
    #[test]
    fn the_adjoint_is_the_transpose() {
        for (planes, h, w, f) in [(3, 4, 5, 2), (1, 1, 6, 4), (2, 7, 1, 2), (2, 8, 12, 2)] {
            let n = planes * h * w;
            let m = n * f * f;
            let g = values(m, 3);
            let adj = upsample_adjoint(&g, planes, h, w, f);
            let want: Vec<f32> = (0..n)
                .map(|i| {
                    let mut e = vec![0.0; n];
                    e[i] = 1.0;
                    upsample(&e, planes, h, w, f).iter().zip(&g).map(|(&a, &b)| a as f64 * b as f64).sum::<f64>() as f32
                })
                .collect();
            assert_close(&adj, &want, &format!("{planes}×{h}×{w} ×{f}"));
        }
    }
}
