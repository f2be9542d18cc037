//! Which vector instructions the neighbour selection of the tiled queries uses: found at run
//! time from the CPU, and lowered on request (to compare the paths' speed, or to test each one).
//! Every level gives bit-identical results.

use std::sync::atomic::{AtomicU8, Ordering};

/// A set of vector instructions, from the least to the most capable.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum SimdLevel {
    /// Portable code (SSE2 on `x86_64`, which every such CPU has).
    Portable,
    /// AVX2 (`x86_64`).
    Avx2,
    /// AVX-512F (`x86_64`).
    Avx512,
}

impl SimdLevel {
    const ALL: [SimdLevel; 3] = [SimdLevel::Portable, SimdLevel::Avx2, SimdLevel::Avx512];

    /// Every level this CPU can run, from the least capable.
    pub fn available() -> impl Iterator<Item = SimdLevel> {
        Self::ALL.into_iter().filter(|&l| l <= detected_simd_level())
    }
}

/// The most capable level this CPU has.
pub fn detected_simd_level() -> SimdLevel {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx512f") {
            return SimdLevel::Avx512;
        }
        if std::is_x86_feature_detected!("avx2") {
            return SimdLevel::Avx2;
        }
    }
    SimdLevel::Portable
}

/// `SimdLevel as u8`, or this before the first use.
const UNSET: u8 = u8::MAX;
static LEVEL: AtomicU8 = AtomicU8::new(UNSET);

/// The level in use: the detected one unless [`set_simd_level`] lowered it.
#[inline]
pub fn simd_level() -> SimdLevel {
    match LEVEL.load(Ordering::Relaxed) {
        0 => SimdLevel::Portable,
        1 => SimdLevel::Avx2,
        2 => SimdLevel::Avx512,
        _ => {
            let level = detected_simd_level();
            LEVEL.store(level as u8, Ordering::Relaxed);
            level
        }
    }
}

/// Uses `level`, or the detected level if that is lower, for the queries started from now on
/// (process-wide); returns the level in effect.
pub fn set_simd_level(level: SimdLevel) -> SimdLevel {
    let level = level.min(detected_simd_level());
    LEVEL.store(level as u8, Ordering::Relaxed);
    level
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn levels_never_exceed_the_cpu() {
        let detected = detected_simd_level();
        assert!(SimdLevel::available().all(|l| l <= detected));
        assert_eq!(SimdLevel::available().last(), Some(detected));
        assert!(simd_level() <= detected);
    }
}
