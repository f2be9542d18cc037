//! Three nearest neighbours with inverse-distance weights (PointNet++ feature propagation).

use crate::cloud::PointIndex;
use crate::error::Result;
use crate::knn::knn;
use crate::neighbourhood::Neighbourhoods;

/// Distances below this are clamped before inversion, as PMP-Net's `PointNet_FP_Module`
/// (`dist.clamp_min(1e-10)`), so a query on top of a point gets a finite, dominant weight.
pub const MIN_INTERPOLATION_DIST: f32 = 1e-10;

/// Interpolation neighbours: `indices [M × 3]` and `weights [M × 3]`, each row summing to 1.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ThreeNn {
    pub indices: Vec<u32>,
    pub weights: Vec<f32>,
}

/// For each query, its three nearest points in `cloud` and the normalised inverse-distance
/// weights `w_j = (1/d_j) / Σ_l (1/d_l)` with Euclidean `d` clamped at
/// [`MIN_INTERPOLATION_DIST`]. A cloud of fewer than three points pads with the nearest and gives
/// the padded slots weight 0, so the interpolation uses each real point once.
pub fn three_nn(cloud: &PointIndex, queries: &[[f32; 3]]) -> Result<ThreeNn> {
    Ok(idw_weights(knn(cloud, queries, 3)?))
}

/// Normalised inverse-distance weights of a 3-NN result (shared with the brute-force reference).
pub(crate) fn idw_weights(nb: Neighbourhoods) -> ThreeNn {
    let mut weights = vec![0.0f32; nb.indices.len()];
    for (i, w) in weights.chunks_exact_mut(nb.k).enumerate() {
        let real = nb.counts[i] as usize;
        for (wj, d) in w[..real].iter_mut().zip(nb.row_sq_dists(i)) {
            *wj = 1.0 / d.sqrt().max(MIN_INTERPOLATION_DIST);
        }
        let total: f32 = w.iter().sum();
        w.iter_mut().for_each(|x| *x /= total);
    }
    ThreeNn { indices: nb.indices, weights }
}
