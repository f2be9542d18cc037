//! The attention layers' tail, `x + LN₂(MLP([x, LN₁(merge(message))]))`, in training on flex:
//! one host step (`crate::host_step`) whose forward is `kernels::tail`'s and whose backward is
//! `kernels::tail::AttentionTail::backward` (docs/performance.md, "The attention layers'
//! backward on the host").
//!
//! As Burn ops the tail is about thirty nodes on the tape per layer (each LayerNorm alone is a
//! mean, a variance, a square root, a division and the affine map, each with its backward),
//! every one a pass over `[rows, C]` on one core. GCMF's self-attention takes it in every
//! training step, and the cross-attention's tail runs on a chunk's local tape inside the
//! recomputed step's backward pass (`super::chunk_terms::backward`). The step's backward
//! computes the tail's forward again a block of rows at a time and goes back through it while
//! the block is in cache; only the inputs are kept between the passes.
//!
//! Tested against Burn's tape below (values, and the gradients of both inputs and of every
//! layer, with biases and non-trivial norms).

use burn::tensor::Tensor;
use kernels::tail::AttentionTail;

use super::attention_layer::AttentionLayer;
use crate::host_step::{self, HostGradients, Operand};

/// The layer's tail on `x, message: [rows, C]` → `[rows, C]` as the step, or `None` where the
/// tensors are not on `Autodiff<Flex>` or nothing is tracked (the caller runs Burn's ops).
pub(super) fn finish(layer: &AttentionLayer, x: &Tensor<2>, message: &Tensor<2>) -> Option<Tensor<2>> {
    let matrix = |t: &Tensor<2>| Operand::Matrix(t.clone());
    let l = layer;
    let operands = [
        matrix(x),
        matrix(message),
        matrix(&l.merge.weight.val()),
        Operand::of(&l.merge.bias),
        matrix(&l.mlp1.weight.val()),
        Operand::of(&l.mlp1.bias),
        matrix(&l.mlp2.weight.val()),
        Operand::of(&l.mlp2.bias),
        Operand::Vector(l.norm1.gamma.val()),
        Operand::of(&l.norm1.beta),
        Operand::Vector(l.norm2.gamma.val()),
        Operand::of(&l.norm2.beta),
    ];
    host_step::run(&operands, 2, x.dims(), |v| {
        let tail = l.host_tail();
        let y = tail.finish(v[0], v[1]);
        (TailGradients(tail), y)
    })
}

/// The tail's way back, in the operands' order.
#[derive(Debug)]
struct TailGradients(AttentionTail);

impl HostGradients for TailGradients {
    fn gradients(&self, inputs: &[&[f32]], dout: &[f32]) -> Vec<Vec<f32>> {
        let g = self.0.backward(inputs[0], inputs[1], dout);
        let [(mw, mb), (w1, b1), (w2, b2), (g1, be1), (g2, be2)] = [g.merge, g.mlp1, g.mlp2, g.norm1, g.norm2];
        vec![g.dx, g.dmessage, mw, mb, w1, b1, w2, b2, g1, be1, g2, be2]
    }
}

#[cfg(test)]
mod tests {
    use burn::module::Param;
    use burn::tensor::{Device, Distribution};

    use super::*;
    use crate::host_step::{assert_equals_the_tape, grad_values};
    use crate::ops::values;

    /// Values and every gradient (both inputs, each layer's weight and bias, each norm's `γ` and
    /// `β`) equal Burn's tape, for a self-attention's shape and a chunk's (one query per row),
    /// with row counts that fill no block evenly, on every vector path.
    #[test]
    fn equals_burns_tape_values_and_gradients() {
        let device = Device::flex().autodiff();
        device.seed(0x7A11); // the same draws in every run
        for (n, l, c, heads) in [(2, 300, 16, 4), (700, 1, 12, 3)] {
            let mut layer = AttentionLayer::new(c, heads, &device);
            let r = |shape: [usize; 1]| {
                Param::from_tensor(Tensor::random(shape, Distribution::Uniform(-0.5, 0.5), &device))
            };
            layer.merge.bias = Some(r([c]));
            layer.mlp1.bias = Some(r([2 * c]));
            layer.mlp2.bias = Some(r([c]));
            layer.norm1.gamma = Param::from_tensor(Tensor::random([c], Distribution::Uniform(0.5, 1.5), &device));
            layer.norm2.beta = Some(r([c]));
            let x = Tensor::<3>::random([n, l, c], Distribution::Default, &device).require_grad();
            let m = Tensor::<3>::random([n, l, c], Distribution::Default, &device).require_grad();
            let grads_of = |g: &burn::tensor::Gradients| {
                let ls = &layer;
                let mut all = vec![values(x.grad(g).unwrap()), values(m.grad(g).unwrap())];
                for lin in [&ls.merge, &ls.mlp1, &ls.mlp2] {
                    all.extend([grad_values(Some(&lin.weight), g), grad_values(lin.bias.as_ref(), g)]);
                }
                for norm in [&ls.norm1, &ls.norm2] {
                    all.extend([grad_values(Some(&norm.gamma), g), grad_values(norm.beta.as_ref(), g)]);
                }
                all
            };
            let run = |policy| layer.finish(x.clone(), m.clone(), policy);
            assert_equals_the_tape(run, grads_of, &format!("[{n}, {l}, {c}]"));
        }
    }
}
