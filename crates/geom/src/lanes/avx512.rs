//! The small clouds' scans ([`Lanes`]) on `x86_64` CPUs with AVX-512F (found at run time),
//! sixteen points at a time: the K nearest, the nearest, and the Chamfer loss's scan both ways.
//! The arithmetic is the eight-point blocks' (`sq_dist`'s order, no fused multiply-adds) and
//! ties go to the lowest index as there, so the rows are the same to the bit at every level
//! (docs/performance.md, "The small clouds' scans in AVX-512").

use std::arch::x86_64::{
    __m512, __m512i, _CMP_LT_OQ, _mm512_add_ps, _mm512_cmp_ps_mask, _mm512_loadu_epi32, _mm512_loadu_ps,
    _mm512_mask_mov_epi32, _mm512_min_ps, _mm512_mul_ps, _mm512_set1_epi32, _mm512_set1_ps, _mm512_setzero_si512,
    _mm512_storeu_epi32, _mm512_storeu_ps, _mm512_sub_ps,
};

use super::{Columns, Lanes, insert_nearest, join_minima};
use crate::scan::pack;

/// Points per register.
const WIDE: usize = 16;

impl Lanes {
    /// The squared distances of the sixteen points from slot `o` to the query broadcast in `q`:
    /// `((dx·dx + dy·dy) + dz·dz)`, as the eight-point blocks compute them.
    ///
    /// # Safety
    /// `o + 16` must not exceed the arrays' length.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn distances_avx512(&self, q: &[__m512; 3], o: usize) -> __m512 {
        let [xs, ys, zs] = &self.xyz;
        // SAFETY: the caller keeps the register's slots inside the arrays; unaligned loads.
        unsafe {
            let dx = _mm512_sub_ps(q[0], _mm512_loadu_ps(xs.as_ptr().add(o)));
            let dy = _mm512_sub_ps(q[1], _mm512_loadu_ps(ys.as_ptr().add(o)));
            let dz = _mm512_sub_ps(q[2], _mm512_loadu_ps(zs.as_ptr().add(o)));
            _mm512_add_ps(_mm512_add_ps(_mm512_mul_ps(dx, dx), _mm512_mul_ps(dy, dy)), _mm512_mul_ps(dz, dz))
        }
    }

    /// The query broadcast, and the arrays checked to hold whole registers.
    #[target_feature(enable = "avx512f")]
    #[inline]
    fn broadcast(&self, p: &[f32; 3]) -> [__m512; 3] {
        let [xs, ys, zs] = &self.xyz;
        assert!(xs.len() % WIDE == 0 && ys.len() == xs.len() && zs.len() == xs.len(), "lanes: padded arrays");
        [_mm512_set1_ps(p[0]), _mm512_set1_ps(p[1]), _mm512_set1_ps(p[2])]
    }

    /// [`Lanes::k_nearest`] sixteen points at a time: a register's distances are stored only
    /// where one of them is below the current bound (after the first registers, rarely), and
    /// those points are inserted in index order, as the eight-point blocks insert them.
    ///
    /// # Safety
    /// The CPU must have AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn k_nearest_avx512(&self, p: &[f32; 3], k: usize, found: &mut Vec<u64>) {
        found.clear();
        let q = self.broadcast(p);
        let mut bound = f32::INFINITY;
        let mut d = [0.0f32; WIDE];
        for o in (0..self.padded_len()).step_by(WIDE) {
            // SAFETY: `o + 16 ≤ len` (whole registers, asserted by `broadcast`); an unaligned
            // store into a 16-value array.
            let mut mask = unsafe {
                let dist = self.distances_avx512(&q, o);
                let mask = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(dist, _mm512_set1_ps(bound));
                if mask != 0 {
                    _mm512_storeu_ps(d.as_mut_ptr(), dist);
                }
                mask
            };
            while mask != 0 {
                let l = mask.trailing_zeros() as usize;
                mask &= mask - 1;
                bound = insert_nearest(found, k, pack((o + l) as u32, d[l]), bound);
            }
        }
        debug_assert!(found.len() == k.min(self.len));
    }

    /// [`Lanes::nearest`] sixteen points at a time: each lane keeps its first minimum (a strict
    /// `<`, `minps`'s value), then the lanes' minima are joined by value and index.
    ///
    /// # Safety
    /// The CPU must have AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn nearest_avx512(&self, p: &[f32; 3]) -> (u32, f32) {
        let q = self.broadcast(p);
        let mut best = _mm512_set1_ps(f32::INFINITY);
        let mut at = _mm512_setzero_si512();
        for (c, o) in (0..self.padded_len()).step_by(WIDE).enumerate() {
            // SAFETY: `o + 16 ≤ len` (asserted by `broadcast`).
            let d = unsafe { self.distances_avx512(&q, o) };
            let better = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(d, best);
            best = _mm512_min_ps(d, best);
            at = _mm512_mask_mov_epi32(at, better, _mm512_set1_epi32(c as i32));
        }
        join_minima_avx512(best, at)
    }

    /// [`Lanes::nearest_both_ways`] sixteen points at a time (see [`Self::nearest_avx512`] for
    /// the rows; a point's column takes a query only where it is strictly nearer).
    ///
    /// # Safety
    /// The CPU must have AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn nearest_both_ways_avx512(
        &self,
        queries: &[[f32; 3]],
        first: u32,
        rows: &mut Vec<(u32, f32)>,
        cols: &mut Columns,
    ) {
        let n = self.padded_len();
        assert!(cols.d.len() == n && cols.at.len() == n, "lanes: columns of another cloud");
        for (i, p) in queries.iter().enumerate() {
            let q = self.broadcast(p);
            let id = _mm512_set1_epi32((first as usize + i) as i32);
            let mut best = _mm512_set1_ps(f32::INFINITY);
            let mut at = _mm512_setzero_si512();
            for (c, o) in (0..n).step_by(WIDE).enumerate() {
                // SAFETY: `o + 16 ≤ n` for the cloud's arrays (asserted by `broadcast`) and the
                // columns (asserted above); unaligned loads and stores.
                unsafe {
                    let d = self.distances_avx512(&q, o);
                    let better = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(d, best);
                    best = _mm512_min_ps(d, best);
                    at = _mm512_mask_mov_epi32(at, better, _mm512_set1_epi32(c as i32));
                    let (cd, ca) = (cols.d.as_mut_ptr().add(o), cols.at.as_mut_ptr().add(o).cast::<i32>());
                    let r = _mm512_loadu_ps(cd);
                    let closer = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(d, r);
                    _mm512_storeu_ps(cd, _mm512_min_ps(d, r));
                    _mm512_storeu_epi32(ca, _mm512_mask_mov_epi32(_mm512_loadu_epi32(ca), closer, id));
                }
            }
            rows.push(join_minima_avx512(best, at));
        }
    }
}

/// [`join_minima`] of the sixteen lanes of a register of minima and one of their registers'
/// numbers.
#[target_feature(enable = "avx512f")]
#[inline]
fn join_minima_avx512(best: __m512, at: __m512i) -> (u32, f32) {
    let (mut b, mut a) = ([0.0f32; WIDE], [0u32; WIDE]);
    // SAFETY: arrays of sixteen lanes; unaligned stores.
    unsafe {
        _mm512_storeu_ps(b.as_mut_ptr(), best);
        _mm512_storeu_epi32(a.as_mut_ptr().cast(), at);
    }
    join_minima(&b, &a)
}
