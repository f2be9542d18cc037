//! Element-wise functions and the products the kernels share: `e^x`, the logistic function,
//! the attention's feature map `φ` and `tanh` as branch-free `f32` code that the compiler turns
//! into vector instructions (inlined into the AVX2 paths they run eight lanes at a time), a dot
//! product in eight running sums, and a row-major `gemm` product.
//!
//! Why not `f32::exp` or `wide`: the first is a libm call per element, the second picks its
//! instructions when it is compiled, which for the baseline `x86_64` target is SSE2; this one
//! is inlined into the AVX2 path (the figures: docs/performance.md, "Attention on the host").

use std::mem::MaybeUninit;

/// `e^x` to about 1.2e-7 relative for `x` in `[-87.3, 88]`; outside, the argument is clamped
/// (below: about 1.2e-38 instead of a smaller value or 0; above: `e^88` instead of more). NaN
/// stays NaN. σ and φ below absorb the clamp: it moves them by less than 1.3e-38.
///
/// Cody–Waite reduction `x = n·ln 2 + r`, `|r| ≤ ln 2 / 2` (`ln 2` in two parts), `e^r` by its
/// Taylor polynomial to degree 7 (remainder below 6e-9), and `2^n` built in the exponent bits.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    const ROUND: f32 = 12_582_912.0; // 1.5·2^23: adding it rounds to an integer in the low bits
    let c = x.clamp(-87.3, 88.0);
    let t = c * std::f32::consts::LOG2_E + ROUND;
    let n = t - ROUND;
    let r = c - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let p = 1.0
        + r * (1.0
            + r * (0.5 + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0 + r / 5040.0))))));
    let scale = f32::from_bits(t.to_bits().wrapping_sub(ROUND.to_bits()).wrapping_add(127) << 23); // 2^n
    if x.is_nan() { x } else { p * scale }
}

/// The logistic function `σ(x) = 1 / (1 + e^−x)`.
#[inline(always)]
pub fn logistic(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

/// The logistic function in place.
#[inline(always)]
pub fn sigmoid(x: &mut [f32]) {
    for v in x {
        *v = logistic(*v);
    }
}

/// `tanh x` to about 3e-7 relative: `1 − 2 / (e^{2x} + 1)` for `|x| ≥ 0.25`, and below, where
/// that difference would cancel, its odd Taylor polynomial to `x^11` (remainder below 1e-9
/// relative). Saturates to ±1 (exactly, past `|x| ≈ 9`); NaN stays NaN.
#[inline(always)]
pub fn tanh(x: f32) -> f32 {
    let x2 = x * x;
    let series = x
        * (1.0
            + x2 * (-1.0 / 3.0
                + x2 * (2.0 / 15.0 + x2 * (-17.0 / 315.0 + x2 * (62.0 / 2835.0 + x2 * (-1382.0 / 155_925.0))))));
    let far = 1.0 - 2.0 / (exp(2.0 * x) + 1.0);
    if x.abs() < 0.25 { series } else { far }
}

/// `φ(x) = elu(x) + 1 = e^min(x, 0) + max(x, 0)` in place (as `super::linear_attention::phi`;
/// NaN stays NaN).
#[inline(always)]
pub fn phi(x: &mut [f32]) {
    for v in x {
        *v = feature_map(*v);
    }
}

/// `φ(x) = e^min(x, 0) + max(x, 0)` of one value (NaN stays NaN).
#[inline(always)]
pub fn feature_map(x: f32) -> f32 {
    let y = exp(x.min(0.0)) + x.max(0.0);
    if x.is_nan() { x } else { y }
}

/// `φ'(x)` from `y = φ(x)`: `e^x = y` for `x < 0` (exactly where `y < 1`), else 1; NaN stays
/// NaN.
#[inline(always)]
pub fn feature_map_slope(y: f32) -> f32 {
    if y >= 1.0 { 1.0 } else { y }
}

/// `Σ a_i·b_i` over the shorter slice, in eight running sums (one vector's lanes on AVX2), then
/// the sums in order and the tail: another order of addition than left to right, within its
/// rounding. A sum from left to right is one dependent chain, which the compiler may not
/// reorder, so a loop that carries one runs one element at a time.
#[inline(always)]
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut lanes = [0.0f32; 8];
    for (x, y) in a.chunks_exact(8).zip(b.chunks_exact(8)) {
        for ((s, &x), &y) in lanes.iter_mut().zip(x).zip(y) {
            *s += x * y;
        }
    }
    let tail: f32 = a[n / 8 * 8..].iter().zip(&b[n / 8 * 8..]).map(|(x, y)| x * y).sum();
    lanes.iter().sum::<f32>() + tail
}

/// `Σ a_i` in f64, from blocks of 256 values each summed in eight f32 running sums (as [`dot`]),
/// so the loop is vectorised; the blocks' sums are added in f64.
pub fn sum(a: &[f32]) -> f64 {
    a.chunks(256)
        .map(|block| {
            let mut lanes = [0.0f32; 8];
            for x in block.chunks_exact(8) {
                lanes.iter_mut().zip(x).for_each(|(s, &x)| *s += x);
            }
            let tail: f32 = block[block.len() / 8 * 8..].iter().sum();
            (lanes.iter().sum::<f32>() + tail) as f64
        })
        .sum()
}

/// `sums[j] += Σ_rows m[row, j]` over the rows of `m: [rows, n]` (a block's bias gradient),
/// the rows added in f32, the block's sums in f64.
#[inline(always)]
pub fn column_sums(sums: &mut [f64], m: &[f32], n: usize) {
    let mut lanes = vec![0.0f32; n];
    for row in m.chunks_exact(n) {
        lanes.iter_mut().zip(row).for_each(|(s, &v)| *s += v);
    }
    sums.iter_mut().zip(lanes).for_each(|(s, v)| *s += v as f64);
}

/// `out[m×n] = a[m×k] · b[k×n]`, row-major, single-threaded (the callers run side by side).
pub fn matmul(out: &mut [f32], a: &[f32], b: &[f32], m: usize, k: usize, n: usize) {
    matmul_t(out, a, false, b, false, m, k, n, false)
}

/// `out[m×n] = op(a)·op(b)`, or `+=` with `acc`, row-major: `op(a)` is `a` stored `[m×k]`, or
/// with `a_t` its transpose, `a` stored `[k×m]`; `op(b)` is `b` stored `[k×n]`, or with `b_t`
/// stored `[n×k]`. Single-threaded.
#[allow(clippy::too_many_arguments)]
pub fn matmul_t(out: &mut [f32], a: &[f32], a_t: bool, b: &[f32], b_t: bool, m: usize, k: usize, n: usize, acc: bool) {
    let (a, b) = transposed_views(a, a_t, b, b_t, m, k, n);
    matmul_views(out, a, b, m, k, n, acc)
}

/// [`matmul_t`] into a buffer not yet written (`out` exactly `m×n`, from
/// [`crate::fresh::filled`]): every element written, none read first, so the buffer needs no
/// zero-fill. Returns `out` as the values it now holds.
#[allow(clippy::too_many_arguments)]
pub fn matmul_t_fresh<'o>(
    out: &'o mut [MaybeUninit<f32>],
    a: &[f32],
    a_t: bool,
    b: &[f32],
    b_t: bool,
    m: usize,
    k: usize,
    n: usize,
) -> &'o mut [f32] {
    assert_eq!(out.len(), m * n, "matmul: the output is not [m × n]");
    let (a, b) = transposed_views(a, a_t, b, b_t, m, k, n);
    assert!(a.holds(m, k) && b.holds(k, n), "matmul: buffers too short");
    let dst = out.as_mut_ptr().cast::<f32>();
    // SAFETY: the views hold their matrices (checked above) and `out` holds `m×n` values and is
    // exclusively borrowed. Without `read_dst` gemm writes every element of `dst` before any
    // read of it (a zero scale on the old values, and later depth blocks read what the first
    // wrote), so all `m×n` values are initialised when it returns.
    unsafe {
        gemm_into(dst, a, b, m, k, n, false);
        std::slice::from_raw_parts_mut(dst, m * n)
    }
}

/// `op(a)` `[m×k]` and `op(b)` `[k×n]` as views of their buffers (the callers check the lengths).
fn transposed_views<'a>(
    a: &'a [f32],
    a_t: bool,
    b: &'a [f32],
    b_t: bool,
    m: usize,
    k: usize,
    n: usize,
) -> (View<'a>, View<'a>) {
    let a = if a_t { View { data: a, rs: 1, cs: m } } else { View::rows(a, k) };
    let b = if b_t { View { data: b, rs: 1, cs: k } } else { View::rows(b, n) };
    (a, b)
}

/// A matrix read in place from a slice: element `(i, j)` at `data[i·rs + j·cs]`. Its rows may
/// overlap: on a channel-last grid of `C` channels, the window with rows `C` apart and `3·C`
/// wide is the three `[positions, C]` operands of one kernel row's taps side by side.
#[derive(Clone, Copy, Debug)]
pub struct View<'a> {
    pub data: &'a [f32],
    pub rs: usize,
    pub cs: usize,
}

impl<'a> View<'a> {
    /// Rows `rs` apart, each contiguous.
    pub fn rows(data: &'a [f32], rs: usize) -> Self {
        Self { data, rs, cs: 1 }
    }

    /// Whether `rows × cols` elements lie inside `data`.
    fn holds(&self, rows: usize, cols: usize) -> bool {
        rows == 0 || cols == 0 || (rows - 1) * self.rs + (cols - 1) * self.cs < self.data.len()
    }
}

/// `out[m×n] = a·b`, or `+=` with `acc`: `a` `[m×k]` and `b` `[k×n]` as [`View`]s, `out`
/// row-major. Single-threaded (the callers run side by side).
pub fn matmul_views(out: &mut [f32], a: View, b: View, m: usize, k: usize, n: usize, acc: bool) {
    assert!(out.len() >= m * n && a.holds(m, k) && b.holds(k, n), "matmul: buffers too short");
    // SAFETY: the views hold the matrices their strides describe and `out` holds `m×n` values
    // (checked above); `out` is exclusively borrowed, so it aliases neither input.
    unsafe { gemm_into(out.as_mut_ptr(), a, b, m, k, n, acc) }
}

/// The one call into gemm: `dst[m×n]` (row-major) `= a·b`, or `+=` with `acc` (without it the old
/// values are never read). Outputs of 16 columns take [`crate::narrow`]'s kernel where the
/// process runs AVX-512.
///
/// # Safety
///
/// `dst` must be valid for writes of `m×n` values (and reads, with `acc`), alias neither view,
/// and the views must hold their matrices.
unsafe fn gemm_into(dst: *mut f32, a: View, b: View, m: usize, k: usize, n: usize, acc: bool) {
    if crate::narrow::applies(n) {
        // SAFETY: the caller's contract, and `applies` checked the path's CPU.
        return unsafe { crate::narrow::product(dst, a, b, m, k, acc) };
    }
    // SAFETY: the caller's contract.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            n as isize,
            acc,
            a.data.as_ptr(),
            a.cs as isize,
            a.rs as isize,
            b.data.as_ptr(),
            b.cs as isize,
            b.rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_is_within_its_error_over_its_range_and_clamps_outside() {
        let mut worst = 0.0f64;
        for i in 0..=1_000_000 {
            let x = -87.3 + 175.3 * i as f32 / 1e6;
            let x = x.min(88.0);
            let want = (x as f64).exp();
            worst = worst.max(((exp(x) as f64 - want) / want).abs());
        }
        assert!(worst < 2e-7, "worst relative error {worst:e}");
        assert!(exp(-1000.0) <= 1.3e-38 && exp(-1000.0) >= 0.0);
        assert_eq!(exp(1000.0), exp(88.0));
        assert!(exp(f32::NAN).is_nan() && exp(f32::NEG_INFINITY) >= 0.0);
        assert_eq!(exp(0.0), 1.0);
    }

    #[test]
    fn dot_is_the_sum_of_products_at_every_length() {
        for n in [0, 1, 7, 8, 9, 16, 31, 32, 33] {
            let a: Vec<f32> = (0..n).map(|i| (i as f32 * 0.37).sin()).collect();
            let b: Vec<f32> = (0..n + 3).map(|i| 1.5 - (i as f32 * 0.11).cos()).collect();
            let want: f64 = a.iter().zip(&b).map(|(&x, &y)| x as f64 * y as f64).sum();
            assert!((dot(&a, &b) as f64 - want).abs() <= 1e-6 * (1.0 + want.abs()), "n = {n}");
        }
    }

    /// `sum` at lengths around its lane and block sizes, against the f64 sum.
    #[test]
    fn sum_is_the_sum_at_every_length() {
        for n in [0, 1, 7, 8, 9, 255, 256, 257, 1000, 6144] {
            let a: Vec<f32> = (0..n).map(|i| (i as f32 * 0.37).sin() + 0.1).collect();
            let want: f64 = a.iter().map(|&x| x as f64).sum();
            assert!((sum(&a) - want).abs() <= 1e-6 * (1.0 + want.abs()), "n = {n}: {} against {want}", sum(&a));
        }
    }

    #[test]
    fn matmul_t_takes_each_transpose_and_accumulates() {
        let (m, k, n) = (3, 4, 5);
        let a: Vec<f32> = (0..m * k).map(|i| i as f32 * 0.5 - 2.0).collect(); // [m×k]
        let b: Vec<f32> = (0..k * n).map(|i| 1.0 - i as f32 * 0.25).collect(); // [k×n]
        let want: Vec<f32> = (0..m * n).map(|x| (0..k).map(|l| a[(x / n) * k + l] * b[l * n + x % n]).sum()).collect();
        let t = |v: &[f32], r: usize, c: usize| -> Vec<f32> { (0..r * c).map(|x| v[(x % r) * c + x / r]).collect() };
        let (at, bt) = (t(&a, m, k), t(&b, k, n)); // stored [k×m], [n×k]
        for (aa, a_t, bb, b_t) in
            [(&a, false, &b, false), (&at, true, &b, false), (&a, false, &bt, true), (&at, true, &bt, true)]
        {
            let mut out = vec![1.0; m * n];
            matmul_t(&mut out, aa, a_t, bb, b_t, m, k, n, false);
            assert!(out.iter().zip(&want).all(|(o, w)| (o - w).abs() < 1e-5), "a_t = {a_t}, b_t = {b_t}");
            assert_eq!(fresh_product(aa, a_t, bb, b_t, m, k, n), out, "into a fresh buffer");
            matmul_t(&mut out, aa, a_t, bb, b_t, m, k, n, true);
            assert!(out.iter().zip(&want).all(|(o, w)| (o - 2.0 * w).abs() < 1e-5), "accumulated");
        }
    }

    fn fresh_product(a: &[f32], a_t: bool, b: &[f32], b_t: bool, m: usize, k: usize, n: usize) -> Vec<f32> {
        // SAFETY: `matmul_t_fresh` writes all `m×n` values (what the test checks).
        unsafe {
            crate::fresh::filled(m * n, |out| {
                matmul_t_fresh(out, a, a_t, b, b_t, m, k, n);
            })
        }
    }

    /// Into a buffer not yet written: the product whatever the buffer held, over depths that gemm
    /// takes in several blocks, and zeros at depth 0.
    #[test]
    fn matmul_t_fresh_writes_every_value() {
        for (m, k, n) in [(37, 3000, 19), (2048, 6, 16), (16, 2048, 6), (5, 0, 4)] {
            let a: Vec<f32> = (0..m * k).map(|i| ((i * 7 % 13) as f32 - 6.0) * 0.125).collect();
            let b: Vec<f32> = (0..k * n).map(|i| ((i * 5 % 11) as f32 - 5.0) * 0.25).collect();
            for fill in [f32::NAN, 1e30] {
                // The allocator hands back the buffer just freed: the old values are still there.
                drop(vec![fill; m * n]);
                let fresh = fresh_product(&a, false, &b, false, m, k, n);
                let mut want = vec![fill; m * n];
                matmul_t(&mut want, &a, false, &b, false, m, k, n, false);
                assert_eq!(fresh, want, "{m}×{k}×{n}");
            }
        }
    }

    /// A window with overlapping rows reads each row in place: three adjacent positions of a
    /// channel-last grid as one `[positions, 3·C]` operand.
    #[test]
    fn matmul_views_reads_overlapping_rows() {
        let (c, m, n) = (2, 5, 3);
        let grid: Vec<f32> = (0..(m + 2) * c).map(|i| (i as f32 * 0.37).sin()).collect();
        let b: Vec<f32> = (0..3 * c * n).map(|i| (i as f32 * 0.11).cos()).collect();
        let mut out = vec![0.0; m * n];
        matmul_views(&mut out, View::rows(&grid, c), View::rows(&b, n), m, 3 * c, n, false);
        for (i, row) in out.chunks_exact(n).enumerate() {
            for (j, &v) in row.iter().enumerate() {
                let want: f32 = (0..3 * c).map(|l| grid[(i + l / c) * c + l % c] * b[l * n + j]).sum();
                assert!((v - want).abs() < 1e-5, "({i}, {j}): {v} vs {want}");
            }
        }
    }

    #[test]
    fn sigmoid_and_phi_equal_their_definitions() {
        let xs: Vec<f32> = (0..4001).map(|i| (i as f32 - 2000.0) * 0.06).collect();
        let (mut s, mut p) = (xs.clone(), xs.clone());
        sigmoid(&mut s);
        phi(&mut p);
        for ((&x, s), p) in xs.iter().zip(s).zip(p) {
            let ws = 1.0 / (1.0 + (-(x as f64)).exp());
            let wp = if x > 0.0 { x as f64 + 1.0 } else { (x as f64).exp() };
            assert!((s as f64 - ws).abs() <= 3e-7 * ws + 1.3e-38, "σ({x}) = {s}, want {ws}");
            assert!((p as f64 - wp).abs() <= 3e-7 * wp + 1.3e-38, "φ({x}) = {p}, want {wp}");
        }
        let (mut s, mut p) = (vec![f32::NAN], vec![f32::NAN]);
        sigmoid(&mut s);
        phi(&mut p);
        assert!(s[0].is_nan() && p[0].is_nan(), "NaN is not hidden");
    }

    #[test]
    fn tanh_is_within_its_error_and_saturates() {
        let mut worst = 0.0f64;
        for i in 0..=400_000 {
            let x = (i as f32 - 200_000.0) * 1e-4; // [-20, 20], both sides of the switch at 0.25
            let want = (x as f64).tanh();
            let err = (tanh(x) as f64 - want).abs() / want.abs().max(1e-30);
            worst = worst.max(if x == 0.0 { tanh(x).abs() as f64 } else { err });
        }
        assert!(worst < 5e-7, "worst relative error {worst:e}");
        assert_eq!((tanh(1e3), tanh(-1e3), tanh(0.0)), (1.0, -1.0, 0.0));
        assert!((tanh(1e-20) - 1e-20).abs() < 1e-27, "no underflow to 0 near 0");
        assert!(tanh(f32::NAN).is_nan(), "NaN is not hidden");
    }
}
