//! The argument checks every neighbour search of this crate makes before it allocates or
//! searches, and the bounds they enforce: one place, so KNN, the ball queries and three-NN
//! refuse the same inputs with the same [`GeomError`].

use std::num::NonZeroUsize;

use crate::error::{GeomError, Result};

/// The most neighbours one query may ask for. PointNet++ groups 16–64 and ACA 16; the bound
/// only keeps a mistaken value from allocating `queries × k` slots.
pub const MAX_K: usize = 4096;

/// The most slots (`queries × k`) one search may return: 2³¹, 8 GiB of indices and as much of
/// distances.
pub const MAX_NEIGHBOUR_SLOTS: usize = 1 << 31;

/// `k` of a search of `queries` queries: at least 1, at most [`MAX_K`], and `queries × k` at
/// most [`MAX_NEIGHBOUR_SLOTS`].
pub(crate) fn check_k(k: usize, queries: usize) -> Result<NonZeroUsize> {
    let nz = NonZeroUsize::new(k).ok_or(GeomError::ZeroK)?;
    if k > MAX_K {
        return Err(GeomError::KTooLarge { k, max: MAX_K });
    }
    if queries.checked_mul(k).is_none_or(|slots| slots > MAX_NEIGHBOUR_SLOTS) {
        return Err(GeomError::TooManySlots { queries, k, max: MAX_NEIGHBOUR_SLOTS });
    }
    Ok(nz)
}

/// A search radius: finite and ≥ 0 (`index` names the query it belongs to).
pub(crate) fn check_radius(index: usize, radius: f32) -> Result<()> {
    if radius.is_finite() && radius >= 0.0 { Ok(()) } else { Err(GeomError::BadRadius { index, radius }) }
}

/// A searched cloud: at least one point, at most `u32::MAX` (indices are `u32`), every
/// coordinate finite ([`GeomError::NonFinitePoint`] names the first that is not).
pub(crate) fn check_cloud(points: &[[f32; 3]]) -> Result<()> {
    if points.is_empty() {
        return Err(GeomError::EmptyCloud);
    }
    if points.len() > u32::MAX as usize {
        return Err(GeomError::Tree(format!("{} points exceed the u32 index range", points.len())));
    }
    match points.iter().position(|p| p.iter().any(|c| !c.is_finite())) {
        Some(index) => Err(GeomError::NonFinitePoint { index, point: points[index] }),
        None => Ok(()),
    }
}

/// Fails on the first non-finite query point, naming its index.
pub(crate) fn check_queries(queries: &[[f32; 3]]) -> Result<()> {
    match queries.iter().position(|q| q.iter().any(|c| !c.is_finite())) {
        Some(index) => Err(GeomError::NonFiniteQuery { index, point: queries[index] }),
        None => Ok(()),
    }
}
