//! Adaptive correlation aggregation (paper §III-D, docs/design.md, "ACA"): for each pixel of a stage,
//! its point `X_p` back-projected from the pre-fusion depth `D'_k`, a radius from its
//! confidence, its K neighbours in the point cloud `P_k` (from `geom`, on the CPU), and the
//! gated features `A_p = {w_k ⊙ F_pk}` with `w_k = σ(MLP([F_pk, MLP(PI_k)]))`.
//!
//! The search runs once per stage over all pixels ([`Aca::search`]); the aggregation
//! ([`Aca::aggregate`]) works on any range of pixels, so GCMF can process full resolution in
//! chunks. Gradients reach the depth (through `X_p` in the position encoding), the point
//! features and the moved points; the confidence is trained by its own loss (the radius test
//! has no gradient).

use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::activation::{relu, sigmoid};
use burn::tensor::module::linear;
use burn::tensor::{Device, Int, Tensor, TensorData};
use geom::{Intrinsics, PointIndex, QueryLayout};
use serde::{Deserialize, Serialize};

use super::position_encoding::first_layer;
use crate::host;
use crate::row_linear::{forward_rows, linear_rows};

/// Paper Table 6: how a pixel gathers 3D features.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Aggregation {
    /// The single nearest point's projected feature, no gate.
    None,
    /// The K nearest points (ungated unless `aca.gated = true`).
    Knn,
    /// The K nearest inside the fixed radius `r_max` (ungated unless `aca.gated = true`).
    Ball,
    /// The K nearest inside the confidence-adaptive radius, gated.
    #[default]
    Aca,
}

/// `[model.aca]` of a config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AcaConfig {
    pub aggregation: Aggregation,
    pub k: usize,
    /// Radius at confidence 1 (metres).
    pub r_min: f32,
    /// Radius at confidence 0 (metres).
    pub r_max: f32,
    /// Whether the K features pass the position-encoded gates `w_k` (Eqs. (5)–(7)). Unset: only
    /// `aca` is gated — the paper credits ACA's gain to the adaptive radius *and* the weights, so
    /// Table 6's `knn` and `ball` rows are plain groupings. `none` is never gated.
    pub gated: Option<bool>,
}

impl Default for AcaConfig {
    fn default() -> Self {
        Self { aggregation: Aggregation::Aca, k: 16, r_min: 0.05, r_max: 0.1, gated: None }
    }
}

impl AcaConfig {
    /// Checks the section; fields are named relative to it (`k`, `r_min`, …).
    pub fn validate(&self) -> Result<(), crate::ConfigError> {
        use crate::ConfigError;
        if self.k == 0 || self.k > 256 {
            return Err(ConfigError::new("k", "must be in 1..=256"));
        }
        if !(self.r_min > 0.0 && self.r_max >= self.r_min && self.r_max.is_finite()) {
            return Err(ConfigError::new("r_min", "need 0 < r_min ≤ r_max (both finite)"));
        }
        if self.aggregation == Aggregation::None && self.gated == Some(true) {
            return Err(ConfigError::new("gated", "true needs K neighbours: aggregation \"none\" has a single one"));
        }
        Ok(())
    }

    /// Whether the gates of Eqs. (5)–(7) apply (see [`AcaConfig::gated`]).
    pub fn is_gated(&self) -> bool {
        match self.aggregation {
            Aggregation::None => false,
            Aggregation::Aca => self.gated.unwrap_or(true),
            Aggregation::Knn | Aggregation::Ball => self.gated.unwrap_or(false),
        }
    }

    /// Neighbours per pixel (1 for `none`).
    pub fn slots(&self) -> usize {
        if self.aggregation == Aggregation::None { 1 } else { self.k }
    }

    /// `point_channels` of `F_k`, `width` = the hourglass width `w`.
    pub fn init(&self, point_channels: usize, width: usize, device: &Device) -> Aca {
        let lin = |a, b| LinearConfig::new(a, b).init(device);
        let gate = self.is_gated().then(|| AcaGate {
            pe1: lin(10, width),
            pe2: lin(width, width),
            gate1: lin(2 * width, width),
            gate2: lin(width, width),
        });
        Aca { proj: lin(point_channels, width), gate, config: self.clone() }
    }
}

#[derive(Module, Debug)]
pub struct Aca {
    /// `F_k` (C channels) → `w`, once per point, before grouping.
    pub proj: Linear,
    /// The position encoding and gate MLPs (absent when ungated).
    pub gate: Option<AcaGate>,
    #[module(skip)]
    pub config: AcaConfig,
}

/// `w_k = σ(MLP([F_pk, MLP(PI_k)]))`: the two-layer position-encoding MLP and the two-layer gate.
#[derive(Module, Debug)]
pub struct AcaGate {
    pub pe1: Linear,
    pub pe2: Linear,
    pub gate1: Linear,
    pub gate2: Linear,
}

/// The neighbours of every pixel of a stage, over the batch.
#[derive(Clone, Debug)]
pub struct PixelNeighbours {
    /// `[B·h·w · K]` indices into the batch-flattened cloud `[B·N]`.
    pub indices: Vec<i64>,
    /// True in-ball neighbours per pixel `[B·h·w]` (0 = empty ball, nearest point repeated).
    pub counts: Vec<u32>,
    pub slots: usize,
}

/// Eq. (3) of ACA: `r = C·r_min + (1 − C)·r_max`.
pub fn adaptive_radius(confidence: f32, r_min: f32, r_max: f32) -> f32 {
    let c = if confidence.is_finite() { confidence.clamp(0.0, 1.0) } else { 0.0 };
    c * r_min + (1.0 - c) * r_max
}

/// Eq. (1) over a depth map with Burn ops: `depth: [B, 1, h, w]`, one camera per batch element
/// (at this resolution) → `[B, h·w, 3]` camera-frame points, differentiable in the depth.
pub fn back_project(depth: Tensor<4>, cameras: &[Intrinsics]) -> Tensor<3> {
    let [b, _, h, w] = depth.dims();
    assert_eq!(cameras.len(), b, "one camera per batch element");
    let device = depth.device();
    let u = Tensor::<1>::from_data(TensorData::new((0..w).map(|x| x as f32).collect::<Vec<_>>(), [w]), &device)
        .reshape([1, 1, 1, w]);
    let v = Tensor::<1>::from_data(TensorData::new((0..h).map(|y| y as f32).collect::<Vec<_>>(), [h]), &device)
        .reshape([1, 1, h, 1]);
    let col = |f: fn(&Intrinsics) -> f32| {
        Tensor::<1>::from_data(TensorData::new(cameras.iter().map(f).collect::<Vec<_>>(), [b]), &device)
            .reshape([b, 1, 1, 1])
    };
    let x = (u - col(|k| k.cx)) * depth.clone() / col(|k| k.fx); // [B, 1, h, w]
    let y = (v - col(|k| k.cy)) * depth.clone() / col(|k| k.fy);
    Tensor::cat(vec![x, y, depth], 1).reshape([b, 3, h * w]).swap_dims(1, 2) // [B, h·w, 3]
}

/// The neighbour search (no gradient): `pixels: [B, h·w, 3]`, `confidence: [B, 1, h, w]` (needed,
/// and read, only by [`Aggregation::Aca`]; `None` searches at `r_max`), `points: [B, N, 3]`,
/// image width `w` (pixels are row-major).
/// Non-finite coordinates (a diverged network) are searched at the origin.
pub fn search(
    cfg: &AcaConfig,
    pixels: &Tensor<3>,
    confidence: Option<&Tensor<4>>,
    points: &Tensor<3>,
    width: usize,
) -> PixelNeighbours {
    let [b, m, _] = pixels.dims();
    let n = points.dims()[1];
    let slots = cfg.slots();
    // One read for the stage: pixels, points and (for ACA) the confidence, joined.
    let mut parts = vec![host::flat(pixels.clone()), host::flat(points.clone())];
    if let (Aggregation::Aca, Some(c)) = (cfg.aggregation, confidence) {
        parts.push(host::flat(c.clone()));
    }
    let mut read = host::read_f32_joined(&parts).into_iter();
    let (px, pts) = (read.next().unwrap_or_default(), read.next().unwrap_or_default());
    let conf = match (cfg.aggregation, read.next()) {
        (Aggregation::Aca, Some(c)) => c,
        (Aggregation::Aca, None) => vec![0.0; b * m], // confidence 0: radius r_max
        _ => Vec::new(),
    };
    let mut indices = Vec::with_capacity(b * m * slots);
    let mut counts = Vec::with_capacity(b * m);
    for i in 0..b {
        let cloud = host::finite_points(&pts[i * n * 3..(i + 1) * n * 3]);
        let queries = host::finite_points(&px[i * m * 3..(i + 1) * m * 3]);
        // Invariants, not data checks: `finite_points` leaves no non-finite coordinate, N ≥ 1,
        // and K and the radii come from a validated config (`AcaConfig::validate`).
        let index = PointIndex::new(&cloud).expect("invariant: a non-empty cloud of finite points");
        let layout = QueryLayout::image(width);
        let found = match cfg.aggregation {
            Aggregation::None => geom::knn_with_layout(&index, &queries, 1, layout),
            Aggregation::Knn => geom::knn_with_layout(&index, &queries, cfg.k, layout),
            Aggregation::Ball => geom::ball_query(&index, &queries, cfg.r_max, cfg.k, layout),
            Aggregation::Aca => {
                let radii: Vec<f32> =
                    conf[i * m..(i + 1) * m].iter().map(|&c| adaptive_radius(c, cfg.r_min, cfg.r_max)).collect();
                geom::adaptive_ball_query(&index, &queries, &radii, cfg.k, layout)
            }
        }
        .expect("invariant: finite queries and a validated K and radius");
        indices.extend(host::offset(i, n, &found.indices));
        counts.extend(found.counts);
    }
    PixelNeighbours { indices, counts, slots }
}

impl Aca {
    /// The neighbour search of this stage's [`Aggregation`] (no gradient); see [`search`].
    pub fn search(
        &self,
        pixels: &Tensor<3>,
        confidence: &Tensor<4>,
        points: &Tensor<3>,
        width: usize,
    ) -> PixelNeighbours {
        search(&self.config, pixels, Some(confidence), points, width)
    }

    /// `F_k [B, C, N]` → projected per point `[B·N, C]` (do this once per stage).
    pub fn project_points(&self, features: Tensor<3>) -> Tensor<2> {
        let [b, c, n] = features.dims();
        self.proj.forward(features.swap_dims(1, 2).reshape([b * n, c]))
    }

    /// The aggregated 3D features of pixels `range` (indices into the batch-flattened pixels):
    /// `pixels_flat: [B·h·w, 3]`, `points_flat: [B·N, 3]`, `projected: [B·N, C]` →
    /// `[len, K, C]` (`[len, 1, C]` for `none`).
    pub fn aggregate(
        &self,
        pixels_flat: &Tensor<2>,
        points_flat: &Tensor<2>,
        projected: &Tensor<2>,
        nbrs: &PixelNeighbours,
        range: std::ops::Range<usize>,
    ) -> Tensor<3> {
        let xp = pixels_flat.clone().slice([range.start..range.end, 0..3]); // X_p
        aggregate_rows(self.gate.as_ref(), xp, points_flat, projected, nbrs, range)
    }
}

/// [`Aca::aggregate`] with the pixels `range` already cut out, `xp: [len, 3]`, and the gate
/// (`None`: ungated) passed in: the form GCMF's recomputed chunks call (`crate::recompute`).
pub fn aggregate_rows(
    gate: Option<&AcaGate>,
    xp: Tensor<2>,
    points_flat: &Tensor<2>,
    projected: &Tensor<2>,
    nbrs: &PixelNeighbours,
    range: std::ops::Range<usize>,
) -> Tensor<3> {
    let (len, k) = (range.len(), nbrs.slots);
    let device = projected.device();
    let w = projected.dims()[1];
    let idx = host::index_tensor(nbrs.indices[range.start * k..range.end * k].to_vec(), &device);
    let feats = projected.clone().select(0, idx.clone()).reshape([len, k, w]); // F_pk
    let Some(g) = gate else { return feats };
    let pe_hidden = relu(first_layer(&g.pe1, xp, points_flat, idx.clone())); // relu(pe1(PI_k)): [len, K, C]
    let gate = sigmoid(forward_rows(&g.gate2, relu(g.hidden(projected, idx, pe_hidden))));
    gate * feats // [len, K, C]
}

impl AcaGate {
    /// The gate's first layer, `gate1([F_pk, MLP(PI_k)])`, from the projected point features
    /// `F = projected: [B·N, C]`, the neighbour indices `idx: [len·K]` (so `F_pk = F[idx]`) and
    /// the hidden layer `ρ = relu(pe1(PI_k)): [len, K, C]` of the position-encoding MLP
    /// (`MLP(PI_k) = ρ·W_pe2 + b_pe2`) → `[len, K, C]`.
    ///
    /// With `gate1`'s weight split as `[W_a; W_b]` over its two inputs, the layer is
    /// `F_pk·W_a + (ρ·W_pe2 + b_pe2)·W_b + b = (F·W_a + b + b_pe2·W_b)[idx] + ρ·(W_pe2·W_b)`:
    /// - the `F_pk` half depends on the point only, so it is computed once per point and
    ///   gathered, instead of once per (pixel, neighbour);
    /// - `pe2` and the `W_b` half compose into one `w × w` product, so `MLP(PI_k)` and the
    ///   concatenation are never materialised.
    ///
    /// Two matrix products over the `[len·K, w]` rows become one, and the layer keeps one
    /// tensor for the backward pass instead of three (docs/design.md, "Fusion cost"). The
    /// parameters are the paper's layers unchanged.
    fn hidden(&self, projected: &Tensor<2>, idx: Tensor<1, Int>, pe_hidden: Tensor<3>) -> Tensor<3> {
        let [len, k, w] = pe_hidden.dims();
        let (per_point, folded) = self.hidden_terms(projected);
        per_point.select(0, idx).reshape([len, k, w]) + linear_rows(pe_hidden, folded, None)
    }

    /// The two terms of [`AcaGate::hidden`]: per point `F·W_a + b + b_pe2·W_b` (`[B·N, w]`) and
    /// the folded weight `W_pe2·W_b` (`[w, w]`).
    pub(crate) fn hidden_terms(&self, projected: &Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        let weight = self.gate1.weight.val(); // [2w, w] (the default row layout: input × output)
        let [w2, out] = weight.dims();
        let w = w2 / 2;
        let (wa, wb) = (weight.clone().slice([0..w, 0..out]), weight.slice([w..2 * w, 0..out]));
        let folded = self.pe2.weight.val().matmul(wb.clone()); // [w, out]
        let mut bias = self.gate1.bias.as_ref().map(|b| b.val());
        if let Some(b_pe2) = &self.pe2.bias {
            let shifted = b_pe2.val().reshape([1, w]).matmul(wb).reshape([out]);
            bias = Some(match bias {
                Some(b) => b + shifted,
                None => shifted,
            });
        }
        (linear(projected.clone(), wa, bias), folded)
    }
}

#[cfg(test)]
mod tests {
    use burn::tensor::Device;

    use super::*;
    use crate::aca::position_encoding;

    #[test]
    fn confidence_one_searches_r_min_and_zero_r_max() {
        let device = Device::flex();
        device.seed(0x95BC); // the same draws in every run
        // One pixel at (0, 0, 1); points along x at 0.01, 0.02, …, 0.2 m from it.
        let pixels = Tensor::<3>::from_data(TensorData::new(vec![0.0f32, 0.0, 1.0], [1, 1, 3]), &device);
        let pts: Vec<f32> = (1..=20).flat_map(|i| [i as f32 * 0.01 - 0.001, 0.0, 1.0]).collect();
        let points = Tensor::<3>::from_data(TensorData::new(pts, [1, 20, 3]), &device);
        let aca = AcaConfig::default().init(8, 4, &device);
        let count = |c: f32| {
            let conf = Tensor::<4>::from_data(TensorData::new(vec![c], [1, 1, 1, 1]), &device);
            aca.search(&pixels, &conf, &points, 1).counts[0]
        };
        assert_eq!(count(1.0), 5, "r = r_min = 0.05: points at 0.009 … 0.049");
        assert_eq!(count(0.0), 10, "r = r_max = 0.1");
        assert_eq!(count(0.5), 7, "r = 0.075");
        assert_eq!(adaptive_radius(f32::NAN, 0.05, 0.1), 0.1);
    }

    /// The gate as the paper writes it, `σ(gate2(relu(gate1([F_pk, pe2(relu(pe1(PI_k)))]))))`,
    /// with the concatenation materialised and every layer applied by Burn's own `Linear`.
    fn reference_aggregate(
        aca: &Aca,
        pixels: &Tensor<2>,
        points: &Tensor<2>,
        projected: &Tensor<2>,
        nbrs: &PixelNeighbours,
        range: std::ops::Range<usize>,
    ) -> Tensor<3> {
        let (len, k, w) = (range.len(), nbrs.slots, projected.dims()[1]);
        let idx: Vec<i64> = nbrs.indices[range.start * k..range.end * k].to_vec();
        let idx = Tensor::<1, Int>::from_data(TensorData::new(idx, [len * k]), &projected.device());
        let feats = projected.clone().select(0, idx.clone()).reshape([len, k, w]);
        let xpk = points.clone().select(0, idx).reshape([len, k, 3]);
        let xp = pixels.clone().slice([range.start..range.end, 0..3]);
        let g = aca.gate.as_ref().unwrap();
        let pe = g.pe2.forward(relu(g.pe1.forward(position_encoding(xp, xpk))));
        let hidden = relu(g.gate1.forward(Tensor::cat(vec![feats.clone(), pe], 2)));
        sigmoid(g.gate2.forward(hidden)) * feats
    }

    /// The folded gate layer and the row-wise products give the reference's values and the
    /// same gradients for every gate parameter and every input.
    #[test]
    fn the_gated_aggregation_equals_the_paper_formulation_values_and_gradients() {
        let device = Device::flex().autodiff();
        device.seed(0xF3FC); // the same draws in every run
        let (b, h, w, n, c) = (1, 4, 5, 40, 6);
        let depth = Tensor::<4>::random([b, 1, h, w], burn::tensor::Distribution::Uniform(0.8, 1.0), &device);
        let cams = vec![Intrinsics { fx: 5.0, fy: 5.0, cx: 2.0, cy: 1.5 }; b];
        let pixels = back_project(depth, &cams).reshape([b * h * w, 3]).require_grad();
        let points =
            Tensor::<2>::random([b * n, 3], burn::tensor::Distribution::Uniform(-0.3, 1.0), &device).require_grad();
        let projected = Tensor::<2>::random([b * n, c], burn::tensor::Distribution::Default, &device).require_grad();
        let aca = AcaConfig::default().init(8, c, &device);
        let conf = Tensor::<4>::full([b, 1, h, w], 0.2, &device);
        let nbrs = aca.search(&pixels.clone().reshape([b, h * w, 3]), &conf, &points.clone().reshape([b, n, 3]), w);
        let got = aca.aggregate(&pixels, &points, &projected, &nbrs, 3..17);
        let want = reference_aggregate(&aca, &pixels, &points, &projected, &nbrs, 3..17);
        let v = |t: Tensor<3>| t.into_data().try_to_vec::<f32>().unwrap();
        let close = |a: Vec<f32>, b: Vec<f32>, what: &str| {
            assert_eq!(a.len(), b.len(), "{what}");
            for (x, y) in a.iter().zip(&b) {
                assert!((x - y).abs() <= 1e-5 * (1.0 + y.abs()), "{what}: {x} vs {y}");
            }
        };
        close(v(got.clone()), v(want.clone()), "values");
        let weights = Tensor::<3>::random(got.dims(), burn::tensor::Distribution::Default, &device);
        let (gg, gw) = ((got * weights.clone()).sum().backward(), (want * weights).sum().backward());
        let flat = |t: Option<Tensor<2>>| t.unwrap().into_data().try_to_vec::<f32>().unwrap();
        for (x, what) in [(&pixels, "pixels"), (&points, "points"), (&projected, "projected")] {
            close(flat(x.grad(&gg)), flat(x.grad(&gw)), what);
        }
        let g = aca.gate.as_ref().unwrap();
        for (layer, what) in [(&g.pe1, "pe1"), (&g.pe2, "pe2"), (&g.gate1, "gate1"), (&g.gate2, "gate2")] {
            close(flat(layer.weight.grad(&gg)), flat(layer.weight.grad(&gw)), what);
            let bias = |gr| layer.bias.as_ref().unwrap().grad(gr).unwrap().into_data().try_to_vec::<f32>().unwrap();
            close(bias(&gg), bias(&gw), what);
        }
    }

    #[test]
    fn aggregate_shapes_and_the_none_variant() {
        let device = Device::flex();
        device.seed(0xB600); // the same draws in every run
        let (b, h, w, n) = (2, 3, 4, 30);
        let depth = Tensor::<4>::full([b, 1, h, w], 1.0, &device);
        let cams = vec![Intrinsics { fx: 4.0, fy: 4.0, cx: 1.5, cy: 1.0 }; b];
        let pixels = back_project(depth, &cams);
        assert_eq!(pixels.dims(), [b, h * w, 3]);
        let p = pixels.clone().into_data().try_to_vec::<f32>().unwrap();
        assert_eq!(&p[..3], &[-1.5 / 4.0, -0.25, 1.0], "pixel (0, 0) at z = 1");
        let points = Tensor::<3>::random([b, n, 3], burn::tensor::Distribution::Uniform(-0.5, 1.0), &device);
        let feats = Tensor::<3>::random([b, 16, n], burn::tensor::Distribution::Default, &device);
        let conf = Tensor::<4>::full([b, 1, h, w], 0.5, &device);
        for (agg, k) in
            [(Aggregation::Aca, 16), (Aggregation::Knn, 16), (Aggregation::Ball, 16), (Aggregation::None, 1)]
        {
            let aca = AcaConfig { aggregation: agg, ..Default::default() }.init(16, 8, &device);
            let nbrs = aca.search(&pixels, &conf, &points, w);
            let proj = aca.project_points(feats.clone());
            let out = aca.aggregate(
                &pixels.clone().reshape([b * h * w, 3]),
                &points.clone().reshape([b * n, 3]),
                &proj,
                &nbrs,
                5..17,
            );
            assert_eq!(out.dims(), [12, k, 8], "{agg:?}");
            assert!(nbrs.indices[h * w * k..].iter().all(|&j| j >= n as i64), "batch 1 indexes its own cloud");
        }
    }
}
