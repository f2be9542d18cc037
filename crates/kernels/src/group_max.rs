//! The maximum over each group of `k` consecutive rows, per column, and its adjoint: PointNet++'s
//! pooling after a set abstraction's shared MLP, with the (centre, neighbour) pairs as rows
//! `[G·k, C]` and each centre's `k` neighbours consecutive (docs/performance.md, "PMP-Net's
//! recurrent units as rows, and the set abstractions' pooling").
//!
//! The row that gives a column's maximum is the first of the group to reach it (a strict `>`
//! in row order), so the gradient goes to one row, as Burn's `max_dim` sends it to the index
//! it returns. A NaN never compares greater, so it is the maximum only as a group's first row.

use rayon::prelude::*;

use crate::simd::{at_width, width, with_simd_paths};

/// Groups per task.
const GROUPS_PER_TASK: usize = 64;

/// `x: [groups·k × c]` → the maxima `[groups × c]` and, per maximum, its row within the group
/// (`0..k`).
pub fn forward(x: &[f32], groups: usize, k: usize, c: usize) -> (Vec<f32>, Vec<u32>) {
    assert!(k > 0 && c > 0 && k <= u32::MAX as usize, "group_max: k and c must be positive");
    assert_eq!(x.len(), groups * k * c, "group_max: x is not [groups·k × c]");
    let mut max = vec![0.0f32; groups * c];
    let mut arg = vec![0u32; groups * c];
    let pool = Pool { k, c };
    max.par_chunks_mut(GROUPS_PER_TASK * c)
        .zip(arg.par_chunks_mut(GROUPS_PER_TASK * c))
        .zip(x.par_chunks(GROUPS_PER_TASK * k * c))
        .for_each(|((mb, ab), xb)| pool.task(mb, ab, xb));
    (max, arg)
}

/// One task's groups of `k` rows, `c` columns: the pooling compiled for AVX2, and at the widths
/// compiled apart (`crate::simd::at_width`).
struct Pool {
    k: usize,
    c: usize,
}

impl Pool {
    fn task(&self, mb: &mut [f32], ab: &mut [u32], xb: &[f32]) {
        at_width!(self.c, self.task_at(mb, ab, xb))
    }

    with_simd_paths!(task_at<C>, task_avx2, task_avx512, (mb: &mut [f32], ab: &mut [u32], xb: &[f32]) -> (), task_body);

    /// The maxima of the task's groups into `mb` and their rows into `ab`. The update is a
    /// select on every lane (a strict `>`, so the first row to reach the maximum keeps it), which
    /// runs in vector lanes where a branch per value did not.
    #[inline(always)]
    fn task_body<const C: usize>(&self, mb: &mut [f32], ab: &mut [u32], xb: &[f32]) {
        let (k, c) = (self.k, width::<C>(self.c));
        for ((m, a), group) in mb.chunks_exact_mut(c).zip(ab.chunks_exact_mut(c)).zip(xb.chunks_exact(k * c)) {
            m.copy_from_slice(&group[..c]);
            for (r, row) in group.chunks_exact(c).enumerate().skip(1) {
                for ((m, a), &v) in m.iter_mut().zip(a.iter_mut()).zip(row) {
                    let take = v > *m;
                    *m = if take { v } else { *m };
                    *a = if take { r as u32 } else { *a };
                }
            }
        }
    }
}

/// The adjoint: `dmax: [groups × c]` → `dx: [groups·k × c]`, each value at the row its maximum
/// came from, zero elsewhere.
pub fn backward(dmax: &[f32], arg: &[u32], groups: usize, k: usize, c: usize) -> Vec<f32> {
    assert!(dmax.len() == groups * c && arg.len() == groups * c, "group_max: dmax, arg not [groups × c]");
    let mut dx = vec![0.0f32; groups * k * c];
    dx.par_chunks_mut(GROUPS_PER_TASK * k * c)
        .zip(dmax.par_chunks(GROUPS_PER_TASK * c))
        .zip(arg.par_chunks(GROUPS_PER_TASK * c))
        .for_each(|((xb, db), ab)| {
            for ((group, d), a) in xb.chunks_exact_mut(k * c).zip(db.chunks_exact(c)).zip(ab.chunks_exact(c)) {
                for (col, (&d, &r)) in d.iter().zip(a).enumerate() {
                    group[r as usize * c + col] = d;
                }
            }
        });
    dx
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::values;

    /// Against the definition, over more groups than a task, with ties (repeated rows, as a
    /// ball query pads its group with its first point) that must go to the first row, and one
    /// group of a single row.
    #[test]
    fn maxima_their_rows_and_the_adjoint_follow_the_definition() {
        for (groups, k, c) in
            [(GROUPS_PER_TASK * 2 + 5, 7, 3), (3, 1, 4), (1, 32, 33), (GROUPS_PER_TASK + 3, 32, 32), (5, 16, 64)]
        {
            let mut x = values(groups * k * c, 11, 1.0);
            // Group 0 repeats its first row everywhere: every column ties, row 0 wins.
            for r in 1..k {
                let (first, rest) = x.split_at_mut(r * c);
                rest[..c].copy_from_slice(&first[..c]);
            }
            let mut runs = Vec::new();
            crate::testing::at_every_simd_level(|_| runs.push(forward(&x, groups, k, c)));
            assert!(runs.windows(2).all(|w| w[0] == w[1]), "every vector path gives the same maxima and rows");
            let (max, arg) = runs.swap_remove(0);
            for g in 0..groups {
                for col in 0..c {
                    let column: Vec<f32> = (0..k).map(|r| x[(g * k + r) * c + col]).collect();
                    let best = column.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                    let first = column.iter().position(|&v| v == best).unwrap();
                    assert_eq!(max[g * c + col], best, "group {g}, column {col}");
                    assert_eq!(arg[g * c + col] as usize, first, "group {g}, column {col}: the first row");
                }
            }
            let d = values(groups * c, 12, 1.0);
            let dx = backward(&d, &arg, groups, k, c);
            for (i, &v) in dx.iter().enumerate() {
                let (g, r, col) = (i / (k * c), i / c % k, i % c);
                let want = if arg[g * c + col] as usize == r { d[g * c + col] } else { 0.0 };
                assert_eq!(v, want, "dx[{i}]");
            }
        }
    }
}
