//! GCMF's ConvGRU without autodiff on the CPU backends: [`ConvGru::forward`] evaluated on the
//! host in two passes over blocks of image rows, side by side (docs/performance.md, "ConvGRU, tails and up-sampling on the host").
//!
//! Each 3×3 convolution is nine accumulated matrix products over a zero-padded channel-last
//! copy of its input, as `image::host_conv` says. Pass one takes `z` and `r`
//! (the stacked `[h, x]` convolution), `σ`, and writes `r ⊙ h` into a second padded input;
//! pass two, once every row of that input exists, takes `q`, `tanh` and
//! `h' = h + z ⊙ (q − h)`. Burn's CPU backends take the same work as two convolutions at a
//! fraction of the GEMM rate plus `σ` and `tanh` on one core (docs/performance.md, "Element-wise functions on one core"). Tested against the
//! Burn-op GRU on flex and ndarray (`tests` below); autodiff tensors and other backends take
//! Burn ops.

use burn::nn::conv::Conv2d;
use burn::tensor::{Tensor, TensorData};
use rayon::prelude::*;

use super::conv_gru::ConvGru;
use super::host_math::{bias, logistic, tanh, values, with_avx2};
use crate::image::host_conv::{POSITIONS, Padded3x3, same_3x3, tap_kernels};
use crate::recompute::{has_tracked_params, is_cpu};

/// `h: [B, hidden, H, W]`, `x: [B, input, H, W]` → the new hidden state `[B, hidden, H, W]`,
/// or `None` where this path does not apply.
pub(crate) fn forward(gru: &ConvGru, h: &Tensor<4>, x: &Tensor<4>) -> Option<Tensor<4>> {
    if h.is_autodiff()
        || x.is_autodiff()
        || has_tracked_params(gru)
        || !is_cpu(h)
        || ![&gru.conv_z, &gru.conv_r, &gru.conv_q].iter().all(|c| same_3x3(c))
    {
        return None;
    }
    let [b, ch, rows, cols] = h.dims();
    let cx = x.dims()[1];
    let cin = ch + cx;
    let kernels = |convs: &[&Conv2d]| Padded3x3 {
        kernels: tap_kernels(&values(Tensor::cat(convs.iter().map(|c| c.weight.val()).collect(), 0)), cin),
        cin,
        cols,
    };
    let conv_bias = |c: &Conv2d| bias(c.bias.as_ref().map(|p| p.val()), ch);
    let host = HostGru {
        zr: kernels(&[&gru.conv_z, &gru.conv_r]),
        zr_b: [conv_bias(&gru.conv_z), conv_bias(&gru.conv_r)].concat(),
        q: kernels(&[&gru.conv_q]),
        q_b: conv_bias(&gru.conv_q),
        ch,
        cin,
        cols,
        block: POSITIONS.div_ceil(cols + 2).max(1),
    };
    // Channel-last copies: [B, H, W, C].
    let hs = values(h.clone().permute([0, 2, 3, 1]));
    let xs = values(x.clone().permute([0, 2, 3, 1]));
    let plane = rows * cols;
    let mut out = vec![0.0; b * plane * ch];
    for i in 0..b {
        let (hi, xi) = (&hs[i * plane * ch..(i + 1) * plane * ch], &xs[i * plane * cx..(i + 1) * plane * cx]);
        host.image(hi, xi, rows, &mut out[i * plane * ch..(i + 1) * plane * ch]);
    }
    let out = Tensor::<4>::from_data(TensorData::new(out, [b, rows, cols, ch]), &h.device());
    Some(out.permute([0, 3, 1, 2]))
}

/// The GRU's kernels per tap, row-major, and the image's layout.
struct HostGru {
    /// `conv_z` and `conv_r` stacked (`2·hidden` outputs); their biases.
    zr: Padded3x3,
    zr_b: Vec<f32>,
    /// `conv_q` (`hidden` outputs); its bias.
    q: Padded3x3,
    q_b: Vec<f32>,
    ch: usize,
    cin: usize,
    cols: usize,
    /// Output rows per block.
    block: usize,
}

impl HostGru {
    /// One image: `h: [H, W, hidden]`, `x: [H, W, input]` channel-last → `out: [H, W, hidden]`.
    fn image(&self, h: &[f32], x: &[f32], rows: usize, out: &mut [f32]) {
        let (ch, cin, cols, pw) = (self.ch, self.cin, self.cols, self.cols + 2);
        let cx = cin - ch;
        // Padded inputs [(H + 2)·(W + 2) + 2, C_in]: row y of the image is padded row y + 1; the
        // two extra positions keep the last block's last tap inside the buffer.
        let len = ((rows + 2) * pw + 2) * cin;
        let mut hx = vec![0.0; len];
        hx[pw * cin..(rows + 1) * pw * cin].par_chunks_mut(pw * cin).enumerate().for_each(|(y, row)| {
            for c in 0..cols {
                let at = &mut row[(c + 1) * cin..(c + 2) * cin];
                at[..ch].copy_from_slice(&h[(y * cols + c) * ch..(y * cols + c + 1) * ch]);
                at[ch..].copy_from_slice(&x[(y * cols + c) * cx..(y * cols + c + 1) * cx]);
            }
        });
        // Pass one: z into `out` for now, [r ⊙ h, x] into the second padded input.
        let mut rhx = vec![0.0; len];
        let step = self.block;
        rhx[pw * cin..(rows + 1) * pw * cin]
            .par_chunks_mut(step * pw * cin)
            .zip(out.par_chunks_mut(step * cols * ch))
            .enumerate()
            .for_each(|(i, (padded, z))| self.gates(&hx, i * step, padded, z));
        // Pass two: q, and the new state over z.
        out.par_chunks_mut(step * cols * ch)
            .zip(h.par_chunks(step * cols * ch))
            .enumerate()
            .for_each(|(i, (o, hb))| self.update(&rhx, i * step, hb, o));
    }

    with_avx2!(gates, gates_avx2, (hx: &[f32], y0: usize, padded: &mut [f32], z: &mut [f32]) -> (), gates_body);

    /// Pass one for the rows from `y0`: `padded` holds their padded rows of `[r ⊙ h, x]`,
    /// `z: [n_rows, W, hidden]`.
    #[inline(always)]
    fn gates_body(&self, hx: &[f32], y0: usize, padded: &mut [f32], z: &mut [f32]) {
        let (ch, cin, cols, pw) = (self.ch, self.cin, self.cols, self.cols + 2);
        let n_rows = z.len() / (cols * ch);
        let mut zr = vec![0.0; n_rows * pw * 2 * ch];
        self.zr.convolve(hx, y0, n_rows, &mut zr);
        for y in 0..n_rows {
            for c in 0..cols {
                let g = &mut zr[(y * pw + c) * 2 * ch..(y * pw + c + 1) * 2 * ch];
                for (v, b) in g.iter_mut().zip(&self.zr_b) {
                    *v = logistic(*v + b);
                }
                let (zg, rg) = g.split_at(ch);
                z[(y * cols + c) * ch..(y * cols + c + 1) * ch].copy_from_slice(zg);
                let src = &hx[((y0 + y + 1) * pw + c + 1) * cin..((y0 + y + 1) * pw + c + 2) * cin];
                let dst = &mut padded[(y * pw + c + 1) * cin..(y * pw + c + 2) * cin];
                for ((d, s), r) in dst.iter_mut().zip(&src[..ch]).zip(rg) {
                    *d = r * s;
                }
                dst[ch..].copy_from_slice(&src[ch..]);
            }
        }
    }

    with_avx2!(update, update_avx2, (rhx: &[f32], y0: usize, h: &[f32], out: &mut [f32]) -> (), update_body);

    /// Pass two for the rows from `y0`: `out` holds `z` on entry and `h + z ⊙ (q − h)` on return,
    /// `h, out: [n_rows, W, hidden]`.
    #[inline(always)]
    fn update_body(&self, rhx: &[f32], y0: usize, h: &[f32], out: &mut [f32]) {
        let (ch, cols, pw) = (self.ch, self.cols, self.cols + 2);
        let n_rows = out.len() / (cols * ch);
        let mut q = vec![0.0; n_rows * pw * ch];
        self.q.convolve(rhx, y0, n_rows, &mut q);
        for y in 0..n_rows {
            for c in 0..cols {
                let qs = &q[(y * pw + c) * ch..(y * pw + c + 1) * ch];
                let at = (y * cols + c) * ch..(y * cols + c + 1) * ch;
                for (((o, &hv), &qv), b) in out[at.clone()].iter_mut().zip(&h[at]).zip(qs).zip(&self.q_b) {
                    *o = hv + *o * (tanh(qv + b) - hv);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use burn::tensor::{Device, Distribution};

    use super::*;
    use crate::fusion::host_math::{assert_close, at_every_simd_level};

    /// Against the Burn-op GRU: batch of two, sizes that fill no block evenly, a single row and a
    /// single column, on every vector path this CPU has.
    fn equals_the_op_gru(device: Device) {
        for (b, hidden, input, rows, cols) in [(2, 6, 5, 7, 9), (1, 8, 8, 1, 13), (1, 3, 4, 40, 1), (1, 16, 16, 45, 37)]
        {
            let gru = ConvGru::new(hidden, input, &device);
            let h = Tensor::<4>::random([b, hidden, rows, cols], Distribution::Default, &device);
            let x = Tensor::<4>::random([b, input, rows, cols], Distribution::Uniform(-3.0, 3.0), &device);
            let want = values(gru.forward_ops(h.clone(), x.clone()));
            at_every_simd_level(|level| {
                let got = forward(&gru, &h, &x).expect("a CPU backend without autodiff takes the host path");
                assert_eq!(got.dims(), [b, hidden, rows, cols]);
                assert_close(&values(got), &want, &format!("{rows}×{cols}, {level:?}"));
            });
        }
    }

    #[test]
    fn equals_the_op_gru_on_flex() {
        equals_the_op_gru(Device::flex());
    }

    #[test]
    fn equals_the_op_gru_on_ndarray() {
        equals_the_op_gru(crate::test_ndarray::ndarray_device());
    }

    #[test]
    fn autodiff_tensors_take_burn_ops() {
        let device = Device::flex().autodiff();
        let gru = ConvGru::new(2, 2, &device);
        let t = Tensor::<4>::random([1, 2, 3, 3], Distribution::Default, &device);
        assert!(forward(&gru, &t, &t).is_none());
    }
}
