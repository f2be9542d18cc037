//! Shared-MLP layer benchmark (`cargo bench -p kernels --bench linear_bn`).
//!
//! One `relu(BN(x·Wᵀ + b))` layer of PMP-Net's set abstractions at the synthetic benchmark's size
//! (batch 4, 1,024 points, PMP-Net width 32): SA1's layers over 4 × 512 centres × 32 neighbours
//! = 65,536 rows (3 + 3 → 16, 16 → 16, 16 → 32) and SA2's over 4 × 128 × 32 = 16,384 rows
//! (32 + 3 → 32, 32 → 64); and three of the layers with few rows, where the blocks decide how
//! many cores work (`kernels::rows::block_rows`): SA3's over 4 × 128 centres (64 + 3 → 64,
//! 128 → 256), FP2's over 4 × 512 points (96 → 64). Forward and backward (with `dx`), on one
//! thread and on all threads.

use criterion::{Criterion, criterion_group, criterion_main};
use kernels::linear_bn::{Activation, Layer};
use kernels::testing::values;
use rayon::ThreadPoolBuilder;
use std::hint::black_box;

fn bench(c: &mut Criterion) {
    let one = ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    let all = ThreadPoolBuilder::new().build().unwrap();
    let mut g = c.benchmark_group("linear_bn");
    g.sample_size(20);
    for (name, m, cin, cout) in [
        ("sa1_6_to_16", 65_536, 6, 16),
        ("sa1_16_to_32", 65_536, 16, 32),
        ("sa2_35_to_32", 16_384, 35, 32),
        ("sa2_32_to_64", 16_384, 32, 64),
        ("sa3_67_to_64", 512, 67, 64),
        ("sa3_128_to_256", 512, 128, 256),
        ("fp2_96_to_64", 2048, 96, 64),
    ] {
        let x = values(m * cin, 1, 1.0);
        let w = values(cout * cin, 2, 0.5);
        let b = values(cout, 3, 0.1);
        let gamma: Vec<f32> = values(cout, 4, 0.3).iter().map(|v| v + 1.0).collect();
        let beta = values(cout, 5, 0.2);
        let dout = values(m * cout, 6, 1.0);
        let layer =
            Layer { w: &w, b: Some(&b), gamma: &gamma, beta: &beta, cin, cout, eps: 1e-5, act: Activation::Relu };
        let (_, saved) = layer.forward(&x);
        for (threads, pool) in [("1 thread", &one), ("all threads", &all)] {
            g.bench_function(format!("{name} forward {threads}"), |bch| {
                bch.iter(|| pool.install(|| layer.forward(black_box(&x))))
            });
            g.bench_function(format!("{name} backward {threads}"), |bch| {
                bch.iter(|| pool.install(|| layer.backward(black_box(&x), &saved, black_box(&dout), true)))
            });
        }
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
