//! 3×3 convolutions with stride 1 and one pixel of zero padding, as nine accumulated matrix
//! products (docs/performance.md, "3×3 convolutions on the host").
//!
//! Stored channel-last and zero-padded to `(h + 2) × (w + 2)` positions, the input gives the
//! output at padded-grid position `i = y·(w + 2) + x` as `Σ_{dy, dx} P[i + dy·(w + 2) + dx] ·
//! W_{dy, dx}`: for a block of output rows each tap's operand is one contiguous
//! `[rows·(w + 2), C_in]` matrix, so no im2col buffer is built (the two columns past each row's
//! end are computed and dropped). [`Conv3x3`] is a whole layer on channel-first images;
//! [`Padded3x3`] is the product over a padded grid that `crate::gru` shares.
//!
//! With fewer than [`FEW_CHANNELS`] input channels those products' inner dimension is too short
//! for the GEMM, and with fewer output channels their other side is (the GEMM's kernel is 16
//! channels wide); such a layer (MSG-CHN's first layers, its two-channel heads and their input
//! gradient) is evaluated directly instead: each output row as `9·C_in` scaled input rows summed
//! in vector lanes.

use std::mem::MaybeUninit;

use rayon::prelude::*;

use crate::math::{View, matmul_views};
use crate::{fresh, transpose};

/// Padded-grid positions per block of output rows (about; whole rows are taken).
pub const POSITIONS: usize = 640;

/// Below this many input or output channels [`Conv3x3::forward`] evaluates the layer directly,
/// not as products.
pub const FEW_CHANNELS: usize = 8;

/// What a layer applies to its input as it reads it (into its padded copy): nothing, or the
/// ReLU before it (MSG-CHN's pre-activation blocks), so that in inference the rectified input is
/// never written as a tensor of its own.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum InputMap {
    #[default]
    Identity,
    /// `max(v, 0)`.
    Relu,
}

/// `$body` with `$f` bound to `$map` as a closure, compiled once per map (no branch in its
/// loops).
macro_rules! with_map {
    ($map:expr, $f:ident => $body:expr) => {
        match $map {
            $crate::conv3x3::InputMap::Identity => {
                let $f = |v: f32| v;
                $body
            }
            $crate::conv3x3::InputMap::Relu => {
                let $f = |v: f32| v.max(0.0);
                $body
            }
        }
    };
}
pub(crate) use with_map;

/// A 3×3 stride-1 layer with one pixel of zero padding: its kernels per tap and its bias.
pub struct Conv3x3 {
    /// `[9, C_in, O]` ([`tap_kernels`]).
    taps: Vec<f32>,
    /// `[O]`.
    bias: Vec<f32>,
    cin: usize,
    input: InputMap,
}

impl Conv3x3 {
    /// From the layer's weights as Burn and PyTorch store them, `[O, C_in, 3, 3]`, and its bias
    /// (`[O]`, zeros without one).
    pub fn new(weights: &[f32], bias: Option<&[f32]>, cin: usize) -> Self {
        let o = weights.len() / (cin * 9);
        assert_eq!(weights.len(), o * cin * 9, "Conv3x3: weights are not [O, C_in, 3, 3]");
        let bias = bias.map_or_else(|| vec![0.0; o], <[f32]>::to_vec);
        assert_eq!(bias.len(), o, "Conv3x3: one bias per output channel");
        Self { taps: tap_kernels(weights, cin), bias, cin, input: InputMap::Identity }
    }

    /// The same layer applying `map` to its input as it reads it.
    pub fn with_input(self, input: InputMap) -> Self {
        Self { input, ..self }
    }

    /// Output channels.
    pub fn outputs(&self) -> usize {
        self.bias.len()
    }

    /// `x: [B, C_in, H, W]` (row-major) → `[B, O, H, W]`; blocks of rows side by side (with
    /// fewer than [`FEW_CHANNELS`] input or output channels, the output planes).
    pub fn forward(&self, x: &[f32], b: usize, rows: usize, cols: usize) -> Vec<f32> {
        let (cin, o) = (self.cin, self.outputs());
        assert_eq!(x.len(), b * cin * rows * cols, "Conv3x3: input is not [B, C_in, H, W]");
        if cin < FEW_CHANNELS || o < FEW_CHANNELS {
            return self.forward_direct(x, b, rows, cols);
        }
        let layer = Padded3x3 { kernels: self.taps.clone(), cin, cols };
        let plane = rows * cols;
        let write = |out: &mut [MaybeUninit<f32>]| {
            for (image, out) in x.chunks_exact(cin * plane).zip(out.chunks_exact_mut(o * plane)) {
                let padded = pad_channel_last_mapped(image, cin, rows, cols, self.input);
                let convolve = |y0, n_rows, acc: &mut [f32]| layer.convolve(&padded, y0, n_rows, acc);
                grid_to_planes(out, (rows, cols), cols + 2, &self.bias, convolve);
            }
        };
        // SAFETY: `grid_to_planes` writes each image's `[O, rows, cols]` whole.
        unsafe { fresh::filled(b * o * plane, write) }
    }
}

impl Conv3x3 {
    /// The layer directly: every output plane of every image side by side, each row the bias
    /// plus `Σ_{ci, dy, dx} W[o, ci, dy, dx] · P_ci[y + dy, dx ..]` over the input planes padded
    /// channel-first ([`pad_planes`]).
    fn forward_direct(&self, x: &[f32], b: usize, rows: usize, cols: usize) -> Vec<f32> {
        let (cin, o) = (self.cin, self.outputs());
        let plane = rows * cols;
        let padded = pad_planes(x, b * cin, rows, cols, self.input);
        let pp = (rows + 2) * (cols + 2);
        let write = |out: &mut [MaybeUninit<f32>]| {
            out.par_chunks_exact_mut(plane).enumerate().for_each(|(k, out)| {
                let (image, oc) = (k / o, k % o);
                let inputs = &padded[image * cin * pp..(image + 1) * cin * pp];
                self.plane_direct(inputs, oc, rows, cols, out);
            });
        };
        // SAFETY: `plane_direct` writes each `[rows, cols]` output plane whole.
        unsafe { fresh::filled(b * o * plane, write) }
    }

    crate::simd::with_simd_paths!(
        plane_direct,
        plane_direct_avx2,
        plane_direct_avx512,
        (inputs: &[f32], oc: usize, rows: usize, cols: usize, out: &mut [MaybeUninit<f32>]) -> (),
        plane_direct_body
    );

    /// Output plane `oc` of one image from its padded input planes `inputs: [C_in, (H + 2)·(W + 2)]`.
    #[inline(always)]
    fn plane_direct_body(&self, inputs: &[f32], oc: usize, rows: usize, cols: usize, out: &mut [MaybeUninit<f32>]) {
        let (cin, o, pw) = (self.cin, self.outputs(), cols + 2);
        let mut acc = vec![0.0f32; cols];
        for (y, dst) in out.chunks_exact_mut(cols).enumerate() {
            acc.fill(self.bias[oc]);
            for (ci, input) in inputs.chunks_exact((rows + 2) * pw).enumerate() {
                for t in 0..9 {
                    let (dy, dx) = (t / 3, t % 3);
                    let w = self.taps[(t * cin + ci) * o + oc];
                    let src = &input[(y + dy) * pw + dx..][..cols];
                    for (a, &v) in acc.iter_mut().zip(src) {
                        *a += w * v;
                    }
                }
            }
            for (d, &a) in dst.iter_mut().zip(&acc) {
                d.write(a);
            }
        }
    }
}

/// `n` channel-first planes `[n, H, W]` → each zero-padded by one pixel, `[n, (H + 2)·(W + 2)]`,
/// `map` applied to the values.
fn pad_planes(x: &[f32], n: usize, rows: usize, cols: usize, map: InputMap) -> Vec<f32> {
    let pw = cols + 2;
    let mut padded = vec![0.0; n * (rows + 2) * pw];
    with_map!(map, f => {
        padded.par_chunks_exact_mut((rows + 2) * pw).zip(x.par_chunks_exact(rows * cols)).for_each(|(dst, src)| {
            for (d, s) in dst.chunks_exact_mut(pw).skip(1).zip(src.chunks_exact(cols)) {
                d[1..=cols].iter_mut().zip(s).for_each(|(d, &v)| *d = f(v));
            }
        })
    });
    padded
}

/// One image's output `out: [O, rows, cols]`, every value written, from products over a grid
/// of `grid_w ≥ cols` positions a row: `convolve(y0, n_rows, acc)` fills `acc: [n_rows·grid_w,
/// O]` for the output rows from `y0` (the positions past `cols` in each row are dropped).
/// Blocks of about [`POSITIONS`] positions run side by side, each writing its rows of every
/// output channel, transposed and with the bias added, while its products are in cache.
pub(crate) fn grid_to_planes(
    out: &mut [MaybeUninit<f32>],
    (rows, cols): (usize, usize),
    grid_w: usize,
    bias: &[f32],
    convolve: impl Fn(usize, usize, &mut [f32]) + Sync,
) {
    let o = bias.len();
    assert_eq!(out.len(), o * rows * cols, "grid_to_planes: output is not [O, rows, cols]");
    let block = POSITIONS.div_ceil(grid_w).max(1);
    // Block i's rows of each output channel: `parts[i][oc]`.
    let mut parts: Vec<Vec<&mut [MaybeUninit<f32>]>> =
        (0..rows.div_ceil(block)).map(|_| Vec::with_capacity(o)).collect();
    for channel in out.chunks_exact_mut(rows * cols) {
        for (part, its_rows) in parts.iter_mut().zip(channel.chunks_mut(block * cols)) {
            part.push(its_rows);
        }
    }
    parts.into_par_iter().enumerate().for_each_init(Vec::new, |acc: &mut Vec<f32>, (i, mut planes)| {
        let (y0, n_rows) = (i * block, block.min(rows - i * block));
        acc.resize(n_rows * grid_w * o, 0.0);
        convolve(y0, n_rows, acc);
        // With AVX2 and whole 8-channel tiles, each row's whole 8-position groups in vector
        // registers (`transpose`); the rest eight positions at a time for every channel, so the
        // eight rows of `acc` they read stay in the first-level cache while the planes are written.
        let full = cols / 8 * 8;
        for r in 0..n_rows {
            let row = &acc[r * grid_w * o..(r * grid_w + full) * o];
            let start = if transpose::planes_from_rows(&mut planes, r * cols, row, full, bias) { full } else { 0 };
            for x0 in (start..cols).step_by(8) {
                let n = 8.min(cols - x0);
                let rows_of = &acc[(r * grid_w + x0) * o..(r * grid_w + x0 + n) * o];
                for (oc, plane) in planes.iter_mut().enumerate() {
                    let dst = &mut plane[r * cols + x0..r * cols + x0 + n];
                    for (v, row) in dst.iter_mut().zip(rows_of.chunks_exact(o)) {
                        v.write(row[oc] + bias[oc]);
                    }
                }
            }
        }
    });
}

/// The input gradient of a 3×3 stride-1 layer with one pixel of zero padding: `dx = Σ_o g_o ⋆
/// W_o` is itself such a layer, from the output gradient `g: [B, O, H, W]` with the kernels
/// transposed (`O` in, `C_in` out) and flipped (`W'[ci, o, dy, dx] = W[o, ci, 2 − dy, 2 − dx]`)
/// → `dx: [B, C_in, H, W]`. `weights` as Burn stores them, `[O, C_in, 3, 3]`.
pub fn input_gradient(g: &[f32], weights: &[f32], b: usize, cin: usize, rows: usize, cols: usize) -> Vec<f32> {
    let o = weights.len() / (cin * 9);
    assert_eq!(weights.len(), o * cin * 9, "input_gradient: weights are not [O, C_in, 3, 3]");
    let mut flipped = vec![0.0; weights.len()]; // [C_in, O, 3, 3]
    for (oi, per_out) in weights.chunks_exact(cin * 9).enumerate() {
        for (ci, per_in) in per_out.chunks_exact(9).enumerate() {
            for (t, &v) in per_in.iter().enumerate() {
                flipped[(ci * o + oi) * 9 + 8 - t] = v;
            }
        }
    }
    Conv3x3::new(&flipped, None, o).forward(g, b, rows, cols)
}

/// Burn's `[O, C_in, 3, 3]` weights → per tap `[C_in, O]`, taps in row-major order. Written
/// in runs of 16 output channels, so the writes are contiguous and the reads stay within 16
/// rows of the weights (a whole ResNet layer's kernels are megabytes, rearranged every forward).
pub fn tap_kernels(weights: &[f32], cin: usize) -> Vec<f32> {
    const RUN: usize = 16;
    let o = weights.len() / (cin * 9);
    let mut taps = vec![0.0; 9 * cin * o];
    for ob in (0..o).step_by(RUN) {
        let n = RUN.min(o - ob);
        for ci in 0..cin {
            for t in 0..9 {
                let at = (t * cin + ci) * o + ob;
                for (k, v) in taps[at..at + n].iter_mut().enumerate() {
                    *v = weights[((ob + k) * cin + ci) * 9 + t];
                }
            }
        }
    }
    taps
}

/// One channel-first image `[C, H, W]` → the padded channel-last grid `[(H + 2)·(W + 2) + 2, C]`
/// (image row y is padded row y + 1; the two extra positions keep the last block's last tap
/// inside the buffer).
pub fn pad_channel_last(image: &[f32], c: usize, rows: usize, cols: usize) -> Vec<f32> {
    pad_channel_last_mapped(image, c, rows, cols, InputMap::Identity)
}

/// [`pad_channel_last`] with `map` applied to the image's values.
pub fn pad_channel_last_mapped(image: &[f32], c: usize, rows: usize, cols: usize, map: InputMap) -> Vec<f32> {
    let pw = cols + 2;
    let write = |padded: &mut [MaybeUninit<f32>]| {
        let (top, rest) = padded.split_at_mut(pw * c);
        let (inner, bottom) = rest.split_at_mut(rows * pw * c);
        fresh::fill(top, 0.0);
        fresh::fill(bottom, 0.0);
        inner.par_chunks_mut(pw * c).enumerate().for_each(|(y, row)| {
            fresh::fill(&mut row[..c], 0.0);
            fresh::fill(&mut row[(cols + 1) * c..], 0.0);
            // With AVX2 and whole 8-channel tiles, the row's whole 8-position groups in vector
            // registers (`transpose`); the rest eight positions at a time for every channel,
            // their `8·C` values in the first-level cache while the channels' rows are read.
            let full = cols / 8 * 8;
            let planes = &image[y * cols..];
            let start =
                if transpose::rows_from_planes(&mut row[c..], planes, rows * cols, (c, full), map) { full } else { 0 };
            with_map!(map, f => for x0 in (start..cols).step_by(8) {
                let n = 8.min(cols - x0);
                let dst = &mut row[(x0 + 1) * c..(x0 + 1 + n) * c];
                for ci in 0..c {
                    let src = &image[(ci * rows + y) * cols + x0..][..n];
                    for (d, &v) in dst.chunks_exact_mut(c).zip(src) {
                        d[ci].write(f(v));
                    }
                }
            })
        });
    };
    // SAFETY: the padding rows, and each row's first and last position, are zeros; every other
    // position of every row gets the image's values, one per channel.
    unsafe { fresh::filled(((rows + 2) * pw + 2) * c, write) }
}

/// A layer's kernels per tap over a padded grid of `cols + 2` positions a row.
pub struct Padded3x3 {
    /// `[9, C_in, O]` ([`tap_kernels`]).
    pub kernels: Vec<f32>,
    pub cin: usize,
    pub cols: usize,
}

impl Padded3x3 {
    /// `Σ_taps P[i + offset(tap)] · W_tap` for the `[n_rows·(W + 2)]` grid positions of the
    /// output rows from `y0` → `acc: [n_rows·(W + 2), O]`; the last two positions of each row
    /// are not outputs. `padded` as [`pad_channel_last`] lays it out.
    ///
    /// One product per kernel row: its three taps read adjacent grid positions, so their
    /// operands side by side are the window `[positions, 3·C_in]` with rows `C_in` apart, read
    /// in place, and their kernels stacked are the `[3·C_in, O]` that [`tap_kernels`] lays out.
    pub fn convolve(&self, padded: &[f32], y0: usize, n_rows: usize, acc: &mut [f32]) {
        let (cin, pw) = (self.cin, self.cols + 2);
        let (m, o) = (n_rows * pw, self.kernels.len() / (9 * cin));
        for dy in 0..3 {
            let start = (y0 + dy) * pw;
            let a = View::rows(&padded[start * cin..(start + m + 2) * cin], cin);
            let w = View::rows(&self.kernels[dy * 3 * cin * o..(dy + 1) * 3 * cin * o], o);
            matmul_views(acc, a, w, m, 3 * cin, o, dy > 0);
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::testing::assert_close;

    /// A direct 3×3 convolution with zero padding: `x: [B, C_in, H, W]`, `w: [O, C_in, 3, 3]`.
    pub(crate) fn direct(
        x: &[f32],
        w: &[f32],
        bias: &[f32],
        (b, cin, rows, cols): (usize, usize, usize, usize),
    ) -> Vec<f32> {
        let o = bias.len();
        let mut out = vec![0.0; b * o * rows * cols];
        for (n, oc, y, x0) in (0..b).flat_map(|n| {
            (0..o).flat_map(move |oc| (0..rows).flat_map(move |y| (0..cols).map(move |x0| (n, oc, y, x0))))
        }) {
            let mut acc = bias[oc] as f64;
            for ci in 0..cin {
                for dy in 0..3 {
                    for dx in 0..3 {
                        let (yy, xx) = (y as isize + dy as isize - 1, x0 as isize + dx as isize - 1);
                        if yy < 0 || xx < 0 || yy >= rows as isize || xx >= cols as isize {
                            continue;
                        }
                        let v = x[((n * cin + ci) * rows + yy as usize) * cols + xx as usize];
                        acc += (v * w[((oc * cin + ci) * 3 + dy) * 3 + dx]) as f64;
                    }
                }
            }
            out[((n * o + oc) * rows + y) * cols + x0] = acc as f32;
        }
        out
    }

    /// Seeded values in `[-1, 1)`.
    pub(crate) fn values(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                (s >> 40) as f32 / (1u64 << 23) as f32 - 1.0
            })
            .collect()
    }

    #[test]
    fn equals_the_direct_convolution() {
        // Batch 2; a one-row and a one-column image; two output channels (the heads); the
        // hourglass width at a size whose rows do not fill whole blocks; with and without bias.
        // Fewer than `FEW_CHANNELS` input or output channels take the direct path: one channel
        // to the hourglass width, two (MSG-CHN's first layer, a head's input gradient), seven;
        // the hourglass width to two (a head). From 8 input and output channels, the padded path.
        let cases = [
            ((2, 5, 7, 9), 3, true),
            ((1, 8, 1, 40), 4, true),
            ((1, 4, 33, 1), 5, false),
            ((1, 32, 45, 37), 2, true),
            ((2, 1, 13, 17), 16, false),
            ((4, 2, 16, 24), 16, true),
            ((1, 7, 3, 2), 9, true),
            ((2, 16, 9, 30), 2, true),
            // The padded path: channel counts of whole 8-channel tiles (the layout changes in
            // vector registers) with a ragged last tile of positions, and counts that are not.
            ((1, 16, 9, 21), 16, true),
            ((2, 8, 5, 8), 24, false),
            ((1, 12, 6, 11), 10, true),
        ];
        crate::testing::at_every_simd_level(|level| {
            for (i, (shape, o, with_bias)) in cases.into_iter().enumerate() {
                let (b, cin, rows, cols) = shape;
                let x = values(b * cin * rows * cols, i as u64);
                let w = values(o * cin * 9, 100 + i as u64);
                let bias = if with_bias { values(o, 200 + i as u64) } else { vec![0.0; o] };
                let layer = Conv3x3::new(&w, with_bias.then_some(&bias[..]), cin);
                let want = direct(&x, &w, &bias, shape);
                assert_close(&layer.forward(&x, b, rows, cols), &want, &format!("{shape:?} → {o}, {level:?}"));
                // The ReLU applied as the input is read.
                let rectified: Vec<f32> = x.iter().map(|v| v.max(0.0)).collect();
                let layer = layer.with_input(InputMap::Relu);
                let want = direct(&rectified, &w, &bias, shape);
                assert_close(&layer.forward(&x, b, rows, cols), &want, &format!("ReLU {shape:?} → {o}, {level:?}"));
            }
        });
    }

    /// The input gradient against the adjoint of [`direct`] written out: `⟨direct(x), g⟩ =
    /// ⟨x, dx⟩` for every `x`, so `dx[i] = Σ g · ∂direct/∂x[i]`, taken one basis vector at a
    /// time on a small layer, and against the identity `⟨conv(x), g⟩ = ⟨x, dx⟩` at the
    /// hourglass width.
    #[test]
    fn input_gradient_is_the_adjoint() {
        let (b, cin, o, rows, cols) = (2, 3, 4, 5, 6);
        let w = values(o * cin * 9, 7);
        let g = values(b * o * rows * cols, 8);
        let dx = input_gradient(&g, &w, b, cin, rows, cols);
        let n = b * cin * rows * cols;
        let zero = vec![0.0; o];
        let want: Vec<f32> = (0..n)
            .map(|i| {
                let mut e = vec![0.0; n];
                e[i] = 1.0;
                let y = direct(&e, &w, &zero, (b, cin, rows, cols));
                y.iter().zip(&g).map(|(&a, &b)| a as f64 * b as f64).sum::<f64>() as f32
            })
            .collect();
        assert_close(&dx, &want, "adjoint, basis vectors");
        let (b, cin, o, rows, cols) = (1, 16, 16, 19, 23);
        let (x, w, g) = (values(b * cin * rows * cols, 1), values(o * cin * 9, 2), values(b * o * rows * cols, 3));
        let y = Conv3x3::new(&w, None, cin).forward(&x, b, rows, cols);
        let dx = input_gradient(&g, &w, b, cin, rows, cols);
        let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(&a, &b)| a as f64 * b as f64).sum::<f64>();
        let (lhs, rhs) = (dot(&y, &g), dot(&x, &dx));
        assert!((lhs - rhs).abs() < 1e-4 * lhs.abs().max(1.0), "{lhs} against {rhs}");
    }
}
