//! The linear attention of GCMF's attention layers (LoFTR's, `φ = elu + 1`) with its
//! projections, for `L > 1` queries, in two passes over row blocks, side by side
//! (docs/performance.md, "Attention on the host").
//!
//! `out_l = φ(q_l)·KV / (φ(q_l)·Σ_s φ(k_s) + 1e-6)` per head, `KV = Σ_s φ(k_s) ⊗ v_s`: pass one
//! projects a block of source rows to keys and values (one `gemm` against `[W_k | W_v]`), maps
//! the keys, and adds the block's `Σ φ(k)` and, as one more product, its `φ(K)ᵀ·V`; pass two
//! projects a block of query rows, maps them, takes every head's numerator and denominator in
//! one product and divides (docs/performance.md, "The self-attention's products"). The
//! single-query cross-attention is [`crate::chunk`].

use rayon::prelude::*;

use crate::math::{View, matmul, matmul_views, phi};
use crate::simd::with_simd_paths;

/// Rows per block (64 KB of rows at C = 32, 192 KB of projections).
const ROWS: usize = 512;

/// One projection `x·W + b` as Burn stores a linear layer: `weight: [C_in, C_out]` row-major,
/// `bias: [C_out]` (`None` for none).
#[derive(Clone, Copy)]
pub struct Dense<'a> {
    pub weight: &'a [f32],
    pub bias: Option<&'a [f32]>,
}

impl Dense<'_> {
    /// The bias, or zeros.
    pub(crate) fn bias_or_zeros(&self, n: usize) -> Vec<f32> {
        self.bias.map_or_else(|| vec![0.0; n], <[f32]>::to_vec)
    }
}

impl LinearAttention {
    /// The layer's `q`, `k`, `v` projections (`[C, C]` each) and its head count.
    pub fn new(q: Dense, k: Dense, v: Dense, c: usize, heads: usize) -> Self {
        for d in [&q, &k, &v] {
            assert_eq!(d.weight.len(), c * c, "LinearAttention: projections are not [C, C]");
        }
        assert!(heads > 0 && c.is_multiple_of(heads), "LinearAttention: C is not a multiple of the heads");
        let kv = (0..c).flat_map(|i| [&k.weight[i * c..(i + 1) * c], &v.weight[i * c..(i + 1) * c]].concat()).collect();
        LinearAttention {
            q: q.weight.to_vec(),
            q_b: q.bias_or_zeros(c),
            kv,
            kv_b: [k.bias_or_zeros(c), v.bias_or_zeros(c)].concat(),
            c,
            heads,
        }
    }

    /// The message with the heads joined: `x: [N, L, C]`, `source: [N, S, C]` → `[N, L, C]`.
    pub fn attend(&self, x: &[f32], source: &[f32], n: usize, l: usize, s: usize) -> Vec<f32> {
        let c = self.c;
        assert!(x.len() == n * l * c && source.len() == n * s * c, "LinearAttention: inputs are not [N, L, C]");
        let mut out = vec![0.0; n * l * c];
        for b in 0..n {
            // Each block's sums side by side, added in block order: the same result on every
            // run (rayon's `reduce` adds in whatever tree its work-stealing splits into, and a
            // last-bit difference can flip a neighbour choice downstream).
            let blocks: Vec<Sums> =
                source[b * s * c..(b + 1) * s * c].par_chunks(ROWS * c).map(|rows| self.key_sums(rows)).collect();
            let per_head = blocks.into_iter().fold(Sums::zero(self), Sums::add).per_head(c, self.heads);
            let xb = &x[b * l * c..(b + 1) * l * c];
            out[b * l * c..(b + 1) * l * c]
                .par_chunks_mut(ROWS * c)
                .zip(xb.par_chunks(ROWS * c))
                .for_each(|(o, rows)| self.queries(rows, &per_head, o));
        }
        out
    }
}

/// The layer's projections on the host (row-major; biases zero where the layer has none).
pub struct LinearAttention {
    /// `[C, C]`, `[C]`.
    q: Vec<f32>,
    q_b: Vec<f32>,
    /// `[C, 2C]` = `[W_k | W_v]`, `[2C]`.
    kv: Vec<f32>,
    kv_b: Vec<f32>,
    c: usize,
    heads: usize,
}

/// `KV = Σ_s φ(k_s) ⊗ v_s` over all channels (`[C, C]`; each head reads its `[D, D]` block on
/// the diagonal) and `Σ_s φ(k_s)` (`[C]`).
struct Sums {
    kv: Vec<f32>,
    k: Vec<f32>,
}

impl Sums {
    fn zero(w: &LinearAttention) -> Self {
        Sums { kv: vec![0.0; w.c * w.c], k: vec![0.0; w.c] }
    }

    fn add(mut self, other: Sums) -> Sums {
        self.kv.iter_mut().zip(&other.kv).for_each(|(a, b)| *a += b);
        self.k.iter_mut().zip(&other.k).for_each(|(a, b)| *a += b);
        self
    }

    /// The queries' product `[C, C + H]`: each head's block of `KV` on the diagonal (zero
    /// elsewhere), then per head a column holding its part of `Σ φ(k)`, so that one product of
    /// `φ(q)` gives every head's numerator and denominator.
    fn per_head(&self, c: usize, heads: usize) -> Vec<f32> {
        let (d, n) = (c / heads, c + heads);
        let mut m = vec![0.0; c * n];
        for i in 0..c {
            let h = i / d;
            let row = &mut m[i * n..(i + 1) * n];
            row[h * d..(h + 1) * d].copy_from_slice(&self.kv[i * c + h * d..i * c + (h + 1) * d]);
            row[c + h] = self.k[i];
        }
        m
    }
}

impl LinearAttention {
    // One block of source rows `[rows, C]` → its [`Sums`].
    with_simd_paths!(key_sums, key_sums_avx2, key_sums_avx512, (rows: &[f32]) -> Sums, key_sums_body);

    #[inline(always)]
    fn key_sums_body(&self, rows: &[f32]) -> Sums {
        let c = self.c;
        let m = rows.len() / c;
        let mut kv = vec![0.0; m * 2 * c];
        matmul(&mut kv, rows, &self.kv, m, c, 2 * c);
        let mut sums = Sums::zero(self);
        for row in kv.chunks_exact_mut(2 * c) {
            row.iter_mut().zip(&self.kv_b).for_each(|(o, b)| *o += b);
            let key = &mut row[..c];
            phi(key);
            sums.k.iter_mut().zip(key.iter()).for_each(|(a, k)| *a += k);
        }
        // KV = φ(K)ᵀ·V, `[C, m]·[m, C]`, both read in place from the rows `[φ(k) | v]`. The
        // blocks off the diagonal are products across heads, which no head reads: C² a row at
        // the GEMM's rate costs less than the C·D of the heads' own blocks done row by row.
        let keys = View { data: &kv, rs: 1, cs: 2 * c };
        let values = View::rows(&kv[c..], 2 * c);
        matmul_views(&mut sums.kv, keys, values, c, m, c, true);
        sums
    }

    // One block of query rows `[rows, C]` → their rows of the message, `out: [rows, C]`, from
    // the sums' [`Sums::per_head`] product.
    with_simd_paths!(queries, queries_avx2, queries_avx512, (rows: &[f32], per_head: &[f32], out: &mut [f32]) -> (), queries_body);

    #[inline(always)]
    fn queries_body(&self, rows: &[f32], per_head: &[f32], out: &mut [f32]) {
        let (c, heads) = (self.c, self.heads);
        let (d, n) = (c / heads, c + heads);
        let m = rows.len() / c;
        let mut q = vec![0.0; m * c];
        matmul(&mut q, rows, &self.q, m, c, c);
        for qrow in q.chunks_exact_mut(c) {
            qrow.iter_mut().zip(&self.q_b).for_each(|(x, b)| *x += b);
            phi(qrow);
        }
        // [φ(q)·KV_h | φ(q)·Σ φ(k)_h] for every head at once: `[m, C]·[C, C + H]`.
        let mut both = vec![0.0; m * n];
        matmul(&mut both, &q, per_head, m, c, n);
        for (row, o) in both.chunks_exact(n).zip(out.chunks_exact_mut(c)) {
            let (num, den) = row.split_at(c);
            for ((oh, nh), z) in o.chunks_exact_mut(d).zip(num.chunks_exact(d)).zip(den) {
                let z = 1.0 / (z + 1e-6);
                oh.iter_mut().zip(nh).for_each(|(a, v)| *a = v * z);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv3x3::tests::values;
    use crate::testing::{assert_close, at_every_simd_level};

    /// The attention as written: every query against every key, per head.
    fn reference(w: &LinearAttention, x: &[f32], src: &[f32], n: usize, l: usize, s: usize) -> Vec<f32> {
        let (c, heads) = (w.c, w.heads);
        let d = c / heads;
        let project = |rows: &[f32], m: &[f32], b: &[f32], width: usize| -> Vec<f32> {
            rows.chunks_exact(c)
                .flat_map(|r| {
                    (0..width).map(|o| b[o] + (0..c).map(|i| r[i] * m[i * width + o]).sum::<f32>()).collect::<Vec<_>>()
                })
                .collect()
        };
        let phi = |v: f32| if v > 0.0 { v + 1.0 } else { v.exp() };
        let mut out = vec![0.0; n * l * c];
        for b in 0..n {
            let q = project(&x[b * l * c..(b + 1) * l * c], &w.q, &w.q_b, c);
            let kv = project(&src[b * s * c..(b + 1) * s * c], &w.kv, &w.kv_b, 2 * c);
            for (li, h) in (0..l).flat_map(|li| (0..heads).map(move |h| (li, h))) {
                let mut den = 1e-6f32;
                let mut num = vec![0.0f32; d];
                for si in 0..s {
                    let a: f32 = (0..d).map(|e| phi(q[li * c + h * d + e]) * phi(kv[si * 2 * c + h * d + e])).sum();
                    den += a;
                    for e in 0..d {
                        num[e] += a * kv[si * 2 * c + c + h * d + e];
                    }
                }
                for e in 0..d {
                    out[(b * l + li) * c + h * d + e] = num[e] / den;
                }
            }
        }
        out
    }

    /// Self- and cross-attention, row counts that fill no block evenly, on every vector path.
    #[test]
    fn equals_the_attention_as_written() {
        for (i, (n, l, s, c, heads)) in
            [(2, 37, 37, 16, 4), (1, 600, 50, 12, 3), (1, 3, 1100, 8, 1)].into_iter().enumerate()
        {
            let seed = 7 * i as u64;
            let m: Vec<Vec<f32>> =
                (0..6).map(|j| values(if j % 2 == 0 { c * c } else { c }, seed + j as u64)).collect();
            let dense = |j: usize| Dense { weight: &m[2 * j], bias: Some(&m[2 * j + 1]) };
            let w = LinearAttention::new(dense(0), dense(1), dense(2), c, heads);
            let (x, src) = (values(n * l * c, seed + 10), values(n * s * c, seed + 11));
            let want = reference(&w, &x, &src, n, l, s);
            at_every_simd_level(|level| {
                assert_close(&w.attend(&x, &src, n, l, s), &want, &format!("L {l}, S {s}, {level:?}"));
            });
        }
    }
}
