//! Linear scans of a small cloud, eight points at a time: the cloud's coordinates as three
//! arrays, each query's squared distances computed for a block of points at once. Where a
//! cloud holds a few thousand points (PMP-Net's set abstractions, feature propagations and
//! Chamfer loss at the benchmark's size) these beat the tree and the tiled queries, whose
//! per-query set-up is larger than the scan. Distances are [`crate::cloud::sq_dist`]'s
//! expression and ties go to the lowest index, so every scan gives the brute-force
//! reference's rows to the bit, at every [`crate::SimdLevel`] (on AVX2 the distance blocks and
//! the FPS round are written in intrinsics of the same arithmetic; docs/performance.md,
//! "PMP-Net's neighbour searches as scans of eight points"). On AVX-512 the K nearest, the
//! nearest and the Chamfer loss's scan take sixteen points at a time ([`avx512`];
//! docs/performance.md, "The small clouds' scans in AVX-512").

use crate::scan::{pack, unpack};
use crate::simd::{SimdLevel, simd_level};

#[cfg(target_arch = "x86_64")]
mod avx512;

/// Clouds up to this size are scanned rather than searched.
pub(crate) const SCAN_MAX_POINTS: usize = 4096;

/// Points per block.
const LANES: usize = 8;

/// The arrays are padded to a multiple of this: whole blocks of eight, and whole AVX-512
/// registers of sixteen.
const PADDING: usize = 16;

/// A cloud as three coordinate arrays, padded to whole blocks (of [`PADDING`]) with points at
/// infinity (never inside a ball, never nearest: their distance is `+∞`).
pub(crate) struct Lanes {
    xyz: [Vec<f32>; 3],
    len: usize,
}

/// A method `$avx2` that runs `$portable::<true>` compiled for AVX2 where the CPU has it (and
/// [`simd_level`] allows), else `$portable::<false>`: the same values either way.
macro_rules! with_avx2 {
    ($avx2:ident, $portable:ident, ($($arg:ident: $ty:ty),*) -> $ret:ty) => {
        pub(crate) fn $avx2(&self, $($arg: $ty),*) -> $ret {
            #[cfg(target_arch = "x86_64")]
            if simd_level() >= SimdLevel::Avx2 {
                #[target_feature(enable = "avx2")]
                unsafe fn avx2(l: &Lanes, $($arg: $ty),*) -> $ret {
                    l.$portable::<true>($($arg),*)
                }
                // SAFETY: the CPU has AVX2 (`simd_level` never exceeds the detected level).
                return unsafe { avx2(self, $($arg),*) };
            }
            self.$portable::<false>($($arg),*)
        }
    };
}

impl Lanes {
    pub(crate) fn new(points: &[[f32; 3]]) -> Self {
        let n = points.len().next_multiple_of(PADDING);
        let mut xyz = [vec![f32::INFINITY; n], vec![f32::INFINITY; n], vec![f32::INFINITY; n]];
        for (i, p) in points.iter().enumerate() {
            (0..3).for_each(|c| xyz[c][i] = p[c]);
        }
        Self { xyz, len: points.len() }
    }

    /// Slots of the padded arrays (a multiple of 16, at least the cloud's size).
    pub(crate) fn padded_len(&self) -> usize {
        self.xyz[0].len()
    }

    /// Blocks of eight points.
    #[inline(always)]
    fn blocks(&self) -> usize {
        self.xyz[0].len() / LANES
    }

    /// The squared distances from `q` of block `c`'s points.
    #[inline(always)]
    fn distances(&self, q: &[f32; 3], c: usize) -> [f32; LANES] {
        let block = |v: &[f32]| -> [f32; LANES] { v[c * LANES..(c + 1) * LANES].try_into().expect("a whole block") };
        let (x, y, z) = (block(&self.xyz[0]), block(&self.xyz[1]), block(&self.xyz[2]));
        let mut d = [0.0f32; LANES];
        for l in 0..LANES {
            let (dx, dy, dz) = (q[0] - x[l], q[1] - y[l], q[2] - z[l]);
            d[l] = dx * dx + dy * dy + dz * dz;
        }
        d
    }

    /// Block `c`'s squared distances from `q` and the mask of those below `bound` (bit `l` for
    /// lane `l`); with `AVX2` in explicit instructions (the same arithmetic, `sq_dist`'s order,
    /// no fused multiply-adds), for callers compiled for AVX2.
    #[inline(always)]
    fn block<const AVX2: bool>(&self, q: &[f32; 3], c: usize, bound: f32) -> (u32, [f32; LANES]) {
        #[cfg(target_arch = "x86_64")]
        if AVX2 {
            // SAFETY: `AVX2` is set only inside functions compiled for AVX2, which run only where
            // the CPU has it.
            return unsafe { self.block_avx2(q, c, bound) };
        }
        let d = self.distances(q, c);
        (below(&d, bound), d)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    #[inline]
    unsafe fn block_avx2(&self, q: &[f32; 3], c: usize, bound: f32) -> (u32, [f32; LANES]) {
        use std::arch::x86_64::*;
        let o = c * LANES;
        let [xs, ys, zs] = &self.xyz;
        assert!(o + LANES <= xs.len() && xs.len() == ys.len() && xs.len() == zs.len());
        let mut out = [0.0f32; LANES];
        let q = [_mm256_set1_ps(q[0]), _mm256_set1_ps(q[1]), _mm256_set1_ps(q[2])];
        // SAFETY: the block lies inside every array (asserted above); an unaligned store.
        let mask = unsafe {
            let d = self.distances_avx2(&q, o);
            _mm256_storeu_ps(out.as_mut_ptr(), d);
            _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_LT_OQ>(d, _mm256_set1_ps(bound))) as u32
        };
        (mask, out)
    }

    /// The squared distances of the eight points from slot `o` to the query broadcast in `q`:
    /// `((dx·dx + dy·dy) + dz·dz)`, `sq_dist`'s order, without fused multiply-adds.
    ///
    /// # Safety
    /// `o + 8` must not exceed the arrays' length.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    #[inline]
    unsafe fn distances_avx2(&self, q: &[std::arch::x86_64::__m256; 3], o: usize) -> std::arch::x86_64::__m256 {
        use std::arch::x86_64::*;
        let [xs, ys, zs] = &self.xyz;
        // SAFETY: the caller keeps the block inside the arrays; unaligned loads.
        unsafe {
            let dx = _mm256_sub_ps(q[0], _mm256_loadu_ps(xs.as_ptr().add(o)));
            let dy = _mm256_sub_ps(q[1], _mm256_loadu_ps(ys.as_ptr().add(o)));
            let dz = _mm256_sub_ps(q[2], _mm256_loadu_ps(zs.as_ptr().add(o)));
            _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(dx, dx), _mm256_mul_ps(dy, dy)), _mm256_mul_ps(dz, dz))
        }
    }

    with_avx2!(first_in_ball, first_in_ball_with, (q: &[f32; 3], r2: f32, k: usize, hits: &mut Vec<u64>) -> ());

    /// The first `k` indices in increasing order with squared distance `< r2`, into `hits`
    /// (cleared first).
    #[inline(always)]
    fn first_in_ball_with<const AVX2: bool>(&self, q: &[f32; 3], r2: f32, k: usize, hits: &mut Vec<u64>) {
        hits.clear();
        for c in 0..self.blocks() {
            let mut mask = self.block::<AVX2>(q, c, r2).0;
            while mask != 0 {
                hits.push((c * LANES + mask.trailing_zeros() as usize) as u64);
                if hits.len() == k {
                    return;
                }
                mask &= mask - 1;
            }
        }
    }

    /// The `min(k, n)` nearest as packed (distance, index) keys sorted by (distance, index),
    /// into `found` (cleared first). For small `k`: each candidate is inserted into the sorted
    /// list ([`insert_nearest`]); on AVX-512 sixteen points at a time.
    pub(crate) fn k_nearest(&self, q: &[f32; 3], k: usize, found: &mut Vec<u64>) {
        #[cfg(target_arch = "x86_64")]
        if simd_level() >= SimdLevel::Avx512 {
            // SAFETY: the CPU has AVX-512F (`simd_level` never exceeds the detected level).
            return unsafe { self.k_nearest_avx512(q, k, found) };
        }
        self.k_nearest_by_8(q, k, found)
    }

    with_avx2!(k_nearest_by_8, k_nearest_with, (q: &[f32; 3], k: usize, found: &mut Vec<u64>) -> ());

    /// [`Self::k_nearest`], a block of eight points at a time.
    #[inline(always)]
    fn k_nearest_with<const AVX2: bool>(&self, q: &[f32; 3], k: usize, found: &mut Vec<u64>) {
        found.clear();
        let mut bound = f32::INFINITY;
        for c in 0..self.blocks() {
            let (mut mask, d) = self.block::<AVX2>(q, c, bound);
            while mask != 0 {
                let l = mask.trailing_zeros() as usize;
                mask &= mask - 1;
                bound = insert_nearest(found, k, pack((c * LANES + l) as u32, d[l]), bound);
            }
        }
        debug_assert!(found.len() == k.min(self.len));
    }

    /// The nearest point to `q` and its squared distance, the lowest index among equidistant
    /// points: each lane keeps its first minimum (a strict `<`), then the lanes' minima are
    /// joined by value and index ([`Self::nearest_both_ways`]'s rule, one way). On AVX2 in
    /// explicit instructions: the portable loop, compiled for AVX2, ran a block in about three
    /// times the instructions.
    pub(crate) fn nearest(&self, q: &[f32; 3]) -> (u32, f32) {
        #[cfg(target_arch = "x86_64")]
        if simd_level() >= SimdLevel::Avx512 {
            // SAFETY: the CPU has AVX-512F (`simd_level` never exceeds the detected level).
            return unsafe { self.nearest_avx512(q) };
        }
        #[cfg(target_arch = "x86_64")]
        if simd_level() >= SimdLevel::Avx2 {
            // SAFETY: the CPU has AVX2 (`simd_level` never exceeds the detected level).
            return unsafe { self.nearest_avx2(q) };
        }
        let mut best = [f32::INFINITY; LANES];
        let mut at = [0u32; LANES];
        for c in 0..self.blocks() {
            keep_first_minima(&mut best, &mut at, &self.distances(q, c), c);
        }
        join_minima(&best, &at)
    }

    /// [`Self::nearest`] in AVX2 instructions: `minps(d, best)` is `d < best ? d : best`, the
    /// portable loop's select.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn nearest_avx2(&self, p: &[f32; 3]) -> (u32, f32) {
        use std::arch::x86_64::*;
        let [xs, ys, zs] = &self.xyz;
        assert!(ys.len() == xs.len() && zs.len() == xs.len());
        let q = [_mm256_set1_ps(p[0]), _mm256_set1_ps(p[1]), _mm256_set1_ps(p[2])];
        let mut best = _mm256_set1_ps(f32::INFINITY);
        let mut at = _mm256_setzero_si256();
        for c in 0..self.blocks() {
            // SAFETY: `c · 8 + 8 ≤ len` for every array (asserted above); unaligned loads.
            let d = unsafe { self.distances_avx2(&q, c * LANES) };
            let better = _mm256_castps_si256(_mm256_cmp_ps::<_CMP_LT_OQ>(d, best));
            best = _mm256_min_ps(d, best);
            at = _mm256_blendv_epi8(at, _mm256_set1_epi32(c as i32), better);
        }
        join_minima_avx2(best, at)
    }

    /// One round of farthest-point sampling ([`Self::farthest_round_portable`]); on AVX2 in
    /// explicit instructions, because the compiler turns the portable loop's running-minimum
    /// update into a masked store, which the next round's load of the same slots waits on
    /// (0.92 against 0.15 ms for FPS 1,024 → 512 on the AMD machine it was measured on).
    pub(crate) fn farthest_round(&self, running: &mut [f32], origin: &[f32; 3]) -> (f32, usize) {
        #[cfg(target_arch = "x86_64")]
        if simd_level() >= SimdLevel::Avx2 {
            // SAFETY: the CPU has AVX2 (`simd_level` never exceeds the detected level).
            return unsafe { self.farthest_round_avx2(running, origin) };
        }
        self.farthest_round_portable(running, origin)
    }

    /// [`Self::farthest_round_portable`] in AVX2 instructions: `minps(d, r)` is `d < r ? d : r`,
    /// the same value; the lanes' first maxima are kept and joined as there.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn farthest_round_avx2(&self, running: &mut [f32], origin: &[f32; 3]) -> (f32, usize) {
        use std::arch::x86_64::*;
        let [xs, ys, zs] = &self.xyz;
        assert!(running.len() == xs.len() && ys.len() == xs.len() && zs.len() == xs.len());
        let q = [_mm256_set1_ps(origin[0]), _mm256_set1_ps(origin[1]), _mm256_set1_ps(origin[2])];
        let mut best = _mm256_set1_ps(-1.0);
        let mut at = _mm256_setzero_si256();
        for c in 0..self.blocks() {
            let o = c * LANES;
            // SAFETY: `o + 8 ≤ len` for every array (asserted above); unaligned loads and stores.
            unsafe {
                let d = self.distances_avx2(&q, o);
                let v = _mm256_min_ps(d, _mm256_loadu_ps(running.as_ptr().add(o)));
                _mm256_storeu_ps(running.as_mut_ptr().add(o), v);
                let better = _mm256_cmp_ps::<_CMP_GT_OQ>(v, best);
                best = _mm256_blendv_ps(best, v, better);
                at = _mm256_blendv_epi8(at, _mm256_set1_epi32(c as i32), _mm256_castps_si256(better));
            }
        }
        let (mut b, mut a) = ([0.0f32; LANES], [0u32; LANES]);
        // SAFETY: arrays of eight lanes.
        unsafe {
            _mm256_storeu_ps(b.as_mut_ptr(), best);
            _mm256_storeu_si256(a.as_mut_ptr().cast(), at);
        }
        join_lanes(&b, &a)
    }

    /// One round of farthest-point sampling, portable: `running ← min(running, d)` for every slot (of
    /// [`Self::padded_len`]), returning the largest entry (at least −1) and its lowest slot.
    /// Each lane keeps its first maximum (a strict `>`), and the lanes' maxima are joined by
    /// value, then by slot.
    #[inline(always)]
    fn farthest_round_portable(&self, running: &mut [f32], origin: &[f32; 3]) -> (f32, usize) {
        let mut best = [-1.0f32; LANES];
        let mut at = [0u32; LANES];
        for (c, r) in running.chunks_exact_mut(LANES).enumerate() {
            let d = self.distances(origin, c);
            for l in 0..LANES {
                // `f32::min` for these operands (no NaN: finite points), written as the compare
                // that `minps` is, so no NaN fix-up or masked store is emitted.
                let v = if d[l] < r[l] { d[l] } else { r[l] };
                r[l] = v;
                let better = v > best[l];
                best[l] = if better { v } else { best[l] };
                at[l] = if better { c as u32 } else { at[l] };
            }
        }
        join_lanes(&best, &at)
    }

    /// Each query's nearest point of this cloud, and each point's nearest query, in one scan
    /// that computes every distance once for both directions (the Chamfer loss's
    /// correspondences). `rows` gets one `(index, squared distance)` per query; `cols` (of
    /// [`Self::padded_len`], `(+∞, 0)` to start) keeps each point's nearest so far, queries
    /// numbered from `first`. Ties go to the lowest index both ways: a lane keeps its first
    /// minimum (a strict `<`) and the lanes' minima are joined by value, then by index; a point
    /// keeps its first nearest query, and later calls must number later queries.
    pub(crate) fn nearest_both_ways(
        &self,
        queries: &[[f32; 3]],
        first: u32,
        rows: &mut Vec<(u32, f32)>,
        cols: &mut Columns,
    ) {
        assert!(
            cols.d.len() == self.padded_len() && cols.at.len() == self.padded_len(),
            "lanes: columns of another cloud"
        );
        #[cfg(target_arch = "x86_64")]
        if simd_level() >= SimdLevel::Avx512 {
            // SAFETY: the CPU has AVX-512F (`simd_level` never exceeds the detected level).
            return unsafe { self.nearest_both_ways_avx512(queries, first, rows, cols) };
        }
        #[cfg(target_arch = "x86_64")]
        if simd_level() >= SimdLevel::Avx2 {
            // SAFETY: the CPU has AVX2 (`simd_level` never exceeds the detected level).
            return unsafe { self.nearest_both_ways_avx2(queries, first, rows, cols) };
        }
        self.nearest_both_ways_portable(queries, first, rows, cols)
    }

    /// [`Self::nearest_both_ways`] in AVX2 instructions: `minps(d, r)` is `d < r ? d : r`, the
    /// same value as the portable loop's compare.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn nearest_both_ways_avx2(
        &self,
        queries: &[[f32; 3]],
        first: u32,
        rows: &mut Vec<(u32, f32)>,
        cols: &mut Columns,
    ) {
        use std::arch::x86_64::*;
        let [xs, ys, zs] = &self.xyz;
        assert!(cols.d.len() == xs.len() && cols.at.len() == xs.len() && ys.len() == xs.len() && zs.len() == xs.len());
        for (i, p) in queries.iter().enumerate() {
            let q = [_mm256_set1_ps(p[0]), _mm256_set1_ps(p[1]), _mm256_set1_ps(p[2])];
            let id = _mm256_set1_epi32((first as usize + i) as i32);
            let mut best = _mm256_set1_ps(f32::INFINITY);
            let mut at = _mm256_setzero_si256();
            for c in 0..self.blocks() {
                let o = c * LANES;
                // SAFETY: `o + 8 ≤ len` for every array (asserted above); unaligned loads and
                // stores.
                unsafe {
                    let d = self.distances_avx2(&q, o);
                    let better = _mm256_cmp_ps::<_CMP_LT_OQ>(d, best);
                    best = _mm256_min_ps(d, best);
                    at = _mm256_blendv_epi8(at, _mm256_set1_epi32(c as i32), _mm256_castps_si256(better));
                    let (cd, ca) = (cols.d.as_mut_ptr().add(o), cols.at.as_mut_ptr().add(o).cast::<__m256i>());
                    let r = _mm256_loadu_ps(cd);
                    let closer = _mm256_castps_si256(_mm256_cmp_ps::<_CMP_LT_OQ>(d, r));
                    _mm256_storeu_ps(cd, _mm256_min_ps(d, r));
                    _mm256_storeu_si256(ca, _mm256_blendv_epi8(_mm256_loadu_si256(ca), id, closer));
                }
            }
            rows.push(join_minima_avx2(best, at));
        }
    }

    /// [`Self::nearest_both_ways`], portable.
    #[inline(always)]
    fn nearest_both_ways_portable(
        &self,
        queries: &[[f32; 3]],
        first: u32,
        rows: &mut Vec<(u32, f32)>,
        cols: &mut Columns,
    ) {
        for (i, p) in queries.iter().enumerate() {
            let id = (first as usize + i) as u32;
            let mut best = [f32::INFINITY; LANES];
            let mut at = [0u32; LANES];
            for (c, (cd, ca)) in cols.d.chunks_exact_mut(LANES).zip(cols.at.chunks_exact_mut(LANES)).enumerate() {
                let d = self.distances(p, c);
                keep_first_minima(&mut best, &mut at, &d, c);
                for l in 0..LANES {
                    let closer = d[l] < cd[l];
                    cd[l] = if closer { d[l] } else { cd[l] };
                    ca[l] = if closer { id } else { ca[l] };
                }
            }
            rows.push(join_minima(&best, &at));
        }
    }
}

/// Each point's nearest query so far, for [`Lanes::nearest_both_ways`]: squared distances `d`
/// and query indices `at`, one slot per padded point.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Columns {
    pub(crate) d: Vec<f32>,
    pub(crate) at: Vec<u32>,
}

impl Columns {
    /// No query yet: every distance `+∞`, every index 0.
    pub(crate) fn new(lanes: &Lanes) -> Self {
        Self { d: vec![f32::INFINITY; lanes.padded_len()], at: vec![0; lanes.padded_len()] }
    }

    /// Takes `later`'s nearer queries, slot by slot: `later` must hold later queries, so a tie
    /// keeps this one's (lower) index.
    pub(crate) fn join(&mut self, later: &Columns) {
        for ((d, a), (&ld, &la)) in self.d.iter_mut().zip(self.at.iter_mut()).zip(later.d.iter().zip(&later.at)) {
            if ld < *d {
                (*d, *a) = (ld, la);
            }
        }
    }
}

/// Each lane's running minimum `best` and its block `at` updated with block `c`'s distances
/// `d`: a strict `<`, so a lane keeps its first minimum (the lowest index among equal ones).
#[inline(always)]
fn keep_first_minima(best: &mut [f32; LANES], at: &mut [u32; LANES], d: &[f32; LANES], c: usize) {
    for l in 0..LANES {
        let better = d[l] < best[l];
        best[l] = if better { d[l] } else { best[l] };
        at[l] = if better { c as u32 } else { at[l] };
    }
}

/// [`join_minima`] of the lanes of two AVX2 registers.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
fn join_minima_avx2(best: std::arch::x86_64::__m256, at: std::arch::x86_64::__m256i) -> (u32, f32) {
    use std::arch::x86_64::*;
    let (mut b, mut a) = ([0.0f32; LANES], [0u32; LANES]);
    // SAFETY: arrays of eight lanes; unaligned stores.
    unsafe {
        _mm256_storeu_ps(b.as_mut_ptr(), best);
        _mm256_storeu_si256(a.as_mut_ptr().cast(), at);
    }
    join_minima(&b, &a)
}

/// The smallest of the lanes' minima `best` and its lowest index (`at[l]` the block of `N`
/// points holding lane `l`'s minimum); index 0 when every distance is `+∞`.
fn join_minima<const N: usize>(best: &[f32; N], at: &[u32; N]) -> (u32, f32) {
    let (i, d) =
        (1..N).map(|l| (at[l] as usize * N + l, best[l])).fold((at[0] as usize * N, best[0]), |(bi, bd), (i, d)| {
            if d < bd || (d == bd && i < bi) { (i, d) } else { (bi, bd) }
        });
    (i as u32, d)
}

/// The largest of the lanes' maxima `best` (at least −1) and its lowest slot (`at[l]` the
/// block of lane `l`'s maximum).
fn join_lanes(best: &[f32; LANES], at: &[u32; LANES]) -> (f32, usize) {
    (0..LANES)
        .map(|l| (best[l], at[l] as usize * LANES + l))
        .fold((-1.0, 0), |(bv, bi), (v, i)| if v > bv || (v == bv && i < bi) { (v, i) } else { (bv, bi) })
}

/// `key` (packed by [`pack`]) into `found`, the nearest so far sorted by key and at most `k`
/// long, if it is among the `k` smallest: returns the distance a later candidate must be
/// below, the `k`-th's once there are `k` (else `bound` as given). A later point at the `k`-th's
/// distance has a higher index and loses the tie.
#[inline(always)]
fn insert_nearest(found: &mut Vec<u64>, k: usize, key: u64, bound: f32) -> f32 {
    if found.len() == k {
        if key >= found[k - 1] {
            return bound;
        }
        found.pop();
    }
    let at = found.partition_point(|&f| f < key);
    found.insert(at, key);
    if found.len() == k { unpack(found[k - 1]).1 } else { bound }
}

/// Bit `l` set where `d[l] < bound`.
#[inline(always)]
fn below(d: &[f32; LANES], bound: f32) -> u32 {
    let mut mask = 0u32;
    for (l, &v) in d.iter().enumerate() {
        mask |= ((v < bound) as u32) << l;
    }
    mask
}
