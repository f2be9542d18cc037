//! The kernels' vector paths: each hot method is compiled twice, for AVX2 and for the portable
//! target, and the run-time level of `geom` picks one ([`geom::simd_level`],
//! [`geom::set_simd_level`]: one detection and one override for the whole process).

pub use geom::{SimdLevel, detected_simd_level, set_simd_level, simd_level};

/// A method `$name(&self, args) -> ret` that runs `self.$body(args)` compiled for AVX2 (as the
/// method `$avx`) where the CPU has it (`geom::simd_level`), and as compiled for the portable
/// target elsewhere: the same code, eight lanes or four. `$body` must be `#[inline(always)]`,
/// so that it is compiled into each.
///
/// `$name<C, D>` makes the three generic over `const` widths (`usize`), handed to `$body`.
macro_rules! with_avx2 {
    ($name:ident<$($g:ident),+>, $avx:ident, ($($arg:ident: $ty:ty),*) -> $ret:ty, $body:ident) => {
        fn $name<$(const $g: usize),+>(&self, $($arg: $ty),*) -> $ret {
            #[cfg(target_arch = "x86_64")]
            if geom::simd_level() >= geom::SimdLevel::Avx2 {
                // SAFETY: the CPU has AVX2.
                return unsafe { self.$avx::<$($g),+>($($arg),*) };
            }
            self.$body::<$($g),+>($($arg),*)
        }

        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2")]
        unsafe fn $avx<$(const $g: usize),+>(&self, $($arg: $ty),*) -> $ret {
            self.$body::<$($g),+>($($arg),*)
        }
    };
    ($name:ident, $avx:ident, ($($arg:ident: $ty:ty),*) -> $ret:ty, $body:ident) => {
        fn $name(&self, $($arg: $ty),*) -> $ret {
            #[cfg(target_arch = "x86_64")]
            if geom::simd_level() >= geom::SimdLevel::Avx2 {
                // SAFETY: the CPU has AVX2.
                return unsafe { self.$avx($($arg),*) };
            }
            self.$body($($arg),*)
        }

        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2")]
        unsafe fn $avx(&self, $($arg: $ty),*) -> $ret {
            self.$body($($arg),*)
        }
    };
}
pub(crate) use with_avx2;
