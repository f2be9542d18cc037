//! GCMF's self-attention layer on the host (`cargo bench -p kernels --bench attention`): the
//! linear attention with its projections (`kernels::attention`) and the layer's tail
//! (`kernels::tail`), on one thread, at the 320×240 bench's 1/1 stage (76,800 tokens of width
//! 32, four heads) and the synthetic benchmark's (4 × 96×64 = 24,576 tokens of width 16), and
//! the tail's backward pass (`AttentionTail::backward`, the training step's). The
//! multiply-adds of each part are printed beside the group, to read its rate against the GEMM's
//! (docs/performance.md, "The self-attention's products").

use criterion::{Criterion, criterion_group, criterion_main};
use kernels::attention::{Dense, LinearAttention};
use kernels::tail::{AttentionTail, Norm};
use kernels::testing::values;
use rayon::ThreadPoolBuilder;
use std::hint::black_box;

fn bench(cr: &mut Criterion) {
    let one = ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    let mut g = cr.benchmark_group("attention");
    g.sample_size(20);
    for (tokens, c) in [(76_800, 32), (24_576, 16)] {
        let w: Vec<Vec<f32>> = (0..8).map(|j| values(4 * c * c, 20 + j, 0.3)).collect();
        let b: Vec<Vec<f32>> = (0..8).map(|j| values(2 * c, 30 + j, 0.3)).collect();
        let dense = |j: usize, n: usize, m: usize| Dense { weight: &w[j][..n * m], bias: Some(&b[j][..m]) };
        let attention = LinearAttention::new(dense(0, c, c), dense(1, c, c), dense(2, c, c), c, 4);
        let gamma = values(c, 40, 1.0);
        let norms = [Norm { gamma: &gamma, beta: Some(&b[6][..c]) }, Norm { gamma: &gamma, beta: Some(&b[7][..c]) }];
        let tail = AttentionTail::new(dense(3, c, c), dense(4, 2 * c, 2 * c), dense(5, 2 * c, c), norms, c, 1e-5);
        let x = values(tokens * c, 1, 1.0);
        let message = attention.attend(&x, &x, 1, tokens, tokens);
        let d = c / 4;
        let attend_mfma = tokens * (3 * c * c + 2 * c * d);
        let tail_mfma = tokens * 7 * c * c;
        println!(
            "attention {tokens} tokens × {c}: attend {:.0} M multiply-adds, tail {:.0} M, its backward {:.0} M",
            attend_mfma as f64 / 1e6,
            tail_mfma as f64 / 1e6,
            3.0 * tail_mfma as f64 / 1e6
        );
        g.bench_function(format!("{tokens}x{c} attend"), |bch| {
            bch.iter(|| one.install(|| black_box(&attention).attend(black_box(&x), &x, 1, tokens, tokens)))
        });
        g.bench_function(format!("{tokens}x{c} tail"), |bch| {
            bch.iter(|| one.install(|| black_box(&tail).finish(black_box(&x), black_box(&message))))
        });
        // The training step's way back through the tail: its forward again and 14 C² a row.
        g.bench_function(format!("{tokens}x{c} tail backward"), |bch| {
            bch.iter(|| one.install(|| black_box(&tail).backward(black_box(&x), black_box(&message), &x)))
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
