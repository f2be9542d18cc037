//! Full-model benchmark at 320×240, batch 1, on flex and ndarray: forward and forward +
//! backward of GAA-TSO (ResNet-18, fusion at 1/4, 1/2, 1/1) beside the image-only Baseline,
//! the forward broken down by component (encoder, hourglasses, PMP-Net, neighbour search,
//! ACA aggregation, GCMF), and the peak heap growth of each run.
//!
//! The training runs are measured with Burn's plain autodiff and with its balanced gradient
//! checkpointing (`Device::autodiff().gradient_checkpointing()`, `train.gradient_checkpointing`
//! in a config).
//!
//! `cargo bench -p model --bench full_model`. Environment: `GAA_BENCH_NDARRAY=0` skips ndarray;
//! `GAA_BENCH_PARTS=forward,train,components` (the default) picks the sections, and
//! `GAA_BENCH_PARTS=checkpointed` runs only the checkpointed GAA-TSO training step (to read the
//! resident peak of that step alone, e.g. under `/usr/bin/time -v`).

use std::time::Instant;

use burn::tensor::{Device, Distribution, Tensor};
use geom::Intrinsics;
use model::aca::back_project;
use model::fusion::StageGeometry;
use model::image::{EncoderKind, ImageBranchConfig};
use model::loss::ImageLossConfig;
use model::{GaaTsoConfig, full_loss};

mod common;

#[global_allocator]
static ALLOC: common::Counting = common::Counting;

/// Seconds of one run of `f` after a warm-up, and the peak heap growth (MiB) during it.
fn measure<T>(mut f: impl FnMut() -> T) -> (f64, f64) {
    drop(f());
    let base = common::reset_peak();
    let s = Instant::now();
    drop(f());
    let t = s.elapsed().as_secs_f64();
    (t, common::peak_mib_since(base))
}

fn sync<const D: usize>(t: Tensor<D>) {
    let _ = t.into_data();
}

#[allow(deprecated)]
fn main() {
    let (h, w, n) = (240, 320, 2048);
    let with_ndarray = std::env::var("GAA_BENCH_NDARRAY").map(|v| v != "0").unwrap_or(true);
    let parts = std::env::var("GAA_BENCH_PARTS").unwrap_or_else(|_| "forward,train,components".into());
    let part = |p: &str| parts.split(',').any(|x| x.trim() == p);
    let mut devices = vec![("flex", Device::flex())];
    if with_ndarray {
        devices.push(("ndarray", Device::ndarray()));
    }
    let cams = vec![Intrinsics { fx: 230.0, fy: 307.0, cx: 160.0, cy: 120.0 }];
    println!("GAA-TSO at {w}×{h}, batch 1, N = {n} points; one timed run after a warm-up; peak = heap growth");
    for (name, device) in devices {
        let image = ImageBranchConfig { encoder: EncoderKind::Resnet18, width: 32 };
        let full_cfg = GaaTsoConfig { image: image.clone(), ..Default::default() };
        let base_cfg = GaaTsoConfig { image, point_branch: false, fusion_scales: vec![], ..Default::default() };
        let rgb = Tensor::<4>::random([1, 3, h, w], Distribution::Uniform(0.0, 1.0), &device);
        let raw = Tensor::<4>::random([1, 1, h, w], Distribution::Uniform(0.6, 1.0), &device);
        let pts = back_project(raw.clone(), &cams).slice([0..1, 0..n, 0..3]); // a real-looking cloud
        println!("\n[{name}]");
        println!("{:<34} {:>10} {:>10}", "run", "seconds", "peak MiB");
        let forward_runs = if part("forward") {
            vec![("Baseline forward", &base_cfg), ("GAA-TSO forward", &full_cfg)]
        } else {
            vec![]
        };
        for (label, cfg) in forward_runs {
            let net = cfg.init(&device);
            let (t, m) =
                measure(|| sync(net.forward(rgb.clone(), raw.clone(), pts.clone(), &cams, false).image.depth()));
            println!("{label:<34} {t:>10.3} {m:>10.1}");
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
        for (label, cfg, ad) in train_runs {
            let (rgb_a, raw_a, pts_a) =
                (rgb.clone().to_device(ad), raw.clone().to_device(ad), pts.clone().to_device(ad));
            let net = cfg.init(ad);
            let (t, m) = measure(|| {
                let out = net.forward(rgb_a.clone(), raw_a.clone(), pts_a.clone(), &cams, true);
                let l = full_loss(
                    &ImageLossConfig::default(),
                    0.01,
                    &out,
                    raw_a.clone(),
                    raw_a.zeros_like(),
                    pts_a.clone(),
                    &[true],
                    1,
                )
                .expect("finite clouds");
                l.total.backward()
            });
            println!("{label:<34} {t:>10.3} {m:>10.1}");
        }

        if !part("components") {
            continue;
        }
        // Forward by component.
        let net = full_cfg.init(&device);
        println!("{:<34} {:>10} {:>10}", "component (forward)", "seconds", "peak MiB");
        let (t, m) = measure(|| net.image.encoder.forward(rgb.clone(), raw.clone()).map(sync));
        println!("{:<34} {t:>10.3} {m:>10.1}", "encoder (ResNet-18 + taps)");
        let (t_img, m_img) = measure(|| sync(net.image.forward(rgb.clone(), raw.clone()).depth()));
        println!("{:<34} {:>10.3} {m_img:>10.1}", "hourglasses (branch − encoder)", t_img - t);
        let pmp = net.point.as_ref().expect("point branch");
        let (t, m) = measure(|| pmp.forward(pts.clone(), false).into_iter().for_each(|s| sync(s.points)));
        println!("{:<34} {t:>10.3} {m:>10.1}", "PMP-Net (3 steps)");
        let steps = pmp.forward(pts.clone(), false);
        for (k, f) in [4usize, 2, 1].into_iter().enumerate() {
            let (hk, wk) = (h / f, w / f);
            let depth = Tensor::<4>::random([1, 1, hk, wk], Distribution::Uniform(0.6, 1.0), &device);
            let conf = Tensor::<4>::random([1, 1, hk, wk], Distribution::Uniform(0.0, 1.0), &device);
            let cams_k: Vec<Intrinsics> = cams.iter().map(|c| c.scaled_by(1.0 / f as f32, 1.0 / f as f32)).collect();
            let pixels = back_project(depth, &cams_k);
            let aca = net.aca[k].as_ref().expect("fused");
            let gcmf = net.gcmf[k].as_ref().expect("fused");
            let (t, m) = measure(|| aca.search(&pixels, &conf, &steps[k].points, wk));
            println!("{:<34} {t:>10.3} {m:>10.1}", format!("stage 1/{f}: neighbour search"));
            let nbrs = aca.search(&pixels, &conf, &steps[k].points, wk);
            let projected = aca.project_points(steps[k].features.clone());
            let px = pixels.clone().reshape([hk * wk, 3]);
            let cloud = steps[k].points.clone().reshape([n, 3]);
            let (t, m) = measure(|| sync(aca.aggregate(&px, &cloud, &projected, &nbrs, 0..hk * wk)));
            println!("{:<34} {t:>10.3} {m:>10.1}", format!("stage 1/{f}: ACA aggregation"));
            let geo = StageGeometry {
                aca,
                pixels: px.clone(),
                points: cloud.clone(),
                projected: projected.clone(),
                neighbours: nbrs,
            };
            let feature = Tensor::<4>::random([1, 32, hk, wk], Distribution::Default, &device);
            let (t, m) = measure(|| sync(gcmf.forward(feature.clone(), &geo)));
            println!("{:<34} {t:>10.3} {m:>10.1}", format!("stage 1/{f}: GCMF (incl. ACA)"));
        }
    }
}
