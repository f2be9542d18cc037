//! Products of 16 columns (`cargo bench -p kernels --bench narrow`): `kernels::narrow`'s
//! AVX-512 kernel against gemm on the same call, one thread. The shapes are the network's at
//! width 16 and the synthetic benchmark's size: a chunk's block (32 pixels × 16 neighbours) by a
//! `16×16` weight; one kernel row of a 3×3 convolution at 1/1 (96×64 positions, the three taps
//! side by side as a window of overlapping rows, added into the output); a weight gradient
//! `xᵀ·dy` over 2,048 rows; an input gradient `dy·Wᵀ` with the weight stored transposed.
//!
//! gemm is taken by lowering the process's vector level to AVX2 (`geom::set_simd_level`),
//! which is all that [`kernels::narrow::applies`] reads; on a CPU without AVX-512 both cases
//! are gemm's.

use criterion::{Criterion, criterion_group, criterion_main};
use geom::SimdLevel;
use kernels::math::{View, matmul_t, matmul_views};
use kernels::testing::values;
use std::hint::black_box;

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("narrow");
    g.sample_size(30);
    let n = 16;
    // (name, m, k, a transposed, b transposed, accumulate)
    let cases = [
        ("chunk block 512x16", 512, 16, false, false, false),
        ("weight gradient 16x2048", 16, 2048, true, false, true),
        ("input gradient 512x32 bt", 512, 32, false, true, false),
    ];
    for (name, m, k, a_t, b_t, acc) in cases {
        let (a, b) = (values(m * k, 1, 1.0), values(k * n, 2, 1.0));
        let mut out = values(m * n, 3, 1.0);
        for (path, level) in [("narrow", SimdLevel::Avx512), ("gemm", SimdLevel::Avx2)] {
            geom::set_simd_level(level);
            g.bench_function(format!("{name} {path}"), |bch| {
                bch.iter(|| matmul_t(&mut out, black_box(&a), a_t, black_box(&b), b_t, m, k, n, acc))
            });
        }
    }
    // One kernel row of a 3×3 layer 16 → 16 at 96×64: positions 16 channels apart, 48 wide.
    let (positions, cin) = (96 * 64, 16);
    let grid = values((positions + 2) * cin, 4, 1.0);
    let w = values(3 * cin * n, 5, 0.3);
    let mut out = vec![0.0; positions * n];
    for (path, level) in [("narrow", SimdLevel::Avx512), ("gemm", SimdLevel::Avx2)] {
        geom::set_simd_level(level);
        g.bench_function(format!("conv kernel row 6144x48 {path}"), |bch| {
            bch.iter(|| {
                let (a, b) = (View::rows(black_box(&grid), cin), View::rows(black_box(&w), n));
                matmul_views(&mut out, a, b, positions, 3 * cin, n, true)
            })
        });
    }
    geom::set_simd_level(geom::detected_simd_level());
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
