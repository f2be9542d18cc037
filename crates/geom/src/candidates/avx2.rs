//! The AVX2 ranking loop of [`super::rank_by_distance_then_position`], for `x86_64` CPUs that
//! have AVX2 (found at run time): one 256-bit register per block where the portable version,
//! built for SSE2, takes two.

use std::arch::x86_64::{
    __m256, __m256i, _CMP_LE_OQ, _CMP_LT_OQ, _mm256_blendv_ps, _mm256_castps_si256, _mm256_castsi256_ps, _mm256_cmp_ps,
    _mm256_loadu_ps, _mm256_loadu_si256, _mm256_set1_ps, _mm256_setzero_si256, _mm256_storeu_si256, _mm256_sub_epi32,
};

use super::{LANES, LATER, place};

/// The block at `at` of `v`.
#[inline]
#[target_feature(enable = "avx2")]
fn block(v: &[f32], at: usize) -> __m256 {
    let b = &v[at..at + LANES];
    // SAFETY: `b` holds the eight f32 read.
    unsafe { _mm256_loadu_ps(b.as_ptr()) }
}

/// Adds 1 to each lane of `count` where `mask` is set (all ones, -1 as an i32).
#[inline]
#[target_feature(enable = "avx2")]
fn count_where(count: __m256i, mask: __m256) -> __m256i {
    _mm256_sub_epi32(count, _mm256_castps_si256(mask))
}

/// [`super::rank_by_distance_then_position`] on AVX2.
#[target_feature(enable = "avx2")]
pub(super) fn rank_by_distance_then_position(d: &[f32], p: &[u32], top: usize, slot: &mut [u32]) {
    for at in (0..d.len()).step_by(LANES) {
        let di = block(d, at);
        let mut rank = _mm256_setzero_si256();
        for &dj in &d[..at] {
            rank = count_where(rank, _mm256_cmp_ps::<_CMP_LE_OQ>(_mm256_set1_ps(dj), di));
        }
        for (o, &dj) in d[at..at + LANES].iter().enumerate() {
            let dj = _mm256_set1_ps(dj);
            // SAFETY: `LATER[o]` is eight i32.
            let later = _mm256_castsi256_ps(unsafe { _mm256_loadu_si256(LATER[o].as_ptr().cast()) });
            let below =
                _mm256_blendv_ps(_mm256_cmp_ps::<_CMP_LT_OQ>(dj, di), _mm256_cmp_ps::<_CMP_LE_OQ>(dj, di), later);
            rank = count_where(rank, below);
        }
        for &dj in &d[at + LANES..] {
            rank = count_where(rank, _mm256_cmp_ps::<_CMP_LT_OQ>(_mm256_set1_ps(dj), di));
        }
        let mut ranks = [0i32; LANES];
        // SAFETY: `ranks` holds the eight i32 written.
        unsafe { _mm256_storeu_si256(ranks.as_mut_ptr().cast(), rank) };
        place(ranks, &p[at..at + LANES], top, slot);
    }
}
