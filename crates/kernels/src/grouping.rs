//! A set abstraction's grouping, PointNet++'s `grouping_operation` with the centres
//! subtracted, as rows: for each cloud, centre and neighbour one row `[x_j − x_c, f_j]` of
//! `3 + C` values, and its adjoint (docs/performance.md, "The set abstractions' grouping as one
//! step"). The clouds are side by side: `xyz: [clouds·n × 3]`, `feat: [clouds·n × C]`, each
//! cloud's `s` centres and `s·k` neighbours given as indices into its own `n` points.

use rayon::prelude::*;

/// The groups' shape: `clouds` clouds of `n` points, `s` centres each with `k` neighbours, `c`
/// feature channels.
#[derive(Clone, Copy, Debug)]
pub struct Groups {
    pub clouds: usize,
    pub n: usize,
    pub s: usize,
    pub k: usize,
    pub c: usize,
}

impl Groups {
    fn check(&self, centres: &[Vec<u32>], neighbours: &[Vec<u32>]) {
        assert!(centres.len() == self.clouds && neighbours.len() == self.clouds, "grouping: one index list per cloud");
        let within = |v: &Vec<u32>, len: usize| v.len() == len && v.iter().all(|&i| (i as usize) < self.n);
        assert!(centres.iter().all(|v| within(v, self.s)), "grouping: centres are not s indices below n");
        assert!(neighbours.iter().all(|v| within(v, self.s * self.k)), "grouping: groups are not s·k indices below n");
    }

    /// Values per row: 3 coordinates, then the features.
    pub fn width(&self) -> usize {
        3 + self.c
    }
}

/// The rows `[clouds·s·k × (3 + c)]`: neighbour `j` of centre `i` of cloud `b` at row
/// `(b·s + i)·k + j`.
pub fn forward(xyz: &[f32], feat: &[f32], centres: &[Vec<u32>], neighbours: &[Vec<u32>], g: Groups) -> Vec<f32> {
    g.check(centres, neighbours);
    assert!(xyz.len() == g.clouds * g.n * 3 && feat.len() == g.clouds * g.n * g.c, "grouping: xyz, feat sizes");
    let w = g.width();
    let mut out = vec![0.0f32; g.clouds * g.s * g.k * w];
    out.par_chunks_mut(g.k * w).enumerate().for_each(|(row, group)| {
        let (b, i) = (row / g.s, row % g.s);
        let (pts, fts) = (&xyz[b * g.n * 3..(b + 1) * g.n * 3], &feat[b * g.n * g.c..(b + 1) * g.n * g.c]);
        let ci = centres[b][i] as usize;
        let centre = &pts[ci * 3..ci * 3 + 3];
        for (r, &j) in group.chunks_exact_mut(w).zip(&neighbours[b][i * g.k..(i + 1) * g.k]) {
            let j = j as usize;
            for a in 0..3 {
                r[a] = pts[j * 3 + a] - centre[a];
            }
            r[3..].copy_from_slice(&fts[j * g.c..(j + 1) * g.c]);
        }
    });
    out
}

/// The adjoint: the rows' gradient `d: [clouds·s·k × (3 + c)]` → `(d xyz [clouds·n × 3],
/// d feat [clouds·n × c])`. Each cloud is summed on one thread in row order, so the result does
/// not depend on the number of threads.
pub fn backward(d: &[f32], centres: &[Vec<u32>], neighbours: &[Vec<u32>], g: Groups) -> (Vec<f32>, Vec<f32>) {
    g.check(centres, neighbours);
    let w = g.width();
    assert_eq!(d.len(), g.clouds * g.s * g.k * w, "grouping: d is not [clouds·s·k × (3 + c)]");
    let mut dxyz = vec![0.0f32; g.clouds * g.n * 3];
    let mut dfeat = vec![0.0f32; g.clouds * g.n * g.c];
    dxyz.par_chunks_mut((g.n * 3).max(1))
        .zip(dfeat.par_chunks_mut((g.n * g.c).max(1)))
        .zip(d.par_chunks(g.s * g.k * w))
        .enumerate()
        .for_each(|(b, ((dp, df), db))| {
            for (i, group) in db.chunks_exact(g.k * w).enumerate() {
                let ci = centres[b][i] as usize;
                for (r, &j) in group.chunks_exact(w).zip(&neighbours[b][i * g.k..(i + 1) * g.k]) {
                    let j = j as usize;
                    for a in 0..3 {
                        dp[j * 3 + a] += r[a];
                        dp[ci * 3 + a] -= r[a];
                    }
                    df[j * g.c..(j + 1) * g.c].iter_mut().zip(&r[3..]).for_each(|(v, &x)| *v += x);
                }
            }
        });
    (dxyz, dfeat)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::values;

    /// Against the definition, and the adjoint by `⟨forward(x), d⟩ = ⟨x, backward(d)⟩` in f64
    /// over two clouds, with repeated neighbours and a centre among its own neighbours.
    #[test]
    fn rows_and_their_adjoint_follow_the_definition() {
        let g = Groups { clouds: 2, n: 9, s: 3, k: 4, c: 5 };
        let xyz = values(g.clouds * g.n * 3, 21, 1.0);
        let feat = values(g.clouds * g.n * g.c, 22, 1.0);
        let centres = vec![vec![0, 4, 8], vec![2, 2, 7]];
        let neighbours = vec![vec![0, 1, 1, 1, 4, 3, 5, 4, 8, 8, 8, 8], vec![2, 0, 1, 3, 2, 6, 6, 6, 7, 5, 4, 1]];
        let rows = forward(&xyz, &feat, &centres, &neighbours, g);
        let w = g.width();
        for b in 0..g.clouds {
            for i in 0..g.s {
                for jj in 0..g.k {
                    let (row, j, ci) =
                        ((b * g.s + i) * g.k + jj, neighbours[b][i * g.k + jj] as usize, centres[b][i] as usize);
                    for a in 0..3 {
                        let want = xyz[(b * g.n + j) * 3 + a] - xyz[(b * g.n + ci) * 3 + a];
                        assert_eq!(rows[row * w + a], want, "row {row}, coordinate {a}");
                    }
                    assert_eq!(&rows[row * w + 3..(row + 1) * w], &feat[(b * g.n + j) * g.c..(b * g.n + j + 1) * g.c]);
                }
            }
        }
        let d = values(rows.len(), 23, 1.0);
        let (dxyz, dfeat) = backward(&d, &centres, &neighbours, g);
        let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(&x, &y)| x as f64 * y as f64).sum::<f64>();
        let lhs = dot(&rows, &d);
        let rhs = dot(&xyz, &dxyz) + dot(&feat, &dfeat);
        assert!((lhs - rhs).abs() <= 1e-5 * lhs.abs().max(1.0), "adjoint: {lhs} against {rhs}");
    }
}
