//! The attention layers' linear attention with its projections, `attn(W_q x, W_k s, W_v s)`,
//! in training on flex for `L > 1` queries (GCMF's self-attention): one host step
//! (`crate::host_step`) whose forward is `kernels::attention`'s and whose backward is
//! `kernels::attention::LinearAttention::backward` (docs/performance.md, "The attention
//! layers' backward on the host").
//!
//! As Burn ops it is three projections, the feature map, and per head `D × D` matrix products
//! batched over images and heads, with the layout changes between `[N, L, H, D]` and `[N, H,
//! L, D]` taken both ways, each a node on the tape. The step keeps the inputs only; its
//! backward computes the per-head sums and each block's forward again.
//!
//! Tested against Burn's tape below (values, the gradients of both inputs and of every
//! projection, with biases).

use burn::tensor::Tensor;
use kernels::attention::LinearAttention;

use super::attention_layer::AttentionLayer;
use crate::host_step::{self, HostGradients, Operand};

/// The attention of `x: [N·L, C]` (queries) against `source: [N·S, C]` → the message `[N·L,
/// C]` as the step, or `None` where the tensors are not on `Autodiff<Flex>` or nothing is
/// tracked (the caller runs Burn's ops).
pub(super) fn attend(
    layer: &AttentionLayer,
    x: &Tensor<2>,
    source: &Tensor<2>,
    n: usize,
    l: usize,
    s: usize,
) -> Option<Tensor<2>> {
    let matrix = |t: &Tensor<2>| Operand::Matrix(t.clone());
    let operands = [
        matrix(x),
        matrix(source),
        matrix(&layer.q.weight.val()),
        Operand::of(&layer.q.bias),
        matrix(&layer.k.weight.val()),
        Operand::of(&layer.k.bias),
        matrix(&layer.v.weight.val()),
        Operand::of(&layer.v.bias),
    ];
    host_step::run(&operands, 2, x.dims(), |v| {
        let attention = layer.host_attention();
        let y = attention.attend(v[0], v[1], n, l, s);
        (AttentionGradients { attention, n, l, s }, y)
    })
}

/// The attention's way back, in the operands' order.
#[derive(Debug)]
struct AttentionGradients {
    attention: LinearAttention,
    n: usize,
    l: usize,
    s: usize,
}

impl HostGradients for AttentionGradients {
    fn gradients(&self, inputs: &[&[f32]], dout: &[f32]) -> Vec<Vec<f32>> {
        let g = self.attention.backward(inputs[0], inputs[1], self.n, self.l, self.s, dout);
        let [(wq, bq), (wk, bk), (wv, bv)] = [g.q, g.k, g.v];
        vec![g.dx, g.dsource, wq, bq, wk, bk, wv, bv]
    }
}

#[cfg(test)]
mod tests {
    use burn::module::Param;
    use burn::tensor::{Device, Distribution};

    use super::*;
    use crate::host_step::{assert_equals_the_tape, grad_values};
    use crate::ops::values;

    /// Values and every gradient (queries, source, each projection's weight and bias) equal
    /// Burn's tape, for a self-attention (the source the queries' tensor) and a cross-attention
    /// with `L ≠ S` over several blocks, on every vector path.
    #[test]
    fn equals_burns_tape_values_and_gradients() {
        let device = Device::flex().autodiff();
        device.seed(0xA77E); // the same draws in every run
        for (n, l, s, c, heads, same) in [(2, 300, 300, 16, 4, true), (1, 700, 530, 12, 3, false)] {
            let mut layer = AttentionLayer::new(c, heads, &device);
            let r = || Param::from_tensor(Tensor::random([c], Distribution::Uniform(-0.5, 0.5), &device));
            for lin in [&mut layer.q, &mut layer.k, &mut layer.v] {
                lin.bias = Some(r());
            }
            let x = Tensor::<3>::random([n, l, c], Distribution::Default, &device).require_grad();
            let src = match same {
                true => x.clone(),
                false => Tensor::<3>::random([n, s, c], Distribution::Default, &device).require_grad(),
            };
            let grads_of = |g: &burn::tensor::Gradients| {
                let mut all = vec![values(x.grad(g).unwrap())];
                if !same {
                    all.push(values(src.grad(g).unwrap()));
                }
                for lin in [&layer.q, &layer.k, &layer.v] {
                    all.extend([grad_values(Some(&lin.weight), g), grad_values(lin.bias.as_ref(), g)]);
                }
                all
            };
            let run = |policy| layer.attend(x.clone(), src.clone(), policy);
            assert_equals_the_tape(run, grads_of, &format!("L {l}, S {s}"));
        }
    }
}
