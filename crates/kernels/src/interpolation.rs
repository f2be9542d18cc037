//! A feature propagation's interpolation, PointNet++'s `three_interpolate`, as rows: each dense
//! point's feature is the weighted sum of its three nearest sparse points' features, and the
//! adjoint (docs/performance.md, "The feature propagations' interpolation as one step"). The
//! clouds are side by side: `sparse: [clouds·s × C]`, per cloud `3·n` indices into its own `s`
//! points and `[clouds·n × 3]` weights.

use rayon::prelude::*;

/// The interpolation's shape: `clouds` clouds of `n` dense and `s` sparse points, `c` channels.
#[derive(Clone, Copy, Debug)]
pub struct Taps {
    pub clouds: usize,
    pub n: usize,
    pub s: usize,
    pub c: usize,
}

impl Taps {
    fn check(&self, idx: &[Vec<u32>], w: &[f32]) {
        assert_eq!(idx.len(), self.clouds, "interpolation: one index list per cloud");
        let within = |v: &Vec<u32>| v.len() == 3 * self.n && v.iter().all(|&i| (i as usize) < self.s);
        assert!(idx.iter().all(within), "interpolation: indices are not 3·n below s");
        assert_eq!(w.len(), self.clouds * self.n * 3, "interpolation: weights are not [clouds·n × 3]");
    }
}

/// `[clouds·n × c]`: dense point `i` of cloud `b` is `Σ_t w[b, i, t]·sparse[b, idx[b][3i + t]]`.
pub fn forward(sparse: &[f32], idx: &[Vec<u32>], w: &[f32], t: Taps) -> Vec<f32> {
    t.check(idx, w);
    assert_eq!(sparse.len(), t.clouds * t.s * t.c, "interpolation: sparse is not [clouds·s × c]");
    let mut out = vec![0.0f32; t.clouds * t.n * t.c];
    out.par_chunks_mut((t.n * t.c).max(1)).enumerate().for_each(|(b, ob)| {
        let src = &sparse[b * t.s * t.c..(b + 1) * t.s * t.c];
        for (i, row) in ob.chunks_exact_mut(t.c).enumerate() {
            let (ix, wx) = (&idx[b][3 * i..3 * i + 3], &w[(b * t.n + i) * 3..(b * t.n + i) * 3 + 3]);
            let at = |q: usize| &src[ix[q] as usize * t.c..(ix[q] as usize + 1) * t.c];
            let (a, bb, cc) = (at(0), at(1), at(2));
            for (k, v) in row.iter_mut().enumerate() {
                *v = a[k] * wx[0] + bb[k] * wx[1] + cc[k] * wx[2];
            }
        }
    });
    out
}

/// The adjoint: `d: [clouds·n × c]` → `d sparse: [clouds·s × c]`, each cloud summed on one
/// thread in dense-point order (so the result does not depend on the number of threads).
pub fn backward(d: &[f32], idx: &[Vec<u32>], w: &[f32], t: Taps) -> Vec<f32> {
    t.check(idx, w);
    assert_eq!(d.len(), t.clouds * t.n * t.c, "interpolation: d is not [clouds·n × c]");
    let mut ds = vec![0.0f32; t.clouds * t.s * t.c];
    ds.par_chunks_mut((t.s * t.c).max(1)).enumerate().for_each(|(b, sb)| {
        for (i, row) in d[b * t.n * t.c..(b + 1) * t.n * t.c].chunks_exact(t.c).enumerate() {
            for q in 0..3 {
                let (j, wq) = (idx[b][3 * i + q] as usize, w[(b * t.n + i) * 3 + q]);
                sb[j * t.c..(j + 1) * t.c].iter_mut().zip(row).for_each(|(v, &g)| *v += g * wq);
            }
        }
    });
    ds
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::values;

    /// Against the definition, and the adjoint by `⟨forward(x), d⟩ = ⟨x, backward(d)⟩` in f64,
    /// over two clouds with a sparse point taken twice by one dense point.
    #[test]
    fn rows_and_their_adjoint_follow_the_definition() {
        let t = Taps { clouds: 2, n: 7, s: 4, c: 5 };
        let sparse = values(t.clouds * t.s * t.c, 31, 1.0);
        let w = values(t.clouds * t.n * 3, 32, 1.0);
        let idx: Vec<Vec<u32>> =
            (0..t.clouds).map(|b| (0..3 * t.n).map(|i| ((i * 5 + b) % t.s) as u32).collect()).collect();
        let mut idx = idx;
        idx[0][0..3].copy_from_slice(&[2, 2, 1]);
        let out = forward(&sparse, &idx, &w, t);
        for b in 0..t.clouds {
            for i in 0..t.n {
                for k in 0..t.c {
                    let want: f32 = (0..3)
                        .map(|q| w[(b * t.n + i) * 3 + q] * sparse[(b * t.s + idx[b][3 * i + q] as usize) * t.c + k])
                        .sum();
                    let got = out[(b * t.n + i) * t.c + k];
                    assert!((got - want).abs() <= 1e-6, "cloud {b}, point {i}, channel {k}: {got} against {want}");
                }
            }
        }
        let d = values(out.len(), 33, 1.0);
        let ds = backward(&d, &idx, &w, t);
        let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(&x, &y)| x as f64 * y as f64).sum::<f64>();
        let (lhs, rhs) = (dot(&out, &d), dot(&sparse, &ds));
        assert!((lhs - rhs).abs() <= 1e-5 * lhs.abs().max(1.0), "adjoint: {lhs} against {rhs}");
    }
}
