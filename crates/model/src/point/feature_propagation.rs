//! PointNet++ feature propagation as PMP-Net uses it (`PointNet_FP_Module`): features of a
//! sparse set interpolated onto a dense set with inverse-distance weights of the three nearest
//! (`geom::three_nn`, distances clamped at 1e-10 as PMP-Net), concatenated with the dense set's
//! own features, then a shared MLP.

use burn::module::Module;
use burn::tensor::{Device, Tensor};
use geom::PointIndex;
use rayon::prelude::*;

use super::interpolation::interpolate;
use super::shared_mlp::PointMlp;

#[derive(Module, Debug)]
pub struct FeaturePropagation {
    pub mlp: PointMlp,
}

impl FeaturePropagation {
    /// `c_sparse` + `c_dense` input channels.
    pub fn new(c_sparse: usize, c_dense: usize, mlp: &[usize], device: &Device) -> Self {
        Self { mlp: PointMlp::new(c_sparse + c_dense, mlp, device) }
    }

    /// Host copies of the dense `[B][N]` and sparse `[B][S]` positions (only the neighbour
    /// search needs positions), `dense: [B, C1, N]`, `sparse: [B, C2, S]` → `[B, C', N]`.
    pub fn forward(
        &self,
        dense_xyz: &[Vec<[f32; 3]>],
        sparse_xyz: &[Vec<[f32; 3]>],
        dense: Tensor<3>,
        sparse: Tensor<3>,
    ) -> Tensor<3> {
        let [b, _, n] = dense.dims();
        // Invariants, not data checks: both clouds come from `host::clouds` (finite,
        // non-empty), so neither the index nor the search can fail. The batch's clouds side by side.
        let found: Vec<geom::ThreeNn> = dense_xyz
            .par_iter()
            .zip(sparse_xyz)
            .map(|(d, sp)| {
                let index = PointIndex::new(sp).expect("invariant: a non-empty cloud of finite points");
                geom::three_nn(&index, d).expect("invariant: finite queries")
            })
            .collect();
        let (mut idx, mut weights) = (Vec::with_capacity(b), Vec::with_capacity(b * n * 3));
        for nn in found {
            idx.push(nn.indices);
            weights.extend(nn.weights);
        }
        let interpolated = interpolate(sparse, &idx, weights); // [B·N, C2]
        let c1 = dense.dims()[1];
        let rows = Tensor::cat(vec![interpolated, dense.swap_dims(1, 2).reshape([b * n, c1])], 1); // [B·N, C2 + C1]
        let out = self.mlp.forward_rows(rows); // [B·N, C']
        let c_out = out.dims()[1];
        out.reshape([b, n, c_out]).swap_dims(1, 2)
    }
}
