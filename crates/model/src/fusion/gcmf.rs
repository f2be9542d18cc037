//! GCMF at one stage (paper §III-E; `docs/design.md`, "GCMF"): linear
//! self-attention over the stage's 2D tokens, then cross-attention from each pixel's token to
//! its K aggregated 3D features (ACA), then a ConvGRU with the 2D feature as hidden state and
//! the attended feature as input. The aggregation and cross-attention run over pixel chunks, so
//! a full-resolution stage never materialises all B·H·W·K grouped features at once; in training
//! the chunks are one custom autodiff step, recomputed chunk by chunk in the backward pass
//! (`crate::recompute`), so they are not kept either, except the host kernel's activations of
//! as many chunks as `kept_activations_mib` holds, which that backward pass then reads instead
//! of evaluating those chunks again. Where `crate::ops` allows, the attention, the chunks and
//! the GRU run on the host kernels (`super::chunk_terms`, `kernels`).

use std::ops::Range;
use std::sync::Arc;

use burn::module::{Module, Param};
use burn::tensor::{Device, Gradients, Tensor};
use serde::{Deserialize, Serialize};

use super::attention_layer::AttentionLayer;
use super::chunk_terms;
use super::conv_gru::ConvGru;
use super::start::{FusionStart, GATE_CLOSED_BIAS};
use crate::aca::{Aca, AcaGate, PixelNeighbours, aggregate_rows};
use crate::ops::{self, Policy};
use crate::recompute::{Backprop, ChunkBackward, ChunkFn, ChunkHost, ChunkKeep, Kept, chunked_rows_with};

/// `[model.gcmf]` of a config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GcmfConfig {
    /// Attention heads (4 at w = 32, as LoFTR's 8 at 256 channels scaled down).
    pub heads: usize,
    /// Pixels per cross-attention chunk, at most (`crate::recompute::chunk_ranges` shares a
    /// stage's pixels out evenly, and cuts a small stage into four chunks for the cores). Small
    /// chunks keep each grouped `[pixels, K, C]` tensor a few MB, so the allocator reuses memory
    /// instead of mapping fresh pages for every tensor (the measured effect: docs/design.md,
    /// "Fusion cost").
    pub chunk_pixels: usize,
    /// Where the fused feature goes: `false` (default) only to the stage's post-fusion head;
    /// `true` also to the next stage's encoder, in place of the decoder output `x4` it would
    /// receive (`docs/design.md`, "Where GCMF's output goes").
    pub feeds_next_stage: bool,
    /// MiB of the host chunk's activations that a training step's forward pass may keep for
    /// the backward pass, per stage: the chunks they cover (from the first) are not evaluated
    /// again there. `0` keeps none (every chunk recomputed: the least memory). The default
    /// covers every stage at the synthetic benchmark's size (96×64, batch 4; 1/1 at width 16
    /// takes 122 MiB) and a sixth of the 1/1 stage at 320×240 (width 32: 755 MiB), where what it
    /// saves was within the timings' noise; docs/performance.md, "The forward's activations kept
    /// within a budget".
    pub kept_activations_mib: usize,
}

impl Default for GcmfConfig {
    fn default() -> Self {
        Self { heads: 4, chunk_pixels: 2048, feeds_next_stage: false, kept_activations_mib: 128 }
    }
}

impl GcmfConfig {
    /// Checks the section for channel width `width`; fields are named relative to it.
    pub fn validate(&self, width: usize) -> Result<(), crate::ConfigError> {
        if self.heads == 0 || !width.is_multiple_of(self.heads) {
            return Err(crate::ConfigError::new("heads", format!("must divide the width {width}")));
        }
        if self.chunk_pixels == 0 {
            return Err(crate::ConfigError::new("chunk_pixels", "must be at least 1"));
        }
        Ok(())
    }

    pub fn init(&self, width: usize, device: &Device) -> Gcmf {
        Gcmf {
            self_attn: AttentionLayer::new(width, self.heads, device),
            cross_attn: AttentionLayer::new(width, self.heads, device),
            gru: ConvGru::new(width, width, device),
            rezero: None,
            chunk_pixels: self.chunk_pixels,
            feeds_next_stage: self.feeds_next_stage,
            kept_bytes: self.kept_activations_mib << 20,
        }
    }
}

/// The bytes the host chunk keeps for `pixels` pixels of `k` neighbours at width `c`, with ACA's
/// gate or without: what `kept_activations_mib` counts (`kernels::chunk::Activations::bytes`).
pub fn kept_chunk_bytes(pixels: usize, k: usize, c: usize, gated: bool) -> usize {
    kernels::chunk::Activations::bytes(pixels, k, c, gated)
}

/// The field name of [`Gcmf::rezero`]: every ReZero scale's parameter path contains it (the
/// trainer gives these parameters their own learning rate, `train.rezero_lr_factor`).
pub const REZERO_FIELD: &str = "rezero";

#[derive(Module, Debug)]
pub struct Gcmf {
    pub self_attn: AttentionLayer,
    pub cross_attn: AttentionLayer,
    pub gru: ConvGru,
    /// `α` of [`FusionStart::Rezero`], `[1]`: the output is `h + α·(GRU(h, x) − h)`. Absent
    /// otherwise (the output is `GRU(h, x)`).
    pub rezero: Option<Param<Tensor<1>>>,
    pub chunk_pixels: usize,
    #[module(skip)]
    pub feeds_next_stage: bool,
    /// `kept_activations_mib` in bytes.
    #[module(skip)]
    pub kept_bytes: usize,
}

/// The stage's 3D side, prepared once: pixels, cloud, projected point features, neighbours.
pub struct StageGeometry<'a> {
    pub aca: &'a Aca,
    /// `[B·h·w, 3]` back-projected pre-fusion depth.
    pub pixels: Tensor<2>,
    /// `[B·N, 3]` the point cloud `P_k`.
    pub points: Tensor<2>,
    /// `[B·N, C]` the projected point features.
    pub projected: Tensor<2>,
    /// Shared with the chunks' backward pass, which reads them again.
    pub neighbours: Arc<PixelNeighbours>,
}

/// The layers a chunk uses: ACA's gate and GCMF's cross-attention (the parameters of the
/// recomputed step).
#[derive(Module, Debug)]
struct ChunkLayers {
    gate: Option<AcaGate>,
    cross_attn: AttentionLayer,
}

impl Gcmf {
    /// The stage started as `start` says ([`FusionStart`]): ReZero's `α = 0`, or the update
    /// gate's bias at [`GATE_CLOSED_BIAS`].
    pub fn with_start(mut self, start: FusionStart, device: &Device) -> Self {
        match start {
            FusionStart::Random => {}
            FusionStart::Rezero => self.rezero = Some(Param::from_tensor(Tensor::zeros([1], device))),
            FusionStart::GateBias => {
                let hidden = self.gru.conv_z.weight.lazy_shape()[0];
                self.gru.conv_z.bias = Some(Param::from_tensor(Tensor::full([hidden], GATE_CLOSED_BIAS, device)));
            }
        }
        self
    }

    /// `feature: [B, C, h, w]` → the fused feature `[B, C, h, w]`.
    pub fn forward(&self, feature: Tensor<4>, geo: &StageGeometry, policy: Policy) -> Tensor<4> {
        self.forward_gated(feature, geo, policy).0
    }

    /// [`Gcmf::forward`] and the ConvGRU's mean update gate ([`ConvGru::forward_gated`]: `[1]`,
    /// detached; `None` where the host GRU ran).
    pub fn forward_gated(
        &self,
        feature: Tensor<4>,
        geo: &StageGeometry,
        policy: Policy,
    ) -> (Tensor<4>, Option<Tensor<1>>) {
        self.forward_traced(feature, geo, Backprop::Recompute, policy)
    }

    /// [`Gcmf::forward`], with the chunks differentiated as `backprop` says ([`Backprop::Tape`]
    /// and [`Policy::Reference`] are the references the tests compare with).
    pub fn forward_with(
        &self,
        feature: Tensor<4>,
        geo: &StageGeometry,
        backprop: Backprop,
        policy: Policy,
    ) -> Tensor<4> {
        self.forward_traced(feature, geo, backprop, policy).0
    }

    /// [`Gcmf::forward_with`] and the mean update gate of [`Gcmf::forward_gated`].
    fn forward_traced(
        &self,
        feature: Tensor<4>,
        geo: &StageGeometry,
        backprop: Backprop,
        policy: Policy,
    ) -> (Tensor<4>, Option<Tensor<1>>) {
        if let Some(fused) = self.forward_host(&feature, geo, backprop, policy) {
            return (fused, None);
        }
        let [b, c, h, w] = feature.dims();
        let t1 = self.self_attend(feature.clone(), policy); // [B·h·w, C]
        let t2 = self.cross_attend(t1, geo, backprop, policy); // [B·h·w, C]
        let t2 = t2.reshape([b, h * w, c]).swap_dims(1, 2).reshape([b, c, h, w]); // [B, C, h, w]
        let (gated, gate) = self.gru.forward_gated(feature.clone(), t2, policy); // [B, C, h, w]
        let out = match &self.rezero {
            Some(alpha) => feature.clone() + (gated - feature) * alpha.val().reshape([1, 1, 1, 1]),
            None => gated,
        };
        (out, gate)
    }

    /// [`Gcmf::forward_traced`] on the host kernels where [`ops::host_path`] allows the whole
    /// stage (nothing tracked, on flex, the GRU's convolutions the kernel's): the
    /// tokens' values are laid out channel-last once, the self-attention and the GRU read them
    /// there, and the GRU's output is laid out channel-first once. Burn's ops would copy the
    /// tokens in one layout or the other five times (docs/performance.md, "GCMF's stage without
    /// layout copies"). `feature: [B, C, h, w]` → `[B, C, h, w]`; `None` where it does not apply.
    fn forward_host(
        &self,
        feature: &Tensor<4>,
        geo: &StageGeometry,
        backprop: Backprop,
        policy: Policy,
    ) -> Option<Tensor<4>> {
        let [b, c, h, w] = feature.dims();
        let p = h * w;
        if p < 2 || !self.gru.host_kernel_applies() || !ops::host_path(policy, &[feature], &[self]) {
            return None;
        }
        HOST_STAGES.with(|n| n.set(n.get() + 1));
        let device = feature.device();
        let tokens = tokens(feature); // [B·h·w, C]
        let t1 = self.self_attend_values(&tokens, b, p); // [B·h·w, C]
        let t2 = self.cross_attend(ops::tensor(t1, [b * p, c], &device), geo, backprop, policy); // [B·h·w, C]
        let gated = ops::with_values(&t2, |x| self.gru.forward_channel_last(&tokens, x, b, h, w)); // [B·h·w, C]
        let gated = ops::tensor(kernels::transpose::channel_first(&gated, b, c, p), [b, c, h, w], &device);
        Some(match &self.rezero {
            Some(alpha) => feature.clone() + (gated - feature.clone()) * alpha.val().reshape([1, 1, 1, 1]),
            None => gated,
        })
    }

    /// The linear self-attention over the stage's tokens: `feature: [B, C, h, w]` →
    /// `[B·h·w, C]`.
    ///
    /// On the host path the tokens are laid out channel-last once and read there as both the
    /// queries and the source.
    pub fn self_attend(&self, feature: Tensor<4>, policy: Policy) -> Tensor<2> {
        let [b, c, h, w] = feature.dims();
        if h * w > 1 && ops::host_path(policy, &[&feature], &[&self.self_attn]) {
            let out = self.self_attend_values(&tokens(&feature), b, h * w);
            return ops::tensor(out, [b * h * w, c], &feature.device());
        }
        // The tokens laid out once (the first reshape copies the swapped tensor; the second is a
        // view): the attention's queries, its source and the tail's residual share that buffer,
        // where each would otherwise copy the strided tensor again.
        let tokens = feature.reshape([b, c, h * w]).swap_dims(1, 2).reshape([b * h * w, c]).reshape([b, h * w, c]); // [B, h·w, C]
        self.self_attn.forward(tokens.clone(), tokens, policy).reshape([b * h * w, c])
    }

    /// The self-attention on the host, on the tokens' values: `tokens: [B·P, C]` → `[B·P, C]`.
    fn self_attend_values(&self, tokens: &[f32], b: usize, p: usize) -> Vec<f32> {
        self.self_attn.forward_values(tokens, tokens, b, p, p)
    }

    /// Each pixel's self-attended token `t1: [B·h·w, C]` against its K aggregated 3D features
    /// (ACA), in chunks of `chunk_pixels` → `[B·h·w, C]`.
    pub fn cross_attend(&self, t1: Tensor<2>, geo: &StageGeometry, backprop: Backprop, policy: Policy) -> Tensor<2> {
        let c = t1.dims()[1];
        let layers = ChunkLayers { gate: geo.aca.gate.clone(), cross_attn: self.cross_attn.clone() };
        let nbrs = geo.neighbours.clone();
        // rows = [t1, X_p] cut to the chunk, whole = [P_k, projected F_k]: → [len, C].
        let chunk: Arc<ChunkFn<ChunkLayers>> = Arc::new(move |l: &ChunkLayers, rows, whole, range| {
            let len = range.len();
            let inputs = [&rows[0], &rows[1], &whole[0], &whole[1]];
            let host = chunk_terms::message(l.gate.as_ref(), &l.cross_attn, inputs, &nbrs, range.clone(), policy);
            let message = host.unwrap_or_else(|| {
                let query = rows[0].clone().reshape([len, 1, c]); // [len, 1, C]
                let kv = aggregate_rows(l.gate.as_ref(), rows[1].clone(), &whole[0], &whole[1], &nbrs, range); // [len, K, C]
                l.cross_attn.attend(query, kv, Policy::Reference).reshape([len, c])
            }); // [len, C]
            finish(&l.cross_attn, &rows[0], message, policy)
        });
        // The training step's forward: the host chunk keeping its activations, for the chunks
        // within the budget (from the first).
        let nbrs = geo.neighbours.clone();
        let per_chunk = kept_chunk_bytes(self.chunk_pixels, nbrs.slots, c, geo.aca.gate.is_some());
        // The budget in pixels: a chunk is kept when all of its pixels are within it.
        let kept_pixels = (self.kept_bytes / per_chunk.max(1)) * self.chunk_pixels;
        let keep = move |l: &ChunkLayers, rows: &[Tensor<2>], whole: &[Tensor<2>], range: Range<usize>| {
            if range.end > kept_pixels {
                return None;
            }
            let inputs = [&rows[0], &rows[1], &whole[0], &whole[1]];
            let (message, kept) =
                chunk_terms::message_keeping(l.gate.as_ref(), &l.cross_attn, inputs, &nbrs, range, policy)?;
            Some((finish(&l.cross_attn, &rows[0], message, policy), kept))
        };
        let keep: Option<Arc<ChunkKeep<ChunkLayers>>> = (kept_pixels > 0).then(|| Arc::new(keep) as _);
        // The chunk's gradients in the recomputed step's backward pass: on the host where
        // `ops::host_backward` allows, else Burn's autodiff through `chunk`.
        let nbrs = geo.neighbours.clone();
        let f = move |l: &ChunkLayers,
                      rows: &[Tensor<2>],
                      whole: &[Tensor<2>],
                      range: Range<usize>,
                      grad_out: Tensor<2>,
                      kept: Option<Kept>,
                      backward: &mut dyn FnMut(Tensor<1>) -> Gradients| {
            let gate = l.gate.as_ref();
            chunk_terms::backward(gate, &l.cross_attn, rows, whole, &nbrs, range, grad_out, kept, backward, policy)
        };
        let backward: Arc<ChunkBackward<ChunkLayers>> = Arc::new(f);
        // Without gradients the chunks run side by side on the CPU: Burn's CPU backends take
        // exp and sigmoid on one core, and those are much of a chunk's time (docs/design.md,
        // "Fusion cost"). With gradients they are one recomputed step, side by side again.
        let rows = vec![t1, geo.pixels.clone()];
        let whole = vec![geo.points.clone(), geo.projected.clone()];
        let host = ChunkHost { backward, keep };
        chunked_rows_with(&layers, rows, whole, self.chunk_pixels, chunk, Some(host), backprop)
    }
}

/// A stage's tokens, channel-last: `feature: [B, C, h, w]` → values `[B·h·w, C]`.
fn tokens(feature: &Tensor<4>) -> Vec<f32> {
    let [b, c, h, w] = feature.dims();
    ops::with_values(feature, |f| kernels::transpose::channel_last(f, b, c, h * w))
}

thread_local! {
    static HOST_STAGES: std::cell::Cell<u64> = const { std::cell::Cell::new(0) };
}

/// How many stages [`Gcmf::forward_host`] has run on this thread (tests check that it does).
pub fn host_stages_on_this_thread() -> u64 {
    HOST_STAGES.with(|n| n.get())
}

/// The cross-attention layer's tail on a chunk's message: `query, message: [len, C]` →
/// `[len, C]`.
fn finish(attn: &AttentionLayer, query: &Tensor<2>, message: Tensor<2>, policy: Policy) -> Tensor<2> {
    let [len, c] = query.dims();
    attn.finish(query.clone().reshape([len, 1, c]), message.reshape([len, 1, c]), policy).reshape([len, c])
}

#[cfg(test)]
mod tests {
    use burn::tensor::Distribution;
    use geom::Intrinsics;

    use super::*;
    use crate::aca::{Aca, AcaConfig, Aggregation, back_project};

    /// A stage of `b` images `h × w` against `n` random points for `aca` (16 point channels):
    /// depth in 0.8–1.0 m, confidence 0.3.
    fn stage<'a>(aca: &'a Aca, (b, h, w, n): (usize, usize, usize, usize), device: &Device) -> StageGeometry<'a> {
        let depth = Tensor::<4>::random([b, 1, h, w], Distribution::Uniform(0.8, 1.0), device);
        let cams = vec![Intrinsics { fx: 5.0, fy: 5.0, cx: 2.5, cy: 1.5 }; b];
        let pixels = back_project(depth, &cams);
        let points = Tensor::<3>::random([b, n, 3], Distribution::Uniform(-0.3, 1.0), device);
        let conf = Tensor::<4>::full([b, 1, h, w], 0.3, device);
        let neighbours = aca.search(&pixels, &conf, &points, w);
        let projected = aca.project_points(Tensor::random([b, 16, n], Distribution::Default, device));
        StageGeometry {
            aca,
            pixels: pixels.reshape([b * h * w, 3]),
            points: points.reshape([b * n, 3]),
            projected,
            neighbours: Arc::new(neighbours),
        }
    }

    /// The whole stage without autodiff, host paths (the stage's, and the self-attention's on
    /// its own) against Burn ops, for the gated, plain-K and single-neighbour aggregations, with
    /// and without ReZero's residual.
    fn host_kernel_equals_ops(device: Device) {
        device.seed(0xD7E4); // the same draws in every run
        let (b, c, h, w, n) = (2, 8, 5, 6, 40);
        for aggregation in [Aggregation::Aca, Aggregation::Knn, Aggregation::None] {
            let aca = AcaConfig { aggregation, ..Default::default() }.init(16, c, &device);
            let geo = stage(&aca, (b, h, w, n), &device);
            let feature = Tensor::<4>::random([b, c, h, w], Distribution::Default, &device);
            let plain = GcmfConfig { heads: 2, chunk_pixels: 13, ..Default::default() }.init(c, &device);
            // ReZero's α away from its start, so that the residual's both terms count.
            let mut rezero = plain.clone().with_start(FusionStart::Rezero, &device);
            rezero.rezero = Some(Param::from_tensor(Tensor::full([1], 0.7, &device)));
            let attended = |policy| plain.self_attend(feature.clone(), policy).into_data().try_to_vec::<f32>().unwrap();
            for (x, y) in attended(Policy::Host).iter().zip(&attended(Policy::Reference)) {
                assert!((x - y).abs() <= 1e-5 * (1.0 + y.abs()), "{aggregation:?}, self-attention: {x} vs {y}");
            }
            for (name, gcmf) in [("plain", plain), ("ReZero", rezero)] {
                let run = |policy| gcmf.forward_with(feature.clone(), &geo, Backprop::Recompute, policy);
                let before = host_stages_on_this_thread();
                let host = run(Policy::Host).into_data().try_to_vec::<f32>().unwrap();
                assert_eq!(host_stages_on_this_thread() - before, 1, "{name}: the stage ran on the host");
                let ops = run(Policy::Reference).into_data().try_to_vec::<f32>().unwrap();
                assert_eq!(host_stages_on_this_thread() - before, 1, "{name}: the reference took Burn's ops");
                for (x, y) in host.iter().zip(&ops) {
                    assert!((x - y).abs() <= 1e-5 * (1.0 + y.abs()), "{aggregation:?}, {name}: {x} vs {y}");
                }
            }
        }
    }

    #[test]
    fn host_kernel_equals_ops_on_flex() {
        host_kernel_equals_ops(Device::flex());
    }

    #[test]
    fn chunking_does_not_change_the_result_and_shapes_hold() {
        let device = Device::flex();
        device.seed(0xA574); // the same draws in every run
        let (b, c, h, w, n) = (2, 8, 4, 6, 40);
        let aca = AcaConfig::default().init(16, c, &device);
        let geo = stage(&aca, (b, h, w, n), &device);
        let feature = Tensor::<4>::random([b, c, h, w], Distribution::Default, &device);
        let whole = GcmfConfig { heads: 2, chunk_pixels: 1000, ..Default::default() }.init(c, &device);
        let a = whole.forward(feature.clone(), &geo, Policy::Host);
        assert_eq!(a.dims(), [b, c, h, w]);
        let chunked = Gcmf { chunk_pixels: 7, ..whole };
        let b2 = chunked.forward(feature, &geo, Policy::Host);
        let (a, b2) = (a.into_data().try_to_vec::<f32>().unwrap(), b2.into_data().try_to_vec::<f32>().unwrap());
        for (x, y) in a.iter().zip(&b2) {
            assert!((x - y).abs() < 1e-5);
        }
    }
}
