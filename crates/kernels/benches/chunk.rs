//! GCMF's chunk kernel benchmark (`cargo bench -p kernels --bench chunk`).
//!
//! One chunk of 2,048 pixels, K = 16 neighbours each, against 2,048 points, gated (ACA), four
//! heads, on one thread (the model runs chunks side by side, one per core): at width 32 (the
//! 320×240 bench's ResNet-18 stages) and width 16 (the synthetic benchmark's MSG-CHN w16).
//! `message` is the forward pass of evaluation and of the recomputed step; `forward` the same
//! keeping the activations; `grads` the gradients from them; `backward` the two together, what
//! the recomputed step's backward pass runs per chunk. The multiply-adds of the
//! three products per row (`4·C²`) are printed beside the group, to read the rate against the
//! GEMM's (docs/performance.md, "The chunk's activations kept for its gradients, and the fused
//! rows against PyTorch").

use criterion::{Criterion, criterion_group, criterion_main};
use kernels::chunk::{Chunk, Gate};
use kernels::testing::values;
use rayon::ThreadPoolBuilder;
use std::hint::black_box;

const PIXELS: usize = 2048;
const POINTS: usize = 2048;
const K: usize = 16;

fn chunk(idx: &[usize], c: usize) -> Chunk<'_> {
    let v = |n: usize, seed: u64| values(n, seed, 1.0);
    Chunk {
        idx,
        k: K,
        c,
        heads: 4,
        features: v(POINTS * c, 1),
        query: v(PIXELS * c, 2),
        kv_w: values(c * 2 * c, 3, 0.3),
        kv_b: v(2 * c, 4),
        gate: Some(Gate {
            per_pixel: v(PIXELS * c, 5),
            pe_point: v(POINTS * c, 6),
            dist: v(c, 7),
            xp: v(PIXELS * 3, 8),
            points: v(POINTS * 3, 9),
            folded: values(c * c, 10, 0.3),
            gate_point: v(POINTS * c, 11),
            gate2_w: values(c * c, 12, 0.3),
            gate2_b: v(c, 13),
        }),
    }
}

fn bench(cr: &mut Criterion) {
    let one = ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    // Each pixel's neighbours: nearby points, as a ball query gives them (some repeated).
    let idx: Vec<usize> = (0..PIXELS * K).map(|r| (r / K + (r % K) * 37) % POINTS).collect();
    let mut g = cr.benchmark_group("chunk");
    g.sample_size(20);
    for c in [32, 16] {
        let ch = chunk(&idx, c);
        let d_message = values(PIXELS * c, 14, 1.0);
        let (_, activations) = ch.forward();
        let mfma = (PIXELS * K * 4 * c * c) as f64 / 1e6;
        println!("chunk width {c}: {PIXELS} pixels × {K} neighbours, products {mfma:.0} M multiply-adds forward");
        g.bench_function(format!("width {c} message"), |b| b.iter(|| one.install(|| black_box(&ch).message())));
        g.bench_function(format!("width {c} forward"), |b| b.iter(|| one.install(|| black_box(&ch).forward())));
        g.bench_function(format!("width {c} grads"), |b| {
            b.iter(|| one.install(|| black_box(&ch).grads(&activations, black_box(&d_message))))
        });
        // What the recomputed step's backward pass runs per chunk: the message with its
        // activations, then the gradients from them.
        g.bench_function(format!("width {c} backward"), |b| {
            b.iter(|| {
                one.install(|| {
                    let (message, activations) = black_box(&ch).forward();
                    (message, ch.grads(&activations, black_box(&d_message)))
                })
            })
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
