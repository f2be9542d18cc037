//! Ball queries: the adaptive-radius query of ACA (paper Eq. (4)), the fixed-radius query, and
//! the first-K query of PointNet++ set abstraction ([`ball_query_first_k`]).
//!
//! Semantics (of the first two): a point is inside the ball when `‖p − q‖² < r²` (strict, as
//! PointNet++'s `ball_query` kernel); the row holds the `K` nearest inside points sorted by
//! (distance, index), padded to `K` by repeating the nearest; an empty ball falls back to the
//! single nearest point of the cloud repeated `K` times, with a count of 0. This differs from
//! PointNet++, which takes the first `K` hits in index order and returns point 0 for an empty
//! ball; the nearest-first choice is ACA's (docs/design.md, "ACA").

use kiddo::SquaredEuclidean;

use crate::checks::{check_k, check_queries, check_radius};
use crate::cloud::{PointIndex, sq_dist};
use crate::error::{GeomError, Result};
use crate::neighbourhood::{Neighbourhoods, fill_row, par_rows};
use crate::tiled::{QueryLayout, tiled_query};

/// Eq. (4), the neighbour set of ACA: for each query `q_i` with its own radius `r_i`, the `K`
/// nearest points of `cloud` with `‖p − q_i‖ < r_i`.
///
/// `queries: [M]`, `radii: [M]` → [`Neighbourhoods`] `[M × K]`. `layout` says how the queries
/// are ordered ([`QueryLayout::image`] for one pixel per query, row-major), which only affects
/// speed. Errors on K = 0, a radius that is negative or not finite, a non-finite query, or
/// `radii.len() != queries.len()`.
pub fn adaptive_ball_query(
    cloud: &PointIndex,
    queries: &[[f32; 3]],
    radii: &[f32],
    k: usize,
    layout: QueryLayout,
) -> Result<Neighbourhoods> {
    let k = check_k(k, queries.len())?;
    if radii.len() != queries.len() {
        return Err(GeomError::RadiusCountMismatch { queries: queries.len(), radii: radii.len() });
    }
    radii.iter().enumerate().try_for_each(|(i, &r)| check_radius(i, r))?;
    check_queries(queries)?;
    Ok(tiled_query(cloud, queries, |i| radii[i], k, layout))
}

/// The fixed-radius ball query of PointNet++ set abstraction, with the padding and fallback of
/// [`adaptive_ball_query`]: `queries: [M]` → `[M × K]`.
pub fn ball_query(
    cloud: &PointIndex,
    queries: &[[f32; 3]],
    radius: f32,
    k: usize,
    layout: QueryLayout,
) -> Result<Neighbourhoods> {
    let k = check_k(k, queries.len())?;
    check_radius(0, radius)?;
    check_queries(queries)?;
    Ok(tiled_query(cloud, queries, |_| radius, k, layout))
}

/// The ball query of PointNet++'s CUDA kernel (`ball_query_gpu.cu`), as PMP-Net's set
/// abstraction groups: for each query, the *first* `K` points of `cloud` in index order with
/// `‖p − q‖ < r` (not the `K` nearest), the first hit repeated to fill `K`. The cloud's order is
/// random in PMP-Net, so on a dense cloud the group is a random sample of the whole ball, where
/// [`ball_query`] would keep only its core.
///
/// `queries: [M]` → `[M × K]`, each row in increasing index order; `sq_dists` are the slots'
/// squared distances and `counts[i]` the true hits (at most K). An empty ball (possible only
/// when the query is not a cloud point) falls back to the nearest point repeated, count 0, as
/// [`ball_query`]; the kernel would return point 0 there. Errors as [`ball_query`].
pub fn ball_query_first_k(cloud: &PointIndex, queries: &[[f32; 3]], radius: f32, k: usize) -> Result<Neighbourhoods> {
    let k = check_k(k, queries.len())?.get();
    check_radius(0, radius)?;
    check_queries(queries)?;
    let points = cloud.points();
    let r2 = radius * radius;
    // A small cloud is scanned in index order, each scan stopping at its K-th hit: at
    // PMP-Net's sizes (1,024 and 512 points, radii covering much of the cloud) the tree
    // returned hundreds of hits per query to keep 32.
    if let Some(soa) = cloud.lanes() {
        return Ok(par_rows(queries.len(), k, |i, hits, idx, dist| {
            let q = &queries[i];
            soa.first_in_ball(q, r2, k, hits);
            first_k_row(hits, k, |j| sq_dist(q, &points[j as usize]), || cloud.nearest(q, None), idx, dist)
        }));
    }
    // kiddo's `within` may include the boundary; the strict test below decides.
    let probe = r2 * (1.0 + 1e-5) + f32::MIN_POSITIVE;
    Ok(par_rows(queries.len(), k, |i, hits, idx, dist| {
        let q = &queries[i];
        hits.extend(
            cloud
                .tree()
                .query(q)
                .within::<SquaredEuclidean<f32>>(probe)
                .unsorted()
                .execute()
                .iter()
                .filter(|h| sq_dist(q, &points[h.item as usize]) < r2)
                .map(|h| h.item as u64),
        );
        first_k_row(hits, k, |j| sq_dist(q, &points[j as usize]), || cloud.nearest(q, None), idx, dist)
    }))
}

/// Writes one row of [`ball_query_first_k`] from the unordered in-ball indices `hits`: the `k`
/// lowest in increasing order, padded with the first. Shared with the brute-force reference.
pub(crate) fn first_k_row(
    hits: &mut [u64],
    k: usize,
    sq_dist_of: impl Fn(u32) -> f32,
    fallback: impl FnOnce() -> (u32, f32),
    idx: &mut [u32],
    dist: &mut [f32],
) -> u32 {
    let n = hits.len().min(k);
    if hits.len() > k {
        hits.select_nth_unstable(k - 1);
    }
    let first = &mut hits[..n];
    first.sort_unstable();
    fill_row(first.iter().map(|&j| (j as u32, sq_dist_of(j as u32))), fallback, idx, dist)
}
