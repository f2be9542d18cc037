//! How a layer over rows is cut into tasks for the cores ([`block_rows`], [`blocks_or_empty`])
//! and how the tasks' parts are joined ([`add_in_block_order`]), shared by [`crate::linear_bn`]
//! and [`crate::linear`].

use std::mem::MaybeUninit;

/// Rows per task, at most. A layer of fewer than `4·BLOCK` rows takes smaller blocks
/// ([`block_rows`]), so that its parts still run on several cores.
pub const BLOCK: usize = 2048;

/// Rows per task, at least.
const MIN_BLOCK: usize = 256;

/// The rows per task for a layer of `m` rows: the largest power of two within a quarter of `m`,
/// kept within `MIN_BLOCK..=BLOCK`. PMP-Net's layers after its first two set abstractions have
/// 512 to 4,096 rows at the synthetic benchmark's size, one or two blocks of `BLOCK`, so one
/// core ran them while the other waited (docs/performance.md, "Both cores on the small
/// layers"). A function of `m` alone, so a layer's sums over blocks run in the same order (and
/// its result is the same, bit for bit) on every machine and thread count.
pub fn block_rows(m: usize) -> usize {
    (1usize << (m / 4).max(1).ilog2()).clamp(MIN_BLOCK, BLOCK)
}

/// `buf` cut into `n` blocks of `len` values (the last may be shorter), or, where `buf` is
/// empty (an input gradient not asked for), `n` empty blocks: one per block of rows either way.
pub fn blocks_or_empty(buf: &mut [MaybeUninit<f32>], len: usize, n: usize) -> Vec<&mut [MaybeUninit<f32>]> {
    let mut blocks: Vec<&mut [MaybeUninit<f32>]> = buf.chunks_mut(len).collect();
    blocks.resize_with(n, Default::default);
    blocks
}

/// The blocks' parts of a weight gradient (`n_w` values) and of a column sum (`n_b`, in f64),
/// added in block order (a block's sum part may be empty: no bias).
pub fn add_in_block_order(parts: &[(Vec<f32>, Vec<f64>)], n_w: usize, n_b: usize) -> (Vec<f32>, Vec<f64>) {
    let (mut w, mut b) = (vec![0.0f32; n_w], vec![0.0f64; n_b]);
    for (pw, pb) in parts {
        w.iter_mut().zip(pw).for_each(|(d, p)| *d += p);
        b.iter_mut().zip(pb).for_each(|(d, p)| *d += p);
    }
    (w, b)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Layers of few rows still make several blocks; large ones keep `BLOCK`.
    #[test]
    fn layers_of_few_rows_take_smaller_blocks() {
        let blocks = |m: usize| m.div_ceil(block_rows(m));
        assert_eq!([512, 2048, 4096, 16_384, 65_536].map(block_rows), [256, 512, 1024, 2048, 2048]);
        assert_eq!([512, 2048, 4096, 16_384, 65_536].map(blocks), [2, 4, 4, 8, 32]);
        assert_eq!([1, 100, 300].map(blocks), [1, 1, 2]);
    }
}
