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

use crate::math::{View, column_sums, feature_map_slope, matmul, matmul_t, matmul_views, phi};
use crate::rows::add_in_block_order;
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
#[derive(Clone, Debug)]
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

    /// A block of source rows `[m, C]` → `[φ(k) | v]`, `[m, 2C]`.
    #[inline(always)]
    fn keys_values(&self, rows: &[f32]) -> Vec<f32> {
        let c = self.c;
        let m = rows.len() / c;
        let mut kv = vec![0.0; m * 2 * c];
        matmul(&mut kv, rows, &self.kv, m, c, 2 * c);
        for row in kv.chunks_exact_mut(2 * c) {
            row.iter_mut().zip(&self.kv_b).for_each(|(o, b)| *o += b);
            phi(&mut row[..c]);
        }
        kv
    }

    /// A block of query rows `[m, C]` → `φ(q)` `[m, C]` and, from the sums' [`Sums::per_head`]
    /// product, `[φ(q)·KV_h | φ(q)·Σ φ(k)_h]` for every head at once (`[m, C]·[C, C + H]`).
    #[inline(always)]
    fn queries_mapped(&self, rows: &[f32], per_head: &[f32]) -> (Vec<f32>, Vec<f32>) {
        let (c, n) = (self.c, self.c + self.heads);
        let m = rows.len() / c;
        let mut q = vec![0.0; m * c];
        matmul(&mut q, rows, &self.q, m, c, c);
        for qrow in q.chunks_exact_mut(c) {
            qrow.iter_mut().zip(&self.q_b).for_each(|(x, b)| *x += b);
            phi(qrow);
        }
        let mut both = vec![0.0; m * n];
        matmul(&mut both, &q, per_head, m, c, n);
        (q, both)
    }

    #[inline(always)]
    fn key_sums_body(&self, rows: &[f32]) -> Sums {
        let c = self.c;
        let m = rows.len() / c;
        let kv = self.keys_values(rows);
        let mut sums = Sums::zero(self);
        for row in kv.chunks_exact(2 * c) {
            sums.k.iter_mut().zip(&row[..c]).for_each(|(a, k)| *a += k);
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
        let (_, both) = self.queries_mapped(rows, per_head);
        for (row, o) in both.chunks_exact(n).zip(out.chunks_exact_mut(c)) {
            let (num, den) = row.split_at(c);
            for ((oh, nh), z) in o.chunks_exact_mut(d).zip(num.chunks_exact(d)).zip(den) {
                let z = 1.0 / (z + 1e-6);
                oh.iter_mut().zip(nh).for_each(|(a, v)| *a = v * z);
            }
        }
    }
}

/// The attention's gradients ([`LinearAttention::backward`]): the queries' and the source's
/// (`[N·L, C]`, `[N·S, C]`) and each projection's `(dW [C, C], db [C])`, in Burn's layout.
pub struct AttentionGrads {
    pub dx: Vec<f32>,
    pub dsource: Vec<f32>,
    pub q: (Vec<f32>, Vec<f32>),
    pub k: (Vec<f32>, Vec<f32>),
    pub v: (Vec<f32>, Vec<f32>),
}

impl LinearAttention {
    /// The gradients of [`LinearAttention::attend`] at `x: [N, L, C]`, `source: [N, S, C]` for
    /// the message's gradient `dout: [N, L, C]`, in three passes over row blocks per image, each
    /// computing its part of the forward again:
    ///
    /// 1. the source blocks' sums, as the forward's pass one;
    /// 2. the query blocks: with `[num | den] = φ(q)·PH` ([`Sums::per_head`]), the gradient of
    ///    `[num | den]` gives `dφ(q) = d[num | den]·PHᵀ` and the block's part of `dPH =
    ///    φ(Q)ᵀ·d[num | den]`, whose diagonal blocks are `dKV` and whose head columns `dΣφ(k)`;
    ///    then `q`'s projection backward;
    /// 3. the source blocks again: `dφ(K) = V·dKVᵀ + dΣφ(k)`, `dV = φ(K)·dKV`, then the
    ///    `[W_k | W_v]` projection backward.
    ///
    /// The blocks' parts are added in block order and the images in order, so the result does
    /// not depend on the number of threads.
    pub fn backward(&self, x: &[f32], source: &[f32], n: usize, l: usize, s: usize, dout: &[f32]) -> AttentionGrads {
        let (c, heads) = (self.c, self.heads);
        assert!(
            x.len() == n * l * c && source.len() == n * s * c && dout.len() == x.len(),
            "LinearAttention: inputs are not [N, L, C]"
        );
        let (d, ph) = (c / heads, c * (c + heads));
        let (mut dx, mut dsource) = (vec![0.0; x.len()], vec![0.0; source.len()]);
        let (mut dq_w, mut dq_b) = (vec![0.0f32; c * c], vec![0.0f64; c]);
        let (mut dkv_w, mut dkv_b) = (vec![0.0f32; 2 * c * c], vec![0.0f64; 2 * c]);
        for b in 0..n {
            let src = &source[b * s * c..(b + 1) * s * c];
            let blocks: Vec<Sums> = src.par_chunks(ROWS * c).map(|rows| self.key_sums(rows)).collect();
            let per_head = blocks.into_iter().fold(Sums::zero(self), Sums::add).per_head(c, heads);
            let span = b * l * c..(b + 1) * l * c;
            let parts: Vec<(Vec<f32>, Vec<f64>)> = (dx[span.clone()].par_chunks_mut(ROWS * c))
                .zip(x[span.clone()].par_chunks(ROWS * c).zip(dout[span].par_chunks(ROWS * c)))
                .map(|(dxb, (rows, g))| self.queries_back(rows, g, &per_head, dxb))
                .collect();
            // Each block's part: `[dPH | dW_q]` and `db_q`.
            let (w, bias) = add_in_block_order(&parts, ph + c * c, c);
            let (d_ph, d_wq) = w.split_at(ph);
            dq_w.iter_mut().zip(d_wq).for_each(|(a, b)| *a += b);
            dq_b.iter_mut().zip(&bias).for_each(|(a, b)| *a += b);
            // dKV: the heads' blocks on the diagonal of dPH; dΣφ(k): each channel's head column.
            let n_ph = c + heads;
            let mut d_kv = vec![0.0f32; c * c];
            let mut d_ks = vec![0.0f32; c];
            for i in 0..c {
                let h = i / d;
                let row = &d_ph[i * n_ph..(i + 1) * n_ph];
                d_kv[i * c + h * d..i * c + (h + 1) * d].copy_from_slice(&row[h * d..(h + 1) * d]);
                d_ks[i] = row[c + h];
            }
            let parts: Vec<(Vec<f32>, Vec<f64>)> = (dsource[b * s * c..(b + 1) * s * c].par_chunks_mut(ROWS * c))
                .zip(src.par_chunks(ROWS * c))
                .map(|(dsb, rows)| self.keys_back(rows, &d_kv, &d_ks, dsb))
                .collect();
            let (w, bias) = add_in_block_order(&parts, 2 * c * c, 2 * c);
            dkv_w.iter_mut().zip(&w).for_each(|(a, b)| *a += b);
            dkv_b.iter_mut().zip(&bias).for_each(|(a, b)| *a += b);
        }
        let f32s = |v: &[f64]| v.iter().map(|&a| a as f32).collect::<Vec<f32>>();
        // `[W_k | W_v]`'s rows hold a row of each: split them back.
        let (mut dk_w, mut dv_w) = (Vec::with_capacity(c * c), Vec::with_capacity(c * c));
        for row in dkv_w.chunks_exact(2 * c) {
            dk_w.extend_from_slice(&row[..c]);
            dv_w.extend_from_slice(&row[c..]);
        }
        AttentionGrads {
            dx,
            dsource,
            q: (dq_w, f32s(&dq_b)),
            k: (dk_w, f32s(&dkv_b[..c])),
            v: (dv_w, f32s(&dkv_b[c..])),
        }
    }

    // One block of query rows back: `rows, dout, dx: [m, C]` → the block's `[dPH | dW_q]` and
    // `db_q` (f64).
    with_simd_paths!(
        queries_back, queries_back_avx2, queries_back_avx512,
        (rows: &[f32], dout: &[f32], per_head: &[f32], dx: &mut [f32]) -> (Vec<f32>, Vec<f64>),
        queries_back_body
    );

    #[inline(always)]
    fn queries_back_body(&self, rows: &[f32], dout: &[f32], per_head: &[f32], dx: &mut [f32]) -> (Vec<f32>, Vec<f64>) {
        let (c, heads) = (self.c, self.heads);
        let (d, n) = (c / heads, c + heads);
        let m = rows.len() / c;
        // The forward again: φ(q) and [num | den].
        let (q, mut both) = self.queries_mapped(rows, per_head);
        // out = num·z with z = 1/(den + 1e-6): dnum = dout·z, dden = −z²·(dout·num) per head.
        for (row, g) in both.chunks_exact_mut(n).zip(dout.chunks_exact(c)) {
            let (num, den) = row.split_at_mut(c);
            for ((nh, gh), z) in num.chunks_exact_mut(d).zip(g.chunks_exact(d)).zip(den.iter_mut()) {
                let inv = 1.0 / (*z + 1e-6);
                let dot: f32 = nh.iter().zip(gh).map(|(a, b)| a * b).sum();
                nh.iter_mut().zip(gh).for_each(|(a, g)| *a = g * inv);
                *z = -inv * inv * dot;
            }
        }
        let mut w = vec![0.0f32; n * c + c * c];
        let (d_ph, d_wq) = w.split_at_mut(n * c);
        matmul_t(d_ph, &q, true, &both, false, c, m, n, false);
        // dφ(q) = d[num | den]·PHᵀ, then through φ.
        let mut dq = vec![0.0; m * c];
        matmul_t(&mut dq, &both, false, per_head, true, m, n, c, false);
        dq.iter_mut().zip(&q).for_each(|(g, y)| *g *= feature_map_slope(*y));
        matmul_t(d_wq, rows, true, &dq, false, c, m, c, false);
        matmul_t(dx, &dq, false, &self.q, true, m, c, c, false);
        let mut db = vec![0.0f64; c];
        column_sums(&mut db, &dq, c);
        (w, db)
    }

    // One block of source rows back: `rows, dsource: [m, C]`, `d_kv: [C, C]`, `d_ks: [C]` →
    // the block's `dW_kv` (`[C, 2C]`) and `db_kv` (f64).
    with_simd_paths!(
        keys_back, keys_back_avx2, keys_back_avx512,
        (rows: &[f32], d_kv: &[f32], d_ks: &[f32], dsource: &mut [f32]) -> (Vec<f32>, Vec<f64>),
        keys_back_body
    );

    #[inline(always)]
    fn keys_back_body(&self, rows: &[f32], d_kv: &[f32], d_ks: &[f32], dsource: &mut [f32]) -> (Vec<f32>, Vec<f64>) {
        let c = self.c;
        let m = rows.len() / c;
        // The forward again: [φ(k) | v].
        let kv = self.keys_values(rows);
        // dφ(K) = V·dKVᵀ (+ dΣφ(k) on every row), dV = φ(K)·dKV.
        let (mut dk, mut dv) = (vec![0.0; m * c], vec![0.0; m * c]);
        let d_kv_t = View { data: d_kv, rs: 1, cs: c };
        matmul_views(&mut dk, View::rows(&kv[c..], 2 * c), d_kv_t, m, c, c, false);
        matmul_views(&mut dv, View::rows(&kv, 2 * c), View::rows(d_kv, c), m, c, c, false);
        let mut d_both = vec![0.0; m * 2 * c];
        for (((row, dkr), dvr), kvr) in
            d_both.chunks_exact_mut(2 * c).zip(dk.chunks_exact(c)).zip(dv.chunks_exact(c)).zip(kv.chunks_exact(2 * c))
        {
            for (((o, g), s), y) in row[..c].iter_mut().zip(dkr).zip(d_ks).zip(&kvr[..c]) {
                *o = (g + s) * feature_map_slope(*y);
            }
            row[c..].copy_from_slice(dvr);
        }
        let mut dw = vec![0.0f32; 2 * c * c];
        matmul_t(&mut dw, rows, true, &d_both, false, c, m, 2 * c, false);
        matmul_t(dsource, &d_both, false, &self.kv, true, m, 2 * c, c, false);
        let mut db = vec![0.0f64; 2 * c];
        column_sums(&mut db, &d_both, 2 * c);
        (dw, db)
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

    /// `Σ out·dout` of the attention in f64, from `[x, source, W_q, b_q, W_k, b_k, W_v, b_v]`
    /// (the per-head sums taken first, as the kernel does: linear in `L + S`).
    fn loss(p: &[Vec<f64>], dout: &[f64], (n, l, s, c, heads): (usize, usize, usize, usize, usize)) -> f64 {
        let d = c / heads;
        let phi = |v: f64| if v > 0.0 { v + 1.0 } else { v.exp() };
        let project = |r: &[f64], w: &[f64], b: &[f64]| -> Vec<f64> {
            (0..c).map(|o| b[o] + (0..c).map(|i| r[i] * w[i * c + o]).sum::<f64>()).collect()
        };
        let mut total = 0.0;
        for b in 0..n {
            let (mut kv, mut ks) = (vec![0.0; c * d], vec![0.0; c]);
            for si in 0..s {
                let r = &p[1][(b * s + si) * c..(b * s + si + 1) * c];
                let (k, v) = (project(r, &p[4], &p[5]), project(r, &p[6], &p[7]));
                for i in 0..c {
                    ks[i] += phi(k[i]);
                    for e in 0..d {
                        kv[i * d + e] += phi(k[i]) * v[i / d * d + e];
                    }
                }
            }
            for li in 0..l {
                let row = (b * l + li) * c;
                let q: Vec<f64> = project(&p[0][row..row + c], &p[2], &p[3]).into_iter().map(phi).collect();
                for h in 0..heads {
                    let den: f64 = (h * d..(h + 1) * d).map(|i| q[i] * ks[i]).sum::<f64>() + 1e-6;
                    for e in 0..d {
                        let num: f64 = (h * d..(h + 1) * d).map(|i| q[i] * kv[i * d + e]).sum();
                        total += num / den * dout[row + h * d + e];
                    }
                }
            }
        }
        total
    }

    /// Every gradient equals central differences of the attention in f64, on every vector
    /// path, for self- and cross-attention with several blocks of queries and of keys; the
    /// threads do not change a bit.
    #[test]
    fn gradients_equal_the_attentions_differences() {
        for (i, shape) in [(2, 37, 37, 8, 2), (1, 600, 530, 4, 2)].into_iter().enumerate() {
            let (n, l, s, c, heads) = shape;
            let seed = 17 * i as u64 + 5;
            let sizes = [n * l * c, n * s * c, c * c, c, c * c, c, c * c, c];
            let p: Vec<Vec<f32>> = sizes.iter().zip(0..).map(|(&m, j)| values(m, seed + j)).collect();
            let dout = values(n * l * c, seed + 20);
            let dense = |k: usize| Dense { weight: &p[k], bias: Some(&p[k + 1]) };
            let w = LinearAttention::new(dense(2), dense(4), dense(6), c, heads);
            let p64: Vec<Vec<f64>> = p.iter().map(|v| v.iter().map(|&a| a as f64).collect()).collect();
            let g64: Vec<f64> = dout.iter().map(|&a| a as f64).collect();
            let want = crate::testing::central_differences(&p64, |q| loss(q, &g64, shape));
            at_every_simd_level(|level| {
                let g = w.backward(&p[0], &p[1], n, l, s, &dout);
                let got = [&g.dx, &g.dsource, &g.q.0, &g.q.1, &g.k.0, &g.k.1, &g.v.0, &g.v.1];
                for (k, (got, want)) in got.into_iter().zip(&want).enumerate() {
                    crate::testing::assert_close_scaled(got, want, &format!("gradient {k}, L {l}, S {s}, {level:?}"));
                }
            });
            let run = || {
                let g = w.backward(&p[0], &p[1], n, l, s, &dout);
                [g.dx, g.dsource, g.q.0, g.k.0, g.v.1]
            };
            let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap().install(run);
            let three = rayon::ThreadPoolBuilder::new().num_threads(3).build().unwrap().install(run);
            assert!(one == three, "one thread and three differ");
        }
    }
}
