//! Buffers that a kernel writes whole, handed to it unwritten: zero-filling a layer's output or
//! its padded copy of the input before overwriting every value was a pass over memory per layer
//! (docs/performance.md, "The image branch's forward without copies").

use std::mem::MaybeUninit;

/// `n` values, each written by `fill` into the unwritten buffer it is given.
///
/// # Safety
///
/// `fill` must write every one of the `n` elements (`MaybeUninit::write`); the values it leaves
/// unwritten would be read as `f32` afterwards.
pub unsafe fn filled(n: usize, fill: impl FnOnce(&mut [MaybeUninit<f32>])) -> Vec<f32> {
    let mut v: Vec<f32> = Vec::with_capacity(n);
    fill(&mut v.spare_capacity_mut()[..n]);
    // SAFETY: the capacity is at least `n`, and the caller's `fill` initialised all `n` values.
    unsafe { v.set_len(n) };
    v
}

/// Writes `value` into every element of `buf`.
pub fn fill(buf: &mut [MaybeUninit<f32>], value: f32) {
    for x in buf {
        x.write(value);
    }
}
