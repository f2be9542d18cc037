//! Products whose output has 16 columns, in AVX-512: `out[m×16] = a[m×k]·b[k×16]`, or `+=`.
//!
//! At width 16 most of the network's products are this shape: a block of rows times a `16×16`
//! (or `3·16 × 16`) weight in the chunk, the 3×3 convolutions' taps, the shared MLPs' 16-channel
//! layers, and their gradients with the two operands swapped (`dW = xᵀ·dy`, `k` the rows). `gemm`
//! runs them in its narrowest micro-kernel (one register of 16 lanes by six rows), at 70–100
//! GFLOP/s on one core where its wide shapes reach 190 (docs/performance.md, "Products of 16
//! columns"). Sixteen columns are one AVX-512 register, so a row of the output is one
//! accumulator: each step of the depth loads `b`'s row once and adds `a[i, j]·b[j, ·]` into
//! sixteen rows' accumulators, the scalar broadcast from memory. That is one load per sixteen
//! fused multiply-adds, against gemm's packing of both operands for a depth this short.
//!
//! Each output value is `Σ_j a[i, j]·b[j, c]` in the order of `j`, one fused multiply-add per
//! term from zero, then added to the old value when accumulating: the order gemm uses within one
//! depth block. Compared with gemm 0.19 on the development machine (AVX-512), the outputs were
//! gemm's to the bit at every depth up to 512, and differed by rounding at 2,048, where gemm
//! splits the depth into blocks.
//!
//! [`crate::math`]'s one call into gemm takes this path where the output has 16 columns and the
//! process's vector level ([`geom::simd_level`]) is AVX-512.

use crate::math::View;

/// The output's columns: one AVX-512 register of `f32`.
pub const COLUMNS: usize = 16;

/// Whether [`product`] runs here: 16 columns, and AVX-512 in use.
pub fn applies(n: usize) -> bool {
    n == COLUMNS && cfg!(target_arch = "x86_64") && geom::simd_level() >= geom::SimdLevel::Avx512
}

/// `dst[m×16]` (rows 16 apart) `= a·b`, or `+=` with `acc` (without it the old values are never
/// read): `a` `[m×k]` and `b` `[k×16]` as [`View`]s, any strides.
///
/// # Safety
///
/// [`applies`]`(16)` must hold; `dst` must be valid for writes of `m×16` values (and reads, with
/// `acc`) and alias neither view; the views must hold their matrices.
pub unsafe fn product(dst: *mut f32, a: View, b: View, m: usize, k: usize, acc: bool) {
    let operands = |b: *const f32, b_rs| Operands { dst, a: a.data.as_ptr(), rs: a.rs, cs: a.cs, b, b_rs, k, acc };
    // `b`'s rows contiguous, as the kernel loads them: in place, or copied (`k×16` values
    // against the product's `m×k×16`), on the stack up to a depth of `STACK_DEPTH`.
    const STACK_DEPTH: usize = 128;
    let pack = |packed: &mut [f32]| {
        for (j, row) in packed.chunks_exact_mut(COLUMNS).enumerate() {
            for (c, v) in row.iter_mut().enumerate() {
                *v = b.data[j * b.rs + c * b.cs];
            }
        }
    };
    // SAFETY (each): the caller's contract, and `b`'s rows as `operands` describes them.
    unsafe {
        if b.cs == 1 {
            rows(operands(b.data.as_ptr(), b.rs), m);
        } else if k <= STACK_DEPTH {
            let mut on_stack = [0.0f32; STACK_DEPTH * COLUMNS];
            pack(&mut on_stack[..k * COLUMNS]);
            rows(operands(on_stack.as_ptr(), COLUMNS), m);
        } else {
            let mut on_heap = vec![0.0f32; k * COLUMNS];
            pack(&mut on_heap);
            rows(operands(on_heap.as_ptr(), COLUMNS), m);
        }
    }
}

/// The kernel on every row of `o`.
///
/// # Safety
///
/// As [`product`]'s, with `o`'s pointers holding `m` rows of `a` and of the output and `k` rows
/// of `b`.
unsafe fn rows(o: Operands, m: usize) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: the caller's contract; `applies` checked AVX-512F.
    unsafe {
        avx512::rows(o, m)
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (o, m);
}

/// A product's operands as the kernel reads them: `a`'s element `(i, j)` at `a + i·rs + j·cs`,
/// `b`'s `k` rows of 16 `b_rs` apart, the output's rows of 16 from `dst`, added to with `acc`.
#[derive(Clone, Copy)]
struct Operands {
    dst: *mut f32,
    a: *const f32,
    rs: usize,
    cs: usize,
    b: *const f32,
    b_rs: usize,
    k: usize,
    acc: bool,
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::{__m512, _mm512_add_ps, _mm512_fmadd_ps, _mm512_loadu_ps, _mm512_set1_ps};
    use std::arch::x86_64::{_mm512_setzero_ps, _mm512_storeu_ps};

    use super::{COLUMNS, Operands};

    /// All `m` rows: blocks of 16 (sixteen accumulators and `b`'s row in registers), then 8,
    /// 4 and single rows for the rest.
    ///
    /// # Safety
    ///
    /// AVX-512F; `o`'s pointers hold `m` rows of `a` and of the output and `k` rows of `b`.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn rows(o: Operands, m: usize) {
        let mut i = 0;
        // SAFETY (each block): rows `i..i + R` lie within `m`; the caller's contract.
        unsafe {
            while i + 16 <= m {
                block::<16>(o, i);
                i += 16;
            }
            if i + 8 <= m {
                block::<8>(o, i);
                i += 8;
            }
            if i + 4 <= m {
                block::<4>(o, i);
                i += 4;
            }
            while i < m {
                block::<1>(o, i);
                i += 1;
            }
        }
    }

    /// Rows `i..i + R` of the output.
    ///
    /// # Safety
    ///
    /// As [`rows`], with `i + R ≤ m`.
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn block<const R: usize>(o: Operands, i: usize) {
        let Operands { dst, a, rs, cs, b, b_rs, k, acc } = o;
        let mut sums: [__m512; R] = [_mm512_setzero_ps(); R];
        // SAFETY: every offset is of an element the caller's contract says is there.
        unsafe {
            for j in 0..k {
                let row = _mm512_loadu_ps(b.add(j * b_rs));
                let a_j = a.add(i * rs + j * cs);
                for (r, sum) in sums.iter_mut().enumerate() {
                    *sum = _mm512_fmadd_ps(_mm512_set1_ps(*a_j.add(r * rs)), row, *sum);
                }
            }
            for (r, sum) in sums.into_iter().enumerate() {
                let out = dst.add((i + r) * COLUMNS);
                let value = if acc { _mm512_add_ps(_mm512_loadu_ps(out), sum) } else { sum };
                _mm512_storeu_ps(out, value);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::values;

    /// `a·b` (+ `old`) in f64, `a` element `(i, j)` at `i·rs + j·cs`, `b` at `j·b_rs + c·b_cs`.
    #[allow(clippy::too_many_arguments)]
    fn reference(
        a: &[f32],
        (rs, cs): (usize, usize),
        b: &[f32],
        (b_rs, b_cs): (usize, usize),
        m: usize,
        k: usize,
        old: Option<&[f32]>,
    ) -> Vec<f64> {
        (0..m * COLUMNS)
            .map(|x| {
                let (i, c) = (x / COLUMNS, x % COLUMNS);
                let s: f64 = (0..k).map(|j| a[i * rs + j * cs] as f64 * b[j * b_rs + c * b_cs] as f64).sum();
                s + old.map_or(0.0, |o| o[x] as f64)
            })
            .collect()
    }

    /// Every row count about the blocks (16, 8, 4, single rows), depths from 0 to longer than a
    /// gemm depth block, `a` by rows, transposed and as overlapping windows, `b` by rows and
    /// transposed, written and accumulated: within f32 rounding of the sum in f64.
    #[test]
    fn products_equal_the_definition() {
        if !applies(COLUMNS) {
            eprintln!("no AVX-512 here: the path is not taken, nothing to test");
            return;
        }
        for (m, k) in [(1, 5), (3, 16), (4, 0), (13, 48), (16, 16), (29, 7), (45, 96), (16, 700), (300, 33)] {
            let a_rows = values(m * k, 1, 1.0);
            let a_t: Vec<f32> = (0..m * k).map(|x| a_rows[(x % m) * k + x / m]).collect(); // [k×m]
            let window = values(2 * m + k, 2, 1.0); // rows 2 apart, k wide: overlapping
            let b_rows = values(k * COLUMNS, 3, 1.0);
            let b_t: Vec<f32> = (0..k * COLUMNS).map(|x| b_rows[(x % k) * COLUMNS + x / k]).collect(); // [16×k]
            let old = values(m * COLUMNS, 4, 1.0);
            let a_cases = [(&a_rows[..], (k, 1)), (&a_t[..], (1, m)), (&window[..], (2, 1))];
            let b_cases = [(&b_rows[..], (COLUMNS, 1)), (&b_t[..], (1, k))];
            for (a, (rs, cs)) in a_cases {
                for (b, (b_rs, b_cs)) in b_cases {
                    for acc in [false, true] {
                        let mut out = if acc { old.clone() } else { vec![f32::NAN; m * COLUMNS] };
                        let (va, vb) = (View { data: a, rs, cs }, View { data: b, rs: b_rs, cs: b_cs });
                        // SAFETY: AVX-512 (checked), the views hold their matrices, `out` m×16.
                        unsafe { product(out.as_mut_ptr(), va, vb, m, k, acc) };
                        let want = reference(a, (rs, cs), b, (b_rs, b_cs), m, k, acc.then_some(&old[..]));
                        for (x, (&o, &w)) in out.iter().zip(&want).enumerate() {
                            let tol = 1e-6 * (1.0 + k as f64).sqrt() * (1.0 + w.abs()) * 4.0;
                            assert!(
                                (o as f64 - w).abs() <= tol,
                                "{m}×{k}, a {rs},{cs}, b {b_rs},{b_cs}, acc {acc}: [{x}] {o} vs {w}"
                            );
                        }
                    }
                }
            }
        }
    }
}
