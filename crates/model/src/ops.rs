//! The one place that decides whether a layer runs on the host kernels (`kernels`, plain
//! slices) or as Burn ops, and the conversions between the two (docs/design.md, "Host paths on
//! the CPU backends", which has the backend × autodiff → path table).
//!
//! A layer takes its host kernel when all of these hold ([`host_path`]):
//! - the policy passed down from [`crate::GaaTso::forward`] is [`Policy::Host`] (the default;
//!   [`Policy::Reference`] runs Burn ops everywhere, the reference the tests compare with);
//! - its inputs are on flex (ndarray, wgpu and CUDA always take Burn ops: ndarray stays the
//!   Burn-op reference our users name, and reading a tensor out of it costs about what its
//!   own convolution does);
//! - no input is tracked by autodiff, and no parameter of the layer is (a layer being trained
//!   needs Burn's tape for its gradients; see [`has_tracked_params`]).
//!
//! The one exception is the fusion's chunk inside the recomputed step's backward pass
//! (`crate::recompute`), whose inputs are tracked by construction: [`host_backward`] asks only
//! for the policy and the backend. Each layer has one `forward` that takes the policy; nothing
//! else chooses a path.
//!
//! Burn 0.22's backend-extension traits (a backend implementing our own op trait) were
//! considered for this and not used: they dispatch on the backend type, but the choice here
//! also depends on the autodiff state of the inputs and the parameters, and the host code would
//! need a trait implementation per backend and autodiff wrapper. The custom autodiff step of
//! `crate::recompute` is where Burn's extension API is used.

use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::ops::{Backward, OpsKind};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, DispatchKindConversion, DispatchTensor, Flex};
use burn::module::{Module, ModuleVisitor, Param};
use burn::nn::PaddingConfig2d;
use burn::nn::conv::{Conv2d, ConvTranspose2d};
use burn::tensor::{Device, Tensor, TensorData};
use kernels::conv3x3::InputMap;

/// Which evaluation a forward pass uses where a layer has a host kernel.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Policy {
    /// The host kernels wherever [`host_path`] allows them, Burn ops elsewhere. The default.
    #[default]
    Host,
    /// Burn ops everywhere: the reference.
    Reference,
}

/// A tensor as the dispatch sees it: on which backend, and whether autodiff tracks it.
pub trait Placed {
    /// On flex (under autodiff or not).
    fn on_flex(&self) -> bool;
    fn tracked(&self) -> bool;
}

impl<const D: usize> Placed for Tensor<D> {
    fn on_flex(&self) -> bool {
        self.clone().inner().try_into_primitive::<Flex>().is_ok()
    }

    fn tracked(&self) -> bool {
        self.is_autodiff()
    }
}

/// A layer as the dispatch sees it: whether any parameter is tracked.
pub trait Tracked {
    fn tracked_params(&self) -> bool;
}

impl<M: Module> Tracked for M {
    fn tracked_params(&self) -> bool {
        has_tracked_params(self)
    }
}

/// May the layers `layers` evaluate `inputs` on the host kernels? (The rules: module docs.)
pub fn host_path(policy: Policy, inputs: &[&dyn Placed], layers: &[&dyn Tracked]) -> bool {
    policy == Policy::Host
        && inputs.iter().all(|t| t.on_flex() && !t.tracked())
        && !layers.iter().any(|l| l.tracked_params())
}

/// May a gradient inside the recomputed step's backward pass be taken on the host? Its inputs
/// are tracked by construction, so only the policy and the backend count.
pub fn host_backward(policy: Policy, input: &dyn Placed) -> bool {
    policy == Policy::Host && input.on_flex()
}

/// Whether any parameter of `layers` is on autodiff (a layer being trained). Asked besides the
/// inputs because `is_autodiff` follows the primitive: an input moved onto an autodiff device
/// with `to_device` keeps its backend's, so it can read as untracked while it meets tracked
/// weights, which need Burn's ops for their gradient.
pub fn has_tracked_params<M: Module>(layers: &M) -> bool {
    struct AnyTracked(bool);
    impl ModuleVisitor for AnyTracked {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            self.0 |= param.val().is_autodiff();
        }
    }
    let mut v = AnyTracked(false);
    layers.visit(&mut v);
    v.0
}

/// A tensor's values, row-major (on the CPU a copy, not a device transfer).
///
/// On flex a contiguous f32 tensor whose buffer is shared (a clone of it is alive, as for the
/// operands the training steps read) is copied once, straight from its buffer; `into_data`
/// copies such a buffer into bytes and the conversion to `Vec<f32>` may copy it again.
pub fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    let t = t.inner();
    if let Ok(flex) = t.clone().try_into_primitive::<Flex>()
        // `t` and `flex` hold the buffer (the count read adds one): more holders, shared.
        && std::sync::Arc::strong_count(&flex.data_arc()) > 3
        && let Some(v) = flex.as_slice::<f32>()
    {
        return v.to_vec();
    }
    t.into_data().convert::<f32>().try_into_vec::<f32>().expect("f32 after convert")
}

/// `f` of a tensor's values, row-major, read in place where they lie contiguous in a flex
/// buffer (no copy: a layer's input is usually shared with the skip connections that read it
/// again, and [`values`] would copy it), else of a copy ([`values`]).
pub fn with_values<const D: usize, R>(t: &Tensor<D>, f: impl FnOnce(&[f32]) -> R) -> R {
    if let Ok(flex) = t.clone().inner().try_into_primitive::<Flex>()
        && let Some(v) = flex.as_slice::<f32>()
    {
        return f(v);
    }
    f(&values(t.clone()))
}

/// A parameter's values, if there is one (a layer's optional bias).
pub fn param_values<const D: usize>(p: &Option<Param<Tensor<D>>>) -> Option<Vec<f32>> {
    p.as_ref().map(|p| values(p.val()))
}

/// A layer's weight and bias on the host, in Burn's layout, lent to a kernel's weight struct.
pub struct LayerValues {
    pub weight: Vec<f32>,
    pub bias: Option<Vec<f32>>,
}

impl LayerValues {
    /// A linear layer: `[C_in, C_out]` and `[C_out]`.
    pub fn linear(m: &burn::nn::Linear) -> Self {
        Self { weight: values(m.weight.val()), bias: param_values(&m.bias) }
    }

    /// A convolution: `[C_out, C_in, kh, kw]` and `[C_out]`.
    pub fn conv(c: &Conv2d) -> Self {
        Self { weight: values(c.weight.val()), bias: param_values(&c.bias) }
    }

    /// A LayerNorm: `γ` and `β`.
    pub fn norm(n: &burn::nn::LayerNorm) -> Self {
        Self { weight: values(n.gamma.val()), bias: param_values(&n.beta) }
    }

    pub fn dense(&self) -> kernels::attention::Dense<'_> {
        kernels::attention::Dense { weight: &self.weight, bias: self.bias.as_deref() }
    }

    pub fn scale(&self) -> kernels::tail::Norm<'_> {
        kernels::tail::Norm { gamma: &self.weight, beta: self.bias.as_deref() }
    }

    pub fn gate(&self) -> kernels::gru::GateWeights<'_> {
        kernels::gru::GateWeights { weight: &self.weight, bias: self.bias.as_deref() }
    }
}

/// Row-major `values` of `shape` as a tensor on `device`.
pub fn tensor<const D: usize>(values: Vec<f32>, shape: [usize; D], device: &Device) -> Tensor<D> {
    Tensor::from_data(TensorData::new(values, shape), device)
}

/// Row-major `values` of `shape` as a primitive of backend `B` on `device` (the inner device of
/// a custom autodiff step), for the steps' outputs and gradients.
pub fn primitive<B: Backend, const D: usize>(values: Vec<f32>, shape: [usize; D], device: &Device) -> FloatTensor<B>
where
    DispatchTensor: DispatchKindConversion<B>,
{
    tensor(values, shape, device).try_into_primitive::<B>().expect("invariant: on the step's backend")
}

/// An input of a custom autodiff step on `Autodiff<B, C>`: its primitive there (whose node is the
/// step's parent) and its values' tensor on `B`; `None` where `x` is of another backend or
/// checkpointing strategy (the step does not apply).
pub fn step_input<B, C, const D: usize>(x: &Tensor<D>) -> Option<(FloatTensor<Autodiff<B, C>>, Tensor<D>)>
where
    B: Backend,
    C: CheckpointStrategy,
    DispatchTensor: DispatchKindConversion<B> + DispatchKindConversion<Autodiff<B, C>>,
{
    let tracked = x.clone().try_into_primitive::<Autodiff<B, C>>().ok()?;
    let inner = Tensor::<D>::from_primitive::<B>(x.clone().inner().try_into_primitive::<B>().ok()?);
    Some((tracked, inner))
}

/// `t` as a parent of the step when autodiff tracks it (`Some(None)` for a constant or an absent
/// bias); `None` when it is on autodiff but of another backend or strategy (the step then does
/// not apply).
#[allow(clippy::type_complexity)]
pub fn step_parent<B, C, const D: usize>(t: Option<Tensor<D>>) -> Option<Option<FloatTensor<Autodiff<B, C>>>>
where
    B: Backend,
    C: CheckpointStrategy,
    DispatchTensor: DispatchKindConversion<Autodiff<B, C>>,
{
    match t.filter(|t| t.is_autodiff()) {
        Some(t) => t.try_into_primitive::<Autodiff<B, C>>().ok().map(Some),
        None => Some(None),
    }
}

/// A step's parents from its operands' [`step_parent`] slots: one per slot, an untracked slot
/// standing in with the first tracked operand (the graph takes a parent per slot), and which
/// slots stand for a tracked operand (the backward pass registers gradients for those only).
/// `None` when no operand is tracked.
#[allow(clippy::type_complexity)]
pub fn step_parents<T, const N: usize>(slots: &[Option<T>; N]) -> Option<([&T; N], [bool; N])> {
    let first = slots.iter().flatten().next()?;
    Some((slots.each_ref().map(|p| p.as_ref().unwrap_or(first)), slots.each_ref().map(|p| p.is_some())))
}

/// A custom step's output `out` recorded on the graph with `parents` (from [`step_input`] or
/// [`step_parents`]):
/// with `state` for the backward pass where a parent is tracked, without it where none is.
pub fn finish_step<B, C, S, const N: usize, const D: usize>(
    step: S,
    parents: [&FloatTensor<Autodiff<B, C>>; N],
    state: S::State,
    out: FloatTensor<B>,
) -> Tensor<D>
where
    B: Backend,
    C: CheckpointStrategy,
    S: Backward<B, N>,
    DispatchTensor: DispatchKindConversion<Autodiff<B, C>>,
{
    let out = match step.prepare::<C>(parents.map(|p| p.node())).compute_bound().stateful() {
        OpsKind::Tracked(prep) => prep.finish(state, out),
        OpsKind::UnTracked(prep) => prep.finish(out),
    };
    Tensor::from_primitive::<Autodiff<B, C>>(out)
}

/// A 3×3 convolution, stride 1, no dilation or groups, one pixel of zero padding on each side:
/// the layers that `kernels::conv3x3` evaluates.
pub fn same_3x3(conv: &Conv2d) -> bool {
    let pad = matches!(conv.padding, PaddingConfig2d::Explicit(1, 1, 1, 1) | PaddingConfig2d::Same);
    conv.kernel_size == [3, 3] && conv.stride == [1, 1] && conv.dilation == [1, 1] && conv.groups == 1 && pad
}

/// A 3×3 convolution with stride 2, one pixel of zero padding, groups 1 and no dilation: the
/// layers `kernels::conv3x3_stride2` evaluates.
pub fn stride2_3x3(conv: &Conv2d) -> bool {
    let pad = matches!(conv.padding, PaddingConfig2d::Explicit(1, 1, 1, 1));
    conv.kernel_size == [3, 3] && conv.stride == [2, 2] && conv.dilation == [1, 1] && conv.groups == 1 && pad
}

/// `conv(x)`: `x: [B, C_in, H, W]` → `[B, C_out, H', W']`, on the host kernels where
/// [`host_path`] allows it and `conv` is [`same_3x3`] (`kernels::conv3x3`) or [`stride2_3x3`]
/// (`kernels::conv3x3_stride2`), else Burn's convolution. Every convolution of the image branch
/// goes through here or [`conv2d_of_relu`].
pub fn conv2d(conv: &Conv2d, x: Tensor<4>, policy: Policy) -> Tensor<4> {
    conv2d_mapped(conv, x, policy, InputMap::Identity)
}

/// `conv(relu(x))`, as [`conv2d`]; on the host kernels the ReLU is applied as they read `x`, so
/// no rectified tensor is written. MSG-CHN's pre-activation layers go through here.
pub fn conv2d_of_relu(conv: &Conv2d, x: Tensor<4>, policy: Policy) -> Tensor<4> {
    conv2d_mapped(conv, x, policy, InputMap::Relu)
}

/// Burn's ReLU where `input` asks for one.
fn burn_input(x: Tensor<4>, input: InputMap) -> Tensor<4> {
    match input {
        InputMap::Identity => x,
        InputMap::Relu => burn::tensor::activation::relu(x),
    }
}

fn conv2d_mapped(conv: &Conv2d, x: Tensor<4>, policy: Policy, input: InputMap) -> Tensor<4> {
    // Training on flex: Burn's ReLU, then the step of `conv_backward` (the weight gradient as
    // matrix products, a 3×3 layer's forward and input gradient on the host).
    if policy == Policy::Host && (x.is_autodiff() || conv.tracked_params()) {
        let x = burn_input(x, input);
        return crate::conv_backward::conv2d(conv, &x).unwrap_or_else(|| conv.forward(x));
    }
    // A stride-2 layer with few input channels is faster on flex's direct kernel (as the
    // stride-1 kernel measured: docs/performance.md, "The Baseline's training step on the host").
    let (same, stride2) = (same_3x3(conv), stride2_3x3(conv) && x.dims()[1] >= crate::conv_backward::HOST_MIN_CHANNELS);
    if !(same || stride2) || !host_path(policy, &[&x], &[conv]) {
        return conv.forward(burn_input(x, input));
    }
    let [b, cin, rows, cols] = x.dims();
    let (o, bias) = (conv.weight.dims()[0], param_values(&conv.bias));
    let y = with_values(&conv.weight.val(), |w| {
        with_values(&x, |v| {
            if stride2 {
                kernels::conv3x3_stride2::forward(v, w, bias.as_deref(), (b, cin, rows, cols), input)
            } else {
                kernels::conv3x3::Conv3x3::new(w, bias.as_deref(), cin).with_input(input).forward(v, b, rows, cols)
            }
        })
    });
    let (oh, ow) = if stride2 {
        use kernels::conv3x3_stride2::out_size;
        (out_size(rows), out_size(cols))
    } else {
        (rows, cols)
    };
    tensor(y, [b, o, oh, ow], &x.device())
}

/// A transposed 3×3 convolution with stride 2, one pixel of padding, output padding 0 or 1,
/// groups 1 and no dilation: the layers `kernels::conv3x3_transposed2` evaluates.
pub fn transposed2_3x3(conv: &ConvTranspose2d) -> bool {
    conv.kernel_size == [3, 3]
        && conv.stride == [2, 2]
        && conv.padding == [1, 1]
        && conv.padding_out.iter().all(|&p| p < 2)
        && conv.dilation == [1, 1]
        && conv.groups == 1
}

/// `conv(x)` for a transposed convolution: `x: [B, C_in, H, W]` → `[B, C_out, H', W']`. Trained
/// on flex ([`Policy::Host`]), through [`crate::conv_backward`] (the weight gradient as matrix
/// products, a [`transposed2_3x3`] layer's forward and input gradient on the host kernels);
/// in inference a [`transposed2_3x3`] layer with enough input channels on
/// `kernels::conv3x3_transposed2` where [`host_path`] allows it; otherwise Burn's transposed
/// convolution.
pub fn conv_transpose2d(conv: &ConvTranspose2d, x: Tensor<4>, policy: Policy) -> Tensor<4> {
    conv_transpose2d_mapped(conv, x, policy, InputMap::Identity)
}

/// `conv(relu(x))` for a transposed convolution, as [`conv_transpose2d`]; on the host kernel
/// the ReLU is applied as it reads `x`. MSG-CHN's up-sampling steps go through here.
pub fn conv_transpose2d_of_relu(conv: &ConvTranspose2d, x: Tensor<4>, policy: Policy) -> Tensor<4> {
    conv_transpose2d_mapped(conv, x, policy, InputMap::Relu)
}

fn conv_transpose2d_mapped(conv: &ConvTranspose2d, x: Tensor<4>, policy: Policy, input: InputMap) -> Tensor<4> {
    if policy == Policy::Host && (x.is_autodiff() || conv.tracked_params()) {
        let x = burn_input(x, input);
        return crate::conv_backward::conv_transpose2d(conv, &x).unwrap_or_else(|| conv.forward(x));
    }
    let [b, cin, h, w] = x.dims();
    if !transposed2_3x3(conv) || cin < crate::conv_backward::HOST_MIN_CHANNELS || !host_path(policy, &[&x], &[conv]) {
        return conv.forward(burn_input(x, input));
    }
    let (o, bias) = (conv.weight.dims()[1], param_values(&conv.bias));
    let y = with_values(&conv.weight.val(), |wt| {
        with_values(&x, |v| {
            kernels::conv3x3_transposed2::forward(v, wt, bias.as_deref(), (b, cin, h, w), conv.padding_out, input)
        })
    });
    use kernels::conv3x3_transposed2::out_size;
    tensor(y, [b, o, out_size(h, conv.padding_out[0]), out_size(w, conv.padding_out[1])], &x.device())
}

#[cfg(test)]
mod tests {
    use burn::nn::conv::Conv2dConfig;
    use burn::tensor::Distribution;

    use super::*;
    use kernels::testing::assert_close;

    fn conv(c: Conv2dConfig, device: &Device) -> Conv2d {
        c.init(device)
    }

    /// `values` and `with_values` read the same numbers on every path: a shared buffer (read
    /// from it), a unique one, a view that is not contiguous (a transpose) or starts inside its
    /// buffer (a slice), an autodiff tensor, and on ndarray.
    #[test]
    #[allow(deprecated)]
    fn values_are_the_data_on_every_path() {
        let flex = Device::flex();
        flex.seed(0x24F4); // the same draws in every run
        let want: Vec<f32> = (0..24).map(|v| v as f32 * 0.5 - 3.0).collect();
        let make = |d: &Device| Tensor::<2>::from_data(TensorData::new(want.clone(), [4, 6]), d);
        let data = |t: Tensor<2>| t.into_data().convert::<f32>().try_into_vec::<f32>().unwrap();
        let both = |t: Tensor<2>, want: &[f32], what: &str| {
            assert_eq!(with_values(&t, <[f32]>::to_vec), want, "{what}: with_values");
            let _holder = t.clone();
            assert_eq!(values(t), want, "{what}: values");
        };
        both(make(&flex), &want, "shared");
        assert_eq!(values(make(&flex)), want, "unique");
        let t = make(&flex).transpose();
        both(t.clone(), &data(t), "transposed");
        let s = make(&flex).slice([1..3, 2..5]);
        both(s.clone(), &data(s), "a slice");
        both(make(&flex).slice([1..3, 0..6]), &want[6..18], "whole rows"); // contiguous, inside its buffer
        both(make(&flex.clone().autodiff()).require_grad(), &want, "autodiff");
        both(make(&Device::ndarray()), &want, "ndarray");
    }

    fn same(cin: usize, o: usize) -> Conv2dConfig {
        Conv2dConfig::new([cin, o], [3, 3]).with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
    }

    /// The host convolution equals Burn's on flex, with and without bias, at shapes whose rows
    /// fill no block evenly.
    #[test]
    fn the_host_convolution_equals_burns_on_flex() {
        let device = Device::flex();
        device.seed(0x6A06); // the same draws in every run
        for (shape, o, with_bias) in [([2, 5, 7, 9], 3, true), ([1, 4, 33, 1], 5, false), ([1, 32, 45, 37], 2, true)] {
            let mut layer = conv(same(shape[1], o).with_bias(with_bias), &device);
            if with_bias {
                let b = Tensor::random([o], Distribution::Uniform(-1.0, 1.0), &device);
                layer.bias = Some(Param::from_tensor(b));
            }
            let x = Tensor::<4>::random(shape, Distribution::Uniform(-1.0, 1.0), &device);
            let host = conv2d(&layer, x.clone(), Policy::Host);
            let reference = conv2d(&layer, x, Policy::Reference);
            assert_eq!(host.dims(), [shape[0], o, shape[2], shape[3]]);
            assert_close(&values(host), &values(reference), &format!("{shape:?} → {o}"));
        }
    }

    /// In evaluation the stride-2 convolutions take the host kernel and equal Burn's: even and
    /// odd sizes, with and without bias.
    #[test]
    fn the_host_stride_2_convolution_equals_burns_on_flex() {
        let device = Device::flex();
        device.seed(0x3BCE); // the same draws in every run
        for (shape, o, with_bias) in [([2, 16, 32, 48], 32, true), ([1, 8, 15, 9], 4, false)] {
            let layer = conv(
                Conv2dConfig::new([shape[1], o], [3, 3])
                    .with_stride([2, 2])
                    .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                    .with_bias(with_bias),
                &device,
            );
            assert!(stride2_3x3(&layer));
            let x = Tensor::<4>::random(shape, Distribution::Uniform(-1.0, 1.0), &device);
            let (host, reference) = (conv2d(&layer, x.clone(), Policy::Host), conv2d(&layer, x, Policy::Reference));
            assert_eq!(host.dims(), reference.dims());
            assert_close(&values(host), &values(reference), &format!("stride 2 {shape:?} → {o}"));
        }
    }

    /// In evaluation the stride-2 transposed convolutions with enough input channels take the
    /// host kernel and equal Burn's: both output paddings, with and without bias; the others
    /// (few input channels, stride 1) keep Burn's.
    #[test]
    fn the_host_transposed_convolution_equals_burns_on_flex() {
        use burn::nn::conv::ConvTranspose2dConfig;
        let device = Device::flex();
        device.seed(0x6194); // the same draws in every run
        let t = |c: [usize; 2], pad_out: usize| {
            ConvTranspose2dConfig::new(c, [3, 3])
                .with_stride([2, 2])
                .with_padding([1, 1])
                .with_padding_out([pad_out; 2])
        };
        for (config, shape) in [
            (t([16, 16], 1), [2, 16, 16, 24]),
            (t([8, 5], 0).with_bias(false), [1, 8, 7, 9]),
            (t([4, 8], 1), [2, 4, 6, 5]),
            (ConvTranspose2dConfig::new([8, 8], [3, 3]).with_padding([1, 1]), [1, 8, 5, 6]),
        ] {
            let mut layer = config.init(&device);
            if let Some(b) = layer.bias.as_mut() {
                *b = Param::from_tensor(Tensor::random(b.dims(), Distribution::Uniform(-1.0, 1.0), &device));
            }
            let x = Tensor::<4>::random(shape, Distribution::Uniform(-1.0, 1.0), &device);
            let host = conv_transpose2d(&layer, x.clone(), Policy::Host);
            let reference = conv_transpose2d(&layer, x, Policy::Reference);
            assert_eq!(host.dims(), reference.dims());
            assert_close(&values(host), &values(reference), &format!("transposed {shape:?}"));
        }
        let stride1 = ConvTranspose2dConfig::new([8, 8], [3, 3]).with_padding([1, 1]).init(&device);
        assert!(transposed2_3x3(&t([8, 8], 1).init(&device)) && !transposed2_3x3(&stride1));
        assert!(!transposed2_3x3(&t([8, 8], 1).with_dilation([2, 2]).init(&device)));
    }

    /// `conv2d_of_relu` and `conv_transpose2d_of_relu` are the convolution of Burn's ReLU, on the
    /// host (the ReLU applied as the kernel reads: a stride-1 layer on products and directly,
    /// stride 2, transposed), with Burn's ops, and in training (Burn's ReLU, then the step), where
    /// the gradient reaches the input through the ReLU.
    #[test]
    fn a_convolution_of_the_relu_equals_burns() {
        use burn::nn::conv::ConvTranspose2dConfig;
        use burn::tensor::activation::relu;
        let device = Device::flex();
        device.seed(0x40E3); // the same draws in every run
        let ad = device.clone().autodiff();
        let x = Tensor::<4>::random([2, 8, 10, 14], Distribution::Uniform(-1.0, 1.0), &device);
        let stride2 =
            Conv2dConfig::new([8, 16], [3, 3]).with_stride([2, 2]).with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1));
        for (config, what) in [(same(8, 16), "stride 1"), (same(8, 3), "stride 1, direct"), (stride2, "stride 2")] {
            let layer = conv(config.clone(), &device);
            let want = values(conv2d(&layer, relu(x.clone()), Policy::Reference));
            for policy in [Policy::Host, Policy::Reference] {
                assert_close(&values(conv2d_of_relu(&layer, x.clone(), policy)), &want, &format!("{what}, {policy:?}"));
            }
            let layer_ad = conv(config, &ad);
            let xa = x.clone().autodiff().require_grad();
            let (host, reference) = (
                conv2d_of_relu(&layer_ad, xa.clone(), Policy::Host),
                conv2d(&layer_ad, relu(xa.clone()), Policy::Reference),
            );
            let (gh, gr) = (host.sum().backward(), reference.sum().backward());
            assert_close(&values(xa.grad(&gh).unwrap()), &values(xa.grad(&gr).unwrap()), &format!("{what}: dx"));
        }
        let up = ConvTranspose2dConfig::new([8, 8], [3, 3])
            .with_stride([2, 2])
            .with_padding([1, 1])
            .with_padding_out([1, 1]);
        let layer = up.init(&device);
        let want = values(conv_transpose2d(&layer, relu(x.clone()), Policy::Reference));
        for policy in [Policy::Host, Policy::Reference] {
            assert_close(
                &values(conv_transpose2d_of_relu(&layer, x.clone(), policy)),
                &want,
                &format!("transposed, {policy:?}"),
            );
        }
    }

    /// The table of docs/design.md: the host path only on flex, without autodiff on inputs or
    /// weights, under the `Host` policy, for layers it implements.
    #[test]
    fn the_host_path_is_taken_only_where_the_rules_allow() {
        let flex = Device::flex();
        flex.seed(0xB1AE); // the same draws in every run
        let x = Tensor::<4>::random([1, 4, 6, 6], Distribution::Default, &flex);
        let layer = conv(same(4, 4), &flex);
        assert!(host_path(Policy::Host, &[&x], &[&layer]));
        assert!(!host_path(Policy::Reference, &[&x], &[&layer]), "the reference policy");
        for other in [
            same(4, 4).with_stride([2, 2]),
            Conv2dConfig::new([4, 4], [3, 3]),
            Conv2dConfig::new([4, 4], [1, 1]),
            same(4, 4).with_dilation([2, 2]),
            same(4, 4).with_groups(2),
        ] {
            assert!(!same_3x3(&conv(other, &flex)));
        }
        let ad = flex.clone().autodiff();
        let tracked = Tensor::<4>::random([1, 4, 6, 6], Distribution::Default, &ad);
        assert!(!host_path(Policy::Host, &[&tracked], &[&conv(same(4, 4), &ad)]), "autodiff input");
        // Data moved onto the autodiff device reads as untracked, but the weights are tracked.
        let moved = x.clone().to_device(&ad);
        assert!(!host_path(Policy::Host, &[&moved], &[&conv(same(4, 4), &ad)]), "tracked weights");
        assert!(host_backward(Policy::Host, &tracked) && !host_backward(Policy::Reference, &tracked));
        let nd = crate::test_ndarray::ndarray_device();
        let on_ndarray = Tensor::<4>::random([1, 4, 6, 6], Distribution::Default, &nd);
        assert!(!host_path(Policy::Host, &[&on_ndarray], &[&conv(same(4, 4), &nd)]), "ndarray takes Burn ops");
        assert!(!host_backward(Policy::Host, &on_ndarray));
    }

    /// A layer being trained with an untracked input takes Burn's convolution, so its weights
    /// get their gradient.
    #[test]
    fn tracked_weights_take_burn_ops_and_get_gradients() {
        let ad = Device::flex().autodiff();
        ad.seed(0x88C7); // the same draws in every run
        let layer = conv(same(3, 4), &ad);
        let x = Tensor::<4>::random([1, 3, 5, 6], Distribution::Default, &Device::flex()).to_device(&ad);
        let grads = conv2d(&layer, x, Policy::Host).sum().backward();
        assert!(layer.weight.grad(&grads).is_some(), "the weights of a trained layer get a gradient");
    }
}
