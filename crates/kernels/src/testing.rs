//! Support for the kernels' tests and their callers' (`model`'s adapters compare these kernels
//! with Burn's ops): run a check at every vector level, and compare buffers.

/// Test support: `f` at every vector path this CPU has (the level is process-wide; nextest runs
/// each test in a process of its own), the detected level restored after.
pub fn at_every_simd_level(mut f: impl FnMut(geom::SimdLevel)) {
    for level in geom::SimdLevel::available() {
        geom::set_simd_level(level);
        f(level);
    }
    geom::set_simd_level(geom::detected_simd_level());
}

/// Test support: `got` equals `want` to `1e-5·(1 + |want|)` value by value, and has its length.
pub fn assert_close(got: &[f32], want: &[f32], what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: lengths");
    for (a, b) in got.iter().zip(want) {
        assert!((a - b).abs() <= 1e-5 * (1.0 + b.abs()), "{what}: {a} vs {b}");
    }
}

/// Test support: `got` equals `want` to within `1e-5` of `want`'s largest magnitude (at least 1),
/// and has its length: for sums of many products (a weight gradient), where a value near zero is
/// a cancellation whose rounding is that of the terms, not of the result.
pub fn assert_close_scaled(got: &[f32], want: &[f32], what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: lengths");
    let scale = want.iter().fold(1.0f32, |m, v| m.max(v.abs()));
    let worst = got.iter().zip(want).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    assert!(worst <= 1e-5 * scale, "{what}: worst difference {worst:e} at scale {scale}");
}

/// Test support: the bias gradients of a layer followed by batch norm in training, from a
/// host step (`step`, summed in f64) and from Burn's tape (`tape`, summed in f32). Each is `Σ dy`
/// over the layer's `m` rows, which batch norm makes zero: both values are rounding residue, so
/// they are held to zero rather than to each other. The step to `5e-7·m` (at least `1e-4`);
/// the tape, whose f32 rounding on unseeded inputs reached 1.4× that bound at `m` = 65,536 in a
/// CI run, to ten times it, which still catches a wrong sum.
pub fn assert_bias_gradient_vanishes(step: &[f32], tape: &[f32], m: usize, what: &str) {
    assert_eq!(step.len(), tape.len(), "{what}: lengths");
    let bound = (5e-7 * m as f32).max(1e-4);
    assert!(step.iter().all(|v| v.abs() < bound), "{what}: the step's db {step:?} (the tape's {tape:?})");
    assert!(tape.iter().all(|v| v.abs() < 10.0 * bound), "{what}: the tape's db {tape:?} (the step's {step:?})");
}

/// Test and bench support: `n` deterministic values in `[-scale, scale)` from `seed` (a
/// 64-bit linear congruential stream, its top 24 bits).
pub fn values(n: usize, seed: u64, scale: f32) -> Vec<f32> {
    let mut s = seed;
    (0..n)
        .map(|_| {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 2.0 * scale
        })
        .collect()
}

/// Test support: the central differences (step `1e-6`, in f64) of `loss` with respect to every
/// value of its operands `p`, in their layout: what a kernel's gradients are checked against.
pub fn central_differences(p: &[Vec<f64>], loss: impl Fn(&[Vec<f64>]) -> f64) -> Vec<Vec<f32>> {
    let h = 1e-6;
    let mut q = p.to_vec();
    (0..p.len())
        .map(|k| {
            (0..p[k].len())
                .map(|j| {
                    q[k][j] = p[k][j] + h;
                    let up = loss(&q);
                    q[k][j] = p[k][j] - h;
                    let down = loss(&q);
                    q[k][j] = p[k][j];
                    ((up - down) / (2.0 * h)) as f32
                })
                .collect()
        })
        .collect()
}
