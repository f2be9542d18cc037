//! The weight gradient of a 2-D convolution (groups 1) as one matrix product per kernel
//! offset: `dW[:, :, ky, kx] = G · X_(ky,kx)ᵀ`, where `G` is the output gradient as
//! `[C_out, B·H_out·W_out]` and `X_(ky,kx)` the input samples that offset reads, `[C_in,
//! B·H_out·W_out]` (zero where it reads padding). The same arithmetic as Burn's autodiff, which
//! takes it as a convolution with the batch as input channels; on flex that convolution goes to a
//! direct kernel at small batches and widths (docs/performance.md, "The training step at the
//! benchmark's size").

use std::mem::MaybeUninit;

use rayon::prelude::*;

use crate::conv3x3::pad_channel_last;
use crate::fresh;
use crate::math::matmul_t;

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
/// 3×3 stride-1 layer with one pixel of padding gathers no samples: its nine products read the
/// input padded channel-last and the gradient on that grid ([`gradient_grid`]), each built
/// once per image.
pub fn weight_grad(x: &[f32], g: &[f32], s: &ConvShape) -> Vec<f32> {
    let (oh, ow) = s.out_size();
    let plane = oh * ow;
    let image = s.cin * s.h * s.w;
    assert!(x.len() == s.batch * image && g.len() == s.batch * s.cout * plane, "weight_grad: sizes");
    let pointwise = s.kh == 1 && s.kw == 1 && s.stride == [1, 1] && s.padding == [0, 0] && (oh, ow) == (s.h, s.w);
    let same = (s.kh, s.kw) == (3, 3) && s.stride == [1, 1] && s.padding == [1, 1] && s.dilation == [1, 1];
    let offsets: Vec<(usize, usize)> = (0..s.kh).flat_map(|ky| (0..s.kw).map(move |kx| (ky, kx))).collect();
    // A 3×3 stride-1 layer: per image, the input padded channel-last and the gradient on the
    // same grid (see [`gradient_grid`]), built once for the nine offsets.
    let grids: Vec<(Vec<f32>, Vec<f32>)> = if same {
        (0..s.batch)
            .into_par_iter()
            .map(|b| {
                let padded = pad_channel_last(&x[b * image..][..image], s.cin, s.h, s.w);
                (padded, gradient_grid(&g[b * s.cout * plane..][..s.cout * plane], s.w))
            })
            .collect()
    } else {
        Vec::new()
    };
    let tasks: Vec<(usize, usize)> = (0..offsets.len()).flat_map(|o| (0..s.batch).map(move |b| (o, b))).collect();
    let partial: Vec<Vec<f32>> = tasks
        .par_iter()
        .map(|&(o, b)| {
            let gb = &g[b * s.cout * plane..][..s.cout * plane];
            let xb = &x[b * image..][..image];
            let mut prod = vec![0.0f32; s.cout * s.cin];
            if let Some((padded, grid)) = grids.get(b) {
                let (ky, kx) = offsets[o];
                let (m, start) = (s.h * (s.w + 2), ky * (s.w + 2) + kx);
                let rows = &padded[start * s.cin..(start + m) * s.cin];
                matmul_t(&mut prod, grid, false, rows, false, s.cout, m, s.cin, false);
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
        let (ky, kx) = offsets[o];
        for (i, &v) in prod.iter().enumerate() {
            dw[(i * s.kh + ky) * s.kw + kx] += v;
        }
    }
    dw
}

/// One image's output gradient `[C_out, H, W]` on the padded input's grid of a 3×3 stride-1
/// layer, `[C_out, H·(W + 2)]`: each row followed by two zeros. Output `(y, x)` reads padded
/// position `(y + ky)·(W + 2) + x + kx` at offset `(ky, kx)`, so against the padded input
/// ([`pad_channel_last`]) from that position on, each offset's weight gradient is one product
/// with both operands read in place; the two zeros drop the positions past each row's end.
fn gradient_grid(gb: &[f32], w: usize) -> Vec<f32> {
    let write = |grid: &mut [MaybeUninit<f32>]| {
        for (dst, src) in grid.chunks_exact_mut(w + 2).zip(gb.chunks_exact(w)) {
            for (d, &v) in dst.iter_mut().zip(src) {
                d.write(v);
            }
            fresh::fill(&mut dst[w..], 0.0);
        }
    };
    if w == 0 {
        return Vec::new();
    }
    // SAFETY: each of the `gb.len() / w` rows of `w + 2` values gets its `w` values and two zeros.
    unsafe { fresh::filled(gb.len() / w * (w + 2), write) }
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
        // The 3×3 stride-1 layers (the first three) take the padded grid; the others the
        // offsets' samples, and the 1×1 layer its input in place.
        let shapes = [
            shape([4, 3, 16], [9, 13], [3, 3], [1, 1], [1, 1], [1, 1]),
            shape([2, 6, 5], [7, 1], [3, 3], [1, 1], [1, 1], [1, 1]),
            shape([1, 9, 3], [1, 11], [3, 3], [1, 1], [1, 1], [1, 1]),
            shape([2, 5, 4], [10, 7], [3, 3], [2, 2], [1, 1], [1, 1]),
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
