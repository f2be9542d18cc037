//! Convolutions trained on flex with their weight gradient as matrix products
//! (`kernels::conv_grad`): a custom autodiff step whose forward is Burn's convolution (or
//! transposed convolution) and whose backward takes the input gradient from Burn
//! (`conv2d_x_backward`, `conv_transpose2d_x_backward`), the weight gradient from the kernel and
//! the bias gradient as a sum. A 3×3 layer with one pixel of zero padding and enough channels
//! takes parts from the host kernels instead of Burn's (`Host3x3` below): a stride-1 layer its
//! forward and its input gradient (`kernels::conv3x3`); a stride-2 layer and a stride-2
//! transposed layer both, since each one's input gradient is the other's forward
//! (`kernels::conv3x3_stride2`, `kernels::conv3x3_transposed2`) (docs/performance.md, "The
//! Baseline's training step on the host", "Transposed convolutions on the host").
//!
//! Why: Burn's autodiff takes a convolution's weight gradient as another convolution with the
//! batch as input channels, and flex runs that one with its direct small-channel kernel at the
//! benchmark's batch of 4 and width of 16: 72% of the Baseline's training time
//! (docs/performance.md, "The training step at the benchmark's size"). A transposed
//! convolution's weight gradient is the same product with the roles of input and output
//! gradient swapped (`dW[ci, co, ky, kx] = Σ x[b, ci, iy, ix] · g[b, co, iy·s − p + ky, …]`, a
//! convolution's weight gradient with `g` as its input and `x` as its output gradient). The
//! arithmetic is the same; the gradients are Burn's to rounding (tested against the tape).
//!
//! It applies to a [`Conv2d`] with groups 1 and symmetric padding and to a [`ConvTranspose2d`]
//! with groups 1 and output padding below the stride, on `Autodiff<Flex>`, with either
//! checkpointing strategy, when something of it is tracked; [`crate::ops::conv2d`] and
//! [`crate::ops::conv_transpose2d`] decide, everything else keeps Burn's.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::{BalancedCheckpointing, CheckpointStrategy, NoCheckpointing};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, DispatchKindConversion, DispatchTensor, Flex};
use burn::nn::conv::{Conv1d, Conv2d, ConvTranspose2d};
use burn::nn::{PaddingConfig1d, PaddingConfig2d};
use burn::tensor::Tensor;
use burn::tensor::ops::{ConvOptions, ConvTransposeOptions};
use kernels::conv_grad::{ConvShape, weight_grad};
use kernels::conv3x3::InputMap;

use crate::ops::{finish_step, primitive, step_parent, step_parents, values, with_values};

/// The step's backward pass.
#[derive(Debug)]
struct ConvWeightGemm;

/// Which operation the step stands for, with Burn's options for it.
#[derive(Clone, Debug)]
enum Kind {
    Conv(ConvOptions<2>),
    Transpose(ConvTransposeOptions<2>),
}

/// What the backward pass needs: the input and weight values, the operation, and which of the
/// three parent slots (input, weight, bias) stand for a real parent. `shape` is the weight
/// gradient's convolution: the operation's own for [`Kind::Conv`]; for [`Kind::Transpose`] the
/// one whose input is the output gradient and whose output gradient is `x`, so that its
/// `[cout, cin, kh, kw]` weight gradient is the transposed weight's `[C_in, C_out, kh, kw]`.
#[derive(Clone, Debug)]
struct State<B: Backend> {
    x: FloatTensor<B>,
    w: FloatTensor<B>,
    kind: Kind,
    shape: ConvShape,
    real: [bool; 3],
    /// Where the input gradient runs on the host ([`Host3x3`]).
    host_dx: Option<Layer3x3>,
}

/// The 3×3 layers with one pixel of zero padding whose forward or input gradient the host
/// kernels cover.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Layer3x3 {
    /// A convolution with stride 1 (`kernels::conv3x3`), forward and input gradient (the same
    /// kind of layer, kernels transposed and flipped).
    Same,
    /// A convolution with stride 2 (`kernels::conv3x3_stride2`): its forward, and its input
    /// gradient, the transposed layer of the output gradient (`kernels::conv3x3_transposed2`).
    Stride2,
    /// A transposed convolution with stride 2 and output padding below it
    /// (`kernels::conv3x3_transposed2`): its forward, and its input gradient, the stride-2
    /// convolution of the output gradient (`kernels::conv3x3_stride2`).
    Transposed2,
}

/// Where a 3×3 layer ([`Layer3x3`]) runs on the host kernels in training. A stride-1 layer
/// always: `kernels::conv3x3` evaluates one with fewer than eight input or output channels
/// directly, not as products. A stride-2 layer or a transposed one: its forward when the
/// forward's products have at least [`HOST_MIN_CHANNELS`] channels in their inner dimension
/// (the input channels), its input gradient when that layer's products have that many (the
/// output channels). At the benchmark's size the same-3×3 kernel took a quarter to a half of
/// flex's time for 16 and 32 channels, the stride-2 kernel 0.35–0.42 of flex's at 16 channels
/// (docs/performance.md, "The Baseline's training step on the host", "Strided and transposed
/// 3×3 layers on the host", "Transposed convolutions on the host").
#[derive(Clone, Copy, Debug, Default)]
struct Host3x3 {
    forward: Option<Layer3x3>,
    input_gradient: Option<Layer3x3>,
}

/// The fewest channels of a product's inner dimension for which [`Host3x3`] takes the host.
pub(crate) const HOST_MIN_CHANNELS: usize = 8;

impl Host3x3 {
    fn of(kind: &Kind, s: &ConvShape) -> Self {
        let base = (s.kh, s.kw) == (3, 3) && s.padding == [1, 1] && s.dilation == [1, 1];
        let (fwd, bwd) = (s.cin >= HOST_MIN_CHANNELS, s.cout >= HOST_MIN_CHANNELS);
        match kind {
            // Any width: `kernels::conv3x3` evaluates a layer with few input or output channels
            // directly.
            Kind::Conv(_) if base && s.stride == [1, 1] => {
                Self { forward: Some(Layer3x3::Same), input_gradient: Some(Layer3x3::Same) }
            }
            Kind::Conv(_) if base && s.stride == [2, 2] => {
                Self { forward: fwd.then_some(Layer3x3::Stride2), input_gradient: bwd.then_some(Layer3x3::Stride2) }
            }
            // `s` is the weight gradient's convolution, whose input is the output gradient: the
            // input gradient is that convolution's forward, inner dimension `s.cin`, and the
            // layer's forward is its adjoint, inner dimension `s.cout`.
            Kind::Transpose(o) if base && s.stride == [2, 2] && o.groups == 1 => Self {
                forward: bwd.then_some(Layer3x3::Transposed2),
                input_gradient: fwd.then_some(Layer3x3::Transposed2),
            },
            _ => Self::default(),
        }
    }

    /// The forward on the host: `x` the layer's input, `w` as Burn stores the weights, `bias`
    /// per output channel → the output and its dims.
    fn forward(layer: Layer3x3, x: &[f32], w: &[f32], bias: Option<&[f32]>, s: &ConvShape) -> (Vec<f32>, [usize; 4]) {
        use kernels::conv3x3_stride2::{forward, out_size};
        match layer {
            Layer3x3::Same => {
                let y = kernels::conv3x3::Conv3x3::new(w, bias, s.cin).forward(x, s.batch, s.h, s.w);
                (y, [s.batch, s.cout, s.h, s.w])
            }
            Layer3x3::Stride2 => {
                let y = forward(x, w, bias, (s.batch, s.cin, s.h, s.w), InputMap::Identity);
                (y, [s.batch, s.cout, out_size(s.h), out_size(s.w)])
            }
            Layer3x3::Transposed2 => Self::adjoint(x, w, bias, s),
        }
    }

    /// The input gradient on the host from the output gradient `g` → `dx` and its dims.
    fn input_gradient(layer: Layer3x3, g: &[f32], w: &[f32], s: &ConvShape) -> (Vec<f32>, [usize; 4]) {
        match layer {
            Layer3x3::Same => {
                (kernels::conv3x3::input_gradient(g, w, s.batch, s.cin, s.h, s.w), [s.batch, s.cin, s.h, s.w])
            }
            Layer3x3::Stride2 => Self::adjoint(g, w, None, s),
            // The weight gradient's convolution run forward, `g` its input.
            Layer3x3::Transposed2 => Self::forward(Layer3x3::Stride2, g, w, None, s),
        }
    }

    /// The adjoint of the stride-2 convolution `s` (a transposed layer) from `y: [B, s.cout,
    /// H_out, W_out]` to `[B, s.cin, s.h, s.w]`. `w` is `s`'s `[s.cout, s.cin, 3, 3]`, which is
    /// the transposed layer's `[C_in, C_out, 3, 3]` as Burn stores it; the output padding is what
    /// gives back `s.h × s.w` (1 for an even size, 0 for an odd one).
    fn adjoint(y: &[f32], w: &[f32], bias: Option<&[f32]>, s: &ConvShape) -> (Vec<f32>, [usize; 4]) {
        let (oh, ow) = s.out_size();
        let pad_out = [s.h + 1 - 2 * oh, s.w + 1 - 2 * ow];
        let x =
            kernels::conv3x3_transposed2::forward(y, w, bias, (s.batch, s.cout, oh, ow), pad_out, InputMap::Identity);
        (x, [s.batch, s.cin, s.h, s.w])
    }
}

impl<B> Backward<B, 3> for ConvWeightGemm
where
    B: Backend,
    DispatchTensor: DispatchKindConversion<B>,
{
    type State = State<B>;

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let s = ops.state;
        let grad = grads.consume::<B>(&ops.node); // [B, C_out, H_out, W_out]
        let parent = |i: usize| ops.parents[i].as_ref().filter(|_| s.real[i]).map(|p| p.id);
        let (xid, wid, bid) = (parent(0), parent(1), parent(2));
        let grad_t = Tensor::<4>::from_primitive::<B>(grad.clone());
        let [_, channels, oh, ow] = grad_t.dims();
        let device = grad_t.device();
        let sh = s.shape;
        // The output gradient's values, read once (in place) for the host's products.
        let host_dx = s.host_dx.filter(|_| xid.is_some());
        let with_g = |f: &mut dyn FnMut(Option<&[f32]>)| {
            if host_dx.is_some() || wid.is_some() || bid.is_some() {
                with_values(&grad_t, |g| f(Some(g)))
            } else {
                f(None)
            }
        };
        with_g(&mut |g| {
            if let Some(id) = xid {
                let dx = match (&s.kind, g, host_dx) {
                    (_, Some(g), Some(layer)) => {
                        let w = Tensor::<4>::from_primitive::<B>(s.w.clone());
                        let (dx, dims) = with_values(&w, |w| Host3x3::input_gradient(layer, g, w, &sh));
                        primitive::<B, 4>(dx, dims, &device)
                    }
                    (Kind::Conv(o), _, _) => B::conv2d_x_backward(s.x.clone(), s.w.clone(), grad.clone(), o.clone()),
                    (Kind::Transpose(o), _, _) => B::conv_transpose2d_x_backward(s.w.clone(), grad.clone(), o.clone()),
                };
                grads.register::<B>(id, dx);
            }
            let Some(g) = g else { return };
            if let Some(id) = wid {
                let dw = with_values(&Tensor::<4>::from_primitive::<B>(s.x.clone()), |x| match s.kind {
                    Kind::Conv(_) => weight_grad(x, g, &sh),
                    Kind::Transpose(_) => weight_grad(g, x, &sh),
                });
                grads.register::<B>(id, primitive::<B, 4>(dw, [sh.cout, sh.cin, sh.kh, sh.kw], &device));
            }
            if let Some(id) = bid {
                let mut db = vec![0.0f64; channels];
                for (k, chunk) in g.chunks(oh * ow).enumerate() {
                    db[k % channels] += kernels::math::sum(chunk);
                }
                let db: Vec<f32> = db.into_iter().map(|v| v as f32).collect();
                grads.register::<B>(id, primitive::<B, 1>(db, [channels], &device));
            }
        });
    }
}

/// The symmetric zero padding of `conv` for an input of `h × w`, if it has one.
fn padding(conv: &Conv2d) -> Option<[usize; 2]> {
    match conv.padding {
        PaddingConfig2d::Valid => Some([0, 0]),
        PaddingConfig2d::Explicit(top, left, bottom, right) if top == bottom && left == right => Some([top, left]),
        // `Same` is symmetric for stride 1 and odd kernels.
        PaddingConfig2d::Same if conv.stride == [1, 1] && conv.kernel_size.iter().all(|k| k % 2 == 1) => {
            Some([conv.dilation[0] * (conv.kernel_size[0] - 1) / 2, conv.dilation[1] * (conv.kernel_size[1] - 1) / 2])
        }
        _ => None,
    }
}

/// `conv(x)` through the step, or `None` where it does not apply (another backend, groups,
/// asymmetric padding, nothing tracked).
pub fn conv2d(conv: &Conv2d, x: &Tensor<4>) -> Option<Tensor<4>> {
    if conv.groups != 1 {
        return None;
    }
    let padding = padding(conv)?;
    let bias = conv.bias.as_ref().map(|b| b.val());
    conv2d_with(x, conv.weight.val(), bias, conv.stride, padding, conv.dilation)
}

/// `conv(x)` for a 1-D convolution with kernel 1 (PMP-Net's shared MLPs and units), `x: [B,
/// C_in, N]` → `[B, C_out, N]`, as a 1-row 2-D convolution through the step.
pub fn conv1d_pointwise(conv: &Conv1d, x: &Tensor<3>) -> Option<Tensor<3>> {
    let valid =
        matches!(conv.padding, PaddingConfig1d::Valid | PaddingConfig1d::Explicit(0, 0) | PaddingConfig1d::Same);
    if conv.kernel_size != 1 || conv.stride != 1 || conv.groups != 1 || !valid {
        return None;
    }
    let weight: Tensor<4> = conv.weight.val().unsqueeze_dim(2); // [C_out, C_in, 1, 1]
    let bias = conv.bias.as_ref().map(|b| b.val());
    let y = conv2d_with(&x.clone().unsqueeze_dim(2), weight, bias, [1, 1], [0, 0], [1, 1])?;
    Some(y.squeeze_dim(2))
}

/// `conv(x)` for a pointwise 1-D convolution: the step where it applies, else Burn's.
pub fn pointwise(conv: &Conv1d, x: Tensor<3>) -> Tensor<3> {
    conv1d_pointwise(conv, &x).unwrap_or_else(|| conv.forward(x))
}

/// The step for a convolution given as tensors: `x: [B, C_in, H, W]`, `weight: [C_out, C_in,
/// k_h, k_w]`, symmetric zero `padding` per axis, groups 1 → `[B, C_out, H_out, W_out]`.
pub fn conv2d_with(
    x: &Tensor<4>,
    weight: Tensor<4>,
    bias: Option<Tensor<1>>,
    stride: [usize; 2],
    padding: [usize; 2],
    dilation: [usize; 2],
) -> Option<Tensor<4>> {
    let [batch, cin, h, w] = x.dims();
    let [cout, _, kh, kw] = weight.dims();
    let shape = ConvShape { batch, cin, cout, h, w, kh, kw, stride, padding, dilation };
    let kind = Kind::Conv(ConvOptions::new(stride, padding, dilation, 1));
    let args = Args { x, weight: &weight, bias: bias.as_ref(), kind, shape };
    run::<Flex, NoCheckpointing>(&args).or_else(|| run::<Flex, BalancedCheckpointing>(&args))
}

/// `conv(x)` for a transposed convolution, `x: [B, C_in, H, W]` → `[B, C_out, H', W']`
/// (`H' = (H − 1)·s − 2p + d·(k − 1) + p_out + 1`), through the step; `None` where it does not
/// apply (another backend, groups, output padding not below the stride, nothing tracked).
pub fn conv_transpose2d(conv: &ConvTranspose2d, x: &Tensor<4>) -> Option<Tensor<4>> {
    let [batch, _, h, w] = x.dims();
    let [cin, cout, kh, kw] = conv.weight.val().dims();
    if conv.groups != 1 {
        return None;
    }
    let out = |a: usize, n: usize, k: usize| {
        ((n - 1) * conv.stride[a] + conv.dilation[a] * (k - 1) + conv.padding_out[a] + 1)
            .checked_sub(2 * conv.padding[a])
    };
    let (oh, ow) = (out(0, h, kh)?, out(1, w, kw)?);
    // The weight gradient's convolution: the output gradient `[B, C_out, H', W']` as its input,
    // `x` as its output gradient.
    let shape = ConvShape {
        batch,
        cin: cout,
        cout: cin,
        h: oh,
        w: ow,
        kh,
        kw,
        stride: conv.stride,
        padding: conv.padding,
        dilation: conv.dilation,
    };
    // Holds exactly when the output padding is below the stride (otherwise the output's last
    // rows or columns are read by no input site of the weight gradient's convolution).
    if shape.out_size() != (h, w) {
        return None;
    }
    let kind = Kind::Transpose(ConvTransposeOptions::new(
        conv.stride,
        conv.padding,
        conv.padding_out,
        conv.dilation,
        conv.groups,
    ));
    let (weight, bias) = (conv.weight.val(), conv.bias.as_ref().map(|b| b.val()));
    let args = Args { x, weight: &weight, bias: bias.as_ref(), kind, shape };
    run::<Flex, NoCheckpointing>(&args).or_else(|| run::<Flex, BalancedCheckpointing>(&args))
}

/// One convolution's operands.
struct Args<'a> {
    x: &'a Tensor<4>,
    weight: &'a Tensor<4>,
    bias: Option<&'a Tensor<1>>,
    kind: Kind,
    shape: ConvShape,
}

fn run<B, C>(a: &Args) -> Option<Tensor<4>>
where
    B: Backend,
    C: CheckpointStrategy,
    DispatchTensor: DispatchKindConversion<B> + DispatchKindConversion<Autodiff<B, C>>,
{
    let (x, weight, bias, shape) = (a.x, a.weight.clone(), a.bias.cloned(), a.shape);
    // The tracked ones, as the step's parents (in slots input, weight, bias).
    let slots = [
        step_parent::<B, C, 4>(Some(x.clone()))?,
        step_parent::<B, C, 4>(Some(weight.clone()))?,
        step_parent::<B, C, 1>(bias.clone())?,
    ];
    let (parents, real) = step_parents(&slots)?;
    let inner = |t: Tensor<4>| t.inner().try_into_primitive::<B>().ok();
    let (xi, wi) = (inner(x.clone())?, inner(weight)?);
    let bi = match bias {
        Some(b) => Some(b.inner().try_into_primitive::<B>().ok()?),
        None => None,
    };
    let host = Host3x3::of(&a.kind, &shape);
    let out = match (&a.kind, host.forward) {
        (_, Some(layer)) => {
            let inner = |t: &FloatTensor<B>| Tensor::<4>::from_primitive::<B>(t.clone());
            let device = inner(&xi).device();
            let b = bi.map(|b| values(Tensor::<1>::from_primitive::<B>(b)));
            let (y, dims) = with_values(&inner(&xi), |x| {
                with_values(&inner(&wi), |w| Host3x3::forward(layer, x, w, b.as_deref(), &shape))
            });
            primitive::<B, 4>(y, dims, &device)
        }
        (Kind::Conv(o), None) => B::conv2d(xi.clone(), wi.clone(), bi, o.clone()),
        (Kind::Transpose(o), None) => B::conv_transpose2d(xi.clone(), wi.clone(), bi, o.clone()),
    };
    let state = State { x: xi, w: wi, kind: a.kind.clone(), shape, real, host_dx: host.input_gradient };
    Some(finish_step(ConvWeightGemm, parents, state, out))
}

#[cfg(test)]
mod tests {
    use burn::nn::conv::Conv2dConfig;
    use burn::tensor::{Device, Distribution};
    use kernels::testing::{assert_close, assert_close_scaled};

    use crate::ops::{Policy, conv2d as dispatched};

    use super::*;

    /// Output and every gradient (input, weight, bias) equal Burn's tape, for the image branch's
    /// shapes at the benchmark's batch (3×3 stride 1 and 2, 1×1, `Same`, without bias), and the
    /// step is the one that ran.
    #[test]
    fn the_gemm_weight_gradient_step_equals_burns_tape() {
        let ad = Device::flex().autodiff();
        ad.seed(0xF911); // the same draws in every run
        let cases = [
            (Conv2dConfig::new([16, 16], [3, 3]).with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1)), [4, 16, 16, 24]),
            (
                Conv2dConfig::new([8, 16], [3, 3])
                    .with_stride([2, 2])
                    .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1)),
                [4, 8, 17, 12],
            ),
            (Conv2dConfig::new([5, 3], [1, 1]).with_bias(false), [2, 5, 7, 9]),
            (Conv2dConfig::new([4, 6], [5, 3]).with_padding(PaddingConfig2d::Same), [3, 4, 10, 8]),
            // Same-3×3 with few inputs and with few outputs (both directions direct on the
            // host): MSG-CHN's first layers and its heads.
            (Conv2dConfig::new([2, 16], [3, 3]).with_padding(PaddingConfig2d::Same), [4, 2, 13, 11]),
            (Conv2dConfig::new([16, 1], [3, 3]).with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1)), [2, 16, 9, 14]),
            // Stride 2 with its forward on the host (even sizes: MSG-CHN's encoder; odd: a
            // ResNet block's), and with few inputs (all Burn's but the weight gradient).
            (
                Conv2dConfig::new([16, 32], [3, 3])
                    .with_stride([2, 2])
                    .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1)),
                [4, 16, 32, 48],
            ),
            (
                Conv2dConfig::new([8, 8], [3, 3])
                    .with_stride([2, 2])
                    .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                    .with_bias(false),
                [2, 8, 15, 9],
            ),
            (
                Conv2dConfig::new([3, 16], [3, 3])
                    .with_stride([2, 2])
                    .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1)),
                [2, 3, 12, 10],
            ),
        ];
        for (config, shape) in cases {
            let layer = config.init(&ad);
            let x = Tensor::<4>::random(shape, Distribution::Uniform(-1.0, 1.0), &ad).require_grad();
            let direction = |y: &Tensor<4>| Tensor::<4>::random(y.dims(), Distribution::Uniform(-1.0, 1.0), &ad);
            assert!(conv2d(&layer, &x).is_some(), "{shape:?}: the step applies");
            let host = dispatched(&layer, x.clone(), Policy::Host);
            let reference = dispatched(&layer, x.clone(), Policy::Reference);
            let r = direction(&host);
            assert_close(&values(host.clone()), &values(reference.clone()), &format!("{shape:?} forward"));
            let (gh, gr) = ((host * r.clone()).sum().backward(), (reference * r).sum().backward());
            let grad = |g: &burn::tensor::Gradients| {
                let gx = values(x.grad(g).expect("an input gradient"));
                let gw = values(layer.weight.grad(g).expect("a weight gradient"));
                let gb = layer.bias.as_ref().map(|b| values(b.grad(g).expect("a bias gradient")));
                (gx, gw, gb)
            };
            let ((hx, hw, hb), (rx, rw, rb)) = (grad(&gh), grad(&gr));
            assert_close(&hx, &rx, &format!("{shape:?} input gradient"));
            assert_close_scaled(&hw, &rw, &format!("{shape:?} weight gradient"));
            if let (Some(hb), Some(rb)) = (hb, rb) {
                assert_close_scaled(&hb, &rb, &format!("{shape:?} bias gradient"));
            }
        }
    }

    /// Which 3×3 parts take the host: by the channels of each product's inner dimension; the
    /// forward and input gradient of a stride-1 convolution, a stride-2 one and a stride-2
    /// transposed one, always with one pixel of padding and no dilation.
    #[test]
    fn host_3x3_is_chosen_by_shape() {
        let shape = |cin, cout, k: usize, stride, padding, dilation| ConvShape {
            batch: 4,
            cin,
            cout,
            h: 8,
            w: 8,
            kh: k,
            kw: k,
            stride: [stride; 2],
            padding: [padding; 2],
            dilation: [dilation; 2],
        };
        let conv = |s: &ConvShape| Kind::Conv(ConvOptions::new(s.stride, s.padding, s.dilation, 1));
        let of = |s: ConvShape| {
            let h = Host3x3::of(&conv(&s), &s);
            (h.forward, h.input_gradient)
        };
        let (same, s2, t2) = (Some(Layer3x3::Same), Some(Layer3x3::Stride2), Some(Layer3x3::Transposed2));
        assert_eq!(of(shape(16, 16, 3, 1, 1, 1)), (same, same));
        // At any width: the host evaluates a stride-1 layer with few channels directly.
        assert_eq!(of(shape(1, 16, 3, 1, 1, 1)), (same, same));
        assert_eq!(of(shape(16, 1, 3, 1, 1, 1)), (same, same));
        assert_eq!(of(shape(16, 16, 3, 2, 1, 1)), (s2, s2));
        assert_eq!(of(shape(2, 16, 3, 2, 1, 1)), (None, s2));
        assert_eq!(of(shape(16, 4, 3, 2, 1, 1)), (s2, None));
        for s in
            [shape(16, 16, 3, 3, 1, 1), shape(16, 16, 3, 1, 0, 1), shape(16, 16, 3, 1, 2, 2), shape(16, 16, 1, 1, 0, 1)]
        {
            assert_eq!(of(s), (None, None), "{s:?}");
        }
        // A transposed layer by its weight gradient's convolution: `cin` its output channels,
        // the inner dimension of its input gradient's products, `cout` its input channels,
        // its forward's.
        let t = |stride: usize| Kind::Transpose(ConvTransposeOptions::new([stride; 2], [1, 1], [1, 1], [1, 1], 1));
        let ht = |s: ConvShape, stride| {
            let h = Host3x3::of(&t(stride), &s);
            (h.forward, h.input_gradient)
        };
        assert_eq!(ht(shape(16, 16, 3, 2, 1, 1), 2), (t2, t2));
        assert_eq!(ht(shape(4, 16, 3, 2, 1, 1), 2), (t2, None));
        assert_eq!(ht(shape(16, 4, 3, 2, 1, 1), 2), (None, t2));
        assert_eq!(ht(shape(16, 16, 3, 1, 1, 1), 1), (None, None));
    }

    /// Transposed convolutions through the step (MSG-CHN's up-sampling step, 3×3 stride 2 with
    /// output padding 1, at the benchmark's batch; a 2×2 stride 2 without bias; stride 1 with
    /// channels changing): output and every gradient equal Burn's tape.
    #[test]
    fn the_transposed_step_equals_burns_tape() {
        use crate::ops::conv_transpose2d as dispatched_t;
        use burn::nn::conv::ConvTranspose2dConfig;
        let ad = Device::flex().autodiff();
        ad.seed(0xAB60); // the same draws in every run
        let cases = [
            (
                ConvTranspose2dConfig::new([16, 16], [3, 3])
                    .with_stride([2, 2])
                    .with_padding([1, 1])
                    .with_padding_out([1, 1]),
                [4, 16, 8, 12],
            ),
            // The input gradient on the host: with few outputs, and without output padding (an
            // odd output) and bias; with few inputs Burn's.
            (
                ConvTranspose2dConfig::new([32, 8], [3, 3])
                    .with_stride([2, 2])
                    .with_padding([1, 1])
                    .with_padding_out([1, 1]),
                [2, 32, 6, 5],
            ),
            (
                ConvTranspose2dConfig::new([8, 8], [3, 3]).with_stride([2, 2]).with_padding([1, 1]).with_bias(false),
                [2, 8, 5, 7],
            ),
            (ConvTranspose2dConfig::new([8, 4], [3, 3]).with_stride([2, 2]).with_padding([1, 1]), [2, 8, 5, 7]),
            (ConvTranspose2dConfig::new([6, 4], [2, 2]).with_stride([2, 2]).with_bias(false), [3, 6, 5, 7]),
            (ConvTranspose2dConfig::new([5, 8], [3, 3]).with_padding([1, 1]), [2, 5, 9, 6]),
        ];
        for (config, shape) in cases {
            let layer = config.init(&ad);
            let x = Tensor::<4>::random(shape, Distribution::Uniform(-1.0, 1.0), &ad).require_grad();
            assert!(conv_transpose2d(&layer, &x).is_some(), "{shape:?}: the step applies");
            let host = dispatched_t(&layer, x.clone(), Policy::Host);
            let reference = dispatched_t(&layer, x.clone(), Policy::Reference);
            assert_eq!(host.dims(), reference.dims());
            let r = Tensor::<4>::random(host.dims(), Distribution::Uniform(-1.0, 1.0), &ad);
            assert_close(&values(host.clone()), &values(reference.clone()), &format!("{shape:?} forward"));
            let (gh, gr) = ((host * r.clone()).sum().backward(), (reference * r).sum().backward());
            assert_close(&values(x.grad(&gh).unwrap()), &values(x.grad(&gr).unwrap()), &format!("{shape:?} dx"));
            let w = |g| values(layer.weight.grad(g).unwrap());
            assert_close_scaled(&w(&gh), &w(&gr), &format!("{shape:?} weight gradient"));
            if let Some(bias) = layer.bias.as_ref() {
                let b = |g| values(bias.grad(g).unwrap());
                assert_close_scaled(&b(&gh), &b(&gr), &format!("{shape:?} bias gradient"));
            }
        }
        let grouped = ConvTranspose2dConfig::new([4, 4], [3, 3]).with_groups(2).init(&ad);
        let x = Tensor::<4>::random([1, 4, 5, 5], Distribution::Default, &ad).require_grad();
        assert!(conv_transpose2d(&grouped, &x).is_none(), "groups keep Burn's");
    }

    /// A pointwise 1-D convolution through the step: output and gradients equal Burn's tape.
    #[test]
    fn the_pointwise_1d_step_equals_burns_tape() {
        use burn::nn::conv::Conv1dConfig;
        let ad = Device::flex().autodiff();
        ad.seed(0x8C41); // the same draws in every run
        let layer = Conv1dConfig::new(6, 16, 1).init(&ad);
        let x = Tensor::<3>::random([4, 6, 50], Distribution::Uniform(-1.0, 1.0), &ad).require_grad();
        let host = pointwise(&layer, x.clone());
        assert!(conv1d_pointwise(&layer, &x).is_some());
        let reference = layer.forward(x.clone());
        let r = Tensor::<3>::random(host.dims(), Distribution::Uniform(-1.0, 1.0), &ad);
        assert_close(&values(host.clone()), &values(reference.clone()), "forward");
        let (gh, gr) = ((host * r.clone()).sum().backward(), (reference * r).sum().backward());
        assert_close(&values(x.grad(&gh).unwrap()), &values(x.grad(&gr).unwrap()), "input gradient");
        let w = |g| values(layer.weight.grad(g).unwrap());
        assert_close_scaled(&w(&gh), &w(&gr), "weight gradient");
        let b = |g| values(layer.bias.as_ref().unwrap().grad(g).unwrap());
        assert_close_scaled(&b(&gh), &b(&gr), "bias gradient");
        assert!(conv1d_pointwise(&Conv1dConfig::new(6, 16, 3).init(&ad), &x).is_none(), "kernel 3 keeps Burn's");
    }

    /// Groups and asymmetric padding keep Burn's convolution; so does a layer off autodiff.
    #[test]
    fn other_convolutions_keep_burns() {
        let ad = Device::flex().autodiff();
        ad.seed(0xAFC7); // the same draws in every run
        let x = Tensor::<4>::random([1, 4, 6, 6], Distribution::Default, &ad).require_grad();
        let grouped = Conv2dConfig::new([4, 4], [3, 3]).with_groups(2).init(&ad);
        let asymmetric =
            Conv2dConfig::new([4, 4], [3, 3]).with_padding(PaddingConfig2d::Explicit(1, 0, 0, 1)).init(&ad);
        assert!(conv2d(&grouped, &x).is_none() && conv2d(&asymmetric, &x).is_none());
        let plain = Conv2dConfig::new([4, 4], [3, 3]).init(&Device::flex());
        assert!(conv2d(&plain, &x.inner()).is_none(), "nothing on autodiff");
    }
}
