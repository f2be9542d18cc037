//! K nearest neighbours (paper "KNN"; also the 3-NN of PointNet++ feature propagation).

use crate::checks::{check_k, check_queries};
use crate::cloud::PointIndex;
use crate::error::Result;
use crate::neighbourhood::{Neighbourhoods, fill_row, par_rows};
use crate::scan::unpack;
use crate::tiled::{QueryLayout, tiled_query};

/// Rows up to this long are found by scanning a small cloud (each candidate inserted into the
/// sorted row); longer ones go to the tiled query.
const SCAN_MAX_K: usize = 8;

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
    if let Some(lanes) = cloud.lanes()
        && k.get() <= SCAN_MAX_K
    {
        // A small cloud and a short row: one scan per query (the three nearest of the feature
        // propagations, `nearest` on a small cloud), the same rows as the tiled query.
        return Ok(par_rows(queries.len(), k.get(), |i, found, idx, dist| {
            lanes.k_nearest(&queries[i], idx.len(), found);
            fill_row(found.iter().map(|&key| unpack(key)), || unpack(found[0]), idx, dist)
        }));
    }
    Ok(tiled_query(cloud, queries, |_| f32::INFINITY, k, layout))
}

/// The nearest point of `cloud` for each query: indices `[M]` and squared distances `[M]`.
pub fn nearest(cloud: &PointIndex, queries: &[[f32; 3]]) -> Result<(Vec<u32>, Vec<f32>)> {
    let n = knn(cloud, queries, 1)?;
    Ok((n.indices, n.sq_dists))
}
