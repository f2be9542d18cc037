//! LoFTR's encoder layer (`transformer.py`, `LoFTREncoderLayer`) with linear attention:
//! `x + LN(MLP([x, LN(merge(attn(Wq x, Wk s, Wv s)))]))`. Self-attention is `layer(x, x)`,
//! cross-attention `layer(x, source)`.

use burn::module::Module;
use burn::nn::{Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};

use kernels::attention::LinearAttention;
use kernels::tail::AttentionTail;

use super::attention_step;
use super::linear_attention::linear_attention;
use super::tail_step;
use crate::ops::{self, LayerValues, Policy, values};
use crate::row_linear::forward_rows;

#[derive(Module, Debug)]
pub struct AttentionLayer {
    pub q: Linear,
    pub k: Linear,
    pub v: Linear,
    pub merge: Linear,
    pub mlp1: Linear,
    pub mlp2: Linear,
    pub norm1: LayerNorm,
    pub norm2: LayerNorm,
    pub heads: usize,
}

/// ε of the layer's two LayerNorms (PyTorch's and Burn's default; the host tail,
/// `kernels::tail`, is given it too).
pub const LAYER_NORM_EPSILON: f64 = 1e-5;

fn linear(d_in: usize, d_out: usize, device: &Device) -> Linear {
    // LoFTR: Xavier-uniform on every weight, no biases.
    LinearConfig::new(d_in, d_out)
        .with_bias(false)
        .with_initializer(Initializer::XavierUniform { gain: 1.0 })
        .init(device)
}

impl AttentionLayer {
    /// `channels` must be divisible by `heads`.
    pub fn new(channels: usize, heads: usize, device: &Device) -> Self {
        assert!(heads > 0 && channels.is_multiple_of(heads), "{channels} channels cannot be split into {heads} heads");
        Self {
            q: linear(channels, channels, device),
            k: linear(channels, channels, device),
            v: linear(channels, channels, device),
            merge: linear(channels, channels, device),
            mlp1: linear(2 * channels, 2 * channels, device),
            mlp2: linear(2 * channels, channels, device),
            norm1: LayerNormConfig::new(channels).with_epsilon(LAYER_NORM_EPSILON).init(device),
            norm2: LayerNormConfig::new(channels).with_epsilon(LAYER_NORM_EPSILON).init(device),
            heads,
        }
    }

    /// `x: [N, L, C]` queries, `source: [N, S, C]` keys and values → `[N, L, C]`.
    pub fn forward(&self, x: Tensor<3>, source: Tensor<3>, policy: Policy) -> Tensor<3> {
        let message = self.attend(x.clone(), source, policy);
        self.finish(x, message, policy)
    }

    /// The attention itself, `attn(Wq x, Wk s, Wv s)` with the heads joined again:
    /// `x: [N, L, C]`, `source: [N, S, C]` → the message `[N, L, C]`. For `L > 1` on the host
    /// kernel (`kernels::attention`, the same sum) where [`ops::host_path`] allows, and in
    /// training on flex as the host step of `super::attention_step`; single queries (the
    /// cross-attention) have theirs in the chunk (`super::chunk_terms`).
    pub fn attend(&self, x: Tensor<3>, source: Tensor<3>, policy: Policy) -> Tensor<3> {
        let [n, l, c] = x.dims();
        let s = source.dims()[1];
        if l > 1 && ops::host_path(policy, &[&x, &source], &[self]) {
            let out = ops::with_values(&x, |x| self.host_attention().attend(x, &values(source), n, l, s));
            return ops::tensor(out, [n, l, c], &x.device());
        }
        if l > 1
            && policy == Policy::Host
            && let Some(out) = attention_step::attend(
                self,
                &x.clone().reshape([n * l, c]),
                &source.clone().reshape([n * s, c]),
                n,
                l,
                s,
            )
        {
            return out.reshape([n, l, c]);
        }
        let (h, d) = (self.heads, c / self.heads);
        let q = forward_rows(&self.q, x).reshape([n, l, h, d]);
        let k = forward_rows(&self.k, source.clone()).reshape([n, s, h, d]);
        let v = forward_rows(&self.v, source).reshape([n, s, h, d]);
        linear_attention(q, k, v).reshape([n, l, c]) // [N, L, C]
    }

    /// The rest of the layer, `x + LN(MLP([x, LN(merge(message))]))`: `x, message: [N, L, C]` →
    /// `[N, L, C]`; on the host kernel (`kernels::tail`, the same function) where
    /// [`ops::host_path`] allows, and in training on flex as the host step of
    /// `super::tail_step`.
    pub fn finish(&self, x: Tensor<3>, message: Tensor<3>, policy: Policy) -> Tensor<3> {
        if ops::host_path(policy, &[&x, &message], &[self]) {
            let out = ops::with_values(&x, |x| self.host_tail().finish(x, &values(message)));
            return ops::tensor(out, x.dims(), &x.device());
        }
        let [n, l, c] = x.dims();
        if policy == Policy::Host
            && let Some(out) =
                tail_step::finish(self, &x.clone().reshape([n * l, c]), &message.clone().reshape([n * l, c]))
        {
            return out.reshape([n, l, c]);
        }
        let m = self.norm1.forward(forward_rows(&self.merge, message));
        let m = forward_rows(&self.mlp2, relu(forward_rows(&self.mlp1, Tensor::cat(vec![x.clone(), m], 2)))); // [N, L, C]
        x + self.norm2.forward(m)
    }
}

impl AttentionLayer {
    /// The whole layer on the host kernels, on values: `x: [N, L, C]` queries (`L > 1`),
    /// `source: [N, S, C]` → `[N, L, C]`, as [`AttentionLayer::forward`] gives it on the host
    /// path. The caller checks [`ops::host_path`] (GCMF's stage, which has its tokens'
    /// values already, `super::gcmf`).
    pub fn forward_values(&self, x: &[f32], source: &[f32], n: usize, l: usize, s: usize) -> Vec<f32> {
        let message = self.host_attention().attend(x, source, n, l, s);
        self.host_tail().finish(x, &message)
    }

    /// The attention's projections on the host.
    pub(super) fn host_attention(&self) -> LinearAttention {
        let c = self.q.weight.dims()[0];
        let [q, k, v] = [&self.q, &self.k, &self.v].map(LayerValues::linear);
        LinearAttention::new(q.dense(), k.dense(), v.dense(), c, self.heads)
    }

    /// The tail's layers on the host.
    pub(super) fn host_tail(&self) -> AttentionTail {
        let c = self.q.weight.dims()[0];
        let [merge, mlp1, mlp2] = [&self.merge, &self.mlp1, &self.mlp2].map(LayerValues::linear);
        let [n1, n2] = [&self.norm1, &self.norm2].map(LayerValues::norm);
        let norms = [n1.scale(), n2.scale()];
        AttentionTail::new(merge.dense(), mlp1.dense(), mlp2.dense(), norms, c, LAYER_NORM_EPSILON as f32)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::parity_fixtures::{assert_matches, load_pytorch, tensor, tensors};

    /// Parity with LoFTR's encoder layer built in PyTorch (`scripts/make_parity_fixtures.py`),
    /// its weights loaded under LoFTR's names: self-attention, cross-attention with L ≠ S, and
    /// one query against 16 keys (GCMF's cross-attention, which takes the single-query order).
    #[test]
    fn equals_loftrs_encoder_layer_in_pytorch() {
        let device = Device::flex();
        device.seed(0xC58C); // the same draws in every run
        let mut layer = AttentionLayer::new(32, 4, &device);
        let renames = [
            (r"^q_proj\.", "q."),
            (r"^k_proj\.", "k."),
            (r"^v_proj\.", "v."),
            (r"^mlp\.0\.", "mlp1."),
            (r"^mlp\.2\.", "mlp2."),
        ];
        load_pytorch(&mut layer, "loftr_layer.safetensors", &renames);
        let io = tensors("loftr_layer_io.safetensors");
        let t = |key: &str| tensor::<3>(&io, key, &device);
        for policy in [Policy::Host, Policy::Reference] {
            assert_matches(layer.forward(t("x"), t("x"), policy), &io["self_out"], "self-attention");
            assert_matches(layer.forward(t("x"), t("source"), policy), &io["cross_out"], "cross-attention");
            let single = layer.forward(t("x1"), t("source1"), policy);
            assert_matches(single, &io["single_out"], "one query against K = 16");
        }
    }

    /// The host attention and tail equal Burn's ops on flex, self- and cross-attention, with
    /// biases and non-trivial norms, at row counts that fill no block evenly, on every vector
    /// path; autodiff inputs and single queries take Burn ops.
    #[test]
    fn the_host_path_equals_burn_ops_on_flex() {
        use burn::module::Param;
        use burn::tensor::Distribution;
        let device = Device::flex();
        device.seed(0x9C18); // the same draws in every run
        for (n, l, s, c, heads) in [(2, 37, 37, 16, 4), (1, 600, 50, 12, 3), (2, 1, 16, 8, 2)] {
            let mut layer = AttentionLayer::new(c, heads, &device);
            let r = |shape: [usize; 1]| {
                Param::from_tensor(Tensor::random(shape, Distribution::Uniform(-0.5, 0.5), &device))
            };
            for lin in [&mut layer.q, &mut layer.k, &mut layer.v, &mut layer.merge] {
                lin.bias = Some(r([c]));
            }
            layer.mlp1.bias = Some(r([2 * c]));
            layer.mlp2.bias = Some(r([c]));
            layer.norm1.gamma = r([c]);
            layer.norm2.beta = Some(r([c]));
            let x = Tensor::<3>::random([n, l, c], Distribution::Default, &device);
            let src = Tensor::<3>::random([n, s, c], Distribution::Default, &device);
            let want = values(layer.forward(x.clone(), src.clone(), Policy::Reference));
            kernels::testing::at_every_simd_level(|level| {
                let got = values(layer.forward(x.clone(), src.clone(), Policy::Host));
                kernels::testing::assert_close(&got, &want, &format!("L {l}, S {s}, {level:?}"));
            });
        }
    }
}
