//! A tile's candidate list, and the per-member selection of the tiled queries ([`crate::tiled`]):
//! the `k` nearest candidates inside a member's ball, sorted by (distance, index).
//!
//! The work is laid out for the vector units: the list is held as structure-of-arrays padded to
//! whole blocks of [`LANES`], and distances are computed a block at a time. The order is found
//! in one of two ways, by the CPU's [`crate::SimdLevel`]:
//! - AVX-512 ([`avx512`]): each in-ball candidate becomes a (distance bits, index) key, and the
//!   keys are sorted by a bitonic network in registers.
//! - Otherwise, by counting for each in-ball candidate the candidates nearer than it (its rank
//!   is its place in the answer), with blocks of f32 compares and no branches (portable `wide`
//!   vectors, or [`avx2`]); ties are then repaired by index.
//!
//! Distances use the same expression as the scalar scan of [`crate::scan`], and ties are broken
//! by index, so rows are bit-identical to the brute-force references on every path.

use std::mem::MaybeUninit;

use bytemuck::cast;
use wide::{f32x8, i32x8};

use crate::cloud::sq_dist;
use crate::scan::{keep_best, pack, unpack};
#[cfg(target_arch = "x86_64")]
mod avx2;
#[cfg(target_arch = "x86_64")]
mod avx512;
mod dispatch;

/// Entries per block of the vectorised loops (one AVX register of f32, two of SSE2).
const LANES: usize = 8;

/// The block at `at` of `v` (whose length is a whole number of blocks).
#[inline(always)]
fn block(v: &[f32], at: usize) -> f32x8 {
    let b: [f32; LANES] = v[at..at + LANES].try_into().expect("a whole block");
    f32x8::new(b)
}

/// Adds 1 to each lane of `count` where `mask` is set (a set lane is all ones, -1 as an i32).
#[inline(always)]
fn count_where(count: &mut i32x8, mask: f32x8) {
    *count -= cast::<f32x8, i32x8>(mask);
}

/// Balls of at most this many in-ball candidates are ranked by counting; fuller ones are sorted.
const RANK_MAX: usize = 63;

/// Scans of at most this many entries are ranked in place, out-of-ball entries included (they
/// rank last); longer ones are first compacted to their in-ball entries.
const IN_PLACE_MAX: usize = 64;

/// The slot that takes every rank not kept.
const DUMP: usize = RANK_MAX;

/// A candidate list, ordered by distance to the tile's centre, and the scratch of one selection.
#[derive(Default)]
pub(crate) struct Candidates {
    /// Cloud indices and coordinates, padded to whole blocks.
    index: Vec<u32>,
    x: Vec<f32>,
    y: Vec<f32>,
    z: Vec<f32>,
    /// Squared distance of each candidate to the centre, ascending, padded with `+∞`. Entries
    /// with equal values are in index order.
    centre_sq: Vec<f32>,
    /// `0, 1, 2, …`: the list positions.
    position: Vec<u32>,
    /// Squared distances of the last member's scan, `+∞` outside its ball.
    d: Vec<f32>,
    /// The in-ball entries of a long scan, compacted: distances, list positions, cloud indices.
    ball_d: Vec<f32>,
    ball_p: Vec<u32>,
    ball_i: Vec<u32>,
    /// List positions by place in the answer (`DUMP` takes the places not kept).
    slot: Vec<u32>,
    /// The answer of a ball with more than `RANK_MAX` points, as sorted keys.
    long: Vec<u64>,
    /// The in-ball keys of the AVX-512 selection.
    #[cfg(target_arch = "x86_64")]
    packed: Vec<u64>,
    /// One row of the portable selection, before it is copied to the output.
    row_i: Vec<u32>,
    row_d: Vec<f32>,
}

impl Candidates {
    /// Replaces the list with the cloud points `indices`, ordered by (distance to `centre`,
    /// index), so that each member's scan can stop at its reach (see [`Candidates::row`]).
    pub(crate) fn set(&mut self, indices: &[u32], points: &[[f32; 3]], centre: &[f32; 3], order: &mut Vec<u64>) {
        order.clear();
        order.extend(indices.iter().map(|&i| pack(i, sq_dist(centre, &points[i as usize]))));
        if !dispatch::sort_keys(order) {
            order.sort_unstable();
        }
        let padded = indices.len().next_multiple_of(LANES);
        for v in [&mut self.x, &mut self.y, &mut self.z, &mut self.centre_sq] {
            v.clear();
        }
        self.index.clear();
        for (i, d) in order.iter().map(|&key| unpack(key)) {
            let [x, y, z] = points[i as usize];
            self.index.push(i);
            self.x.push(x);
            self.y.push(y);
            self.z.push(z);
            self.centre_sq.push(d);
        }
        // Padding: never within reach, and at an infinite distance from every query.
        for v in [&mut self.x, &mut self.y, &mut self.z, &mut self.centre_sq] {
            v.resize(padded, f32::INFINITY);
        }
        self.index.resize(padded, u32::MAX);
        if self.position.len() < padded {
            self.position = (0..padded as u32).collect();
        }
        self.d.resize(padded, f32::INFINITY);
        self.ball_d.resize(padded + LANES, f32::INFINITY);
        self.ball_p.resize(padded + LANES, 0);
        self.ball_i.resize(padded + LANES, u32::MAX);
        self.slot.resize(RANK_MAX + 1, 0);
    }

    /// Writes the row of `q` to `idx`/`dist` (its `k = idx.len()` slots): the nearest
    /// candidates with squared distance `< r2`, sorted by (distance, index), padded by
    /// repeating the nearest, or `fallback()` in every slot when the ball is empty; returns the
    /// count of true neighbours. `reach` bounds the distance from the centre of any candidate
    /// that can be in the answer (see [`crate::tiled`]; infinite for KNN), so the scan stops there.
    #[inline]
    pub(crate) fn row(
        &mut self,
        q: &[f32; 3],
        r2: f32,
        reach: f32,
        idx: &mut [MaybeUninit<u32>],
        dist: &mut [MaybeUninit<f32>],
        fallback: impl FnOnce() -> (u32, f32),
    ) -> u32 {
        if let Some((m, first)) = dispatch::k_nearest(self, q, r2, reach * reach, idx, dist) {
            return pad(m, first, fallback, idx, dist);
        }
        let k = idx.len();
        let (mut row_i, mut row_d) = (std::mem::take(&mut self.row_i), std::mem::take(&mut self.row_d));
        row_i.resize(k, 0);
        row_d.resize(k, 0.0);
        let m = self.k_nearest(q, r2, reach, &mut row_i, &mut row_d);
        for ((i, d), (&ri, &rd)) in idx.iter_mut().zip(dist.iter_mut()).zip(row_i.iter().zip(&row_d)).take(m) {
            i.write(ri);
            d.write(rd);
        }
        let first = (row_i[0], row_d[0]);
        (self.row_i, self.row_d) = (row_i, row_d);
        pad(m, first, fallback, idx, dist)
    }

    /// Writes to `idx`/`dist` the `k = idx.len()` nearest candidates to `q` with squared
    /// distance `< r2`, sorted by (distance, index), and returns how many there are (at most
    /// `k`, 0 when the ball is empty; the slots after them are left as they were).
    fn k_nearest(&mut self, q: &[f32; 3], r2: f32, reach: f32, idx: &mut [u32], dist: &mut [f32]) -> usize {
        let k = idx.len();
        let scan = self.within_reach(reach).next_multiple_of(LANES);
        let n = self.distances(q, r2, scan);
        if n == 0 {
            return 0;
        }
        if n > RANK_MAX {
            return self.sorted(k, scan, idx, dist);
        }
        let m = n.min(k);
        // The answer and the entry after it, which shows a tie across the cut.
        let top = (m + 1).min(n);
        let compacted = scan > IN_PLACE_MAX;
        let (d, p) = match compacted {
            false => (&self.d[..scan], &self.position[..scan]),
            true => {
                let padded = self.compact(scan);
                (&self.ball_d[..padded], &self.ball_p[..padded])
            }
        };
        dispatch::rank_by_distance_then_position(d, p, top, &mut self.slot);
        if self.write_answer(m, n, idx, dist) {
            return m;
        }
        // A tie across the cut: which of the tied entries are kept depends on their index, so
        // rank again by (distance, index).
        let (d, p, i) = match compacted {
            false => (&self.d[..scan], &self.position[..scan], &self.index[..scan]),
            true => {
                let padded = n.next_multiple_of(LANES);
                (&self.ball_d[..padded], &self.ball_p[..padded], &self.ball_i[..padded])
            }
        };
        rank_by_distance_then_index(d, p, i, m, &mut self.slot);
        for (s, &pos) in self.slot[..m].iter().enumerate() {
            (idx[s], dist[s]) = (self.index[pos as usize], self.d[pos as usize]);
        }
        m
    }

    /// Writes the `m` first places of `slot`, ranked by (distance, list position), to
    /// `idx`/`dist`, sorted by (distance, index). Returns false when the entry after them (of
    /// `n` in the ball) is at the same distance as the last: then the tie decides which
    /// entries belong to the answer, not only their order, and the caller ranks again.
    ///
    /// Equal distances meet often (points on a row of pixels, symmetric about the query's
    /// column, or duplicate points); within the answer, they only need their indices sorted.
    /// Duplicates, being at the same distance from the centre too, already are.
    #[inline]
    fn write_answer(&self, m: usize, n: usize, idx: &mut [u32], dist: &mut [f32]) -> bool {
        let mut misordered = false;
        let (mut prev_d, mut prev_i) = (f32::NAN, 0);
        for (s, &pos) in self.slot[..m].iter().enumerate() {
            let (i, d) = (self.index[pos as usize], self.d[pos as usize]);
            (idx[s], dist[s]) = (i, d);
            misordered |= (d == prev_d) & (i < prev_i);
            (prev_d, prev_i) = (d, i);
        }
        if n > m && self.d[self.slot[m] as usize] == prev_d {
            return false;
        }
        if misordered {
            sort_tied_indices(&mut idx[..m], &dist[..m]);
        }
        true
    }

    /// How many candidates lie within `reach` of the centre (a count over the sorted list,
    /// which vectorises, where a binary search would wait on each load). `reach` is inflated
    /// far beyond the rounding of its square.
    #[inline]
    fn within_reach(&self, reach: f32) -> usize {
        let (reach2, mut count) = (f32x8::splat(reach * reach), i32x8::ZERO);
        for at in (0..self.centre_sq.len()).step_by(LANES) {
            count_where(&mut count, block(&self.centre_sq, at).simd_le(reach2));
        }
        count.to_array().iter().sum::<i32>() as usize
    }

    /// Fills `d[..scan]` with the squared distances to `q`, `+∞` outside the ball (`≥ r2`, or
    /// past the list's end); returns how many are inside.
    #[inline]
    fn distances(&mut self, q: &[f32; 3], r2: f32, scan: usize) -> usize {
        let (qx, qy, qz) = (f32x8::splat(q[0]), f32x8::splat(q[1]), f32x8::splat(q[2]));
        let (r2, inf) = (f32x8::splat(r2), f32x8::splat(f32::INFINITY));
        let mut inside = 0;
        for at in (0..scan).step_by(LANES) {
            let (dx, dy, dz) = (qx - block(&self.x, at), qy - block(&self.y, at), qz - block(&self.z, at));
            // The expression of `sq_dist`, lane by lane (no fused multiply-add).
            let d = dx * dx + dy * dy + dz * dz;
            let keep = d.simd_lt(r2);
            self.d[at..at + LANES].copy_from_slice(&keep.select(d, inf).to_array());
            inside += keep.to_bitmask().count_ones() as usize;
        }
        inside
    }

    /// Moves the in-ball entries of `d[..scan]` to the front of the `ball_*` lists, in list
    /// order, padded with `+∞` to whole blocks; returns the padded length. Branchless: every
    /// entry is written, the cursor moves only past in-ball ones (in or out is close to random,
    /// so a branch would mispredict).
    fn compact(&mut self, scan: usize) -> usize {
        let mut n = 0;
        for (pos, (&i, &d)) in self.index[..scan].iter().zip(&self.d[..scan]).enumerate() {
            self.ball_d[n] = d;
            self.ball_p[n] = pos as u32;
            self.ball_i[n] = i;
            n += d.is_finite() as usize;
        }
        let padded = n.next_multiple_of(LANES);
        self.ball_d[n..padded].fill(f32::INFINITY);
        self.ball_i[n..padded].fill(u32::MAX);
        padded
    }

    /// The answer of a ball with more than [`RANK_MAX`] points: the `k` smallest keys, sorted.
    fn sorted(&mut self, k: usize, scan: usize, idx: &mut [u32], dist: &mut [f32]) -> usize {
        self.long.clear();
        let entries = self.index[..scan].iter().zip(&self.d[..scan]);
        self.long.extend(entries.filter(|(_, d)| d.is_finite()).map(|(&i, &d)| pack(i, d)));
        keep_best(&mut self.long, k);
        for ((key, i), d) in self.long.iter().zip(idx.iter_mut()).zip(dist.iter_mut()) {
            (*i, *d) = unpack(*key);
        }
        self.long.len()
    }
}

/// Pads a row whose first `m` slots are written, `first` being the nearest, by repeating it;
/// with `m == 0`, every slot gets `fallback()`. Returns the count `m`.
#[inline]
fn pad(
    m: usize,
    first: (u32, f32),
    fallback: impl FnOnce() -> (u32, f32),
    idx: &mut [MaybeUninit<u32>],
    dist: &mut [MaybeUninit<f32>],
) -> u32 {
    let (pi, pd) = if m > 0 { first } else { fallback() };
    for (i, d) in idx.iter_mut().zip(dist.iter_mut()).skip(m) {
        i.write(pi);
        d.write(pd);
    }
    m as u32
}

/// Sorts the indices within each run of equal distances of a row sorted by distance (an
/// insertion sort: the runs are short).
fn sort_tied_indices(idx: &mut [u32], dist: &[f32]) {
    for s in 1..idx.len() {
        let mut t = s;
        while t > 0 && dist[t - 1] == dist[t] && idx[t - 1] > idx[t] {
            idx.swap(t - 1, t);
            t -= 1;
        }
    }
}

/// `LATER[o]`: the lanes after lane `o`, as a mask.
const LATER: [[i32; LANES]; LANES] = {
    let mut masks = [[0; LANES]; LANES];
    let mut o = 0;
    while o < LANES {
        let mut l = o + 1;
        while l < LANES {
            masks[o][l] = -1;
            l += 1;
        }
        o += 1;
    }
    masks
};

/// Writes to `slot[r]` the list position `p[e]` of the entry `e` of `d` that ranks `r`-th by
/// (distance, position in `d`), for `r < top`; other ranks go to [`DUMP`]. The ranks have no
/// ties, so this is one pass of compares: an entry before `e` counts when its distance is at
/// most `e`'s, one after it when it is smaller. `+∞` entries rank after every finite one.
#[inline]
fn rank_by_distance_then_position(d: &[f32], p: &[u32], top: usize, slot: &mut [u32]) {
    for at in (0..d.len()).step_by(LANES) {
        let di = block(d, at);
        let mut rank = i32x8::ZERO;
        for &dj in &d[..at] {
            count_where(&mut rank, f32x8::splat(dj).simd_le(di));
        }
        for (o, &dj) in d[at..at + LANES].iter().enumerate() {
            let dj = f32x8::splat(dj);
            let later = cast::<i32x8, f32x8>(i32x8::new(LATER[o]));
            count_where(&mut rank, later.select(dj.simd_le(di), dj.simd_lt(di)));
        }
        for &dj in &d[at + LANES..] {
            count_where(&mut rank, f32x8::splat(dj).simd_lt(di));
        }
        place(rank.to_array(), &p[at..at + LANES], top, slot);
    }
}

/// Writes each list position `p[l]` of a block to `slot[ranks[l]]` when that rank is below
/// `top`, else to [`DUMP`].
#[inline]
fn place(ranks: [i32; LANES], p: &[u32], top: usize, slot: &mut [u32]) {
    for (&r, &pos) in ranks.iter().zip(p) {
        let r = r as usize;
        slot[if r < top { r } else { DUMP }] = pos;
    }
}

/// As [`rank_by_distance_then_position`] for the `m` first places, ranking by (distance, cloud
/// index `i`): the fallback when a tie crosses the `m`-th place, so that the index decides which
/// entries are kept. Padding entries are `+∞` with index `u32::MAX`, so they rank last.
#[inline]
fn rank_by_distance_then_index(d: &[f32], p: &[u32], i: &[u32], m: usize, slot: &mut [u32]) {
    // Indices compared as signed i32 after flipping the top bit, which keeps their order.
    let flip = |x: u32| (x ^ 0x8000_0000) as i32;
    for at in (0..d.len()).step_by(LANES) {
        let di = block(d, at);
        let ii = i32x8::new(std::array::from_fn(|l| flip(i[at + l])));
        let mut rank = i32x8::ZERO;
        for (&dj, &ij) in d.iter().zip(i) {
            let dj = f32x8::splat(dj);
            let index_below = cast::<i32x8, f32x8>(i32x8::splat(flip(ij)).simd_lt(ii));
            count_where(&mut rank, dj.simd_lt(di) | (dj.simd_eq(di) & index_below));
        }
        place(rank.to_array(), &p[at..at + LANES], m, slot);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::StdRng;
    use rand::{RngExt, SeedableRng};

    /// Distances with ties and `+∞` (out-of-ball) entries, in whole blocks.
    fn distances(rng: &mut StdRng, blocks: usize) -> Vec<f32> {
        (0..blocks * LANES)
            .map(|_| match rng.random_range(0..10) {
                0..2 => f32::INFINITY,
                2..4 => rng.random_range(0..4) as f32 * 0.25,
                _ => rng.random_range(0.0..1.0),
            })
            .collect()
    }

    /// One random case: whole blocks of distances, and how many of them are finite.
    fn random_case(rng: &mut StdRng) -> (Vec<f32>, usize) {
        let blocks = rng.random_range(1..9);
        let d = distances(rng, blocks);
        let finite = d.iter().filter(|x| x.is_finite()).count();
        (d, finite)
    }

    /// The reference: a stable sort by distance is (distance, position) order.
    fn reference(d: &[f32], top: usize) -> Vec<u32> {
        let mut order: Vec<u32> = (0..d.len() as u32).collect();
        order.sort_by(|&a, &b| d[a as usize].total_cmp(&d[b as usize]));
        order.truncate(top);
        order
    }

    #[test]
    fn ranking_by_distance_then_position_is_a_stable_sort() {
        let mut rng = StdRng::seed_from_u64(3);
        for case in 0..300 {
            let (d, finite) = random_case(&mut rng);
            let top = rng.random_range(0..=finite.min(RANK_MAX));
            let p: Vec<u32> = (0..d.len() as u32).collect();
            let want = reference(&d, top);
            let mut slot = vec![u32::MAX; RANK_MAX + 1];
            rank_by_distance_then_position(&d, &p, top, &mut slot);
            assert_eq!(slot[..top], want[..], "portable, case {case}");
            #[cfg(target_arch = "x86_64")]
            if std::is_x86_feature_detected!("avx2") {
                let mut slot = vec![u32::MAX; RANK_MAX + 1];
                // SAFETY: the CPU has AVX2.
                unsafe { avx2::rank_by_distance_then_position(&d, &p, top, &mut slot) };
                assert_eq!(slot[..top], want[..], "AVX2, case {case}");
            }
        }
    }

    #[test]
    fn ranking_by_distance_then_index_breaks_ties_by_index() {
        let mut rng = StdRng::seed_from_u64(4);
        for case in 0..300 {
            let (d, finite) = random_case(&mut rng);
            let m = rng.random_range(0..=finite.min(RANK_MAX));
            let mut index: Vec<u32> = (0..d.len() as u32).collect();
            for i in (1..index.len()).rev() {
                index.swap(i, rng.random_range(0..=i));
            }
            let p: Vec<u32> = (0..d.len() as u32).collect();
            let mut want = p.clone();
            want.sort_by(|&a, &b| {
                d[a as usize].total_cmp(&d[b as usize]).then(index[a as usize].cmp(&index[b as usize]))
            });
            let mut slot = vec![u32::MAX; RANK_MAX + 1];
            rank_by_distance_then_index(&d, &p, &index, m, &mut slot);
            assert_eq!(slot[..m], want[..m], "case {case}");
        }
    }

    #[test]
    fn tied_indices_are_sorted_within_runs_only() {
        let dist = [0.1, 0.2, 0.2, 0.2, 0.3, 0.4, 0.4];
        let mut idx = [9, 7, 3, 5, 1, 8, 2];
        sort_tied_indices(&mut idx, &dist);
        assert_eq!(idx, [9, 3, 5, 7, 1, 2, 8]);
    }
}
