//! The engine behind the ball and KNN queries: queries are grouped into small spatial tiles that
//! share one tree search, then each query scans only its tile's candidates.
//!
//! Exactness. For a group with centroid `c`, members within `t` of `c`, largest radius `r̂`, and
//! `d_K(c)` the distance from `c` to its K-th nearest point: a member `q` at `δ = ‖q − c‖ ≤ t`
//! with radius `r` has K points within `d_K(c) + δ` (triangle inequality), so when that is below
//! `r` they are all in its ball, and every one of its K nearest in-ball points `p` satisfies
//! `‖p − q‖ ≤ min(r, d_K(c) + δ)`, hence `‖p − c‖ ≤ min(r, d_K(c) + δ) + δ`, which is at most
//! `min(r̂, d_K(c) + t) + t` for the whole group. So the candidates within that reach of `c`
//! contain every answer, ties included, and each member's scan stops at its own reach; when a
//! scan finds the ball empty, the bound was `r` and the ball is truly empty. One `within(r̂ + t)`
//! search fetches a superset; when it holds more than 2K points, `d_K(c)` is read off it and the
//! set is tightened. Selection orders by (distance, index), with distances computed by the same
//! expression as the brute-force scan ([`crate::scan`], [`crate::candidates`]), so rows are
//! bit-identical to [`crate::brute_force`], ties included.
//!
//! Speed. A tile across a depth edge holds far-apart surfaces and would fetch a large candidate
//! set for every member: such groups are split in two along their widest axis until each is
//! compact compared with its search radius.

use std::mem::MaybeUninit;
use std::num::NonZeroUsize;

use kiddo::SquaredEuclidean;
use rayon::prelude::*;

use crate::candidates::Candidates;
use crate::cloud::{PointIndex, sq_dist};
use crate::neighbourhood::Neighbourhoods;
use crate::scan::{pack, unpack};

/// How the queries are laid out, which decides how they are grouped into tiles.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct QueryLayout {
    width: usize,
    band_rows: usize,
    tile_cols: usize,
}

impl QueryLayout {
    /// Queries in no known spatial order: tiles of 8 consecutive queries (still exact; fastest
    /// when consecutive queries are near each other).
    pub fn list() -> Self {
        Self { width: 8, band_rows: 1, tile_cols: 8 }
    }

    /// Row-major pixels of an image `width` pixels wide (e.g. the back-projected depth of one
    /// stage): tiles of 8×8 pixels.
    pub fn image(width: usize) -> Self {
        Self { width: width.max(1), band_rows: 8, tile_cols: 8 }
    }
}

#[derive(Default)]
struct Scratch {
    members: Vec<u32>,
    /// Member ranges still to process (tiles split at depth edges).
    work: Vec<(usize, usize)>,
    /// Cloud indices of the current group's candidates.
    candidates: Vec<u32>,
    soa: Candidates,
    found: Vec<u64>,
}

/// Runs the query for every row, bands of the layout in parallel on the current rayon pool.
/// `radius(i)` is query `i`'s ball radius (`f32::INFINITY` for plain KNN). Inputs are validated
/// by the callers.
pub(crate) fn tiled_query<R>(
    cloud: &PointIndex,
    queries: &[[f32; 3]],
    radius: R,
    k: NonZeroUsize,
    layout: QueryLayout,
) -> Neighbourhoods
where
    R: Fn(usize) -> f32 + Sync,
{
    let (kk, m) = (k.get(), queries.len());
    let band = layout.width * layout.band_rows;
    // The rows are written once each, straight into uninitialised buffers: zeroing 2·M·K
    // values first would cost a pass over memory as long as the writes themselves.
    let mut indices: Vec<u32> = Vec::with_capacity(m * kk);
    let mut sq_dists: Vec<f32> = Vec::with_capacity(m * kk);
    let mut counts = vec![0u32; m];
    indices.spare_capacity_mut()[..m * kk]
        .par_chunks_mut(band * kk)
        .zip(sq_dists.spare_capacity_mut()[..m * kk].par_chunks_mut(band * kk))
        .zip(counts.par_chunks_mut(band))
        .enumerate()
        .for_each_init(Scratch::default, |s, (b, ((idx, dist), cnt))| {
            let start = b * band;
            let mut written = 0;
            for col0 in (0..layout.width).step_by(layout.tile_cols) {
                s.members.clear();
                for r in 0..layout.band_rows {
                    for c in col0..(col0 + layout.tile_cols).min(layout.width) {
                        let j = r * layout.width + c;
                        if j < cnt.len() {
                            s.members.push(j as u32);
                        }
                    }
                }
                if !s.members.is_empty() {
                    written += s.members.len();
                    let rows = Rows { idx: &mut *idx, dist: &mut *dist, cnt: &mut *cnt };
                    tile(cloud, &queries[start..], |j| radius(start + j), k, s, rows);
                }
            }
            // The tiles are disjoint (each (row, column) of the band is listed once), so
            // covering the band's length means every row of it was written.
            assert_eq!(written, cnt.len(), "the tiles of band {b} cover its rows");
        });
    // SAFETY: every band wrote each of its rows in full (asserted above; a panic there
    // propagates out of the parallel loop before this point).
    unsafe {
        indices.set_len(m * kk);
        sq_dists.set_len(m * kk);
    }
    Neighbourhoods { k: kk, indices, sq_dists, counts }
}

/// The output rows of one band, not yet written.
struct Rows<'a> {
    idx: &'a mut [MaybeUninit<u32>],
    dist: &'a mut [MaybeUninit<f32>],
    cnt: &'a mut [u32],
}

/// A group whose members lie further than this fraction of the group's radius from their
/// centroid is split in two (a tile across a depth edge holds two far-apart surfaces).
const SPLIT_SPREAD: f32 = 0.5;

fn tile(
    cloud: &PointIndex,
    queries: &[[f32; 3]],
    radius: impl Fn(usize) -> f32,
    k: NonZeroUsize,
    s: &mut Scratch,
    out: Rows<'_>,
) {
    let Scratch { members, work, candidates, soa, found } = s;
    let kk = k.get();
    work.clear();
    work.push((0, members.len()));
    // The last empty ball's nearest point, which bounds the next one's search (the tile's
    // queries are neighbours, so their nearest points are near each other).
    let mut hint = None;
    while let Some((a, b)) = work.pop() {
        let group = &mut members[a..b];
        let (c, spread) = centre_and_spread(queries, group);
        let r_hat = max_over(group, &radius);
        // The search scale: the radius, or for KNN the centre's K-th neighbour distance.
        // A cloud of at most K points is taken whole, so there is nothing to split for.
        let scale = match cloud.len() > kk {
            false => None,
            true if r_hat.is_finite() => Some(r_hat),
            true => Some(kth_distance(cloud, &c, k)),
        };
        if let Some(scale) = scale
            && group.len() > 1
            && spread > SPLIT_SPREAD * scale
        {
            let mid = a + split(queries, group);
            work.push((a, mid));
            work.push((mid, b));
            continue;
        }
        let d_k = gather(cloud, &Group { centre: c, spread, r_hat, scale }, k, candidates, found);
        soa.set(candidates, cloud.points(), &c, found);
        for &j in group.iter() {
            let j = j as usize;
            let q = &queries[j];
            let r = radius(j);
            // The member's answer lies within min(r, d_K(c) + δ) of it, δ = ‖q − c‖ (see the
            // module documentation), so within that plus δ of the centre.
            let delta = sq_dist(q, &c).sqrt();
            let bound = d_k.map_or(r, |d_k| r.min(d_k + delta));
            let reach = (bound + delta) * (1.0 + 1e-4) + 1e-6;
            let slots = j * kk..(j + 1) * kk;
            let (idx, dist) = (&mut out.idx[slots.clone()], &mut out.dist[slots]);
            let nearest = || {
                let found = cloud.nearest(q, hint);
                hint = Some(found.0);
                found
            };
            out.cnt[j] = soa.row(q, r * r, reach, idx, dist, nearest);
        }
    }
}

/// The centroid of a group of queries and the largest member distance from it.
fn centre_and_spread(queries: &[[f32; 3]], group: &[u32]) -> ([f32; 3], f32) {
    // Four running sums, so that the additions overlap.
    let mut sums = [[0.0f64; 3]; 4];
    for (n, &j) in group.iter().enumerate() {
        for (a, x) in sums[n % 4].iter_mut().zip(queries[j as usize]) {
            *a += x as f64;
        }
    }
    let c = std::array::from_fn(|a| (sums.iter().map(|s| s[a]).sum::<f64>() / group.len() as f64) as f32);
    let spread = max_over(group, |j| sq_dist(&c, &queries[j])).sqrt();
    (c, spread)
}

/// The largest `value(j)` over the members `j` of `group` (0 for none; values are finite),
/// with four running maxima, so that the compares overlap.
fn max_over(group: &[u32], value: impl Fn(usize) -> f32) -> f32 {
    let mut m = [0.0f32; 4];
    let blocks = group.chunks_exact(4);
    for &j in blocks.remainder() {
        m[0] = m[0].max(value(j as usize));
    }
    for block in blocks {
        for (m, &j) in m.iter_mut().zip(block) {
            let v = value(j as usize);
            if v > *m {
                *m = v;
            }
        }
    }
    m[0].max(m[1]).max(m[2].max(m[3]))
}

/// Partitions `group` in place at the midpoint of its widest axis; returns the size of the
/// lower part, which is in `1..group.len()` whenever the members are not all equal.
fn split(queries: &[[f32; 3]], group: &mut [u32]) -> usize {
    let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
    for &j in group.iter() {
        for a in 0..3 {
            lo[a] = lo[a].min(queries[j as usize][a]);
            hi[a] = hi[a].max(queries[j as usize][a]);
        }
    }
    let axis = (0..3).max_by(|&x, &y| (hi[x] - lo[x]).total_cmp(&(hi[y] - lo[y]))).unwrap_or(0);
    let mid = 0.5 * (lo[axis] + hi[axis]);
    let mut n = 0;
    for i in 0..group.len() {
        if queries[group[i] as usize][axis] < mid {
            group.swap(i, n);
            n += 1;
        }
    }
    n.clamp(1, group.len() - 1)
}

/// Distance from `c` to its K-th nearest point of the cloud (the cloud has more than K points).
fn kth_distance(cloud: &PointIndex, c: &[f32; 3], k: NonZeroUsize) -> f32 {
    let hits = cloud.tree().query(c).nearest_n::<SquaredEuclidean<f32>>(k).execute();
    hits.iter().map(|h| sq_dist(c, &cloud.points()[h.item as usize])).fold(0.0, f32::max).sqrt()
}

/// What the candidate search of a group needs to know of it.
#[derive(Clone, Copy)]
struct Group {
    /// The centroid `c` of the members.
    centre: [f32; 3],
    /// The largest member distance `t` from `c`.
    spread: f32,
    /// The largest radius `r̂`, infinite for KNN.
    r_hat: f32,
    /// `None` for a cloud of at most K points (all of it is taken), else `r̂`, or `d_K(c)` for
    /// KNN.
    scale: Option<f32>,
}

/// Collects into `candidates` every point any member of `group` can need: see the module
/// documentation. Returns `d_K(c)` when it is known (KNN, or a ball search that found more than
/// 2K points).
fn gather(
    cloud: &PointIndex,
    group: &Group,
    k: NonZeroUsize,
    candidates: &mut Vec<u32>,
    keys: &mut Vec<u64>,
) -> Option<f32> {
    let (points, tree, kk) = (cloud.points(), cloud.tree(), k.get());
    let Group { centre: c, spread, r_hat, scale } = *group;
    let c = &c;
    // Inflated a little so rounding in the bound never drops a candidate.
    let inflate = |r: f32| r * (1.0 + 1e-4) + 1e-6;
    candidates.clear();
    let Some(scale) = scale else {
        candidates.extend(0..points.len() as u32);
        return None;
    };
    // Ball: everything is within r̂ + t. KNN: within d_K(c) + 2t.
    let reach = inflate(if r_hat.is_finite() { r_hat + spread } else { scale + 2.0 * spread });
    let within = tree.query(c).within::<SquaredEuclidean<f32>>(reach * reach).unsorted();
    within.visit(|h| candidates.push(h.item));
    // With more than K candidates, c's K nearest are among them: tighten to
    // min(d_K(c) + t, r̂) + t.
    if r_hat.is_finite() && candidates.len() > 2 * kk {
        keys.clear();
        keys.extend(candidates.iter().map(|&i| pack(i, sq_dist(c, &points[i as usize]))));
        let (_, kth, _) = keys.select_nth_unstable(kk - 1);
        let d_k = unpack(*kth).1.sqrt();
        let tight = inflate((d_k + spread).min(r_hat) + spread);
        let t2 = tight * tight;
        candidates.clear();
        candidates.extend(keys.iter().map(|&key| unpack(key)).filter(|&(_, d)| d <= t2).map(|(i, _)| i));
        return Some(d_k);
    }
    r_hat.is_infinite().then_some(scale)
}
