//! The selection of [`super::Candidates::k_nearest`] on `x86_64` CPUs that have AVX-512F (found
//! at run time): each in-ball candidate becomes a 64-bit key, (squared distance bits, cloud
//! index), whose integer order is the answer's (distance, index) order with no ties; the keys
//! are packed together and up to 64 of them sorted in eight registers by a bitonic network.

use std::arch::x86_64::{
    __m256, __m256i, __m512i, _CMP_LT_OQ, _mm_cvtsi128_si64, _mm256_add_ps, _mm256_castps_si256, _mm256_cmp_ps,
    _mm256_loadu_ps, _mm256_loadu_si256, _mm256_movemask_ps, _mm256_mul_ps, _mm256_set1_ps, _mm256_sub_ps,
    _mm512_castsi512_si128, _mm512_cvtepu32_epi64, _mm512_loadu_epi64, _mm512_mask_blend_epi64,
    _mm512_mask_cvtepi64_storeu_epi32, _mm512_mask_loadu_epi64, _mm512_mask_storeu_epi64, _mm512_maskz_compress_epi64,
    _mm512_max_epu64, _mm512_min_epu64, _mm512_or_si512, _mm512_permutexvar_epi64, _mm512_set1_epi64,
    _mm512_setr_epi64, _mm512_slli_epi64, _mm512_srli_epi64, _mm512_storeu_epi64,
};

use std::mem::MaybeUninit;

use super::{Candidates, LANES};

/// The most entries a scan may have to take this path, and the most of them in the ball.
pub(super) const MAX_SCAN: usize = 16 * LANES;
const MAX_IN_BALL: usize = REGISTERS * LANES;

/// Registers of keys the network sorts.
const REGISTERS: usize = 8;

/// The layers `(k, j)` of the bitonic network on 64 keys: element `i` is compared with `i ^ j`,
/// ascending where `i & k == 0`. The layers with `k ≤ N` sort the first `N` keys.
const LAYERS: [(usize, usize); 21] = {
    let mut layers = [(0, 0); 21];
    let (mut at, mut k) = (0, 2);
    while k <= MAX_IN_BALL {
        let mut j = k / 2;
        while j > 0 {
            layers[at] = (k, j);
            at += 1;
            j /= 2;
        }
        k *= 2;
    }
    layers
};

/// `TAKE_MIN[layer][r]`: the lanes of register `r` (elements `8r ..`) that keep the smaller key
/// of their pair in that layer.
const TAKE_MIN: [[u8; REGISTERS]; LAYERS.len()] = {
    let mut masks = [[0u8; REGISTERS]; LAYERS.len()];
    let mut layer = 0;
    while layer < LAYERS.len() {
        let (k, j) = LAYERS[layer];
        let mut r = 0;
        while r < REGISTERS {
            let mut l = 0;
            while l < LANES {
                let i = r * LANES + l;
                if (i & j == 0) == (i & k == 0) {
                    masks[layer][r] |= 1 << l;
                }
                l += 1;
            }
            r += 1;
        }
        layer += 1;
    }
    masks
};

/// Loads the block at `at` of `v` (which holds it).
#[inline]
#[target_feature(enable = "avx512f")]
fn block(v: &[f32], at: usize) -> __m256 {
    let b = &v[at..at + LANES];
    // SAFETY: `b` holds the eight f32 read.
    unsafe { _mm256_loadu_ps(b.as_ptr()) }
}

/// [`super::Candidates::row`]'s selection: writes to `idx`/`dist` the `m` nearest candidates to
/// `q` inside the ball (`< r2`), sorted, scanning the list's blocks while their first entry is
/// within `reach2` of the centre, and returns `m` with the nearest (index, squared distance).
/// `None` when the scan or the ball is too long for this path ([`MAX_SCAN`], [`MAX_IN_BALL`]).
#[target_feature(enable = "avx512f")]
pub(super) fn k_nearest(
    c: &mut Candidates,
    q: &[f32; 3],
    r2: f32,
    reach2: f32,
    idx: &mut [MaybeUninit<u32>],
    dist: &mut [MaybeUninit<f32>],
) -> Option<(usize, (u32, f32))> {
    let (qx, qy, qz) = (_mm256_set1_ps(q[0]), _mm256_set1_ps(q[1]), _mm256_set1_ps(q[2]));
    let r2 = _mm256_set1_ps(r2);
    let none = _mm512_set1_epi64(-1);
    // The in-ball keys, packed to the front, then one block of `u64::MAX`.
    let packed = &mut c.packed;
    packed.resize(MAX_SCAN + LANES, u64::MAX);
    let mut n = 0;
    // The list is sorted by distance to the centre and padded with `+∞`: a block whose first
    // entry is out of reach ends the scan.
    for at in (0..c.centre_sq.len()).step_by(LANES).take_while(|&at| c.centre_sq[at] <= reach2) {
        if at == MAX_SCAN {
            return None;
        }
        let dx = _mm256_sub_ps(qx, block(&c.x, at));
        let dy = _mm256_sub_ps(qy, block(&c.y, at));
        let dz = _mm256_sub_ps(qz, block(&c.z, at));
        // The expression of `sq_dist`, in its order: (dx² + dy²) + dz², no fused multiply-add.
        let d = _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(dx, dx), _mm256_mul_ps(dy, dy)), _mm256_mul_ps(dz, dz));
        let inside = _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_LT_OQ>(d, r2)) as u8;
        let index = &c.index[at..at + LANES];
        // SAFETY: `index` holds the eight u32 read.
        let index: __m256i = unsafe { _mm256_loadu_si256(index.as_ptr().cast()) };
        let keys = _mm512_or_si512(
            _mm512_slli_epi64::<32>(_mm512_cvtepu32_epi64(_mm256_castps_si256(d))),
            _mm512_cvtepu32_epi64(index),
        );
        let to = &mut packed[n..n + LANES];
        // SAFETY: `to` holds the eight u64 written (`n ≤ at < MAX_SCAN`).
        unsafe { _mm512_storeu_epi64(to.as_mut_ptr().cast(), _mm512_maskz_compress_epi64(inside, keys)) };
        n += inside.count_ones() as usize;
    }
    if n == 0 || n > MAX_IN_BALL {
        return (n == 0).then_some((0, (0, 0.0)));
    }
    let pad = &mut packed[n..n + LANES];
    // SAFETY: `pad` holds the eight u64 written.
    unsafe { _mm512_storeu_epi64(pad.as_mut_ptr().cast(), none) };
    let mut keys = [none; REGISTERS];
    for (r, key) in keys.iter_mut().enumerate().take(n.div_ceil(LANES)) {
        let b = &packed[r * LANES..(r + 1) * LANES];
        // SAFETY: `b` holds the eight u64 read.
        *key = unsafe { _mm512_loadu_epi64(b.as_ptr().cast()) };
    }
    let m = n.min(idx.len());
    match n.div_ceil(LANES) {
        1 => sort::<1, 0>(&mut keys, m),
        2 => sort::<2, 0>(&mut keys, m),
        3 | 4 => sort::<4, 0>(&mut keys, m),
        _ => sort::<8, 0>(&mut keys, m),
    }
    // The low halves of the keys are the indices, the high halves the distances' bits.
    for (r, key) in keys.iter().enumerate().take(m.div_ceil(LANES)) {
        let live = ((1u32 << (m - r * LANES).min(LANES)) - 1) as u8;
        let (i, d) = (&mut idx[r * LANES..], &mut dist[r * LANES..]);
        // SAFETY: the `live` lanes written lie inside `idx[..m]` and `dist[..m]`.
        unsafe {
            _mm512_mask_cvtepi64_storeu_epi32(i.as_mut_ptr().cast(), live, *key);
            _mm512_mask_cvtepi64_storeu_epi32(d.as_mut_ptr().cast(), live, _mm512_srli_epi64::<32>(*key));
        }
    }
    let first = _mm_cvtsi128_si64(_mm512_castsi512_si128(keys[0])) as u64;
    Some((m, (first as u32, f32::from_bits((first >> 32) as u32))))
}

/// Sorts `keys` ascending when there are at most [`MAX_IN_BALL`] of them; returns whether it did.
#[target_feature(enable = "avx512f")]
pub(super) fn sort_keys(keys: &mut [u64]) -> bool {
    let n = keys.len();
    if n > MAX_IN_BALL {
        return false;
    }
    let mut v = [_mm512_set1_epi64(-1); REGISTERS];
    for (r, b) in keys.chunks(LANES).enumerate() {
        let live = ((1u32 << b.len()) - 1) as u8;
        // SAFETY: only the lanes of `live`, which lie inside `b`, are read.
        v[r] = unsafe { _mm512_mask_loadu_epi64(v[r], live, b.as_ptr().cast()) };
    }
    match n.div_ceil(LANES) {
        0 | 1 => sort::<1, 1>(&mut v, n),
        2 => sort::<2, 1>(&mut v, n),
        3 | 4 => sort::<4, 1>(&mut v, n),
        _ => sort::<8, 1>(&mut v, n),
    }
    for (r, b) in keys.chunks_mut(LANES).enumerate() {
        let live = ((1u32 << b.len()) - 1) as u8;
        // SAFETY: only the lanes of `live`, which lie inside `b`, are written.
        unsafe { _mm512_mask_storeu_epi64(b.as_mut_ptr().cast(), live, v[r]) };
    }
    true
}

/// Sorts the `8R` keys of the first `R` registers ascending (the bitonic network's layers with
/// `k ≤ 8R`), or at least the `keep` smallest of them into the first `⌈keep / 8⌉` registers.
/// Keys that are not candidates are `u64::MAX`, so they sort last.
///
/// `CALLER` tells the callers' instances apart: with one call site each, every instance is
/// inlined into its caller, where the keys stay in registers.
#[inline]
#[target_feature(enable = "avx512f")]
fn sort<const R: usize, const CALLER: usize>(keys: &mut [__m512i; REGISTERS], keep: usize) {
    // Unrolled, so that the layers' constants fold and the keys stay in registers.
    let mut v = *keys;
    // Registers still merged in the last stage: its first layer leaves the smaller half of the
    // keys, a bitonic sequence, in the lower half of the registers, and when `keep` fits there
    // the upper half is dropped (and so on down).
    let mut width = R;
    macro_rules! layers {
        ($($layer:literal)*) => {
            $({
                let (k, j) = LAYERS[$layer];
                if k < R * LANES {
                    layer::<R>(&mut v, $layer);
                } else if k == R * LANES {
                    if width > 1 && j == width * LANES / 2 && keep <= j {
                        width /= 2;
                        for r in 0..width {
                            v[r] = _mm512_min_epu64(v[r], v[r + width]);
                        }
                    } else {
                        match width {
                            1 => layer::<1>(&mut v, $layer),
                            2 => layer::<2>(&mut v, $layer),
                            4 => layer::<4>(&mut v, $layer),
                            _ => layer::<8>(&mut v, $layer),
                        }
                    }
                }
            })*
        };
    }
    layers!(0 1 2 3 4 5 6 7 8 9 10 11 12 13 14 15 16 17 18 19 20);
    *keys = v;
}

/// One layer of the network on the first `R` registers.
#[inline]
#[target_feature(enable = "avx512f")]
fn layer<const R: usize>(v: &mut [__m512i; REGISTERS], layer: usize) {
    let (_, j) = LAYERS[layer];
    let take_min = TAKE_MIN[layer];
    if j < LANES {
        let partner = match j {
            1 => _mm512_setr_epi64(1, 0, 3, 2, 5, 4, 7, 6),
            2 => _mm512_setr_epi64(2, 3, 0, 1, 6, 7, 4, 5),
            _ => _mm512_setr_epi64(4, 5, 6, 7, 0, 1, 2, 3),
        };
        for r in 0..R {
            let other = _mm512_permutexvar_epi64(partner, v[r]);
            let (lo, hi) = (_mm512_min_epu64(v[r], other), _mm512_max_epu64(v[r], other));
            v[r] = _mm512_mask_blend_epi64(take_min[r], hi, lo);
        }
    } else {
        let step = j / LANES;
        for r in 0..R {
            if r & step == 0 {
                let (a, b) = (v[r], v[r + step]);
                let (lo, hi) = (_mm512_min_epu64(a, b), _mm512_max_epu64(a, b));
                v[r] = _mm512_mask_blend_epi64(take_min[r], hi, lo);
                v[r + step] = _mm512_mask_blend_epi64(take_min[r], lo, hi);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::StdRng;
    use rand::{RngExt, SeedableRng};

    #[test]
    fn the_network_sorts_8_to_64_keys_or_their_smallest() {
        if !std::is_x86_feature_detected!("avx512f") {
            return;
        }
        let mut rng = StdRng::seed_from_u64(5);
        for case in 0..500 {
            let count = [8, 16, 32, 64][case % 4];
            // The whole sort, or only the smallest half or fewer.
            let keep = [count, count / 2, rng.random_range(1..=count)][case % 3];
            let mut v: Vec<u64> = (0..count).map(|_| rng.random_range(0..40u64) << rng.random_range(0..40)).collect();
            let mut padded = v.clone();
            padded.resize(MAX_IN_BALL, u64::MAX);
            // SAFETY: the CPU has AVX-512F; the loads and stores cover the 32 u64 of `padded`.
            unsafe {
                let mut keys: [__m512i; REGISTERS] =
                    std::array::from_fn(|r| _mm512_loadu_epi64(padded[r * LANES..].as_ptr().cast()));
                match count {
                    8 => sort::<1, 2>(&mut keys, keep),
                    16 => sort::<2, 2>(&mut keys, keep),
                    32 => sort::<4, 2>(&mut keys, keep),
                    _ => sort::<8, 2>(&mut keys, keep),
                }
                for (r, key) in keys.iter().enumerate() {
                    _mm512_storeu_epi64(padded[r * LANES..].as_mut_ptr().cast(), *key);
                }
            }
            v.sort_unstable();
            assert_eq!(padded[..keep], v[..keep], "case {case}, keeping {keep}");
            let mut w: Vec<u64> = v.iter().rev().copied().take(rng.random_range(0..=count)).collect();
            let mut want = w.clone();
            want.sort_unstable();
            // SAFETY: the CPU has AVX-512F.
            assert!(unsafe { sort_keys(&mut w) });
            assert_eq!(w, want, "sort_keys, case {case}");
        }
    }
}
