//! The linear scan shared by the brute-force references and the tiled tree queries: it keeps
//! the `k` smallest accepted `(distance, index)` pairs, so both give bit-identical rows.

use crate::cloud::sq_dist;

/// A (distance, index) pair packed so that integer order is (distance, index) order: squared
/// distances are never negative (nor NaN, inputs being finite), and the bits of non-negative
/// floats order like the floats.
#[inline(always)]
pub(crate) fn pack(index: u32, sq_dist: f32) -> u64 {
    ((sq_dist.to_bits() as u64) << 32) | index as u64
}

#[inline(always)]
pub(crate) fn unpack(key: u64) -> (u32, f32) {
    (key as u32, f32::from_bits((key >> 32) as u32))
}

/// Scans `candidates` (in increasing index order) and leaves in `found` the `k` nearest to `q`
/// whose squared distance passes `accept`, sorted by (distance, index), so equal distances
/// resolve to the lowest index.
///
/// Accepted pairs are collected and pruned to the best `k` whenever `4k` have piled up; after a
/// prune, a later candidate needs a distance strictly below the current k-th to matter (an equal
/// one has a higher index and loses the tie).
#[inline]
pub(crate) fn k_smallest<'a>(
    candidates: impl Iterator<Item = (u32, &'a [f32; 3])>,
    q: &[f32; 3],
    k: usize,
    accept: impl Fn(f32) -> bool,
    found: &mut Vec<u64>,
) {
    found.clear();
    let mut bound = f32::INFINITY;
    for (i, p) in candidates {
        let d = sq_dist(q, p);
        if d >= bound || !accept(d) {
            continue;
        }
        found.push(pack(i, d));
        if found.len() == 4 * k {
            keep_best(found, k);
            bound = unpack(found[k - 1]).1;
        }
    }
    keep_best(found, k);
}

/// Truncates `found` to its `k` smallest by (distance, index), sorted.
#[inline]
pub(crate) fn keep_best(found: &mut Vec<u64>, k: usize) {
    let n = found.len();
    if n <= RANK_SORT_MAX {
        // Keys are unique (they hold the index), so each key's rank, the number of smaller
        // keys, is its place in sorted order: an n² count without branches, which beats a
        // comparison sort's mispredictions on the short lists a ball query produces.
        let mut sorted = [0u64; RANK_SORT_MAX];
        for &key in found.iter() {
            let rank: usize = found.iter().map(|&other| (other < key) as usize).sum();
            sorted[rank] = key;
        }
        found.clear();
        found.extend_from_slice(&sorted[..n.min(k)]);
        return;
    }
    if n > k {
        found.select_nth_unstable(k - 1);
        found.truncate(k);
    }
    found.sort_unstable();
}

/// Lists up to this long are sorted by rank counting in [`keep_best`].
const RANK_SORT_MAX: usize = 48;

/// `(index, point)` pairs of a whole cloud, in index order.
#[inline]
pub(crate) fn enumerate(points: &[[f32; 3]]) -> impl Iterator<Item = (u32, &[f32; 3])> {
    points.iter().enumerate().map(|(i, p)| (i as u32, p))
}
