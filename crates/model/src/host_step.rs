//! A custom autodiff step for a layer whose forward and backward are host kernels on flex: the
//! operands (inputs, weights, biases) are the step's parents, the inputs' tensors are kept for
//! the backward pass (their buffers shared, not copied), and the kernel's [`HostGradients`]
//! gives every operand's gradient from the inputs' values. GCMF's attention layers use it in
//! training (`fusion::attention_step`, `fusion::tail_step`); `crate::row_linear` and
//! `crate::conv_backward` predate it and keep their own steps.

use std::cell::Cell;
use std::marker::PhantomData;
use std::sync::Arc;

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::{BalancedCheckpointing, CheckpointStrategy, NoCheckpointing};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, DispatchKindConversion, DispatchTensor, Flex};
use burn::tensor::Tensor;

use crate::ops::{finish_step, primitive, step_parent, step_parents, values};

/// One operand of a step: a tensor of rank 1 or 2, or none (a layer without a bias).
#[derive(Clone)]
pub enum Operand {
    Absent,
    Vector(Tensor<1>),
    Matrix(Tensor<2>),
}

impl Operand {
    /// A bias or a norm's `β`, if the layer has one.
    pub fn of(p: &Option<burn::module::Param<Tensor<1>>>) -> Self {
        p.as_ref().map_or(Operand::Absent, |b| Operand::Vector(b.val()))
    }

    fn dims(&self) -> Vec<usize> {
        match self {
            Operand::Absent => Vec::new(),
            Operand::Vector(t) => t.dims().to_vec(),
            Operand::Matrix(t) => t.dims().to_vec(),
        }
    }

    /// The slot's parent on `Autodiff<B, C>` ([`step_parent`]).
    #[allow(clippy::type_complexity)]
    fn parent<B, C>(&self) -> Option<Option<FloatTensor<Autodiff<B, C>>>>
    where
        B: Backend,
        C: CheckpointStrategy,
        DispatchTensor: DispatchKindConversion<Autodiff<B, C>>,
    {
        match self {
            Operand::Absent => Some(None),
            Operand::Vector(t) => step_parent::<B, C, 1>(Some(t.clone())),
            Operand::Matrix(t) => step_parent::<B, C, 2>(Some(t.clone())),
        }
    }
}

/// A kernel's way back: every operand's gradient (in the operands' order, each row-major in its
/// operand's shape) from the values of the step's inputs (the first operands, as the forward
/// read them) and the output's gradient `dout`. Gradients of absent or untracked operands are
/// not read.
pub trait HostGradients: std::fmt::Debug + Send + Sync + 'static {
    fn gradients(&self, inputs: &[&[f32]], dout: &[f32]) -> Vec<Vec<f32>>;
}

/// The step with the operands `operands`, of which the first `inputs` are the inputs (matrices):
/// `forward` gets their values and returns the kernel (for the backward pass) and the output's
/// values, `[rows, cols]` = `out`. `None` where the operands are not on `Autodiff<Flex>` or
/// nothing is tracked: the caller then runs Burn's ops.
pub fn run<K: HostGradients, const N: usize>(
    operands: &[Operand; N],
    inputs: usize,
    out: [usize; 2],
    forward: impl FnOnce(&[&[f32]]) -> (K, Vec<f32>),
) -> Option<Tensor<2>> {
    let mut forward = Some(forward);
    if let Some(t) = on::<Flex, NoCheckpointing, K, N>(operands, inputs, out, &mut forward) {
        return Some(t);
    }
    on::<Flex, BalancedCheckpointing, K, N>(operands, inputs, out, &mut forward)
}

/// The values of `tensors`, read in place where they lie contiguous in a flex buffer, else
/// copied ([`values`]), handed to `f` together.
fn with_all_values<R>(tensors: &[Tensor<2>], f: impl FnOnce(&[&[f32]]) -> R) -> R {
    let flex: Vec<Option<FloatTensor<Flex>>> =
        tensors.iter().map(|t| t.clone().inner().try_into_primitive::<Flex>().ok()).collect();
    let in_place: Vec<Option<&[f32]>> = flex.iter().map(|p| p.as_ref().and_then(|p| p.as_slice::<f32>())).collect();
    let copies: Vec<Option<Vec<f32>>> =
        tensors.iter().zip(&in_place).map(|(t, v)| v.is_none().then(|| values(t.clone()))).collect();
    let slices: Vec<&[f32]> =
        in_place.iter().zip(&copies).map(|(v, copy)| v.or(copy.as_deref()).expect("read in place or copied")).collect();
    f(&slices)
}

/// The step's backward pass, for a kernel of type `K`.
#[derive(Debug)]
struct Step<K>(PhantomData<K>);

/// What the backward pass keeps: the inputs as the tensors they were, the kernel, which slots
/// stand for a tracked tensor and every operand's shape.
#[derive(Debug)]
struct State<B: Backend, K> {
    inputs: Vec<FloatTensor<B>>,
    kernel: K,
    real: Vec<bool>,
    shapes: Vec<Vec<usize>>,
}

impl<B, K, const N: usize> Backward<B, N> for Step<K>
where
    B: Backend,
    K: HostGradients,
    DispatchTensor: DispatchKindConversion<B>,
{
    type State = Arc<State<B, K>>;

    fn backward(self, ops: Ops<Self::State, N>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let s = &ops.state;
        let dout = Tensor::<2>::from_primitive::<B>(grads.consume::<B>(&ops.node));
        let device = dout.device();
        let inputs: Vec<Tensor<2>> = s.inputs.iter().map(|p| Tensor::<2>::from_primitive::<B>(p.clone())).collect();
        let all = with_all_values(&inputs, |v| s.kernel.gradients(v, &values(dout)));
        for (i, grad) in all.into_iter().enumerate().take(N) {
            let Some(parent) = ops.parents[i].as_ref().filter(|_| s.real[i]) else { continue };
            let shape = &s.shapes[i];
            let grad = match shape[..] {
                [a] => primitive::<B, 1>(grad, [a], &device),
                [a, b] => primitive::<B, 2>(grad, [a, b], &device),
                _ => unreachable!("operands are of rank 1 or 2"),
            };
            grads.register::<B>(parent.id, grad);
        }
    }
}

/// [`run`] on `Autodiff<B, C>`; `forward` is taken only where the step applies.
fn on<B, C, K, const N: usize>(
    operands: &[Operand; N],
    inputs: usize,
    out: [usize; 2],
    forward: &mut Option<impl FnOnce(&[&[f32]]) -> (K, Vec<f32>)>,
) -> Option<Tensor<2>>
where
    B: Backend,
    C: CheckpointStrategy,
    K: HostGradients,
    DispatchTensor: DispatchKindConversion<B> + DispatchKindConversion<Autodiff<B, C>>,
{
    let slots: [Option<FloatTensor<Autodiff<B, C>>>; N] = {
        let parents: Vec<_> = operands.iter().map(Operand::parent::<B, C>).collect::<Option<_>>()?;
        parents.try_into().ok()?
    };
    let (parents, real) = step_parents(&slots)?;
    let tensors: Vec<Tensor<2>> = operands[..inputs]
        .iter()
        .map(|o| match o {
            Operand::Matrix(t) => Some(t.clone().inner()),
            _ => None,
        })
        .collect::<Option<_>>()?;
    let kept: Vec<FloatTensor<B>> =
        tensors.iter().map(|t| t.clone().try_into_primitive::<B>().ok()).collect::<Option<_>>()?;
    let device = tensors.first()?.device();
    let (kernel, y) = with_all_values(&tensors, forward.take()?);
    let y = primitive::<B, 2>(y, out, &device);
    TAKEN.with(|t| t.set(t.get() + 1));
    let state = Arc::new(State {
        inputs: kept,
        kernel,
        real: real.to_vec(),
        shapes: operands.iter().map(Operand::dims).collect(),
    });
    Some(finish_step(Step(PhantomData), parents, state, y))
}

thread_local! {
    static TAKEN: Cell<u64> = const { Cell::new(0) };
}

/// How many host steps have been taken on this thread (tests check that theirs is).
pub fn steps_on_this_thread() -> u64 {
    TAKEN.with(|t| t.get())
}

/// Test support for the steps' users: `run(policy)` evaluated with [`crate::ops::Policy::Host`]
/// takes one step, and its values and the gradients `grads_of` reads equal those of
/// [`crate::ops::Policy::Reference`] (Burn's tape), on every vector path: the values to 1e-5,
/// each gradient to 1e-5 of the largest gradient of the step. A bias's gradient is a sum over
/// the rows of terms the size of its weight's gradient, often much larger than the sum, and in
/// f32 both evaluations round at the terms' scale (the kernels' own tests check the gradients
/// against central differences in f64).
#[cfg(test)]
pub(crate) fn assert_equals_the_tape(
    run: impl Fn(crate::ops::Policy) -> Tensor<3>,
    grads_of: impl Fn(&burn::tensor::Gradients) -> Vec<Vec<f32>>,
    what: &str,
) {
    use crate::ops::Policy;
    use kernels::testing::{assert_close, at_every_simd_level};
    let want = run(Policy::Reference);
    let weights = Tensor::<3>::random(want.dims(), burn::tensor::Distribution::Default, &want.device());
    let tape = grads_of(&(want.clone() * weights.clone()).sum().backward());
    at_every_simd_level(|level| {
        let before = steps_on_this_thread();
        let got = run(Policy::Host);
        assert_eq!(steps_on_this_thread() - before, 1, "{what}: the step was not taken");
        let what = |s: &str| format!("{what}, {s}, {level:?}");
        assert_close(&values(got.clone()), &values(want.clone()), &what("values"));
        let grads = grads_of(&(got * weights.clone()).sum().backward());
        let scale = tape.iter().flatten().fold(1.0f32, |m, v| m.max(v.abs()));
        for (i, (got, want)) in grads.iter().zip(&tape).enumerate() {
            assert_eq!(got.len(), want.len(), "{}", what(&format!("gradient {i}: lengths")));
            let worst = got.iter().zip(want).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
            assert!(
                worst <= 1e-5 * scale,
                "{}: worst difference {worst:e} at scale {scale}",
                what(&format!("gradient {i}"))
            );
        }
    });
}

/// Test support: a parameter's gradient, row-major (`None`: absent or without a gradient).
#[cfg(test)]
pub(crate) fn grad_values<const D: usize>(
    p: Option<&burn::module::Param<Tensor<D>>>,
    g: &burn::tensor::Gradients,
) -> Vec<f32> {
    p.and_then(|p| p.grad(g)).map(values).expect("a tracked parameter with a gradient")
}
