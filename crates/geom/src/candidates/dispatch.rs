//! The one place where the candidate selection picks its vector instructions, by the process's
//! [`crate::SimdLevel`]: each function here runs the fastest path the CPU allows and tells the
//! caller when it has to fall back to the portable code. Every `unsafe` call of the intrinsics
//! paths is here, behind the level check that makes it sound.

use std::mem::MaybeUninit;

use super::Candidates;
#[cfg(target_arch = "x86_64")]
use crate::simd::{SimdLevel, simd_level};

/// Sorts `keys` ascending with AVX-512 when it is available and the keys fit its network;
/// returns whether it sorted (else the caller sorts).
pub(super) fn sort_keys(keys: &mut [u64]) -> bool {
    #[cfg(target_arch = "x86_64")]
    if simd_level() >= SimdLevel::Avx512 {
        // SAFETY: the CPU has AVX-512F.
        return unsafe { super::avx512::sort_keys(keys) };
    }
    let _ = keys;
    false
}

/// [`super::avx512::k_nearest`] when AVX-512 is available; `None` when it is not, or when the
/// scan or the ball is too long for that path (the caller then runs the portable selection).
pub(super) fn k_nearest(
    c: &mut Candidates,
    q: &[f32; 3],
    r2: f32,
    reach2: f32,
    idx: &mut [MaybeUninit<u32>],
    dist: &mut [MaybeUninit<f32>],
) -> Option<(usize, (u32, f32))> {
    #[cfg(target_arch = "x86_64")]
    if simd_level() >= SimdLevel::Avx512 {
        // SAFETY: the CPU has AVX-512F.
        return unsafe { super::avx512::k_nearest(c, q, r2, reach2, idx, dist) };
    }
    let _ = (c, q, r2, reach2, idx, dist);
    None
}

/// [`super::rank_by_distance_then_position`], on AVX2 when it is available.
pub(super) fn rank_by_distance_then_position(d: &[f32], p: &[u32], top: usize, slot: &mut [u32]) {
    #[cfg(target_arch = "x86_64")]
    if simd_level() >= SimdLevel::Avx2 {
        // SAFETY: the CPU has AVX2.
        return unsafe { super::avx2::rank_by_distance_then_position(d, p, top, slot) };
    }
    super::rank_by_distance_then_position(d, p, top, slot)
}
