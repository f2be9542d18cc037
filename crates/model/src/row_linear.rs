//! Linear layers applied to the rows of a tensor of any rank.
//!
//! Burn 0.22's `linear` keeps a `[N, S, C]` input batched (`N` products of `[S, C] × [C, C']`
//! with the weight broadcast) unless folding the batches into the rows brings the product
//! closer to square; with GCMF's shapes (`S = K = 16` or `S = 1`, `C = 32`) it never folds. On
//! flex the backward pass of that batched form is several times slower than the same layer on
//! the folded rows (docs/performance.md, "Batched linear layers and their backward pass on
//! flex"). Folding is exact — every row meets the same weight — so the fusion
//! path applies its layers here, to the rows.
//!
//! In training on flex the layer is a custom autodiff step whose forward and backward are
//! `kernels::linear`, the rows in blocks on every core: flex runs a product below 192³
//! multiply-adds on one core, and the attention layers' are below that at the synthetic
//! benchmark's size, forward and backward (docs/performance.md, "Both cores on the small
//! layers"). Elsewhere it is Burn's `linear`; both give the same values to rounding (tested
//! against Burn's tape below).

use std::cell::Cell;
use std::sync::Arc;

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::{BalancedCheckpointing, CheckpointStrategy, NoCheckpointing};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, DispatchKindConversion, DispatchTensor, Flex};
use burn::nn::Linear;
use burn::tensor::Tensor;
use burn::tensor::module::linear;

use crate::ops::{finish_step, primitive, step_parent, step_parents, values, with_values};

/// `x · weight + bias` over the last axis of `x: [..., C]`, as one `[rows, C] × [C, C']`
/// product → `[..., C']`: the host step in training on flex, Burn's `linear` elsewhere.
pub fn linear_rows<const D: usize>(x: Tensor<D>, weight: Tensor<2>, bias: Option<Tensor<1>>) -> Tensor<D> {
    let mut dims = x.dims();
    let [d_in, d_out] = weight.dims();
    assert_eq!(dims[D - 1], d_in, "the last axis must be the layer's input width");
    let rows = dims[..D - 1].iter().product();
    dims[D - 1] = d_out;
    let x = x.reshape([rows, d_in]);
    let args = Args { x: &x, weight: &weight, bias: bias.as_ref() };
    run::<Flex, NoCheckpointing>(&args)
        .or_else(|| run::<Flex, BalancedCheckpointing>(&args))
        .unwrap_or_else(|| linear(x, weight, bias))
        .reshape(dims)
}

/// [`Linear::forward`] on the rows of `x: [..., C]` → `[..., C']` (see [`linear_rows`]).
pub fn forward_rows<const D: usize>(layer: &Linear, x: Tensor<D>) -> Tensor<D> {
    linear_rows(x, layer.weight.val(), layer.bias.as_ref().map(|b| b.val()))
}

thread_local! {
    static TAKEN: Cell<u64> = const { Cell::new(0) };
}

/// How many times the host step has been taken on this thread (tests check that it is).
pub fn steps_on_this_thread() -> u64 {
    TAKEN.with(|t| t.get())
}

/// One layer's operands: `x: [M, C_in]`, `weight: [C_in, C_out]`, `bias: [C_out]`.
struct Args<'a> {
    x: &'a Tensor<2>,
    weight: &'a Tensor<2>,
    bias: Option<&'a Tensor<1>>,
}

/// The step's backward pass.
#[derive(Debug)]
struct LinearStep;

/// What the backward pass needs: the input as the tensor it was (its buffer shared, not
/// copied), the weight's and bias's values on the host; `real` marks which parent slots (input, weight,
/// bias) stand for a tracked tensor.
#[derive(Debug)]
struct State<B: Backend> {
    x: FloatTensor<B>,
    w: Vec<f32>,
    b: Option<Vec<f32>>,
    cin: usize,
    cout: usize,
    real: [bool; 3],
}

impl<B> Backward<B, 3> for LinearStep
where
    B: Backend,
    DispatchTensor: DispatchKindConversion<B>,
{
    type State = Arc<State<B>>;

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let s = &ops.state;
        let grad = Tensor::<2>::from_primitive::<B>(grads.consume::<B>(&ops.node)); // [M, C_out]
        let device = grad.device();
        let parent = |i: usize| ops.parents[i].as_ref().filter(|_| s.real[i]).map(|p| p.id);
        let (xid, wid, bid) = (parent(0), parent(1), parent(2));
        let x = Tensor::<2>::from_primitive::<B>(s.x.clone());
        let m = x.dims()[0];
        // Without the bias among the tracked parents the kernel takes no column sums.
        let b = s.b.as_deref().filter(|_| bid.is_some());
        let layer = kernels::linear::Linear { w: &s.w, b, cin: s.cin, cout: s.cout };
        // The input read in place (it is shared with the forward's other readers), the gradient
        // taken over (usually its only holder).
        let g = with_values(&x, |x| layer.backward(x, &values(grad), xid.is_some()));
        if let (Some(id), Some(dx)) = (xid, g.dx) {
            grads.register::<B>(id, primitive::<B, 2>(dx, [m, s.cin], &device));
        }
        if let Some(id) = wid {
            grads.register::<B>(id, primitive::<B, 2>(g.dw, [s.cin, s.cout], &device));
        }
        if let (Some(id), Some(db)) = (bid, g.db) {
            grads.register::<B>(id, primitive::<B, 1>(db, [s.cout], &device));
        }
    }
}

/// The step on `Autodiff<B, C>`, or `None` when the tensors are not of it or nothing is tracked.
fn run<B, C>(a: &Args) -> Option<Tensor<2>>
where
    B: Backend,
    C: CheckpointStrategy,
    DispatchTensor: DispatchKindConversion<B> + DispatchKindConversion<Autodiff<B, C>>,
{
    // The tracked ones, as the step's parents (in slots input, weight, bias).
    let slots = [
        step_parent::<B, C, 2>(Some(a.x.clone()))?,
        step_parent::<B, C, 2>(Some(a.weight.clone()))?,
        step_parent::<B, C, 1>(a.bias.cloned())?,
    ];
    let (parents, real) = step_parents(&slots)?;
    let inner = a.x.clone().inner();
    let device = inner.device();
    let xi = inner.clone().try_into_primitive::<B>().ok()?;
    let [m, cin] = a.x.dims();
    let cout = a.weight.dims()[1];
    let w = values(a.weight.clone().inner());
    let b = a.bias.map(|b| values(b.clone().inner()));
    let layer = kernels::linear::Linear { w: &w, b: b.as_deref(), cin, cout };
    let y = with_values(&inner, |x| layer.forward(x));
    let out = primitive::<B, 2>(y, [m, cout], &device);
    TAKEN.with(|t| t.set(t.get() + 1));
    Some(finish_step(LinearStep, parents, Arc::new(State { x: xi, w, b, cin, cout, real }), out))
}

#[cfg(test)]
mod tests {
    use burn::nn::LinearConfig;
    use burn::tensor::{Device, Distribution};

    use super::*;

    /// Values and gradients (input, weight, bias) equal Burn's own `Linear::forward`.
    #[test]
    fn equals_the_layer_values_and_gradients() {
        let device = Device::flex().autodiff();
        device.seed(0x6E9A); // the same draws in every run
        let layer = LinearConfig::new(6, 5).init(&device);
        let x = Tensor::<3>::random([7, 4, 6], Distribution::Default, &device).require_grad();
        let before = steps_on_this_thread();
        let got = forward_rows(&layer, x.clone());
        assert_eq!(steps_on_this_thread() - before, 1, "the host step was not taken");
        let want = layer.forward(x.clone());
        assert_eq!(got.dims(), [7, 4, 5]);
        let close = |a: Vec<f32>, b: Vec<f32>| {
            assert_eq!(a.len(), b.len());
            for (p, q) in a.iter().zip(&b) {
                assert!((p - q).abs() <= 1e-5 * (1.0 + q.abs()), "{p} vs {q}");
            }
        };
        let v = |t: Tensor<3>| t.into_data().try_to_vec::<f32>().unwrap();
        close(v(got.clone()), v(want.clone()));
        let weights = Tensor::<3>::random([7, 4, 5], Distribution::Default, &device);
        let (gg, gw) = ((got * weights.clone()).sum().backward(), (want * weights).sum().backward());
        close(v(x.grad(&gg).unwrap()), v(x.grad(&gw).unwrap()));
        let w = |g| layer.weight.grad(g).unwrap().into_data().try_to_vec::<f32>().unwrap();
        close(w(&gg), w(&gw));
        let b = |g| layer.bias.as_ref().unwrap().grad(g).unwrap().into_data().try_to_vec::<f32>().unwrap();
        close(b(&gg), b(&gw));
    }
}
