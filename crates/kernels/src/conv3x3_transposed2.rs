//! 3×3 transposed convolutions with stride 2, one pixel of padding and an output padding of 0
//! or 1, as four phase products over the padded input (docs/performance.md, "Transposed
//! convolutions on the host").
//!
//! Output row `oy` of such a layer reads input row `iy` through kernel row `ky` where `oy = 2·iy
//! − 1 + ky`. An even row `2m` therefore takes only kernel row 1 at `iy = m`, an odd row `2m + 1`
//! kernel rows 0 (at `iy = m + 1`) and 2 (at `iy = m`); the columns alike. Each of the four
//! output phases `(oy mod 2, ox mod 2)` is then a stride-1 product over the input, one tap per
//! (row, column) pair of its kernel rows and columns, nine taps over the four phases. With the
//! input padded channel-last (`crate::conv3x3::pad_channel_last`), a tap's operand for a block of
//! phase rows is one contiguous `[rows·(W + 2), C_in]` matrix, as in `crate::conv3x3`, and an odd
//! column's two taps (input columns `n` and `n + 1`) one `[rows·(W + 2), 2·C_in]` window: six
//! products. The block's four results are interleaved into its output rows.
//!
//! The layer is MSG-CHN's up-sampling step, and it is also a stride-2 3×3 layer's input gradient
//! (the adjoint of `crate::conv3x3_stride2`, with output padding 1 for an even input size and 0
//! for an odd one): `model::conv_backward` takes both here.

use std::mem::MaybeUninit;

use rayon::prelude::*;

use crate::conv3x3::{InputMap, POSITIONS, pad_channel_last_mapped};
use crate::fresh;
use crate::math::{View, matmul_views};

/// The output size on `n` input rows (or columns) with output padding `pad_out`: `2·n − 1 +
/// pad_out`.
pub fn out_size(n: usize, pad_out: usize) -> usize {
    2 * n - 1 + pad_out
}

/// The kernel rows of output phase `a` (`oy mod 2`) with the input offset each reads at: `(k,
/// d)` with `iy = m + d` for output row `2m + a` (the columns are alike; `forward` takes an odd
/// column's two taps as one product).
fn phase_taps(a: usize) -> &'static [(usize, usize)] {
    if a == 0 { &[(1, 0)] } else { &[(0, 1), (2, 0)] }
}

/// `x: [B, C_in, H, W]` (row-major) and Burn's transposed weights `[C_in, O, 3, 3]`, optional
/// bias `[O]`, output padding `pad_out` per axis (each 0 or 1), `input` applied to `x` as it is
/// read → `[B, O, 2H − 1 + p_h, 2W − 1 + p_w]`. Every (image, block of rows) runs side by side.
pub fn forward(
    x: &[f32],
    weights: &[f32],
    bias: Option<&[f32]>,
    (b, cin, h, w): (usize, usize, usize, usize),
    pad_out: [usize; 2],
    input: InputMap,
) -> Vec<f32> {
    let o = weights.len() / (cin * 9);
    assert_eq!(weights.len(), cin * o * 9, "conv3x3_transposed2: weights are not [C_in, O, 3, 3]");
    assert_eq!(x.len(), b * cin * h * w, "conv3x3_transposed2: input is not [B, C_in, H, W]");
    assert!(h > 0 && w > 0 && pad_out.iter().all(|&p| p < 2), "conv3x3_transposed2: sizes");
    // Per kernel row, taps (ky, 2) and (ky, 0), then (ky, 1): an odd output column's two taps
    // read adjacent input columns (offsets 0 and 1), so they are one product over a
    // `[positions, 2·C_in]` window (`math::View`) with their kernels stacked.
    let taps: Vec<f32> = {
        let t = transposed_taps(weights, cin, o); // [9, C_in, O]
        [2, 0, 1, 5, 3, 4, 8, 6, 7].iter().flat_map(|&k| &t[k * cin * o..(k + 1) * cin * o]).copied().collect()
    };
    let bias = bias.map_or_else(|| vec![0.0; o], <[f32]>::to_vec);
    let (oh, ow) = (out_size(h, pad_out[0]), out_size(w, pad_out[1]));
    let qw = w + 2;
    // Phase rows per block: the block writes output rows `2·m0 .. 2·(m0 + n)`.
    let block = POSITIONS.div_ceil(qw).clamp(1, h);
    let blocks = h.div_ceil(block);
    let padded: Vec<Vec<f32>> =
        x.par_chunks_exact(cin * h * w).map(|image| pad_channel_last_mapped(image, cin, h, w, input)).collect();
    let write = |out: &mut [MaybeUninit<f32>]| {
        // Item (image, block)'s output rows of each channel: `items[i][oc]`.
        let mut items: Vec<Vec<&mut [MaybeUninit<f32>]>> = (0..b * blocks).map(|_| Vec::with_capacity(o)).collect();
        for (k, channel) in out.chunks_exact_mut(oh * ow).enumerate() {
            let image = k / o;
            for (j, its_rows) in channel.chunks_mut(2 * block * ow).enumerate() {
                items[image * blocks + j].push(its_rows);
            }
        }
        items.into_par_iter().enumerate().for_each_init(Vec::new, |acc: &mut Vec<f32>, (i, mut planes)| {
            let (image, m0) = (i / blocks, (i % blocks) * block);
            let n = block.min(h - m0);
            let m = n * qw;
            acc.resize(4 * m * o, 0.0);
            let p = &padded[image];
            for (phase, acc) in acc.chunks_exact_mut(m * o).enumerate() {
                let (a, c) = (phase / 2, phase % 2);
                // An even column's tap (kx = 1) or an odd column's two (kx = 2, 0): the kernels
                // from `3·ky + 2` or `3·ky`, and the window's width.
                let (first_tap, width) = if c == 0 { (2, cin) } else { (0, 2 * cin) };
                for (i, &(ky, dy)) in phase_taps(a).iter().enumerate() {
                    // Input row `m0 + dy` is padded row `m0 + dy + 1`, column 0 column 1.
                    let start = (m0 + dy + 1) * qw + 1;
                    let at = (3 * ky + first_tap) * cin * o;
                    let window = View::rows(&p[start * cin..(start + m - 1) * cin + width], cin);
                    matmul_views(acc, window, View::rows(&taps[at..at + width * o], o), m, width, o, i > 0);
                }
            }
            let rows_here = planes[0].len() / ow;
            interleave(&mut planes, acc, (rows_here, ow), m, qw, &bias);
        });
    };
    // SAFETY: `interleave` writes every value of each item's rows of every channel, and the items
    // cover each image's `[O, H', W']`.
    unsafe { fresh::filled(b * o * oh * ow, write) }
}

/// One block's output rows, `planes[oc]: [rows, ow]`, from its four phase results `acc: [4, m, O]`
/// (phase `2a + c` at grid position `r·qw + v` is output `(2r + a, 2v + c)`), with the bias added.
/// Eight positions of a phase at a time for every channel, as `crate::conv3x3::grid_to_planes`.
fn interleave(
    planes: &mut [&mut [MaybeUninit<f32>]],
    acc: &[f32],
    (rows, ow): (usize, usize),
    m: usize,
    qw: usize,
    bias: &[f32],
) {
    let o = bias.len();
    for y in 0..rows {
        let (r, a) = (y / 2, y % 2);
        for c in 0..2 {
            let cols = (ow + 1 - c) / 2; // output columns `2v + c` below `ow`
            let phase = &acc[(2 * a + c) * m * o..(2 * a + c + 1) * m * o];
            for v0 in (0..cols).step_by(8) {
                let k = 8.min(cols - v0);
                let rows_of = &phase[(r * qw + v0) * o..(r * qw + v0 + k) * o];
                for (oc, plane) in planes.iter_mut().enumerate() {
                    let dst = &mut plane[y * ow + 2 * v0 + c..];
                    for (j, row) in rows_of.chunks_exact(o).enumerate() {
                        dst[2 * j].write(row[oc] + bias[oc]);
                    }
                }
            }
        }
    }
}

/// Burn's transposed weights `[C_in, O, 3, 3]` → per tap `[C_in, O]`, taps in row-major order.
fn transposed_taps(weights: &[f32], cin: usize, o: usize) -> Vec<f32> {
    let mut taps = vec![0.0; 9 * cin * o];
    for (ci, per_in) in weights.chunks_exact(o * 9).enumerate() {
        for (co, kernel) in per_in.chunks_exact(9).enumerate() {
            for (t, &v) in kernel.iter().enumerate() {
                taps[(t * cin + ci) * o + co] = v;
            }
        }
    }
    taps
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv3x3::tests::values;
    use crate::testing::assert_close;

    /// A direct 3×3 stride-2 transposed convolution with padding 1, in f64: every input value
    /// scattered through every tap.
    fn direct(
        x: &[f32],
        w: &[f32],
        bias: &[f32],
        (b, cin, h, wd): (usize, usize, usize, usize),
        p: [usize; 2],
    ) -> Vec<f32> {
        let o = bias.len();
        let (oh, ow) = (out_size(h, p[0]), out_size(wd, p[1]));
        let mut out = vec![0.0f64; b * o * oh * ow];
        for n in 0..b {
            for (oc, &bv) in bias.iter().enumerate() {
                out[(n * o + oc) * oh * ow..(n * o + oc + 1) * oh * ow].iter_mut().for_each(|v| *v = bv as f64);
            }
            for ci in 0..cin {
                for iy in 0..h {
                    for ix in 0..wd {
                        let v = x[((n * cin + ci) * h + iy) * wd + ix] as f64;
                        for oc in 0..o {
                            for ky in 0..3 {
                                for kx in 0..3 {
                                    let (oy, ox) = ((2 * iy + ky) as isize - 1, (2 * ix + kx) as isize - 1);
                                    if oy < 0 || ox < 0 || oy >= oh as isize || ox >= ow as isize {
                                        continue;
                                    }
                                    let wv = w[((ci * o + oc) * 3 + ky) * 3 + kx] as f64;
                                    out[((n * o + oc) * oh + oy as usize) * ow + ox as usize] += v * wv;
                                }
                            }
                        }
                    }
                }
            }
        }
        out.into_iter().map(|v| v as f32).collect()
    }

    #[test]
    fn equals_the_direct_transposed_convolution() {
        // Both output paddings on each axis; one row, one column; more rows than one block
        // holds; a bias and none; MSG-CHN's shape at the benchmark's 1/2 scale.
        for (i, (shape, o, pad, with_bias)) in [
            ((2, 5, 4, 6), 3, [1, 1], true),
            ((1, 8, 7, 9), 4, [0, 0], true),
            ((2, 3, 5, 4), 6, [1, 0], false),
            ((1, 4, 3, 5), 2, [0, 1], true),
            ((1, 3, 1, 40), 2, [1, 1], false),
            ((1, 4, 33, 1), 5, [0, 1], true),
            ((3, 6, 70, 12), 7, [1, 1], true),
            ((4, 16, 32, 48), 16, [1, 1], true),
        ]
        .into_iter()
        .enumerate()
        {
            let (b, cin, h, w) = shape;
            let x = values(b * cin * h * w, i as u64);
            let wt = values(cin * o * 9, 100 + i as u64);
            let bias = if with_bias { values(o, 200 + i as u64) } else { vec![0.0; o] };
            let got = forward(&x, &wt, with_bias.then_some(&bias[..]), shape, pad, InputMap::Identity);
            assert_close(&got, &direct(&x, &wt, &bias, shape, pad), &format!("{shape:?} → {o}, {pad:?}"));
            let got = forward(&x, &wt, with_bias.then_some(&bias[..]), shape, pad, InputMap::Relu);
            let rectified: Vec<f32> = x.iter().map(|v| v.max(0.0)).collect();
            assert_close(&got, &direct(&rectified, &wt, &bias, shape, pad), &format!("ReLU {shape:?}, {pad:?}"));
        }
    }

    /// It is the adjoint of the stride-2 layer: `⟨conv(x), g⟩ = ⟨x, conv_t(g)⟩` with the same
    /// weights, output padding 1 for an even input size and 0 for an odd one.
    #[test]
    fn is_the_stride2_layers_adjoint() {
        use crate::conv3x3_stride2::{forward as stride2, out_size as half};
        for (i, (b, cin, h, w, o)) in [(2, 5, 8, 10, 3), (1, 4, 7, 9, 6), (1, 3, 6, 5, 2)].into_iter().enumerate() {
            let x = values(b * cin * h * w, 10 + i as u64);
            let wt = values(o * cin * 9, 20 + i as u64); // [O, C_in, 3, 3]: the transposed layer's [C_in', O']
            let (oh, ow) = (half(h), half(w));
            let g = values(b * o * oh * ow, 30 + i as u64);
            let y = stride2(&x, &wt, None, (b, cin, h, w), InputMap::Identity);
            let dx = forward(&g, &wt, None, (b, o, oh, ow), [1 - h % 2, 1 - w % 2], InputMap::Identity);
            assert_eq!(dx.len(), x.len());
            let dot = |u: &[f32], v: &[f32]| u.iter().zip(v).map(|(&p, &q)| p as f64 * q as f64).sum::<f64>();
            let (l, r) = (dot(&y, &g), dot(&x, &dx));
            assert!((l - r).abs() <= 1e-4 * l.abs().max(1.0), "{i}: {l} vs {r}");
        }
    }
}
