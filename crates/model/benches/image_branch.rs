//! Image-branch benchmark: forward and forward + backward at 320×240, batch 1 and 4, on flex
//! and ndarray, MSG-CHN and ResNet-18 modes, with the peak heap memory of each case and the
//! backend's measured GEMM throughput (a 1024³ matmul), all in one run so the figures can be
//! read against each other.
//!
//! `cargo bench -p model --bench image_branch [-- FLAGS]` (the shared flags of
//! `benches/common/args.rs`): `--quick`: batch 1 only, 1 repeat (`--steps N`: the median of N); `--backends flex` or
//! `ndarray`: that backend only; `--parts branch,conv,strided` (all by default): `conv` times
//! single 3×3 convolutions at 320×240 beside the matrix product of the same shape that an im2col
//! convolution reduces to, the minimal reproduction of docs/performance.md, "Convolutions";
//! `strided` times MSG-CHN's 3×3 layers (stride 1, stride 2, transposed) at the synthetic benchmark's
//! size (batch 4, 96×64, width 16) and at 320×240 through `model::ops` with the host kernels
//! (`Policy::Host`) and with Burn's (`Policy::Reference`), forward and forward + backward.

use std::time::Instant;

use burn::module::Module;
use burn::tensor::{Device, Distribution, Tensor};
use model::image::{EncoderKind, ImageBranchConfig};
use model::loss::{ImageLossConfig, image_loss};

mod common;

#[global_allocator]
static ALLOC: common::Counting = common::Counting;

/// Median seconds of `reps` runs of `f` (after one warm-up), and the peak heap above the
/// starting level during them.
fn time(reps: usize, mut f: impl FnMut()) -> (f64, f64) {
    f();
    let base = common::reset_peak();
    let mut t = Vec::with_capacity(reps);
    for _ in 0..reps {
        let s = Instant::now();
        f();
        t.push(s.elapsed().as_secs_f64());
    }
    t.sort_by(f64::total_cmp);
    (t[t.len() / 2], common::peak_mib_since(base))
}

fn gemm_gflops(device: &Device) -> f64 {
    let n = 1024;
    let a = Tensor::<2>::random([n, n], Distribution::Uniform(-1.0, 1.0), device);
    let b = Tensor::<2>::random([n, n], Distribution::Uniform(-1.0, 1.0), device);
    let (s, _) = time(3, || {
        let _ = a.clone().matmul(b.clone()).into_data();
    });
    2.0 * (n * n * n) as f64 / s / 1e9
}

fn main() {
    let args = common::BenchArgs::get();
    let quick = args.quick;
    let (h, w) = (240, 320);
    let reps = args.steps.unwrap_or(if quick { 1 } else { 3 });
    let batches: &[usize] = if quick { &[1] } else { &[1, 4] };
    println!("image branch at {w}×{h}: median of {reps} runs; peak = heap growth during the runs");
    println!(
        "{:<8} {:<9} {:>2} {:>9} {:>12} {:>11} {:>12} {:>10}",
        "backend", "encoder", "B", "params", "forward s", "peak MiB", "fwd+bwd s", "peak MiB"
    );
    let chosen = |name: &str| args.backend(name);
    let devices = [("flex", Device::flex()), ("ndarray", common::ndarray_device())];
    for (name, device) in devices.into_iter().filter(|(name, _)| chosen(name)) {
        let gflops = gemm_gflops(&device);
        if args.part("conv", true) {
            convolutions(name, &device, reps, h, w);
        }
        if args.part("strided", true) {
            strided(name, &device, if quick { 10 } else { 60 });
        }
        if !args.part("branch", true) {
            println!("{name:<8} GEMM 1024³: {gflops:.1} GFLOP/s");
            continue;
        }
        for kind in [EncoderKind::Msgchn, EncoderKind::Resnet18] {
            let cfg = ImageBranchConfig { encoder: kind, width: 32, pretrained: None };
            for &b in batches {
                let net = cfg.init([false; 3], &device);
                let rgb = Tensor::<4>::random([b, 3, h, w], Distribution::Uniform(0.0, 1.0), &device);
                let raw = Tensor::<4>::random([b, 1, h, w], Distribution::Uniform(0.3, 1.5), &device);
                let (fwd, fwd_mem) = time(reps, || {
                    let _ = net.forward(rgb.clone(), raw.clone(), model::ops::Policy::Host).depth().into_data();
                });
                let ad = device.clone().autodiff();
                let net_ad = cfg.init([false; 3], &ad);
                let (rgb_ad, raw_ad) = (rgb.clone().to_device(&ad), raw.clone().to_device(&ad));
                let loss_cfg = ImageLossConfig::default();
                let (bwd, bwd_mem) = time(reps, || {
                    let out = net_ad.forward(rgb_ad.clone(), raw_ad.clone(), model::ops::Policy::Host);
                    let loss = image_loss(&loss_cfg, &out, raw_ad.clone(), raw_ad.zeros_like(), 1).total;
                    let _ = loss.backward();
                });
                println!(
                    "{name:<8} {:<9} {b:>2} {:>9} {fwd:>12.3} {fwd_mem:>11.1} {bwd:>12.3} {bwd_mem:>10.1}",
                    format!("{kind:?}"),
                    net.num_params()
                );
            }
        }
        println!("{name:<8} GEMM 1024³: {gflops:.1} GFLOP/s");
    }
}

/// One 3×3 convolution (padding 1, batch 1, `h × w`) per channel pair, forward and forward +
/// backward, beside the product `[h·w, 9·c_in] × [9·c_in, c_out]` it amounts to; the
/// convolution's FLOP count is the product's.
fn convolutions(name: &str, device: &Device, reps: usize, h: usize, w: usize) {
    use burn::nn::PaddingConfig2d;
    use burn::nn::conv::Conv2dConfig;
    println!(
        "{:<8} {:<16} {:>10} {:>9} {:>10} {:>9} {:>12}",
        "backend", "3×3 conv", "forward s", "GFLOP/s", "same GEMM", "GFLOP/s", "fwd+bwd s"
    );
    for (c_in, c_out) in [(32, 32), (64, 32), (64, 64)] {
        let flop = 2.0 * (h * w * 9 * c_in * c_out) as f64;
        let conv = Conv2dConfig::new([c_in, c_out], [3, 3]).with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1));
        let layer = conv.init(device);
        let x = Tensor::<4>::random([1, c_in, h, w], Distribution::Default, device);
        let (fwd, _) = time(reps, || {
            let _ = layer.forward(x.clone()).into_data();
        });
        let a = Tensor::<2>::random([h * w, 9 * c_in], Distribution::Default, device);
        let b = Tensor::<2>::random([9 * c_in, c_out], Distribution::Default, device);
        let (gemm, _) = time(reps, || {
            let _ = a.clone().matmul(b.clone()).into_data();
        });
        let ad = device.clone().autodiff();
        let layer_ad = conv.init(&ad);
        let x_ad = Tensor::<4>::random([1, c_in, h, w], Distribution::Default, &ad).require_grad();
        let (bwd, _) = time(reps, || {
            let g = layer_ad.forward(x_ad.clone()).sum().backward();
            let _ = x_ad.grad(&g).map(|t| t.into_data());
        });
        println!(
            "{name:<8} {:<16} {fwd:>10.4} {:>9.1} {gemm:>10.4} {:>9.1} {bwd:>12.4}",
            format!("{c_in} → {c_out}"),
            flop / fwd / 1e9,
            flop / gemm / 1e9
        );
    }
}

/// MSG-CHN's 3×3 convolutions with stride 1 and 2 and its stride-2 transposed 3×3 up-sampling
/// layer, all `c → c`, on the host kernels and on Burn's: the median forward and forward + backward (input
/// and weight gradients) of `reps` runs each, the two policies alternating.
fn strided(name: &str, device: &Device, reps: usize) {
    use burn::nn::PaddingConfig2d;
    use burn::nn::conv::{Conv2dConfig, ConvTranspose2dConfig};
    use burn::tensor::Gradients;
    use model::ops::{Policy, conv_transpose2d, conv2d};
    println!(
        "{:<8} {:<28} {:>11} {:>11} {:>7} {:>11} {:>11} {:>7}",
        "backend",
        "layer, input [B, C, H, W]",
        "fwd Burn s",
        "fwd host s",
        "ratio",
        "train Burn",
        "train host",
        "ratio"
    );
    let ad = device.clone().autodiff();
    for (b, c, h, w) in [(4, 16, 64, 96), (4, 32, 32, 48), (1, 32, 240, 320)] {
        let conv =
            Conv2dConfig::new([c, c], [3, 3]).with_stride([2, 2]).with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1));
        let up = ConvTranspose2dConfig::new([c, c], [3, 3])
            .with_stride([2, 2])
            .with_padding([1, 1])
            .with_padding_out([1, 1]);
        let same = Conv2dConfig::new([c, c], [3, 3]).with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1));
        let (same, same_ad) = (same.init(device), same.init(&ad));
        let (layer, layer_ad) = (conv.init(device), conv.init(&ad));
        let (t, t_ad) = (up.init(device), up.init(&ad));
        let x = Tensor::<4>::random([b, c, h, w], Distribution::Default, device);
        let xs = Tensor::<4>::random([b, c, h / 2, w / 2], Distribution::Default, device);
        // `layer(input, policy)` on `x` and `layer_ad` on `x` tracked, whose weight gradient
        // `weight_grad` reads: both policies forward, then forward + backward.
        type Layer<'a> = &'a dyn Fn(Tensor<4>, Policy) -> Tensor<4>;
        let run = |what: &str, x: &Tensor<4>, layer: Layer, layer_ad: Layer, weight_grad: &dyn Fn(&Gradients)| {
            let x_ad = x.clone().autodiff();
            let fwd = |p| {
                let _ = layer(x.clone(), p).into_data();
            };
            let train = |p| {
                let xa = x_ad.clone().require_grad();
                let g = layer_ad(xa.clone(), p).sum().backward();
                let _ = xa.grad(&g).map(|t| t.into_data());
                weight_grad(&g);
            };
            let median = |f: &dyn Fn(Policy), p: Policy| time(reps, || f(p)).0;
            let (fb, fh) = (median(&fwd, Policy::Reference), median(&fwd, Policy::Host));
            let (tb, th) = (median(&train, Policy::Reference), median(&train, Policy::Host));
            println!(
                "{name:<8} {:<28} {fb:>11.4} {fh:>11.4} {:>7.2} {tb:>11.4} {th:>11.4} {:>7.2}",
                format!("{what} {:?}", x.dims()),
                fh / fb,
                th / tb
            );
        };
        let read = |w: Option<Tensor<4>>| {
            let _ = w.map(|t| t.into_data());
        };
        run("stride-1", &x, &|x, p| conv2d(&same, x, p), &|x, p| conv2d(&same_ad, x, p), &|g| {
            read(same_ad.weight.grad(g))
        });
        run("stride-2", &x, &|x, p| conv2d(&layer, x, p), &|x, p| conv2d(&layer_ad, x, p), &|g| {
            read(layer_ad.weight.grad(g))
        });
        run("transposed", &xs, &|x, p| conv_transpose2d(&t, x, p), &|x, p| conv_transpose2d(&t_ad, x, p), &|g| {
            read(t_ad.weight.grad(g))
        });
    }
}
