//! GCMF's chunk: ACA's gated aggregation (Eqs. (5)–(7)) and the cross-attention's
//! linear-attention kernel, a block of pixels at a time, in one pass over each pixel's K
//! neighbours, forward ([`Chunk::message`], or [`Chunk::forward`] keeping the activations) and
//! backward ([`Chunk::grads`], from those activations) (docs/design.md, "Fusion cost";
//! docs/performance.md, "Attention on the host" and "The chunk's activations kept for its
//! gradients, and the fused rows against PyTorch").
//!
//! The per-pixel and per-point terms (the first layer of the position encoding split by its
//! inputs, the gate's hidden layer folded, the query's projection) come in precomputed; what
//! runs here is the `[len, K, C]` part: a block of 32 pixels (512 rows) is gathered, encoded,
//! gated and attended while its rows are in the cache, the `C`-wide products are `gemm` calls
//! on the block, and the rest is loops in vector lanes (the rows gathered from the per-point
//! terms and the attention's per-head parts through [`crate::tile`]). [`Chunk::grads`]
//! takes the message's gradient back to those terms (the chain rule written out); `model`
//! hands them on to the layers.

use std::ops::Range;

use crate::math::{dot, feature_map_slope, matmul, matmul_t, phi, sigmoid};
use crate::simd::{width, with_simd_paths};
use crate::tile;

/// Pixels per pass: with K = 16 and C = 32 each of the block's buffers is 64 KB.
const BLOCK: usize = 32;

/// `$self.$method::<C, DH>(args)` for the chunk's [`Chunk::shape`]: its body compiled apart, or
/// the general one (`<0, 0>`).
macro_rules! at_shape {
    ($self:ident.$method:ident($($arg:expr),*)) => {
        match $self.shape() {
            (16, 4) => $self.$method::<16, 4>($($arg),*),
            (32, 8) => $self.$method::<32, 8>($($arg),*),
            _ => $self.$method::<0, 0>($($arg),*),
        }
    };
}

/// ACA's gate terms on the host (row-major, the layouts of `model`'s chunk terms; the bias zero
/// where the layer has none). Its gradients have the same layout.
pub struct Gate {
    pub per_pixel: Vec<f32>,
    pub pe_point: Vec<f32>,
    pub dist: Vec<f32>,
    pub xp: Vec<f32>,
    pub points: Vec<f32>,
    pub folded: Vec<f32>,
    pub gate_point: Vec<f32>,
    pub gate2_w: Vec<f32>,
    pub gate2_b: Vec<f32>,
}

impl Gate {
    fn zeros_like(&self) -> Gate {
        let z = |v: &Vec<f32>| vec![0.0; v.len()];
        Gate {
            per_pixel: z(&self.per_pixel),
            pe_point: z(&self.pe_point),
            dist: z(&self.dist),
            xp: z(&self.xp),
            points: z(&self.points),
            folded: z(&self.folded),
            gate_point: z(&self.gate_point),
            gate2_w: z(&self.gate2_w),
            gate2_b: z(&self.gate2_b),
        }
    }
}

/// One chunk's inputs on the host, row-major: `features: [P, C]` (the projected point
/// features `F`), `query: [len, C]` (`x·W_q` + bias, before the feature map), `kv_w: [C, 2C]`
/// (`[W_k | W_v]`), `kv_b: [2C]`; with ACA's gate, its terms ([`Gate`]).
pub struct Chunk<'a> {
    /// `[len·K]` rows of `features` (and `points`), checked in range.
    pub idx: &'a [usize],
    pub k: usize,
    pub c: usize,
    pub heads: usize,
    pub features: Vec<f32>,
    pub gate: Option<Gate>,
    pub query: Vec<f32>,
    pub kv_w: Vec<f32>,
    pub kv_b: Vec<f32>,
}

/// The gradients of a chunk's message with respect to its host inputs (the same layouts).
pub struct Grads {
    pub features: Vec<f32>,
    pub gate: Option<Gate>,
    pub query: Vec<f32>,
    pub kv_w: Vec<f32>,
    pub kv_b: Vec<f32>,
}

/// A block's activations: what the forward computes and the backward reads again.
struct Block {
    /// `[rows, C]`: `ρ = relu(pe1(PI_k))`.
    rho: Vec<f32>,
    /// `[rows, C]`: the gate's hidden layer, after its relu.
    hidden: Vec<f32>,
    /// `[rows, C]`: the gate `w_k = σ(·)`.
    gate: Vec<f32>,
    /// `[rows, 2C]`: `φ(k)` and `v`.
    kv: Vec<f32>,
    /// `[rows]`: `‖X_p − X_pk‖`.
    dist: Vec<f32>,
}

impl Block {
    /// Buffers for `rows` rows; without ACA's gate, the gate's buffers stay empty.
    fn new(rows: usize, c: usize, gated: bool) -> Self {
        let g = |n| if gated { vec![0.0; n] } else { Vec::new() };
        Block { rho: g(rows * c), hidden: g(rows * c), gate: g(rows * c), kv: vec![0.0; rows * 2 * c], dist: g(rows) }
    }
}

/// A block's gathered rows and the attention's input, which the backward pass gathers and
/// multiplies again rather than keep (a copy and a product per value), and its gradient.
struct Staging {
    /// `[rows, C]`: `F_pk`.
    feats: Vec<f32>,
    /// `[rows, C]`: the attention's input, `A_p = w_k ⊙ F_pk` (`F_pk` ungated).
    input: Vec<f32>,
    /// `[rows, C]`: `∂/∂A_p` (backward only; empty in the forward).
    d_input: Vec<f32>,
}

impl Staging {
    fn new(rows: usize, c: usize, backward: bool) -> Self {
        let z = |n| vec![0.0; n];
        Staging { feats: z(rows * c), input: z(rows * c), d_input: if backward { z(rows * c) } else { Vec::new() } }
    }
}

/// A chunk's activations, block by block, as [`Chunk::forward`] leaves them for
/// [`Chunk::grads`]: `(5·C + 1)·K` values a pixel (with C = 32 and K = 16, 10 KiB), for one
/// chunk at a time (the recomputed step's backward pass computes them again chunk by chunk).
pub struct Activations {
    blocks: Vec<Block>,
}

impl Activations {
    /// The bytes [`Chunk::forward`] keeps for `pixels` pixels of `k` neighbours at width `c`:
    /// `(5·C + 1)·K` values a pixel with ACA's gate (ρ, the hidden layer, the gate, keys and
    /// values, the distance), `2·C·K` without (keys and values).
    pub fn bytes(pixels: usize, k: usize, c: usize, gated: bool) -> usize {
        let per_row = if gated { 5 * c + 1 } else { 2 * c };
        pixels * k * per_row * std::mem::size_of::<f32>()
    }
}

impl Chunk<'_> {
    fn len(&self) -> usize {
        self.query.len() / self.c
    }

    /// → `[len, C]`.
    pub fn message(&self) -> Vec<f32> {
        let c = self.c;
        let mut out = vec![0.0; self.len() * c];
        let rows = BLOCK.min(self.len()) * self.k;
        let (mut block, mut st) = (Block::new(rows, c, self.gate.is_some()), Staging::new(rows, c, false));
        for (n, part) in out.chunks_mut(BLOCK * c).enumerate() {
            let start = n * BLOCK;
            self.block_message(start..start + part.len() / c, &mut block, &mut st, part);
        }
        out
    }

    /// The message, `[len, C]`, as [`Chunk::message`] gives it, and the activations that
    /// [`Chunk::grads`] takes back.
    pub fn forward(&self) -> (Vec<f32>, Activations) {
        let c = self.c;
        let mut out = vec![0.0; self.len() * c];
        let mut st = Staging::new(BLOCK.min(self.len()) * self.k, c, false);
        let blocks = out
            .chunks_mut(BLOCK * c)
            .enumerate()
            .map(|(n, part)| {
                let px = n * BLOCK..n * BLOCK + part.len() / c;
                let mut block = Block::new(px.len() * self.k, c, self.gate.is_some());
                self.block_message(px, &mut block, &mut st, part);
                block
            })
            .collect();
        (out, Activations { blocks })
    }

    /// The gradients of the message against `d_message: [len, C]`, from the activations of
    /// [`Chunk::forward`] on the same inputs.
    pub fn grads(&self, activations: &Activations, d_message: &[f32]) -> Grads {
        let c = self.c;
        assert_eq!(activations.blocks.len(), d_message.len().div_ceil(BLOCK * c), "activations of another chunk");
        let mut g = Grads {
            features: vec![0.0; self.features.len()],
            gate: self.gate.as_ref().map(Gate::zeros_like),
            query: vec![0.0; self.query.len()],
            kv_w: vec![0.0; self.kv_w.len()],
            kv_b: vec![0.0; self.kv_b.len()],
        };
        let rows = BLOCK.min(self.len()) * self.k;
        let (mut d, mut st) = (Block::new(rows, c, self.gate.is_some()), Staging::new(rows, c, true));
        for (n, (part, block)) in d_message.chunks(BLOCK * c).zip(&activations.blocks).enumerate() {
            let start = n * BLOCK;
            self.block_grads(start..start + part.len() / c, block, &mut d, &mut st, part, &mut g);
        }
        g
    }

    /// The widths compiled apart, `(C, C / heads)`, or `(0, 0)`: the one body for any width.
    /// With the width and the head's width constants, a row's loops (16 or 32 values, a head's 4
    /// or 8) are unrolled into whole vectors; at a width known only at run time they ran mostly in
    /// the loops' scalar remainders (docs/performance.md, "The chunk's rows in vector lanes").
    /// The arithmetic is the same in the same order, so every width gives the same bits as the
    /// general body (tested).
    fn shape(&self) -> (usize, usize) {
        #[cfg(test)]
        if crate::simd::general_body() {
            return (0, 0);
        }
        match (self.c, self.c / self.heads) {
            shape @ ((16, 4) | (32, 8)) => shape,
            _ => (0, 0),
        }
    }

    /// `(C, C / heads)` of a body compiled for `<C, DH>` (0: read from the chunk).
    #[inline(always)]
    fn widths<const C: usize, const DH: usize>(&self) -> (usize, usize) {
        let c = width::<C>(self.c);
        (c, width::<DH>(c / self.heads))
    }

    fn block_message(&self, px: Range<usize>, b: &mut Block, st: &mut Staging, out: &mut [f32]) {
        at_shape!(self.block_message_at(px, b, st, out))
    }

    fn block_grads(&self, px: Range<usize>, b: &Block, d: &mut Block, st: &mut Staging, dm: &[f32], g: &mut Grads) {
        at_shape!(self.block_grads_at(px, b, d, st, dm, g))
    }

    with_simd_paths!(
        block_message_at<C, DH>,
        block_message_avx2,
        block_message_avx512,
        (px: Range<usize>, b: &mut Block, st: &mut Staging, out: &mut [f32]) -> (),
        block_message_body
    );
    with_simd_paths!(
        block_grads_at<C, DH>,
        block_grads_avx2,
        block_grads_avx512,
        (px: Range<usize>, b: &Block, d: &mut Block, st: &mut Staging, d_message: &[f32], g: &mut Grads) -> (),
        block_grads_body
    );

    #[inline(always)]
    fn block_message_body<const C: usize, const DH: usize>(
        &self,
        px: Range<usize>,
        b: &mut Block,
        st: &mut Staging,
        out: &mut [f32],
    ) {
        self.block_forward::<C>(&px, b, st);
        let ((c, dh), k) = (self.widths::<C, DH>(), self.k);
        let heads = c / dh;
        let mut q = vec![0.0; c];
        let (mut den, mut a) = (vec![0.0f32; heads], vec![0.0f32; heads]);
        for (p, o) in out.chunks_exact_mut(c).enumerate() {
            self.query_features(px.start + p, &mut q[..c]);
            o.fill(0.0);
            den.fill(0.0);
            for row in b.kv[p * k * 2 * c..(p + 1) * k * 2 * c].chunks_exact(2 * c) {
                let (key, value) = row.split_at(c);
                attend_row(&q[..c], key, value, dh, &mut a[..heads], &mut den, o);
            }
            for (h, &z) in den.iter().enumerate() {
                for o in &mut o[h * dh..(h + 1) * dh] {
                    *o /= z + 1e-6;
                }
            }
        }
    }

    /// `φ(q)` of pixel `i`.
    #[inline(always)]
    fn query_features(&self, i: usize, q: &mut [f32]) {
        let c = q.len();
        q.copy_from_slice(&self.query[i * c..(i + 1) * c]);
        phi(q);
    }

    /// The block's activations up to keys and values (`st` its gathered rows and the
    /// attention's input).
    #[inline(always)]
    fn block_forward<const C: usize>(&self, px: &Range<usize>, b: &mut Block, st: &mut Staging) {
        let (k, c) = (self.k, width::<C>(self.c));
        let rows = px.len() * k;
        let idx = &self.idx[px.start * k..px.end * k];
        if let Some(g) = &self.gate {
            for (r, (row, &j)) in b.rho[..rows * c].chunks_exact_mut(c).zip(idx).enumerate() {
                let i = px.start + r / k;
                let (p, q) = (&g.xp[i * 3..i * 3 + 3], &g.points[j * 3..j * 3 + 3]);
                let d2 = (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2);
                let dist = (d2 + 1e-12).sqrt(); // as in `position_encoding`
                b.dist[r] = dist;
                let (pix, pt) = (&g.per_pixel[i * c..(i + 1) * c], &g.pe_point[j * c..(j + 1) * c]);
                for (((o, &a), &e), &w) in row.iter_mut().zip(pix).zip(pt).zip(&g.dist) {
                    *o = (a + e + dist * w).max(0.0); // relu(pe1(PI_k))
                }
            }
            matmul(&mut b.hidden[..rows * c], &b.rho[..rows * c], &g.folded, rows, c, c);
            for (row, &j) in b.hidden[..rows * c].chunks_exact_mut(c).zip(idx) {
                add_relu(row, &g.gate_point[j * c..(j + 1) * c]); // relu(gate1([F_pk, MLP(PI_k)]))
            }
            matmul(&mut b.gate[..rows * c], &b.hidden[..rows * c], &g.gate2_w, rows, c, c);
            for w in b.gate[..rows * c].chunks_exact_mut(c) {
                w.iter_mut().zip(&g.gate2_b).for_each(|(l, &bias)| *l += bias);
                sigmoid(w);
            }
        }
        self.stage::<C>(idx, &b.gate, st);
        matmul(&mut b.kv[..rows * 2 * c], &st.input[..rows * c], &self.kv_w, rows, c, 2 * c);
        for row in b.kv[..rows * 2 * c].chunks_exact_mut(2 * c) {
            row.iter_mut().zip(&self.kv_b).for_each(|(o, &bias)| *o += bias);
            phi(&mut row[..c]); // φ(k)
        }
    }

    /// The rows `F_pk` of `idx` gathered and the attention's input `A_p = w_k ⊙ F_pk` from the
    /// block's gate (`F_pk` where there is none: `gate` empty), into `st`.
    #[inline(always)]
    fn stage<const C: usize>(&self, idx: &[usize], gate: &[f32], st: &mut Staging) {
        let (c, rows) = (width::<C>(self.c), idx.len());
        for (row, &j) in st.feats[..rows * c].chunks_exact_mut(c).zip(idx) {
            row.copy_from_slice(&self.features[j * c..(j + 1) * c]); // F_pk
        }
        if self.gate.is_none() {
            st.input[..rows * c].copy_from_slice(&st.feats[..rows * c]);
            return;
        }
        for ((x, &w), &f) in st.input[..rows * c].iter_mut().zip(&gate[..rows * c]).zip(&st.feats[..rows * c]) {
            *x = w * f; // w_k ⊙ F_pk
        }
    }

    /// The block's share of the gradients: the chain rule from `d_message: [px.len(), C]` back
    /// through the block's activations `b` (`d` holds the activations' gradients).
    #[inline(always)]
    fn block_grads_body<const C: usize, const DH: usize>(
        &self,
        px: Range<usize>,
        b: &Block,
        d: &mut Block,
        st: &mut Staging,
        d_message: &[f32],
        g: &mut Grads,
    ) {
        let ((c, dh), k) = (self.widths::<C, DH>(), self.k);
        let heads = c / dh;
        let rows = px.len() * k;
        let idx = &self.idx[px.start * k..px.end * k];
        self.stage::<C>(idx, &b.gate, st); // the forward's products, again
        // The attention: m_h = Σ_s a_s v_s / (Σ_s a_s + ε), a_s = φ(q)_h·φ(k_s)_h.
        let (mut q, mut dq) = (vec![0.0; c], vec![0.0; c]);
        let (mut num, mut den, mut d_num) = (vec![0.0; c], vec![0.0f32; heads], vec![0.0; c]);
        let (mut a, mut da) = (vec![0.0f32; k * heads], vec![0.0f32; heads]);
        for (p, dm) in d_message.chunks_exact(c).enumerate() {
            let i = px.start + p;
            self.query_features(i, &mut q[..c]);
            num.fill(0.0);
            den.fill(0.0);
            let kv = &b.kv[p * k * 2 * c..(p + 1) * k * 2 * c];
            for (s, row) in kv.chunks_exact(2 * c).enumerate() {
                let (key, value) = row.split_at(c);
                attend_row(&q[..c], key, value, dh, &mut a[s * heads..(s + 1) * heads], &mut den, &mut num[..c]);
            }
            // d_num = dm / z; d_z = −Σ_d dm·num / z² = −Σ_d d_num·m.
            let mut d_den = vec![0.0f32; heads];
            for h in 0..heads {
                let z = den[h] + 1e-6;
                for e in h * dh..(h + 1) * dh {
                    d_num[e] = dm[e] / z;
                    d_den[h] -= d_num[e] * num[e] / z;
                }
            }
            dq.fill(0.0);
            let d_kv = &mut d.kv[p * k * 2 * c..(p + 1) * k * 2 * c];
            for (s, (row, drow)) in kv.chunks_exact(2 * c).zip(d_kv.chunks_exact_mut(2 * c)).enumerate() {
                let (key, value) = row.split_at(c);
                let (d_key, d_value) = drow.split_at_mut(c);
                let w = &a[s * heads..(s + 1) * heads];
                // ∂a_s per head: d_num·v_s + d_z.
                head_dots(&d_num[..c], value, dh, &mut da[..heads]);
                da.iter_mut().zip(&d_den).for_each(|(da, &dz)| *da += dz);
                head_scaled(d_value, &d_num[..c], w, dh);
                key_grads(d_key, &mut dq[..c], key, &q[..c], &da, dh);
            }
            tile::update2(&mut g.query[i * c..(i + 1) * c], &dq, &q, |g, d, q| g + d * feature_map_slope(q)); // through φ(q)
        }
        // Keys and values: [k | v] = A·[W_k | W_v] + b.
        for drow in d.kv[..rows * 2 * c].chunks_exact(2 * c) {
            add_scaled(&mut g.kv_b[..2 * c], drow, 1.0);
        }
        matmul_t(&mut g.kv_w, &st.input[..rows * c], true, &d.kv[..rows * 2 * c], false, c, rows, 2 * c, true);
        matmul_t(&mut st.d_input[..rows * c], &d.kv[..rows * 2 * c], false, &self.kv_w, true, rows, 2 * c, c, false);
        let Some(gt) = &self.gate else {
            for (drow, &j) in st.d_input[..rows * c].chunks_exact(c).zip(idx) {
                add_scaled(&mut g.features[j * c..(j + 1) * c], drow, 1.0);
            }
            return;
        };
        let gg = g.gate.as_mut().expect("gated terms have gated gradients");
        // A = w ⊙ F, w = σ(z): dF = dA ⊙ w, dz = dA ⊙ F ⊙ w(1 − w) (into d.gate).
        // The element-wise parts over the whole block, then each row into its point's row: a
        // loop that also scattered ran one value at a time (docs/performance.md, "The chunk's
        // rows in vector lanes").
        let (da, w, f) = (&st.d_input[..rows * c], &b.gate[..rows * c], &st.feats[..rows * c]);
        for (((dz, &da), &w), &f) in d.gate[..rows * c].iter_mut().zip(da).zip(w).zip(f) {
            *dz = da * f * w * (1.0 - w);
        }
        for (r, &j) in idx.iter().enumerate() {
            let span = r * c..(r + 1) * c;
            add_product(&mut g.features[j * c..(j + 1) * c], &da[span.clone()], &w[span]);
        }
        for dz in d.gate[..rows * c].chunks_exact(c) {
            add_scaled(&mut gg.gate2_b[..c], dz, 1.0);
        }
        // z = H·W_2 + b_2, H = relu(ρ·W_f + G[j]).
        matmul_t(&mut gg.gate2_w, &b.hidden[..rows * c], true, &d.gate[..rows * c], false, c, rows, c, true);
        matmul_t(&mut d.hidden[..rows * c], &d.gate[..rows * c], false, &gt.gate2_w, true, rows, c, c, false);
        relu_backward(&mut d.hidden[..rows * c], &b.hidden[..rows * c]);
        for (r, &j) in idx.iter().enumerate() {
            add_scaled(&mut gg.gate_point[j * c..(j + 1) * c], &d.hidden[r * c..(r + 1) * c], 1.0);
        }
        matmul_t(&mut gg.folded, &b.rho[..rows * c], true, &d.hidden[..rows * c], false, c, rows, c, true);
        matmul_t(&mut d.rho[..rows * c], &d.hidden[..rows * c], false, &gt.folded, true, rows, c, c, false);
        // ρ = relu(P[i] + Q[j] + ‖X_p − X_pk‖·a_4).
        relu_backward(&mut d.rho[..rows * c], &b.rho[..rows * c]);
        for (r, &j) in idx.iter().enumerate() {
            let i = px.start + r / k;
            let dr = &d.rho[r * c..(r + 1) * c];
            let norm = b.dist[r];
            add_scaled(&mut gg.dist[..c], dr, norm);
            add_scaled(&mut gg.per_pixel[i * c..(i + 1) * c], dr, 1.0);
            add_scaled(&mut gg.pe_point[j * c..(j + 1) * c], dr, 1.0);
            let d_dist = dot(dr, &gt.dist);
            // ‖·‖ = √(Σ rel² + 1e-12): ∂/∂X_p = rel / ‖·‖, ∂/∂X_pk = −rel / ‖·‖.
            let scale = d_dist / norm;
            for e in 0..3 {
                let rel = gt.xp[i * 3 + e] - gt.points[j * 3 + e];
                gg.xp[i * 3 + e] += scale * rel;
                gg.points[j * 3 + e] -= scale * rel;
            }
        }
    }
}

/// `acc = relu(acc + x)`.
#[inline(always)]
fn add_relu(acc: &mut [f32], x: &[f32]) {
    tile::update(acc, x, |a, x| (a + x).max(0.0));
}

/// `out[h] = Σ x_e·y_e` over head `h`'s `dh` values, each head's sum from left to right.
#[inline(always)]
fn head_dots(x: &[f32], y: &[f32], dh: usize, out: &mut [f32]) {
    for ((o, x), y) in out.iter_mut().zip(x.chunks_exact(dh)).zip(y.chunks_exact(dh)) {
        *o = tile::dot_in_order(x, y);
    }
}

/// One source row `s` of the attention: `a_h = φ(q)_h·φ(k_s)_h` per head into `a`, added into
/// `den` (`Σ_s a_s`) and, times the values, into `num` (`Σ_s a_s v_s`). The forward's message
/// and the backward's recomputation of it.
#[inline(always)]
fn attend_row(q: &[f32], key: &[f32], value: &[f32], dh: usize, a: &mut [f32], den: &mut [f32], num: &mut [f32]) {
    head_dots(q, key, dh, a);
    den.iter_mut().zip(a.iter()).for_each(|(z, &a)| *z += a);
    add_head_scaled(num, value, a, dh);
}

/// `acc += s_h·x` on each head `h`'s `dh` values.
#[inline(always)]
fn add_head_scaled(acc: &mut [f32], x: &[f32], s: &[f32], dh: usize) {
    for ((acc, x), &s) in acc.chunks_exact_mut(dh).zip(x.chunks_exact(dh)).zip(s) {
        add_scaled(acc, x, s);
    }
}

/// `out = s_h·x` on each head `h`'s `dh` values.
#[inline(always)]
fn head_scaled(out: &mut [f32], x: &[f32], s: &[f32], dh: usize) {
    for ((out, x), &s) in out.chunks_exact_mut(dh).zip(x.chunks_exact(dh)).zip(s) {
        tile::update(out, x, |_, x| s * x);
    }
}

/// The keys' part of the attention's way back, per head `h` (`da_h = ∂a_s`): `d_key = da_h·q·φ'`
/// (through `φ(k)`, read from `key = φ(k)`) and `dq += da_h·key`.
#[inline(always)]
fn key_grads(d_key: &mut [f32], dq: &mut [f32], key: &[f32], q: &[f32], da: &[f32], dh: usize) {
    let heads = d_key.chunks_exact_mut(dh).zip(dq.chunks_exact_mut(dh));
    for (((d_key, dq), (key, q)), &da) in heads.zip(key.chunks_exact(dh).zip(q.chunks_exact(dh))).zip(da) {
        tile::write2(d_key, q, key, |q, k| da * q * feature_map_slope(k));
        tile::update(dq, key, |d, k| d + da * k);
    }
}

/// `dx = 0` where `y ≤ 0` (the relu `y` came out of), as a select, so that every lane stores.
#[inline(always)]
fn relu_backward(dx: &mut [f32], y: &[f32]) {
    for (x, &y) in dx.iter_mut().zip(y) {
        *x = if y <= 0.0 { 0.0 } else { *x };
    }
}

/// `acc += s·x` (`s` = 1 adds `x` as it is: `x·1` is `x` to the bit).
#[inline(always)]
fn add_scaled(acc: &mut [f32], x: &[f32], s: f32) {
    tile::update(acc, x, |a, x| a + x * s);
}

/// `acc += a ⊙ b`.
#[inline(always)]
fn add_product(acc: &mut [f32], a: &[f32], b: &[f32]) {
    tile::update2(acc, a, b, |o, a, b| o + a * b);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv3x3::tests::values;
    use crate::testing::at_every_simd_level;

    /// A chunk of `len` pixels against `p` points, `k` neighbours each (some repeated), gated or not.
    fn inputs(len: usize, p: usize, k: usize, c: usize, gated: bool, seed: u64) -> (Vec<usize>, Vec<Vec<f32>>) {
        let idx: Vec<usize> = (0..len * k).map(|i| (i * 7 + i / k) % p).collect();
        let v = |n: usize, j: u64| values(n, seed + j);
        let mut parts = vec![v(p * c, 0), v(len * c, 1), v(c * 2 * c, 2), v(2 * c, 3)];
        if gated {
            parts.extend([
                v(len * c, 4),
                v(p * c, 5),
                v(c, 6),
                v(len * 3, 7),
                v(p * 3, 8),
                v(c * c, 9),
                v(p * c, 10),
                v(c * c, 11),
                v(c, 12),
            ]);
        }
        (idx, parts)
    }

    fn chunk<'a>(idx: &'a [usize], parts: &[Vec<f32>], k: usize, c: usize, heads: usize) -> Chunk<'a> {
        Chunk {
            idx,
            k,
            c,
            heads,
            features: parts[0].clone(),
            query: parts[1].clone(),
            kv_w: parts[2].clone(),
            kv_b: parts[3].clone(),
            gate: (parts.len() > 4).then(|| Gate {
                per_pixel: parts[4].clone(),
                pe_point: parts[5].clone(),
                dist: parts[6].clone(),
                xp: parts[7].clone(),
                points: parts[8].clone(),
                folded: parts[9].clone(),
                gate_point: parts[10].clone(),
                gate2_w: parts[11].clone(),
                gate2_b: parts[12].clone(),
            }),
        }
    }

    /// Eqs. (5)–(7) and the attention as written, pixel by pixel, in f64.
    fn reference(ch: &Chunk) -> Vec<f64> {
        let (k, c, heads) = (ch.k, ch.c, ch.heads);
        let d = c / heads;
        let phi = |v: f64| if v > 0.0 { v + 1.0 } else { v.exp() };
        let len = ch.query.len() / c;
        let mut out = vec![0.0; len * c];
        for i in 0..len {
            let q: Vec<f64> = ch.query[i * c..(i + 1) * c].iter().map(|&v| phi(v as f64)).collect();
            let mut kvs = Vec::new();
            for s in 0..k {
                let j = ch.idx[i * k + s];
                let f: Vec<f64> = ch.features[j * c..(j + 1) * c].iter().map(|&v| v as f64).collect();
                let a = match &ch.gate {
                    None => f,
                    Some(g) => {
                        let dist =
                            ((0..3).map(|e| ((g.xp[i * 3 + e] - g.points[j * 3 + e]) as f64).powi(2)).sum::<f64>()
                                + 1e-12)
                                .sqrt();
                        let rho: Vec<f64> = (0..c)
                            .map(|e| {
                                (g.per_pixel[i * c + e] as f64 + g.pe_point[j * c + e] as f64 + dist * g.dist[e] as f64)
                                    .max(0.0)
                            })
                            .collect();
                        let hidden: Vec<f64> = (0..c)
                            .map(|o| {
                                ((0..c).map(|e| rho[e] * g.folded[e * c + o] as f64).sum::<f64>()
                                    + g.gate_point[j * c + o] as f64)
                                    .max(0.0)
                            })
                            .collect();
                        (0..c)
                            .map(|o| {
                                let z = (0..c).map(|e| hidden[e] * g.gate2_w[e * c + o] as f64).sum::<f64>()
                                    + g.gate2_b[o] as f64;
                                f[o] / (1.0 + (-z).exp())
                            })
                            .collect()
                    }
                };
                let kv: Vec<f64> = (0..2 * c)
                    .map(|o| ch.kv_b[o] as f64 + (0..c).map(|e| a[e] * ch.kv_w[e * 2 * c + o] as f64).sum::<f64>())
                    .collect();
                kvs.push(kv);
            }
            for h in 0..heads {
                let (mut num, mut den) = (vec![0.0; d], 1e-6);
                for kv in &kvs {
                    let w: f64 = (0..d).map(|e| q[h * d + e] * phi(kv[h * d + e])).sum();
                    den += w;
                    (0..d).for_each(|e| num[e] += w * kv[c + h * d + e]);
                }
                (0..d).for_each(|e| out[i * c + h * d + e] = num[e] / den);
            }
        }
        out
    }

    /// The message against Eqs. (5)–(7) in f64, with heads of 4 to 20 values (wider than a
    /// tile of [`tile::LANES`] included).
    #[test]
    fn the_message_equals_the_equations_as_written() {
        for (gated, c, heads) in [(true, 12, 3), (false, 16, 4), (true, 8, 1), (true, 40, 2)] {
            let (idx, parts) = inputs(70, 9, 16, c, gated, c as u64);
            let ch = chunk(&idx, &parts, 16, c, heads);
            let want = reference(&ch);
            at_every_simd_level(|level| {
                for (a, b) in ch.message().iter().zip(&want) {
                    assert!((*a as f64 - b).abs() <= 2e-5 * (1.0 + b.abs()), "gated {gated}, {level:?}: {a} vs {b}");
                }
            });
        }
    }

    /// Every vector path gives the same message and gradients to the bit (Rust fuses no multiply
    /// and add on its own, and the sums that run in lanes have their running sums written out),
    /// at widths of 12 (a ragged tail) and 32.
    #[test]
    fn every_vector_path_gives_the_same_bits() {
        for (gated, c, heads) in [(true, 12, 3), (true, 32, 4), (false, 32, 4)] {
            let (len, k) = (45, 16);
            let (idx, parts) = inputs(len, 11, k, c, gated, 17);
            let ch = chunk(&idx, &parts, k, c, heads);
            let d_message = values(len * c, 23);
            let mut runs = Vec::new();
            at_every_simd_level(|level| runs.push((level, all_bits(&ch, &d_message))));
            for (level, bits) in &runs[1..] {
                assert!(bits == &runs[0].1, "gated {gated}, width {c}: {level:?} differs from {:?}", runs[0].0);
            }
        }
    }

    /// The message and every gradient of `ch` against `d_message`, as bits.
    fn all_bits(ch: &Chunk, d_message: &[f32]) -> Vec<u32> {
        let (message, kept) = ch.forward();
        assert!(message == ch.message(), "forward's message is message()'s");
        let g = ch.grads(&kept, d_message);
        let mut all = [message, g.features, g.query, g.kv_w, g.kv_b].concat();
        if let Some(gg) = g.gate {
            let terms = [gg.per_pixel, gg.pe_point, gg.dist, gg.xp, gg.points, gg.folded, gg.gate_point];
            all.extend(terms.concat().into_iter().chain(gg.gate2_w).chain(gg.gate2_b));
        }
        all.iter().map(|v| v.to_bits()).collect()
    }

    /// The bodies compiled for widths 16 and 32 (four heads) give the general body's bits, the
    /// message and every gradient, at every vector level.
    #[test]
    fn the_widths_compiled_apart_give_the_general_bits() {
        for (gated, c, heads) in [(true, 16, 4), (false, 16, 4), (true, 32, 4), (false, 32, 4)] {
            let (len, k) = (45, 16);
            let (idx, parts) = inputs(len, 11, k, c, gated, 29);
            let ch = chunk(&idx, &parts, k, c, heads);
            let d_message = values(len * c, 31);
            at_every_simd_level(|level| {
                assert_eq!(ch.shape(), (c, c / heads), "width {c} has a body of its own");
                let compiled_apart = all_bits(&ch, &d_message);
                let general = crate::simd::with_general_body(|| all_bits(&ch, &d_message));
                assert!(compiled_apart == general, "gated {gated}, width {c}, {level:?}: the bits differ");
            });
        }
    }

    /// What [`Activations::bytes`] counts is what [`Chunk::forward`] keeps, with a last block
    /// shorter than the others.
    #[test]
    fn the_activations_take_the_bytes_counted() {
        for (gated, c) in [(true, 12), (false, 16)] {
            let (len, k) = (70, 16);
            let (idx, parts) = inputs(len, 9, k, c, gated, 5);
            let (_, kept) = chunk(&idx, &parts, k, c, 4).forward();
            let values: usize = kept
                .blocks
                .iter()
                .map(|b| [&b.rho, &b.hidden, &b.gate, &b.kv, &b.dist].iter().map(|v| v.len()).sum::<usize>())
                .sum();
            assert_eq!(values * 4, Activations::bytes(len, k, c, gated), "gated {gated}");
        }
    }

    /// Every gradient against central differences of `Σ message ⊙ r` (in f64 through the
    /// reference), on a chunk small enough to perturb every input.
    #[test]
    fn the_gradients_equal_central_differences() {
        let (len, p, k, c, heads) = (3, 5, 4, 4, 2);
        let (idx, parts) = inputs(len, p, k, c, true, 3);
        let r = values(len * c, 99);
        let loss = |parts: &[Vec<f32>]| -> f64 {
            reference(&chunk(&idx, parts, k, c, heads)).iter().zip(&r).map(|(m, &r)| m * r as f64).sum()
        };
        let ch = chunk(&idx, &parts, k, c, heads);
        let (message, activations) = ch.forward();
        assert_eq!(message, ch.message(), "forward's message is message()'s");
        let g = ch.grads(&activations, &r);
        let gg = g.gate.as_ref().unwrap();
        let got = [
            &g.features,
            &g.query,
            &g.kv_w,
            &g.kv_b,
            &gg.per_pixel,
            &gg.pe_point,
            &gg.dist,
            &gg.xp,
            &gg.points,
            &gg.folded,
            &gg.gate_point,
            &gg.gate2_w,
            &gg.gate2_b,
        ];
        for (t, grad) in got.iter().enumerate() {
            for e in 0..parts[t].len() {
                let step = 1e-3f32;
                let (mut up, mut down) = (parts.clone(), parts.clone());
                up[t][e] += step;
                down[t][e] -= step;
                let want = (loss(&up) - loss(&down)) / (2.0 * step as f64);
                assert!(
                    (grad[e] as f64 - want).abs() <= 2e-3 * (1.0 + want.abs()),
                    "term {t}, entry {e}: {} vs {want}",
                    grad[e]
                );
            }
        }
    }
}
