//! Full-model benchmark at 320×240, batch 1 (`--batch N` for another), on flex and ndarray: forward and forward +
//! backward of GAA-TSO (ResNet-18, fusion at 1/4, 1/2, 1/1) beside the image-only Baseline,
//! the forward broken down by component (encoder, hourglasses, PMP-Net, neighbour search,
//! ACA aggregation, GCMF) with each component's FLOP count (`common::flop`, [`StageFlop`]) and
//! achieved GFLOP/s beside the GEMM rate of the same run, and the peak heap growth of each run.
//!
//! The training runs are measured with Burn's plain autodiff and with its balanced gradient
//! checkpointing (`Device::autodiff().gradient_checkpointing()`, `train.gradient_checkpointing`
//! in a config).
//!
//! `cargo bench -p model --bench full_model [-- FLAGS]` (the shared flags of
//! `benches/common/args.rs`): `--backends flex` skips ndarray; `--parts
//! forward,train,components,fusion` (the default) picks the sections (`--batch` applies to
//! `forward`, `train` and `checkpointed`; the other two stay at batch 1), and `--parts
//! checkpointed` runs only the checkpointed GAA-TSO training step (to read the resident peak of
//! that step alone, e.g. under `/usr/bin/time -v`); `--chunk N` sets GCMF's pixels per chunk;
//! `--steps N` times the forward and training runs N rounds, the Baseline and GAA-TSO taking
//! turns, and prints each one's median and GAA-TSO's median over the Baseline's (one round by
//! default); in `components` and `fusion` each row is the median of N runs.
//!
//! `fusion` times one full-resolution fusion stage (ACA + GCMF at 1/1) forward and forward +
//! backward, and each of its parts forward, with their multiply-add counts from the layer shapes
//! and the achieved GFLOP/s beside the GEMM rate of the same backend measured in the same run, so
//! the distance to the compute floor is visible.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use burn::tensor::{Device, Distribution, Tensor};
use geom::Intrinsics;
use model::aca::back_project;
use model::fusion::StageGeometry;
use model::image::{EncoderKind, ImageBranchConfig};
use model::loss::ImageLossConfig;
use model::ops::Policy;
use model::recompute::Backprop;
use model::{GaaTsoConfig, full_loss};

mod common;

#[global_allocator]
static ALLOC: common::Counting = common::Counting;

/// Runs per [`measure`]: `--steps N` (1 by default), set once in `main`.
static MEASURE_RUNS: AtomicUsize = AtomicUsize::new(1);

/// The median seconds of [`MEASURE_RUNS`] runs of `f` after a warm-up, and the peak heap growth
/// (MiB, the largest of the runs).
fn measure<T>(mut f: impl FnMut() -> T) -> (f64, f64) {
    let runs = MEASURE_RUNS.load(Ordering::Relaxed);
    let (times, peak) = alternate(vec![Box::new(|| drop(f()))], runs).remove(0);
    (median(&times), peak)
}

/// The median of `t` (the upper one of an even count).
fn median(t: &[f64]) -> f64 {
    let mut t = t.to_vec();
    t.sort_by(f64::total_cmp);
    t[t.len() / 2]
}

/// One timed case of [`alternate`].
type Case<'a> = Box<dyn FnMut() + 'a>;

/// Seconds of `rounds` runs of each case, the cases taking turns after a warm-up run of each, and
/// each case's peak heap growth (MiB, the largest of its runs).
fn alternate(mut cases: Vec<Case>, rounds: usize) -> Vec<(Vec<f64>, f64)> {
    cases.iter_mut().for_each(|f| f());
    let mut runs = vec![(Vec::new(), 0.0f64); cases.len()];
    for _ in 0..rounds {
        for (f, (times, peak)) in cases.iter_mut().zip(&mut runs) {
            let base = common::reset_peak();
            let s = Instant::now();
            f();
            times.push(s.elapsed().as_secs_f64());
            *peak = peak.max(common::peak_mib_since(base));
        }
    }
    runs
}

/// Rows of [`alternate`]'s cases: the median seconds and the peak, and where the first case is a
/// Baseline, each GAA-TSO case's median over the Baseline's.
fn report(labels: &[&str], runs: &[(Vec<f64>, f64)]) {
    let baseline = labels.first().filter(|l| l.starts_with("Baseline")).map(|_| median(&runs[0].0));
    for (label, (times, peak)) in labels.iter().zip(runs) {
        let t = median(times);
        let ratio = match baseline {
            Some(b) if !label.starts_with("Baseline") => format!("{:>9.2}×", t / b),
            _ => String::new(),
        };
        println!("{label:<34} {t:>10.3} {peak:>10.1} {ratio}");
    }
}

fn sync<const D: usize>(t: Tensor<D>) {
    let _ = t.into_data();
}

fn main() {
    let (h, w, n) = (240, 320, 2048);
    let args = common::BenchArgs::get();
    let part = |p: &str| args.part(p, p != "checkpointed");
    let mut devices = Vec::new();
    if args.backend("flex") {
        devices.push(("flex", Device::flex()));
    }
    if args.backend("ndarray") {
        devices.push(("ndarray", common::ndarray_device()));
    }
    let batch = args.batch.unwrap_or(1);
    let cams = vec![Intrinsics { fx: 230.0, fy: 307.0, cx: 160.0, cy: 120.0 }; batch];
    // The Baseline and GAA-TSO take turns, `--steps N` rounds of them (1 by default), so a slow
    // spell of a shared machine falls on both and their ratio holds.
    let rounds = args.steps.unwrap_or(1).max(1);
    MEASURE_RUNS.store(rounds, Ordering::Relaxed);
    println!(
        "GAA-TSO at {w}×{h}, batch {batch}, N = {n} points; after a warm-up, the median of {rounds} run(s) \
         (--steps), the Baseline and GAA-TSO taking turns, and of as many runs per component row; peak = heap growth"
    );
    if let Some(mib) = args.kept_mib {
        println!("(gcmf.kept_activations_mib = {mib})");
    }
    for (name, device) in devices {
        let image = ImageBranchConfig { encoder: EncoderKind::Resnet18, width: 32, pretrained: None };
        let mut full_cfg = GaaTsoConfig { image: image.clone(), ..Default::default() };
        if let Some(mib) = args.kept_mib {
            full_cfg.gcmf.kept_activations_mib = mib;
        }
        let base_cfg = GaaTsoConfig { image, point_branch: false, fusion_scales: vec![], ..Default::default() };
        let rgb = Tensor::<4>::random([batch, 3, h, w], Distribution::Uniform(0.0, 1.0), &device);
        let raw = Tensor::<4>::random([batch, 1, h, w], Distribution::Uniform(0.6, 1.0), &device);
        let pts = back_project(raw.clone(), &cams).slice([0..batch, 0..n, 0..3]); // a real-looking cloud
        println!("\n[{name}]");
        println!("{:<34} {:>10} {:>10} {:>10}", "run", "seconds", "peak MiB", "× Baseline");
        if part("forward") {
            let nets = [base_cfg.init(&device), full_cfg.init(&device)];
            let cases: Vec<Case> = nets
                .iter()
                .map(|net| {
                    let (rgb, raw, pts, cams) = (&rgb, &raw, &pts, &cams);
                    Box::new(move || {
                        sync(net.forward(rgb.clone(), raw.clone(), pts.clone(), cams, false).image.depth())
                    }) as Case
                })
                .collect();
            report(&["Baseline forward", "GAA-TSO forward"], &alternate(cases, rounds));
        }
        let ad = device.clone().autodiff();
        let ck = device.clone().autodiff().gradient_checkpointing();
        let mut train_runs = Vec::new();
        if part("train") {
            train_runs.push(("Baseline forward+backward", &base_cfg, &ad));
            train_runs.push(("GAA-TSO forward+backward", &full_cfg, &ad));
        }
        if part("train") || part("checkpointed") {
            train_runs.push(("GAA-TSO f+b, checkpointing", &full_cfg, &ck));
        }
        let labels: Vec<&str> = train_runs.iter().map(|r| r.0).collect();
        let cases: Vec<Case> = train_runs
            .into_iter()
            .map(|(_, cfg, ad)| {
                let (rgb, raw, pts) = (rgb.clone().to_device(ad), raw.clone().to_device(ad), pts.clone().to_device(ad));
                let net = cfg.init(ad);
                let cams = cams.clone();
                Box::new(move || {
                    let out = net.forward(rgb.clone(), raw.clone(), pts.clone(), &cams, true);
                    let l = full_loss(
                        &ImageLossConfig::default(),
                        0.01,
                        &out,
                        raw.clone(),
                        raw.zeros_like(),
                        pts.clone(),
                        &vec![true; batch],
                        1,
                    )
                    .expect("finite clouds");
                    drop(l.total.backward());
                }) as Case
            })
            .collect();
        if !cases.is_empty() {
            report(&labels, &alternate(cases, rounds));
        }

        if batch > 1 {
            continue; // the per-component and per-stage runs are at batch 1
        }
        if part("fusion") {
            fusion_stage(&device, &full_cfg, &pts, &cams, h, w);
        }
        if !part("components") {
            continue;
        }
        // Forward by component, each with its FLOP count (`common::flop`, `StageFlop`) and rate.
        let net = full_cfg.init(&device);
        let gemm = gemm_rate(&device, 1024);
        println!("{:<34} {:>10} {:>10} {:>8} {:>8}", "component (forward)", "seconds", "peak MiB", "GFLOP", "GFLOP/s");
        let row = |label: &str, t: f64, m: f64, flop: Option<f64>| flop_row(label, t, Some(m), flop);
        let pixels = h * w;
        let (t, m) = measure(|| net.image.encoder.forward(rgb.clone(), raw.clone(), Policy::Host).map(sync));
        row("encoder (ResNet-18 + taps)", t, m, common::flop::encoder(&net.image.encoder, pixels));
        let (t_img, m_img) = measure(|| sync(net.image.forward(rgb.clone(), raw.clone(), Policy::Host).depth()));
        let hourglasses = common::flop::hourglasses(&net.image, pixels);
        row("hourglasses (branch − encoder)", t_img - t, m_img, Some(hourglasses));
        let pmp = net.point.as_ref().expect("point branch");
        let (t, m) = measure(|| pmp.forward(pts.clone(), false).into_iter().for_each(|s| sync(s.points)));
        row("PMP-Net (3 steps)", t, m, Some(common::flop::pmp(pmp, n)));
        let steps = pmp.forward(pts.clone(), false);
        for (k, f) in [4usize, 2, 1].into_iter().enumerate() {
            let (hk, wk) = (h / f, w / f);
            let depth = Tensor::<4>::random([1, 1, hk, wk], Distribution::Uniform(0.6, 1.0), &device);
            let conf = Tensor::<4>::random([1, 1, hk, wk], Distribution::Uniform(0.0, 1.0), &device);
            let cams_k: Vec<Intrinsics> = cams.iter().map(|c| c.pooled(f)).collect();
            let pixels = back_project(depth, &cams_k);
            let aca = net.aca[k].as_ref().expect("fused");
            let gcmf = net.gcmf[k].as_ref().expect("fused");
            let flop = StageFlop::new(hk * wk, full_cfg.aca.k, full_cfg.image.width, full_cfg.gcmf.heads);
            let (t, m) = measure(|| aca.search(&pixels, &conf, &steps[k].points, wk));
            row(&format!("stage 1/{f}: neighbour search"), t, m, None);
            let nbrs = aca.search(&pixels, &conf, &steps[k].points, wk);
            let projected = aca.project_points(steps[k].features.clone());
            let px = pixels.clone().reshape([hk * wk, 3]);
            let cloud = steps[k].points.clone().reshape([n, 3]);
            let (t, m) = measure(|| sync(aca.aggregate(&px, &cloud, &projected, &nbrs, 0..hk * wk)));
            row(&format!("stage 1/{f}: ACA alone (Burn ops)"), t, m, Some(flop.aca));
            let geo = StageGeometry {
                aca,
                pixels: px.clone(),
                points: cloud.clone(),
                projected: projected.clone(),
                neighbours: std::sync::Arc::new(nbrs),
            };
            let feature = Tensor::<4>::random([1, 32, hk, wk], Distribution::Default, &device);
            let (t, m) = measure(|| sync(gcmf.forward(feature.clone(), &geo, Policy::Host)));
            row(&format!("stage 1/{f}: GCMF (incl. ACA)"), t, m, Some(flop.total()));
        }
        println!("{:<34} {:>10} {:>10} {:>8} {:>8.1}", "GEMM 1024³ (same backend)", "", "", "", gemm);
    }
}

/// FLOP (2 per multiply-add) of the linear layers and attention products of one fused stage of
/// `m` pixels, `k` neighbours, width `c`, `heads` heads, gated ACA, part by part as the paper
/// writes them (the code's reformulation, docs/design.md "Fusion cost", does fewer per
/// (pixel, neighbour)). The point projection (`N` points) and element-wise passes are left out.
struct StageFlop {
    /// GCMF's self-attention over the stage's tokens.
    self_attn: f64,
    /// The ACA gate MLPs per (pixel, neighbour): pe1, pe2, gate1, gate2.
    aca: f64,
    /// GCMF's cross-attention of each pixel against its `k` features.
    cross: f64,
    /// The ConvGRU's 3×3 convolutions (`z` and `r` stacked, then `q`).
    gru: f64,
}

impl StageFlop {
    fn new(m: usize, k: usize, c: usize, heads: usize) -> Self {
        let (m, k, c, d) = (m as f64, k as f64, c as f64, (c / heads) as f64);
        let layer_tail = 7.0 * c * c; // merge (c²), mlp1 (2c→2c: 4c²), mlp2 (2c→c: 2c²) per query
        Self {
            self_attn: 2.0 * m * (3.0 * c * c + 2.0 * c * d + layer_tail), // q, k, v; k⊗v and q·(kv)
            aca: 2.0 * m * k * (10.0 * c + c * c + 2.0 * c * c + c * c),
            // q; k, v per neighbour; a_s and Σ a_s v_s
            cross: 2.0 * m * (c * c + 2.0 * k * c * c + 2.0 * k * c + layer_tail),
            gru: 2.0 * m * 3.0 * 9.0 * 2.0 * c * c,
        }
    }

    fn total(&self) -> f64 {
        self.self_attn + self.aca + self.cross + self.gru
    }
}

/// One row of the stage and component tables: time, peak (if measured), GFLOP and achieved
/// GFLOP/s (`-` where no FLOP model applies).
fn flop_row(label: &str, t: f64, peak: Option<f64>, flop: Option<f64>) {
    let peak = peak.map(|m| format!("{m:.1}")).unwrap_or_default();
    match flop {
        Some(f) => println!("{label:<34} {t:>10.3} {peak:>10} {:>8.2} {:>8.1}", f / 1e9, f / 1e9 / t),
        None => println!("{label:<34} {t:>10.3} {peak:>10} {:>8} {:>8}", "-", "-"),
    }
}

/// A row of the stage table, which has a FLOP model for every part.
fn stage_row(label: &str, t: f64, peak: Option<f64>, flop: f64) {
    flop_row(label, t, peak, Some(flop));
}

/// GFLOP/s of a square `size³` matrix product on `device` (one timed run after a warm-up).
fn gemm_rate(device: &Device, size: usize) -> f64 {
    let a = Tensor::<2>::random([size, size], Distribution::Default, device);
    let b = Tensor::<2>::random([size, size], Distribution::Default, device);
    let (t, _) = measure(|| sync(a.clone().matmul(b.clone())));
    2.0 * (size as f64).powi(3) / t / 1e9
}

/// The full-resolution stage (ACA + GCMF at 1/1) on its own: forward, and forward + backward of
/// the sum of its output, with the FLOP model of [`StageFlop`].
fn fusion_stage(device: &Device, cfg: &GaaTsoConfig, pts: &Tensor<3>, cams: &[Intrinsics], h: usize, w: usize) {
    let n = pts.dims()[1];
    let c = cfg.image.width;
    let mut cfg = cfg.clone();
    if let Some(chunk) = common::BenchArgs::get().chunk {
        cfg.gcmf.chunk_pixels = chunk;
    }
    println!("(fusion: gcmf.chunk_pixels = {})", cfg.gcmf.chunk_pixels);
    let gemm = gemm_rate(device, 1024);
    let flop = StageFlop::new(h * w, cfg.aca.k, c, cfg.gcmf.heads);
    println!(
        "{:<34} {:>10} {:>10} {:>8} {:>8}",
        "fusion stage 1/1 (ACA + GCMF)", "seconds", "peak MiB", "GFLOP", "GFLOP/s"
    );
    for (label, dev, backward) in
        [("forward", device.clone(), false), ("forward+backward", device.clone().autodiff(), true)]
    {
        let net = cfg.init(&dev);
        let (aca, gcmf) = (net.aca[2].as_ref().expect("fused"), net.gcmf[2].as_ref().expect("fused"));
        let depth = Tensor::<4>::random([1, 1, h, w], Distribution::Uniform(0.6, 1.0), &dev);
        let conf = Tensor::<4>::random([1, 1, h, w], Distribution::Uniform(0.0, 1.0), &dev);
        let pixels = back_project(depth, cams);
        let points = pts.clone().to_device(&dev);
        let features = Tensor::<3>::random([1, cfg.point.width, n], Distribution::Default, &dev);
        let feature = Tensor::<4>::random([1, c, h, w], Distribution::Default, &dev);
        let (feature, features) =
            if backward { (feature.require_grad(), features.require_grad()) } else { (feature, features) };
        let nbrs = aca.search(&pixels, &conf, &points, w);
        let shared = std::sync::Arc::new(nbrs.clone());
        let run = || {
            let geo = StageGeometry {
                aca,
                pixels: pixels.clone().reshape([h * w, 3]),
                points: points.clone().reshape([n, 3]),
                projected: aca.project_points(features.clone()),
                neighbours: shared.clone(),
            };
            let out = gcmf.forward(feature.clone(), &geo, Policy::Host);
            if backward {
                drop(out.sum().backward());
            } else {
                sync(out);
            }
        };
        if !backward {
            fusion_parts(aca, gcmf, &pixels, &points, &features, &feature, &nbrs, &flop);
        }
        let (t, m) = measure(run);
        // A backward pass costs about twice the forward's multiply-adds.
        let f = if backward { 3.0 * flop.total() } else { flop.total() };
        stage_row(&format!("  {label}"), t, Some(m), f);
    }
    println!("{:<34} {:>10} {:>10} {:>8} {:>8.1}", "  GEMM 1024³ (same backend)", "", "", "", gemm);
}

/// The forward of the stage part by part, each with its FLOP count and rate: self-attention,
/// the chunks (ACA aggregation and cross-attention) on the path the forward takes (on flex and
/// ndarray the host kernels) and in Burn ops (the reference, and the path under autodiff), the
/// ConvGRU (host and Burn ops likewise).
#[allow(clippy::too_many_arguments)]
fn fusion_parts(
    aca: &model::aca::Aca,
    gcmf: &model::fusion::Gcmf,
    pixels: &Tensor<3>,
    points: &Tensor<3>,
    features: &Tensor<3>,
    feature: &Tensor<4>,
    nbrs: &model::aca::PixelNeighbours,
    flop: &StageFlop,
) {
    let [b, c, h, w] = feature.dims();
    let (m, n) = (b * h * w, points.dims()[1]);
    let px = pixels.clone().reshape([m, 3]);
    let cloud = points.clone().reshape([b * n, 3]);
    let projected = aca.project_points(features.clone());
    let (t, _) = measure(|| sync(gcmf.self_attend(feature.clone(), Policy::Host)));
    stage_row("    self-attention", t, None, flop.self_attn);
    let (t, _) = measure(|| sync(gcmf.self_attend(feature.clone(), Policy::Reference)));
    stage_row("      (Burn ops)", t, None, flop.self_attn);
    let geo = StageGeometry { aca, pixels: px, points: cloud, projected, neighbours: Arc::new(nbrs.clone()) };
    let t1 = Tensor::<2>::random([m, c], Distribution::Default, &feature.device());
    for (label, kernel) in [("    ACA + cross-attention chunks", Policy::Host), ("      (Burn ops)", Policy::Reference)]
    {
        let (t, _) = measure(|| sync(gcmf.cross_attend(t1.clone(), &geo, Backprop::Recompute, kernel)));
        stage_row(label, t, None, flop.aca + flop.cross);
    }
    let (t, _) = measure(|| sync(gcmf.gru.forward(feature.clone(), feature.clone(), Policy::Host)));
    stage_row("    ConvGRU", t, None, flop.gru);
    let (t, _) = measure(|| sync(gcmf.gru.forward(feature.clone(), feature.clone(), Policy::Reference)));
    stage_row("      (Burn ops)", t, None, flop.gru);
}
