//! The weight gradient of a 2-D convolution (groups 1) as one matrix product per kernel
//! offset: `dW[:, :, ky, kx] = G · X_(ky,kx)ᵀ`, where `G` is the output gradient as
//! `[C_out, B·H_out·W_out]` and `X_(ky,kx)` the input samples that offset reads, `[C_in,
//! B·H_out·W_out]` (zero where it reads padding). The same arithmetic as Burn's autodiff, which
//! takes it as a convolution with the batch as input channels; on flex that convolution goes to a
//! direct kernel at small batches and widths (docs/performance.md, "The training step at the
//! benchmark's size").

use std::mem::MaybeUninit;

use rayon::prelude::*;

use crate::conv3x3::{InputMap, pad_channel_last};
use crate::conv3x3_stride2::phase_grid;
use crate::fresh;
use crate::math::{View, matmul_t, matmul_views};

/// A convolution's sizes: input `[batch, cin, h, w]`, kernel `[cout, cin, kh, kw]`, output
/// `[batch, cout, oh, ow]`, with its stride, zero padding (each side) and dilation per axis.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvShape {
    pub batch: usize,
    pub cin: usize,
    pub cout: usize,
    pub h: usize,
    pub w: usize,
    pub kh: usize,
    pub kw: usize,
    pub stride: [usize; 2],
    pub padding: [usize; 2],
    pub dilation: [usize; 2],
}

impl ConvShape {
    /// The output's height and width.
    pub fn out_size(&self) -> (usize, usize) {
        let out = |n: usize, k: usize, a: usize| {
            (n + 2 * self.padding[a]).saturating_sub(self.dilation[a] * (k - 1) + 1) / self.stride[a] + 1
        };
        (out(self.h, self.kh, 0), out(self.w, self.kw, 1))
    }
}

/// `dW` `[cout, cin, kh, kw]` (row-major) from the input `x` `[batch, cin, h, w]` and the output
/// gradient `g` `[batch, cout, oh, ow]`.
///
/// One `[cout, cin]` product per kernel offset and image, `G_b · X_b,(ky,kx)ᵀ` with `G_b = g[b]`
/// as `[cout, oh·ow]` (read in place) and `X_b,(ky,kx)` the samples of `x[b]` the offset reads
/// (`[cin, oh·ow]`; `x[b]` itself, not copied, for a 1×1 stride-1 kernel without padding), the
/// products run side by side and are summed per offset. A batch of 4 gives a 1×1 kernel four
/// tasks, so both cores of the development machine work on PMP-Net's pointwise layers too. A
/// 3×3 layer of stride 1 or 2 with one pixel of padding gathers no samples: its nine products
/// read the input on the grids its forward reads (padded channel-last, or the stride-2 layer's
/// phases) and the gradient laid on the same grid ([`gradient_grid`]), each built once per
/// image.
pub fn weight_grad(x: &[f32], g: &[f32], s: &ConvShape) -> Vec<f32> {
    let (oh, ow) = s.out_size();
    let plane = oh * ow;
    let image = s.cin * s.h * s.w;
    assert!(x.len() == s.batch * image && g.len() == s.batch * s.cout * plane, "weight_grad: sizes");
    let pointwise = s.kh == 1 && s.kw == 1 && s.stride == [1, 1] && s.padding == [0, 0] && (oh, ow) == (s.h, s.w);
    let base = (s.kh, s.kw) == (3, 3) && s.padding == [1, 1] && s.dilation == [1, 1];
    let grid = match s.stride {
        [1, 1] if base => Some(Grid::Same),
        [2, 2] if base => Some(Grid::Stride2),
        _ => None,
    };
    let offsets: Vec<(usize, usize)> = (0..s.kh).flat_map(|ky| (0..s.kw).map(move |kx| (ky, kx))).collect();
    // A 3×3 layer with stride 1 or 2: per image, the input on the forward's grids (padded
    // channel-last, or its four phases) and the gradient on the same grid ([`gradient_grid`]),
    // built once for the nine offsets.
    let grids: Vec<(Vec<Vec<f32>>, Vec<f32>)> = match grid {
        Some(layout) => (0..s.batch)
            .into_par_iter()
            .map(|b| {
                let (xb, gb) = (&x[b * image..][..image], &g[b * s.cout * plane..][..s.cout * plane]);
                match layout {
                    Grid::Same => (vec![pad_channel_last(xb, s.cin, s.h, s.w)], gradient_grid(gb, ow, 2)),
                    Grid::Stride2 => {
                        let phases = (0..4).map(|p| phase_grid(xb, s.cin, s.h, s.w, p, InputMap::Identity)).collect();
                        (phases, gradient_grid(gb, ow, 1))
                    }
                }
            })
            .collect(),
        None => Vec::new(),
    };
    // Offsets per product: a stride-1 3×3 layer's three offsets of one kernel row read adjacent
    // positions of the padded grid, so their operands side by side are one window `[positions,
    // 3·C_in]` with rows `C_in` apart (`math::View`), and one product gives the three.
    let per_task = if matches!(grid, Some(Grid::Same)) { 3 } else { 1 };
    let width = per_task * s.cin;
    let tasks: Vec<(usize, usize)> =
        (0..offsets.len()).step_by(per_task).flat_map(|o| (0..s.batch).map(move |b| (o, b))).collect();
    let partial: Vec<Vec<f32>> = tasks
        .par_iter()
        .map(|&(o, b)| {
            let gb = &g[b * s.cout * plane..][..s.cout * plane];
            let xb = &x[b * image..][..image];
            let mut prod = vec![0.0f32; s.cout * width];
            if let (Some(layout), Some((inputs, grid))) = (grid, grids.get(b)) {
                // Output (y, x) reads grid position (y + ky / f)·gw + x + kx / f of input grid
                // `phase` (f the stride, gw the grid's width).
                let (ky, kx) = offsets[o];
                let (gw, phase, start) = match layout {
                    Grid::Same => (ow + 2, 0, ky * (ow + 2) + kx),
                    Grid::Stride2 => (ow + 1, (ky % 2) * 2 + kx % 2, (ky / 2) * (ow + 1) + kx / 2),
                };
                let m = oh * gw;
                let rows = View::rows(&inputs[phase][start * s.cin..(start + m - 1) * s.cin + width], s.cin);
                matmul_views(&mut prod, View::rows(grid, m), rows, s.cout, m, width, false);
            } else if pointwise {
                matmul_t(&mut prod, gb, false, xb, true, s.cout, plane, s.cin, false);
            } else {
                let cols = offset_samples(xb, offsets[o], s, oh, ow);
                matmul_t(&mut prod, gb, false, &cols, true, s.cout, plane, s.cin, false);
            }
            prod
        })
        .collect();
    let mut dw = vec![0.0f32; s.cout * s.cin * s.kh * s.kw];
    for (&(o, _), prod) in tasks.iter().zip(&partial) {
        // `prod[co, j·C_in + ci]` is offset `o + j`'s.
        for (i, &v) in prod.iter().enumerate() {
            let (co, j, ci) = (i / width, (i % width) / s.cin, i % s.cin);
            let (ky, kx) = offsets[o + j];
            dw[((co * s.cin + ci) * s.kh + ky) * s.kw + kx] += v;
        }
    }
    dw
}

/// The grids a 3×3 layer's input is read on (`crate::conv3x3`, `crate::conv3x3_stride2`).
#[derive(Clone, Copy)]
enum Grid {
    /// Stride 1: padded channel-last, `W + 2` positions a row.
    Same,
    /// Stride 2: the four phases of the padded input, `W_out + 1` positions a row.
    Stride2,
}

/// One image's output gradient `[C_out, H_out, W_out]` on the grid of its layer's input, rows
/// of `W_out + extra` positions: each row followed by `extra` zeros (2 for a stride-1 layer's
/// padded grid, 1 for a stride-2 layer's phases). Output `(y, x)` reads one grid position per
/// kernel offset, at a fixed shift, so against that grid from the shifted position on, each
/// offset's weight gradient is one product with both operands read in place; the zeros drop
/// the positions past each row's end.
fn gradient_grid(gb: &[f32], w: usize, extra: usize) -> Vec<f32> {
    let write = |grid: &mut [MaybeUninit<f32>]| {
        for (dst, src) in grid.chunks_exact_mut(w + extra).zip(gb.chunks_exact(w)) {
            for (d, &v) in dst.iter_mut().zip(src) {
                d.write(v);
            }
            fresh::fill(&mut dst[w..], 0.0);
        }
    };
    if w == 0 {
        return Vec::new();
    }
    // SAFETY: each of the `gb.len() / w` rows of `w + extra` values gets its `w` values and
    // `extra` zeros.
    unsafe { fresh::filled(gb.len() / w * (w + extra), write) }
}

/// The samples of one image `xb` `[cin, h, w]` that kernel offset `(ky, kx)` reads at every
/// output site, `[cin, oh·ow]`, zero where it reads padding.
fn offset_samples(xb: &[f32], (ky, kx): (usize, usize), s: &ConvShape, oh: usize, ow: usize) -> Vec<f32> {
    let mut cols = vec![0.0f32; s.cin * oh * ow];
    // The output columns whose input column lies inside the image: ox·s + kx·d − p ∈ [0, w).
    let ix = |ox: usize| (ox * s.stride[1] + kx * s.dilation[1]) as isize - s.padding[1] as isize;
    let first = (0..ow).find(|&ox| ix(ox) >= 0).unwrap_or(ow);
    let last = (first..ow).take_while(|&ox| ix(ox) < s.w as isize).last().map_or(first, |ox| ox + 1);
    for ci in 0..s.cin {
        let src = &xb[ci * s.h * s.w..][..s.h * s.w];
        let dst = &mut cols[ci * oh * ow..][..oh * ow];
        for oy in 0..oh {
            let iy = (oy * s.stride[0] + ky * s.dilation[0]) as isize - s.padding[0] as isize;
            if iy < 0 || iy >= s.h as isize || first >= last {
                continue;
            }
            let row = &src[iy as usize * s.w..][..s.w];
            let out = &mut dst[oy * ow..][first..last];
            if s.stride[1] == 1 {
                let from = ix(first) as usize;
                out.copy_from_slice(&row[from..from + (last - first)]);
            } else {
                for (o, v) in out.iter_mut().zip(first..last) {
                    *o = row[ix(v) as usize];
                }
            }
        }
    }
    cols
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::assert_close;

    /// The definition, in f64: `dW[co, ci, ky, kx] = Σ_b,oy,ox g[b, co, oy, ox] · x[b, ci, iy, ix]`.
    fn direct(x: &[f32], g: &[f32], s: &ConvShape) -> Vec<f32> {
        let (oh, ow) = s.out_size();
        let mut dw = vec![0.0f32; s.cout * s.cin * s.kh * s.kw];
        for co in 0..s.cout {
            for ci in 0..s.cin {
                for ky in 0..s.kh {
                    for kx in 0..s.kw {
                        let mut acc = 0.0f64;
                        for b in 0..s.batch {
                            for oy in 0..oh {
                                for ox in 0..ow {
                                    let iy = (oy * s.stride[0] + ky * s.dilation[0]) as isize - s.padding[0] as isize;
                                    let ix = (ox * s.stride[1] + kx * s.dilation[1]) as isize - s.padding[1] as isize;
                                    if iy < 0 || ix < 0 || iy >= s.h as isize || ix >= s.w as isize {
                                        continue;
                                    }
                                    let xv = x[((b * s.cin + ci) * s.h + iy as usize) * s.w + ix as usize] as f64;
                                    acc += g[((b * s.cout + co) * oh + oy) * ow + ox] as f64 * xv;
                                }
                            }
                        }
                        dw[((co * s.cin + ci) * s.kh + ky) * s.kw + kx] = acc as f32;
                    }
                }
            }
        }
        dw
    }

    fn values(n: usize, seed: u32) -> Vec<f32> {
        (0..n)
            .map(|i| ((i as u32).wrapping_mul(2_654_435_761).wrapping_add(seed) % 2001) as f32 / 1000.0 - 1.0)
            .collect()
    }

    /// `[batch, cin, cout]`, `[h, w]`, `[kh, kw]`, stride, padding, dilation.
    fn shape(
        [batch, cin, cout]: [usize; 3],
        [h, w]: [usize; 2],
        [kh, kw]: [usize; 2],
        stride: [usize; 2],
        padding: [usize; 2],
        dilation: [usize; 2],
    ) -> ConvShape {
        ConvShape { batch, cin, cout, h, w, kh, kw, stride, padding, dilation }
    }

    #[test]
    fn the_gemm_weight_gradient_is_the_definition() {
        // The 3×3 layers of stride 1 (the first three) and 2 (the next three) take their
        // forward's grids; the others the offsets' samples, and the 1×1 layer its input in place.
        let shapes = [
            shape([4, 3, 16], [9, 13], [3, 3], [1, 1], [1, 1], [1, 1]),
            shape([2, 6, 5], [7, 1], [3, 3], [1, 1], [1, 1], [1, 1]),
            shape([1, 9, 3], [1, 11], [3, 3], [1, 1], [1, 1], [1, 1]),
            shape([2, 5, 4], [10, 7], [3, 3], [2, 2], [1, 1], [1, 1]),
            shape([1, 3, 6], [7, 9], [3, 3], [2, 2], [1, 1], [1, 1]),
            shape([2, 4, 3], [1, 2], [3, 3], [2, 2], [1, 1], [1, 1]),
            shape([1, 2, 3], [8, 8], [5, 3], [1, 2], [2, 0], [1, 2]),
            shape([3, 4, 2], [6, 5], [1, 1], [1, 1], [0, 0], [1, 1]),
        ];
        for s in shapes {
            let (oh, ow) = s.out_size();
            let x = values(s.batch * s.cin * s.h * s.w, 7);
            let g = values(s.batch * s.cout * oh * ow, 11);
            assert_close(&weight_grad(&x, &g, &s), &direct(&x, &g, &s), &format!("{s:?}"));
        }
    }
}
