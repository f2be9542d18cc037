//! Element-wise loops over a row, sixteen values at a time through local arrays: every operand's
//! tile is read into a local array, the tile is computed there, and only then written back.
//!
//! Written as a plain loop, a row that lies in a buffer reached through a struct (a block's
//! activations) updated from a row of another such buffer (a gathered point's terms) ran one
//! value at a time: the compiler could not tell the two buffers apart, so it kept each value's
//! load after the previous value's store, and a loop of 16 or 32 values, unrolled whole, was
//! never put in vector lanes. With the loads of a tile all before its stores, nothing needs
//! reordering (docs/performance.md, "The chunk's loops in vector lanes"). The arithmetic per
//! value is the caller's closure, unchanged, so the values are the same to the bit.

/// Values per tile: one AVX-512 register, two AVX2 ones.
pub const LANES: usize = 16;

/// Up to [`LANES`] values of `x` in a local array (the rest zero). A whole tile is one copy of
/// a fixed size; a shorter one goes value by value (a copy of a length known only at run time
/// would be a call).
#[inline(always)]
fn load(x: &[f32]) -> [f32; LANES] {
    if let Ok(t) = <&[f32; LANES]>::try_from(x) {
        return *t;
    }
    let mut t = [0.0; LANES];
    t.iter_mut().zip(x).for_each(|(t, &x)| *t = x);
    t
}

/// The first `out.len()` (at most [`LANES`]) values of `r` into `out`, as [`load`] reads them.
#[inline(always)]
fn store(out: &mut [f32], r: &[f32; LANES]) {
    match <&mut [f32; LANES]>::try_from(&mut *out) {
        Ok(o) => *o = *r,
        Err(_) => out.iter_mut().zip(r).for_each(|(o, &r)| *o = r),
    }
}

/// `acc[i] = f(acc[i], x[i])` over the shorter of the two.
#[inline(always)]
pub fn update(acc: &mut [f32], x: &[f32], f: impl Fn(f32, f32) -> f32) {
    let n = acc.len().min(x.len());
    for (a, x) in acc[..n].chunks_mut(LANES).zip(x[..n].chunks(LANES)) {
        let (ta, tx) = (load(a), load(x));
        let r: [f32; LANES] = std::array::from_fn(|i| f(ta[i], tx[i]));
        store(a, &r);
    }
}

/// `acc[i] = f(acc[i], x[i], y[i])` over the shortest of the three.
#[inline(always)]
pub fn update2(acc: &mut [f32], x: &[f32], y: &[f32], f: impl Fn(f32, f32, f32) -> f32) {
    let n = acc.len().min(x.len()).min(y.len());
    for ((a, x), y) in acc[..n].chunks_mut(LANES).zip(x[..n].chunks(LANES)).zip(y[..n].chunks(LANES)) {
        let (ta, tx, ty) = (load(a), load(x), load(y));
        let r: [f32; LANES] = std::array::from_fn(|i| f(ta[i], tx[i], ty[i]));
        store(a, &r);
    }
}

/// `out[i] = f(x[i], y[i])` over the shortest of the three (`out` not read).
#[inline(always)]
pub fn write2(out: &mut [f32], x: &[f32], y: &[f32], f: impl Fn(f32, f32) -> f32) {
    let n = out.len().min(x.len()).min(y.len());
    for ((o, x), y) in out[..n].chunks_mut(LANES).zip(x[..n].chunks(LANES)).zip(y[..n].chunks(LANES)) {
        let (tx, ty) = (load(x), load(y));
        let r: [f32; LANES] = std::array::from_fn(|i| f(tx[i], ty[i]));
        store(o, &r);
    }
}

/// `Σ x_i·y_i` over the shorter of two slices, the sum from left to right (the order of
/// `x.iter().zip(y).map(|(x, y)| x * y).sum()`, the same bits): for up to [`LANES`] values (a
/// head's) the products in one tile, for more that expression itself.
#[inline(always)]
pub fn dot_in_order(x: &[f32], y: &[f32]) -> f32 {
    let n = x.len().min(y.len());
    if n > LANES {
        return x[..n].iter().zip(&y[..n]).map(|(x, y)| x * y).sum();
    }
    let (tx, ty) = (load(&x[..n]), load(&y[..n]));
    let p: [f32; LANES] = std::array::from_fn(|i| tx[i] * ty[i]);
    p[..n].iter().sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Each helper gives the plain loop's values to the bit, at lengths around the tile's.
    #[test]
    fn the_tiles_give_the_plain_loops_bits() {
        for n in [0, 1, 4, 8, 15, 16, 17, 32, 33] {
            let v = |s: f32| (0..n).map(|i| ((i as f32 + s) * 0.731).sin() * 3.0).collect::<Vec<f32>>();
            let (a, x, y) = (v(0.0), v(1.0), v(2.0));
            let (mut got, mut want) = (a.clone(), a.clone());
            update(&mut got, &x, |a, x| (a + x * 1.5).max(0.0));
            want.iter_mut().zip(&x).for_each(|(a, &x)| *a = (*a + x * 1.5).max(0.0));
            assert_eq!(got, want, "update, n = {n}");
            let (mut got, mut want) = (a.clone(), a.clone());
            update2(&mut got, &x, &y, |a, x, y| a + x * y);
            want.iter_mut().zip(&x).zip(&y).for_each(|((a, &x), &y)| *a += x * y);
            assert_eq!(got, want, "update2, n = {n}");
            let mut got = vec![7.0; n];
            write2(&mut got, &x, &y, |x, y| x / (y + 4.0));
            let want: Vec<f32> = x.iter().zip(&y).map(|(x, y)| x / (y + 4.0)).collect();
            assert_eq!(got, want, "write2, n = {n}");
            let want: f32 = x.iter().zip(&y).map(|(x, y)| x * y).sum();
            assert_eq!(dot_in_order(&x, &y).to_bits(), want.to_bits(), "dot, n = {n}");
        }
        // Shorter operands bound the loop, as `zip` does.
        let mut acc = vec![1.0; 20];
        update(&mut acc, &[2.0; 18], |a, x| a + x);
        assert_eq!(&acc[16..], &[3.0, 3.0, 1.0, 1.0]);
    }
}
