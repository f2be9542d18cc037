//! PointNet++ set abstraction as PMP-Net uses it (`PointNet_SA_Module`): FPS centres, a ball
//! query, relative coordinates concatenated with the features, a shared MLP, max over the
//! neighbours; or `group_all` (one centre at the origin over every point).
//!
//! FPS and ball-query indices come from `geom`, with the reference kernels' semantics: the
//! group is the first K points in index order inside the ball (`geom::ball_query_first_k`,
//! PointNet++'s `ball_query` kernel), or, as an option, the K nearest inside it.

use burn::module::Module;
use burn::tensor::{Device, Tensor};
use geom::{PointIndex, QueryLayout};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::group_max::group_max;
use super::grouping::group;
use super::shared_mlp::GroupMlp;

/// Which points of the ball a set-abstraction group takes (`model.point.sa_grouping`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SaGrouping {
    /// PointNet++'s kernel: the first K in index order. The cloud's order is random, so the
    /// group samples the whole ball (0.2 m, 0.4 m) — the reference's receptive field.
    #[default]
    FirstK,
    /// The K nearest inside the ball: on a dense metre-scale cloud only the ball's core (a few
    /// centimetres), a receptive field about 3× smaller than the reference's.
    Nearest,
}

/// One cloud's centres (indices and positions) and their groups (`S × K` indices).
type Grouping = (Vec<u32>, Vec<[f32; 3]>, Vec<u32>);

#[derive(Module, Debug)]
pub struct SetAbstraction {
    pub mlp: GroupMlp,
    /// Centres (0 = group all).
    pub npoint: usize,
    pub nsample: usize,
    pub radius: f32,
    #[module(skip)]
    pub grouping: SaGrouping,
}

impl SetAbstraction {
    /// `c_in` feature channels (3 relative coordinates are added).
    pub fn new(
        npoint: usize,
        radius: f32,
        nsample: usize,
        c_in: usize,
        mlp: &[usize],
        grouping: SaGrouping,
        device: &Device,
    ) -> Self {
        Self { mlp: GroupMlp::new(c_in + 3, mlp, device), npoint, nsample, radius, grouping }
    }

    pub fn group_all(c_in: usize, mlp: &[usize], device: &Device) -> Self {
        Self::new(0, 0.0, 0, c_in, mlp, SaGrouping::FirstK, device)
    }

    /// `xyz: [B, N, 3]` with its host copy `xyz_host` (one list per batch element, as
    /// [`crate::host::clouds`] reads it), `features: [B, C, N]` → `(new_xyz [B, S, 3]`, its host copy,
    /// `new_features [B, C', S])`. Passing the host copies along reads each cloud from the
    /// device once per step.
    pub fn forward(
        &self,
        xyz: Tensor<3>,
        xyz_host: &[Vec<[f32; 3]>],
        features: Tensor<3>,
    ) -> (Tensor<3>, Vec<Vec<[f32; 3]>>, Tensor<3>) {
        let [b, n, _] = xyz.dims();
        let c = features.dims()[1];
        let device = xyz.device();
        if self.npoint == 0 {
            // One centre at the origin: rows [B·N, 3 + C] → max over N.
            let x = Tensor::cat(vec![xyz, features.swap_dims(1, 2)], 2).reshape([b * n, 3 + c]);
            let out = self.mlp.forward_rows(x); // [B·N, C']
            let c_out = out.dims()[1];
            let out = group_max(out, n).reshape([b, 1, c_out]).swap_dims(1, 2); // [B, C', 1]
            return (Tensor::zeros([b, 1, 3], &device), vec![vec![[0.0; 3]]; b], out);
        }
        let s = self.npoint.min(n);
        let k = self.nsample;
        // The searches below cannot fail on any input: the host clouds are non-empty (N ≥ 1)
        // and finite (`host::clouds` replaces non-finite coordinates), s ≤ N, and the radius
        // and K are the layer's own constants. So these are invariants, not data checks. The
        // clouds of the batch are searched side by side.
        let searched: Vec<Grouping> = xyz_host
            .par_iter()
            .map(|cloud| {
                let fps = geom::farthest_point_sample(cloud, s).expect("invariant: 1 ≤ s ≤ N");
                let queries: Vec<[f32; 3]> = fps.iter().map(|&i| cloud[i as usize]).collect();
                let index = PointIndex::new(cloud).expect("invariant: a non-empty cloud of finite points");
                let nb = match self.grouping {
                    SaGrouping::FirstK => geom::ball_query_first_k(&index, &queries, self.radius, k),
                    SaGrouping::Nearest => geom::ball_query(&index, &queries, self.radius, k, QueryLayout::list()),
                }
                .expect("invariant: finite queries, the layer's radius and K");
                (fps, queries, nb.indices)
            })
            .collect();
        let mut centres = Vec::with_capacity(b);
        let mut centres_host = Vec::with_capacity(b);
        let mut groups = Vec::with_capacity(b);
        for (fps, queries, group) in searched {
            centres.push(fps);
            centres_host.push(queries);
            groups.push(group);
        }
        // The (centre, neighbour) pairs as rows [B·S·K, 3 + C]: relative coordinates, then features.
        let (x, new_xyz) = group(xyz, features, &centres, &groups, k);
        let out = self.mlp.forward_rows(x); // [B·S·K, C']
        let c_out = out.dims()[1];
        let out = group_max(out, k).reshape([b, s, c_out]).swap_dims(1, 2); // [B, C', S]
        (new_xyz, centres_host, out)
    }
}
