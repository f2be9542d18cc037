//! Flat `[M × K]` neighbour buffers, ready to become Burn tensors (`TensorData::new(v, [m, k])`).

/// The result of a batched neighbour query over `M` queries with `K` slots each.
///
/// Row `i` (slots `i·K .. (i+1)·K`) holds the neighbours of query `i`, nearest first. Rows with
/// fewer than `K` true neighbours are padded by repeating the nearest one; `counts[i]` says how
/// many slots hold true (distinct, in-ball) neighbours, so `counts[i] ≤ K`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Neighbourhoods {
    /// Slots per query.
    pub k: usize,
    /// Point indices into the searched cloud, `[M × K]` row-major.
    pub indices: Vec<u32>,
    /// Squared Euclidean distances of the same slots, `[M × K]`.
    pub sq_dists: Vec<f32>,
    /// True neighbours per query, `[M]`. 0 means the ball was empty and every slot holds the
    /// single nearest point (the fallback).
    pub counts: Vec<u32>,
}

impl Neighbourhoods {
    pub(crate) fn zeroed(m: usize, k: usize) -> Self {
        Self { k, indices: vec![0; m * k], sq_dists: vec![0.0; m * k], counts: vec![0; m] }
    }

    /// Number of queries `M`.
    pub fn len(&self) -> usize {
        self.counts.len()
    }

    pub fn is_empty(&self) -> bool {
        self.counts.is_empty()
    }

    /// Indices of query `i`.
    pub fn row(&self, i: usize) -> &[u32] {
        &self.indices[i * self.k..(i + 1) * self.k]
    }

    /// Squared distances of query `i`.
    pub fn row_sq_dists(&self, i: usize) -> &[f32] {
        &self.sq_dists[i * self.k..(i + 1) * self.k]
    }

    /// Indices as `i64`, the integer type Burn's `TensorData` takes on every backend.
    pub fn indices_i64(&self) -> Vec<i64> {
        self.indices.iter().map(|&i| i as i64).collect()
    }
}

/// Writes one row from `found` ((index, squared distance) pairs sorted nearest first, at most
/// `K`, all true neighbours), padded by [`pad_row`]. Returns the count.
#[inline]
pub(crate) fn fill_row(
    found: impl IntoIterator<Item = (u32, f32)>,
    fallback: impl FnOnce() -> (u32, f32),
    idx: &mut [u32],
    dist: &mut [f32],
) -> u32 {
    let mut n = 0;
    for ((fi, fd), (i, d)) in found.into_iter().zip(idx.iter_mut().zip(dist.iter_mut())) {
        *i = fi;
        *d = fd;
        n += 1;
    }
    pad_row(n, fallback, idx, dist)
}

/// Pads a row whose first `n` slots hold its true neighbours by repeating the first; with
/// `n == 0`, every slot gets `fallback()`. Returns the count `n`.
#[inline]
pub(crate) fn pad_row(n: usize, fallback: impl FnOnce() -> (u32, f32), idx: &mut [u32], dist: &mut [f32]) -> u32 {
    let (pi, pd) = if n > 0 { (idx[0], dist[0]) } else { fallback() };
    idx[n..].fill(pi);
    dist[n..].fill(pd);
    n as u32
}

/// Runs `row(i, scratch, indices, sq_dists) -> count` for every query `i` in parallel on the
/// current rayon pool, each worker reusing one scratch buffer, and collects the flat result.
pub(crate) fn par_rows<F>(m: usize, k: usize, row: F) -> Neighbourhoods
where
    F: Fn(usize, &mut Vec<u64>, &mut [u32], &mut [f32]) -> u32 + Sync,
{
    use rayon::prelude::*;
    let mut out = Neighbourhoods::zeroed(m, k);
    let Neighbourhoods { indices, sq_dists, counts, .. } = &mut out;
    indices
        .par_chunks_mut(k)
        .zip(sq_dists.par_chunks_mut(k))
        .zip(counts.par_iter_mut())
        .enumerate()
        // Many cheap rows: hand them out in blocks to keep scheduling overhead low.
        .with_min_len(64)
        .for_each_init(
            || Vec::with_capacity(k),
            |scratch, (i, ((idx, dist), count))| {
                scratch.clear();
                *count = row(i, scratch, idx, dist);
            },
        );
    out
}
