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

/// A candidate list in structure-of-arrays form, so the distance loop of
/// [`Candidates::k_smallest`] vectorises. It computes `sq_dist` with the same expression as the
/// scalar scan and orders by (distance, index) as the packed keys do, so its rows are
/// bit-identical to [`k_smallest`]'s whatever the candidates' order.
#[derive(Default)]
pub(crate) struct Candidates {
    index: Vec<u32>,
    x: Vec<f32>,
    y: Vec<f32>,
    z: Vec<f32>,
    d: Vec<f32>,
    /// Distance of each candidate to the centre, ascending.
    centre_dist: Vec<f32>,
    /// The in-ball candidates of the last member scanned: squared distances and indices.
    ball_d: Vec<f32>,
    ball_i: Vec<u32>,
    /// Its best keys, nearest first: `RANK_MAX + 1` places by rank,
    keys: Vec<u64>,
    /// or a sorted list when more than `RANK_MAX` are in the ball.
    long: Vec<u64>,
}

impl Candidates {
    /// Replaces the list with `pairs`, ordered by distance to `centre`, so that each member's
    /// scan can stop at its reach (see [`Candidates::k_smallest`]).
    pub(crate) fn set(&mut self, pairs: &[(u32, [f32; 3])], centre: &[f32; 3], order: &mut Vec<u64>) {
        order.clear();
        order.extend(pairs.iter().enumerate().map(|(pos, (_, p))| pack(pos as u32, sq_dist(centre, p))));
        order.sort_unstable();
        self.index.clear();
        self.x.clear();
        self.y.clear();
        self.z.clear();
        self.centre_dist.clear();
        self.centre_dist.extend(order.iter().map(|&key| unpack(key).1.sqrt()));
        for &(i, [x, y, z]) in order.iter().map(|&key| &pairs[unpack(key).0 as usize]) {
            self.index.push(i);
            self.x.push(x);
            self.y.push(y);
            self.z.push(z);
        }
        self.d.resize(pairs.len(), 0.0);
        self.ball_d.resize(pairs.len() + LANES, 0.0);
        self.ball_i.resize(pairs.len() + LANES, 0);
        self.keys.resize(RANK_MAX + 1, 0);
    }

    /// As [`k_smallest`] over this list: the `k` nearest to `q` with squared distance `< r2`,
    /// as packed keys sorted nearest first (at most `k`; empty when the ball is). `reach`
    /// bounds the distance from the centre of any candidate that can be in the ball
    /// (`r + ‖q − centre‖`, slightly inflated; infinite for KNN), so the scan stops there.
    #[inline]
    pub(crate) fn k_smallest(&mut self, q: &[f32; 3], k: usize, r2: f32, reach: f32) -> &[u64] {
        let [qx, qy, qz] = *q;
        let cut = self.centre_dist.partition_point(|&d| d <= reach);
        let d = &mut self.d[..cut];
        for (((d, x), y), z) in d.iter_mut().zip(&self.x).zip(&self.y).zip(&self.z) {
            let (dx, dy, dz) = (qx - x, qy - y, qz - z);
            *d = dx * dx + dy * dy + dz * dz;
        }
        // Branchless compaction of the in-ball candidates: every slot is written, the cursor
        // moves only past accepted ones (in/out is close to random, so a branch would
        // mispredict). The buffers are padded to whole vectors with infinite distances.
        let (bd, bi) = (&mut self.ball_d[..cut + LANES], &mut self.ball_i[..cut + LANES]);
        let mut n = 0;
        for (&i, &d) in self.index.iter().zip(d.iter()) {
            bd[n] = d;
            bi[n] = i;
            n += (d < r2) as usize;
        }
        let padded = n.next_multiple_of(LANES);
        bd[n..padded].fill(f32::INFINITY);
        let (bd, bi) = (&bd[..padded], &bi[..n]);
        let m = n.min(k);
        if n > RANK_MAX {
            let long = &mut self.long;
            long.clear();
            long.extend(bi.iter().zip(bd).map(|(&i, &d)| pack(i, d)));
            keep_best(long, k);
            return long;
        }
        // Each key's rank by distance alone is its place in the answer, found with compares of
        // f32 that vectorise (the packed u64 keys do not, before AVX-512). Equal distances give
        // equal ranks; the check below catches that, and the ranking by (distance, index) after
        // it breaks the tie by index.
        let (mut mask, mut hits) = (0u64, 0);
        for (&i, &di) in bi.iter().zip(bd) {
            let rank = bd.iter().map(|&dj| (dj < di) as u32).sum::<u32>() as usize;
            let slot = if rank < m { rank } else { RANK_MAX };
            self.keys[slot] = pack(i, di);
            mask |= 1 << slot;
            hits += (rank < m) as usize;
        }
        // Without ties, exactly `m` keys rank below `m`, one in each place. A tie either leaves
        // a place empty or, at place `m − 1`, puts two keys in it.
        let full = (1u64 << m) - 1;
        if hits == m && mask & full == full {
            return &self.keys[..m];
        }
        // A tie: rank by (distance, index), still vectorised (duplicate points, which sampling
        // with replacement produces, make this common).
        let bi_padded = &mut self.ball_i[..padded];
        bi_padded[n..].fill(u32::MAX);
        for (&i, &di) in bi_padded.iter().zip(bd).take(n) {
            let rank = bd
                .iter()
                .zip(bi_padded.iter())
                .map(|(&dj, &ij)| ((dj < di) | ((dj == di) & (ij < i))) as u32)
                .sum::<u32>() as usize;
            self.keys[if rank < m { rank } else { RANK_MAX }] = pack(i, di);
        }
        &self.keys[..m]
    }
}

/// Balls of at most this many candidates are ranked by [`Candidates::k_smallest`]'s vectorised
/// count (one slot more takes the ranks beyond `k`); fuller ones are sorted by [`keep_best`].
const RANK_MAX: usize = 63;

/// The candidate lists are padded to a multiple of this many entries.
const LANES: usize = 8;
