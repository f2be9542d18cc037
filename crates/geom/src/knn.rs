//! K nearest neighbours (paper "KNN"; also the 3-NN of PointNet++ feature propagation).

use crate::checks::{check_k, check_queries};
use crate::cloud::PointIndex;
use crate::error::Result;
use crate::neighbourhood::Neighbourhoods;
use crate::tiled::{QueryLayout, tiled_query};

/// The `K` nearest points of `cloud` to each query, sorted by (distance, index):
/// `queries: [M]` → `[M × K]`. When the cloud has fewer than `K` points the row is padded by
/// repeating the nearest and `counts[i]` is the cloud size.
pub fn knn(cloud: &PointIndex, queries: &[[f32; 3]], k: usize) -> Result<Neighbourhoods> {
    knn_with_layout(cloud, queries, k, QueryLayout::list())
}

/// As [`knn`], with the queries' layout (which only affects speed).
pub fn knn_with_layout(
    cloud: &PointIndex,
    queries: &[[f32; 3]],
    k: usize,
    layout: QueryLayout,
) -> Result<Neighbourhoods> {
    let k = check_k(k, queries.len())?;
    check_queries(queries)?;
    Ok(tiled_query(cloud, queries, |_| f32::INFINITY, k, layout))
}

/// The nearest point of `cloud` for each query: indices `[M]` and squared distances `[M]`.
pub fn nearest(cloud: &PointIndex, queries: &[[f32; 3]]) -> Result<(Vec<u32>, Vec<f32>)> {
    let n = knn(cloud, queries, 1)?;
    Ok((n.indices, n.sq_dists))
}
