//! 3×3 convolutions with stride 2 and one pixel of zero padding as accumulated matrix products
//! over phase grids (docs/performance.md, "Strided and transposed 3×3 layers on the host",
//! "Transposed convolutions on the host").
//!
//! The stride-2 layer reads the zero-padded input `P` at `(2y + dy, 2x + dx)`. Split `P` into
//! its four phases `Q_ab[u, v] = P[2u + a, 2v + b]` (`a, b ∈ {0, 1}`), each stored channel-last
//! on a grid of `W_out + 1` positions a row: tap `(dy, dx)` reads phase `(dy mod 2, dx mod 2)`
//! at `(y + dy/2, x + dx/2)`, so for a block of output rows its operand is one contiguous
//! `[rows·(W_out + 1), C_in]` matrix of that phase, as in `crate::conv3x3` (the one column past
//! each row's end is computed and dropped). Taps `(dy, 0)` and `(dy, 2)` read the same phase one
//! position apart, so each kernel row is two products, six in all.
//!
//! A layer's input gradient is the adjoint of this, a stride-2 transposed convolution
//! (`crate::conv3x3_transposed2`), and a stride-2 transposed layer's input gradient is this
//! layer: `model::conv_backward` takes both.

use std::mem::MaybeUninit;

use rayon::prelude::*;

use crate::conv3x3::{InputMap, grid_to_planes, tap_kernels, with_map};
use crate::fresh;
use crate::math::{View, matmul_views};

/// The output size of the stride-2 layer on `n` rows (or columns): `⌈n/2⌉`.
pub fn out_size(n: usize) -> usize {
    n.div_ceil(2)
}

/// `x: [B, C_in, H, W]` (row-major) and Burn's `[O, C_in, 3, 3]` weights, optional bias `[O]`,
/// `input` applied to `x` as it is read → `[B, O, ⌈H/2⌉, ⌈W/2⌉]`; blocks of rows side by side.
pub fn forward(
    x: &[f32],
    weights: &[f32],
    bias: Option<&[f32]>,
    (b, cin, h, w): (usize, usize, usize, usize),
    input: InputMap,
) -> Vec<f32> {
    let o = weights.len() / (cin * 9);
    assert_eq!(weights.len(), o * cin * 9, "conv3x3_stride2: weights are not [O, C_in, 3, 3]");
    assert_eq!(x.len(), b * cin * h * w, "conv3x3_stride2: input is not [B, C_in, H, W]");
    // Per kernel row, taps (dy, 0) and (dy, 2) then (dy, 1): the first two read adjacent
    // positions of the same phase, so they are one product over a `[positions, 2·C_in]` window
    // (`math::View`) with their kernels stacked.
    let taps: Vec<f32> = {
        let t = tap_kernels(weights, cin); // [9, C_in, O]
        [0, 2, 1, 3, 5, 4, 6, 8, 7].iter().flat_map(|&k| &t[k * cin * o..(k + 1) * cin * o]).copied().collect()
    };
    let bias = bias.map_or_else(|| vec![0.0; o], <[f32]>::to_vec);
    let (oh, ow) = (out_size(h), out_size(w));
    let qw = ow + 1;
    let write = |out: &mut [MaybeUninit<f32>]| {
        for (image, out) in x.chunks_exact(cin * h * w).zip(out.chunks_exact_mut(o * oh * ow)) {
            let phases: Vec<Vec<f32>> =
                (0..4).into_par_iter().map(|p| phase_grid(image, cin, h, w, p, input)).collect();
            let convolve = |y0: usize, n_rows: usize, acc: &mut [f32]| {
                let m = n_rows * qw;
                for dy in 0..3 {
                    let start = (y0 + dy / 2) * qw;
                    let kernels = &taps[3 * dy * cin * o..3 * (dy + 1) * cin * o];
                    let (pair, middle) = kernels.split_at(2 * cin * o);
                    let even = &phases[(dy % 2) * 2][start * cin..(start + m + 1) * cin];
                    matmul_views(acc, View::rows(even, cin), View::rows(pair, o), m, 2 * cin, o, dy > 0);
                    let odd = &phases[(dy % 2) * 2 + 1][start * cin..(start + m) * cin];
                    matmul_views(acc, View::rows(odd, cin), View::rows(middle, o), m, cin, o, true);
                }
            };
            grid_to_planes(out, (oh, ow), qw, &bias, convolve);
        }
    };
    // SAFETY: `grid_to_planes` writes each image's `[O, H_out, W_out]` whole.
    unsafe { fresh::filled(b * o * oh * ow, write) }
}

/// Phase `p = 2a + b` of one zero-padded image `[C, H, W]`, channel-last:
/// `[(H_out + 1)·(W_out + 1) + 1, C]` with `Q[u, v] = map(x[2u + a − 1, 2v + b − 1])` (zero
/// outside the image; the extra position keeps the last block's last tap inside the buffer).
pub(crate) fn phase_grid(image: &[f32], c: usize, h: usize, w: usize, p: usize, map: InputMap) -> Vec<f32> {
    with_map!(map, f => phase_grid_with(image, (c, h, w), p, f))
}

fn phase_grid_with(image: &[f32], (c, h, w): (usize, usize, usize), p: usize, f: impl Fn(f32) -> f32) -> Vec<f32> {
    let (a, b) = (p / 2, p % 2);
    let qw = out_size(w) + 1;
    let rows = out_size(h) + 1;
    // Columns `v` of a row that read the image, `x = 2v + b − 1` in `0..w`: from `1 − b`, below
    // `(w − b)/2 + 1` (and the grid's width).
    let (v_lo, v_hi) = (1 - b, ((w - b) / 2 + 1).min(qw));
    let write = |q: &mut [MaybeUninit<f32>]| {
        let (grid, extra) = q.split_at_mut(rows * qw * c);
        fresh::fill(extra, 0.0);
        for (u, row) in grid.chunks_exact_mut(qw * c).enumerate() {
            let Some(y) = (2 * u + a).checked_sub(1).filter(|&y| y < h) else {
                fresh::fill(row, 0.0);
                continue;
            };
            fresh::fill(&mut row[..v_lo * c], 0.0);
            fresh::fill(&mut row[v_hi * c..], 0.0);
            // Eight positions at a time for every channel, as `crate::conv3x3::pad_channel_last`.
            for v0 in (v_lo..v_hi).step_by(8) {
                let n = 8.min(v_hi - v0);
                let dst = &mut row[v0 * c..(v0 + n) * c];
                for ci in 0..c {
                    let src = &image[(ci * h + y) * w + 2 * v0 + b - 1..];
                    for (j, d) in dst.chunks_exact_mut(c).enumerate() {
                        d[ci].write(f(src[2 * j]));
                    }
                }
            }
        }
    };
    // SAFETY: every row is written whole: zeros where it reads no image value (a row outside
    // the image, the columns before `v_lo` and from `v_hi`), the image's values between; the
    // extra position is zeros.
    unsafe { fresh::filled((rows * qw + 1) * c, write) }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv3x3::tests::values;
    use crate::testing::assert_close;

    /// A direct 3×3 stride-2 convolution with one pixel of zero padding, in f64.
    fn direct(x: &[f32], w: &[f32], bias: &[f32], (b, cin, h, wd): (usize, usize, usize, usize)) -> Vec<f32> {
        let o = bias.len();
        let (oh, ow) = (out_size(h), out_size(wd));
        let mut out = vec![0.0; b * o * oh * ow];
        for n in 0..b {
            for oc in 0..o {
                for y in 0..oh {
                    for x0 in 0..ow {
                        let mut acc = bias[oc] as f64;
                        for ci in 0..cin {
                            for dy in 0..3 {
                                for dx in 0..3 {
                                    let (yy, xx) = ((2 * y + dy) as isize - 1, (2 * x0 + dx) as isize - 1);
                                    if yy < 0 || xx < 0 || yy >= h as isize || xx >= wd as isize {
                                        continue;
                                    }
                                    let v = x[((n * cin + ci) * h + yy as usize) * wd + xx as usize] as f64;
                                    acc += v * w[((oc * cin + ci) * 3 + dy) * 3 + dx] as f64;
                                }
                            }
                        }
                        out[((n * o + oc) * oh + y) * ow + x0] = acc as f32;
                    }
                }
            }
        }
        out
    }

    #[test]
    fn equals_the_direct_convolution() {
        // Even and odd sizes; one row, one column; rows that do not fill whole blocks; a bias
        // and none.
        for (i, (shape, o, with_bias)) in [
            ((2, 5, 8, 10), 3, true),
            ((1, 8, 7, 9), 4, true),
            ((1, 3, 1, 40), 2, false),
            ((1, 4, 33, 1), 5, true),
            ((2, 16, 64, 96), 16, true),
        ]
        .into_iter()
        .enumerate()
        {
            let (b, cin, h, w) = shape;
            let x = values(b * cin * h * w, i as u64);
            let wt = values(o * cin * 9, 100 + i as u64);
            let bias = if with_bias { values(o, 200 + i as u64) } else { vec![0.0; o] };
            let got = forward(&x, &wt, with_bias.then_some(&bias[..]), shape, InputMap::Identity);
            assert_close(&got, &direct(&x, &wt, &bias, shape), &format!("{shape:?} → {o}"));
            let got = forward(&x, &wt, with_bias.then_some(&bias[..]), shape, InputMap::Relu);
            let rectified: Vec<f32> = x.iter().map(|v| v.max(0.0)).collect();
            assert_close(&got, &direct(&rectified, &wt, &bias, shape), &format!("ReLU {shape:?} → {o}"));
        }
    }
}
