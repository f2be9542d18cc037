//! The kernels' vector paths: each hot method is compiled three times, for AVX-512F, for AVX2
//! and for the portable target, and the run-time level of `geom` picks one ([`geom::simd_level`],
//! [`geom::set_simd_level`]: one detection and one override for the whole process).

pub use geom::{SimdLevel, detected_simd_level, set_simd_level, simd_level};

/// A method `$name(&self, args) -> ret` that runs `self.$body(args)` compiled for AVX-512F
/// (as the method `$wide`) or for AVX2 (as `$avx`) where the CPU has it (`geom::simd_level`),
/// and as compiled for the portable target elsewhere: the same code, sixteen lanes, eight or
/// four, and the same values (Rust fuses no multiply and add on its own, and reorders no sum).
/// `$body` must be `#[inline(always)]`, so that it is compiled into each.
///
/// `$name<C, D>` makes the four generic over `const` widths (`usize`), handed to `$body`.
macro_rules! with_simd_paths {
    ($name:ident<$($g:ident),+>, $avx:ident, $wide:ident, ($($arg:ident: $ty:ty),*) -> $ret:ty, $body:ident) => {
        fn $name<$(const $g: usize),+>(&self, $($arg: $ty),*) -> $ret {
            #[cfg(target_arch = "x86_64")]
            if geom::simd_level() >= geom::SimdLevel::Avx512 {
                // SAFETY: the CPU has AVX-512F (and so AVX2).
                return unsafe { self.$wide::<$($g),+>($($arg),*) };
            }
            #[cfg(target_arch = "x86_64")]
            if geom::simd_level() >= geom::SimdLevel::Avx2 {
                // SAFETY: the CPU has AVX2.
                return unsafe { self.$avx::<$($g),+>($($arg),*) };
            }
            self.$body::<$($g),+>($($arg),*)
        }

        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2,avx512f")]
        unsafe fn $wide<$(const $g: usize),+>(&self, $($arg: $ty),*) -> $ret {
            self.$body::<$($g),+>($($arg),*)
        }

        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2")]
        unsafe fn $avx<$(const $g: usize),+>(&self, $($arg: $ty),*) -> $ret {
            self.$body::<$($g),+>($($arg),*)
        }
    };
    ($name:ident, $avx:ident, $wide:ident, ($($arg:ident: $ty:ty),*) -> $ret:ty, $body:ident) => {
        fn $name(&self, $($arg: $ty),*) -> $ret {
            #[cfg(target_arch = "x86_64")]
            if geom::simd_level() >= geom::SimdLevel::Avx512 {
                // SAFETY: the CPU has AVX-512F (and so AVX2).
                return unsafe { self.$wide($($arg),*) };
            }
            #[cfg(target_arch = "x86_64")]
            if geom::simd_level() >= geom::SimdLevel::Avx2 {
                // SAFETY: the CPU has AVX2.
                return unsafe { self.$avx($($arg),*) };
            }
            self.$body($($arg),*)
        }

        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2,avx512f")]
        unsafe fn $wide(&self, $($arg: $ty),*) -> $ret {
            self.$body($($arg),*)
        }

        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2")]
        unsafe fn $avx(&self, $($arg: $ty),*) -> $ret {
            self.$body($($arg),*)
        }
    };
}
pub(crate) use with_simd_paths;

/// `$self.$method::<W>(args)` with `W` = `$width` where it is one of the widths the kernels
/// compile apart (16, 32, 64), else `W = 0`: the body that reads the width at run time. With
/// the width a constant, a row's loops are unrolled into whole vectors; at a width known only at
/// run time, short rows ran mostly in the loops' scalar remainders (docs/performance.md, "The
/// chunk's rows in vector lanes").
macro_rules! at_width {
    ($width:expr, $self:ident.$method:ident($($arg:expr),*)) => {
        match $width {
            #[cfg(test)]
            _ if crate::simd::general_body() => $self.$method::<0>($($arg),*),
            16 => $self.$method::<16>($($arg),*),
            32 => $self.$method::<32>($($arg),*),
            64 => $self.$method::<64>($($arg),*),
            _ => $self.$method::<0>($($arg),*),
        }
    };
}
pub(crate) use at_width;

/// The width in a body compiled for `W` ([`at_width`]): `W`, or `run_time` in the general body
/// (`W = 0`).
#[inline(always)]
pub(crate) const fn width<const W: usize>(run_time: usize) -> usize {
    if W == 0 { run_time } else { W }
}

#[cfg(test)]
thread_local! {
    /// Set by a test: the widths compiled apart take the general body instead, on this thread.
    static GENERAL_BODY: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Whether this thread runs the general bodies ([`with_general_body`]).
#[cfg(test)]
pub(crate) fn general_body() -> bool {
    GENERAL_BODY.with(std::cell::Cell::get)
}

/// `f()` with the widths compiled apart taking the general body on this thread.
#[cfg(test)]
pub(crate) fn with_general_body<T>(f: impl FnOnce() -> T) -> T {
    GENERAL_BODY.with(|g| g.set(true));
    let out = f();
    GENERAL_BODY.with(|g| g.set(false));
    out
}
