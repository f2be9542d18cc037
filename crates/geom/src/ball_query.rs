//! Ball queries: the adaptive-radius query of ACA (paper Eq. (4)) and the fixed-radius query of
//! PointNet++ set abstraction (paper "Ball Query").
//!
//! Semantics (shared by both): a point is inside the ball when `‖p − q‖² < r²` (strict, as
//! PointNet++'s `ball_query` kernel); the row holds the `K` nearest inside points sorted by
//! (distance, index), padded to `K` by repeating the nearest; an empty ball falls back to the
//! single nearest point of the cloud repeated `K` times, with a count of 0. This differs from
//! PointNet++, which takes the first `K` hits in index order and returns point 0 for an empty
//! ball (`architecture.md` §3.3); the nearest-first choice is the one SPEC §4 item 5 fixes.

use std::num::NonZeroUsize;

use crate::cloud::{PointIndex, check_queries};
use crate::error::{GeomError, Result};
use crate::neighbourhood::Neighbourhoods;
use crate::tiled::{QueryLayout, tiled_query};

pub(crate) fn check_k(k: usize) -> Result<NonZeroUsize> {
    NonZeroUsize::new(k).ok_or(GeomError::ZeroK)
}

pub(crate) fn check_radius(index: usize, radius: f32) -> Result<()> {
    if radius.is_finite() && radius >= 0.0 { Ok(()) } else { Err(GeomError::BadRadius { index, radius }) }
}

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
    let k = check_k(k)?;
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
    let k = check_k(k)?;
    check_radius(0, radius)?;
    check_queries(queries)?;
    Ok(tiled_query(cloud, queries, |_| radius, k, layout))
}
