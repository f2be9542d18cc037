//! GCMF's ConvGRU (RAFT's, `z = σ(conv_z([h, x]))`, `r = σ(conv_r([h, x]))`,
//! `q = tanh(conv_q([r ⊙ h, x]))`, `h' = h + z ⊙ (q − h)`) in two passes over blocks of image
//! rows, side by side (docs/performance.md, "ConvGRU, tails and up-sampling on the host").
//!
//! Each 3×3 convolution is nine accumulated matrix products over a zero-padded channel-last
//! copy of its input ([`crate::conv3x3::Padded3x3`]). Pass one takes `z` and `r` (the stacked
//! `[h, x]` convolution), `σ`, and writes `r ⊙ h` into a second padded input; pass two, once
//! every row of that input exists, takes `q`, `tanh` and `h' = h + z ⊙ (q − h)`.

use rayon::prelude::*;

use crate::conv3x3::{POSITIONS, Padded3x3, tap_kernels};
use crate::math::{logistic, tanh};
use crate::simd::with_simd_paths;

/// One convolution's weights as Burn and PyTorch store them: `[hidden, hidden + input, 3, 3]`
/// and its bias (`[hidden]`, `None` for none).
pub struct GateWeights<'a> {
    pub weight: &'a [f32],
    pub bias: Option<&'a [f32]>,
}

impl ConvGru {
    /// The GRU of `conv_z`, `conv_r`, `conv_q` for images `cols` wide.
    pub fn new(z: GateWeights, r: GateWeights, q: GateWeights, hidden: usize, input: usize, cols: usize) -> Self {
        let cin = hidden + input;
        for g in [&z, &r, &q] {
            assert_eq!(g.weight.len(), hidden * cin * 9, "ConvGru: weights are not [hidden, hidden + input, 3, 3]");
        }
        let bias = |g: &GateWeights| g.bias.map_or_else(|| vec![0.0; hidden], <[f32]>::to_vec);
        let padded = |w: Vec<f32>| Padded3x3 { kernels: tap_kernels(&w, cin), cin, cols };
        ConvGru {
            zr: padded([z.weight, r.weight].concat()),
            zr_b: [bias(&z), bias(&r)].concat(),
            q: padded(q.weight.to_vec()),
            q_b: bias(&q),
            ch: hidden,
            cin,
            cols,
            block: POSITIONS.div_ceil(cols + 2).max(1),
        }
    }

    /// `h: [B, H, W, hidden]`, `x: [B, H, W, input]` channel-last → the new state
    /// `[B, H, W, hidden]`.
    pub fn forward(&self, h: &[f32], x: &[f32], b: usize, rows: usize) -> Vec<f32> {
        let (ch, cx, plane) = (self.ch, self.cin - self.ch, rows * self.cols);
        assert!(h.len() == b * plane * ch && x.len() == b * plane * cx, "ConvGru: inputs are not [B, H, W, C]");
        let mut out = vec![0.0; b * plane * ch];
        for i in 0..b {
            let (hi, xi) = (&h[i * plane * ch..(i + 1) * plane * ch], &x[i * plane * cx..(i + 1) * plane * cx]);
            self.image(hi, xi, rows, &mut out[i * plane * ch..(i + 1) * plane * ch]);
        }
        out
    }
}

/// The GRU's kernels per tap, row-major, and the image's layout.
pub struct ConvGru {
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

impl ConvGru {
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

    with_simd_paths!(gates, gates_avx2, gates_avx512, (hx: &[f32], y0: usize, padded: &mut [f32], z: &mut [f32]) -> (), gates_body);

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

    with_simd_paths!(update, update_avx2, update_avx512, (rhx: &[f32], y0: usize, h: &[f32], out: &mut [f32]) -> (), update_body);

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
    use super::*;
    use crate::conv3x3::tests::{direct, values};
    use crate::testing::{assert_close, at_every_simd_level};

    /// `[B, C, H, W]` ↔ `[B, H, W, C]`.
    fn to_last(v: &[f32], (b, c, rows, cols): (usize, usize, usize, usize)) -> Vec<f32> {
        let mut out = vec![0.0; v.len()];
        for (n, ci, p) in (0..b).flat_map(|n| (0..c).flat_map(move |ci| (0..rows * cols).map(move |p| (n, ci, p)))) {
            out[(n * rows * cols + p) * c + ci] = v[(n * c + ci) * rows * cols + p];
        }
        out
    }

    /// RAFT's three convolutions, written out on channel-first images.
    #[allow(clippy::too_many_arguments)]
    fn reference(
        h: &[f32],
        x: &[f32],
        w: [&[f32]; 3],
        bias: [&[f32]; 3],
        (b, ch, cx, rows, cols): (usize, usize, usize, usize, usize),
    ) -> Vec<f32> {
        let plane = rows * cols;
        let cat = |a: &[f32], c: &[f32]| -> Vec<f32> {
            (0..b)
                .flat_map(|n| {
                    [&a[n * ch * plane..(n + 1) * ch * plane], &c[n * cx * plane..(n + 1) * cx * plane]].concat()
                })
                .collect()
        };
        let shape = (b, ch + cx, rows, cols);
        let sig = |v: f32| 1.0 / (1.0 + (-v).exp());
        let z: Vec<f32> = direct(&cat(h, x), w[0], bias[0], shape).into_iter().map(sig).collect();
        let r: Vec<f32> = direct(&cat(h, x), w[1], bias[1], shape).into_iter().map(sig).collect();
        let rh: Vec<f32> = r.iter().zip(h).map(|(r, h)| r * h).collect();
        let q: Vec<f32> = direct(&cat(&rh, x), w[2], bias[2], shape).into_iter().map(f32::tanh).collect();
        (0..h.len()).map(|i| (1.0 - z[i]) * h[i] + z[i] * q[i]).collect()
    }

    /// Sizes that fill no block evenly, a single row and a single column, on every vector path.
    #[test]
    fn equals_rafts_three_convolutions() {
        for (i, (b, ch, cx, rows, cols)) in
            [(2, 6, 5, 7, 9), (1, 8, 8, 1, 13), (1, 3, 4, 40, 1), (1, 16, 16, 45, 37)].into_iter().enumerate()
        {
            let seed = 10 * i as u64;
            let h = values(b * ch * rows * cols, seed);
            let x: Vec<f32> = values(b * cx * rows * cols, seed + 1).iter().map(|v| 3.0 * v).collect();
            let w: Vec<Vec<f32>> =
                (0..3).map(|g| values(ch * (ch + cx) * 9, seed + 2 + g).iter().map(|v| v * 0.3).collect()).collect();
            let bias: Vec<Vec<f32>> = (0..3).map(|g| values(ch, seed + 5 + g)).collect();
            let want =
                reference(&h, &x, [&w[0], &w[1], &w[2]], [&bias[0], &bias[1], &bias[2]], (b, ch, cx, rows, cols));
            let gate = |g: usize| GateWeights { weight: &w[g], bias: Some(&bias[g]) };
            let gru = ConvGru::new(gate(0), gate(1), gate(2), ch, cx, cols);
            at_every_simd_level(|level| {
                let got = gru.forward(&to_last(&h, (b, ch, rows, cols)), &to_last(&x, (b, cx, rows, cols)), b, rows);
                assert_close(&got, &to_last(&want, (b, ch, rows, cols)), &format!("{rows}×{cols}, {level:?}"));
            });
        }
    }
}
