//! The model's one bridge to the host. The neighbour searches of `geom` (k-d trees, ball
//! queries, farthest-point sampling) run on the CPU, so each needs its coordinates read back from
//! the device and its answer sent back as an index tensor for `select` (whose gradient is a
//! scatter-add, like PointNet++'s grouping operation). Every such read and every such index goes
//! through here: PMP-Net's grouping, ACA's pixel-to-point search and the Chamfer loss.

use std::cell::Cell;

use burn::tensor::{Device, Int, Tensor, TensorData};

thread_local! {
    static READS: Cell<u64> = const { Cell::new(0) };
}

/// Reads `t` back as f32 values, row-major: one device → host transfer, which on a GPU is a
/// synchronisation (any float dtype is converted first, so the read cannot fail on the element
/// type). Counted: see [`reads_on_this_thread`].
pub fn read_f32<const D: usize>(t: &Tensor<D>) -> Vec<f32> {
    READS.with(|r| r.set(r.get() + 1));
    t.clone().into_data().convert::<f32>().try_into_vec::<f32>().expect("f32 after convert")
}

/// Several tensors read back in one transfer: flattened, joined on the device, read once, and
/// split again on the host (one synchronisation instead of `parts.len()`).
pub fn read_f32_joined(parts: &[Tensor<1>]) -> Vec<Vec<f32>> {
    let lens: Vec<usize> = parts.iter().map(|t| t.dims()[0]).collect();
    let all = read_f32(&Tensor::cat(parts.to_vec(), 0));
    let mut at = 0;
    lens.iter()
        .map(|&n| {
            at += n;
            all[at - n..at].to_vec()
        })
        .collect()
}

/// How many device → host reads [`read_f32`] has made on this thread: the count docs/devices.md ("Host round-trips")
/// reports per forward and per training step, and the tests hold.
pub fn reads_on_this_thread() -> u64 {
    READS.with(|r| r.get())
}

/// `t` flattened to one dimension (for [`read_f32_joined`]).
pub fn flat<const D: usize>(t: Tensor<D>) -> Tensor<1> {
    let n: usize = t.dims().iter().product();
    t.reshape([n])
}

/// `x, y, z` triples of a read-back `[…, 3]` tensor as points, exactly as read.
pub fn points(flat: &[f32]) -> Vec<[f32; 3]> {
    flat.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
}

/// As [`points`], with non-finite coordinates replaced by 0: a diverged network stays
/// searchable (at the origin), and the loss check reports the divergence.
pub fn finite_points(flat: &[f32]) -> Vec<[f32; 3]> {
    let fin = |x: f32| if x.is_finite() { x } else { 0.0 };
    flat.chunks_exact(3).map(|c| [fin(c[0]), fin(c[1]), fin(c[2])]).collect()
}

/// `[B, N, 3]` → one point list per batch element, non-finite coordinates as 0
/// ([`finite_points`]).
pub fn clouds(points: &Tensor<3>) -> Vec<Vec<[f32; 3]>> {
    let [_, n, _] = points.dims();
    let v = read_f32(points);
    v.chunks_exact((n * 3).max(1)).map(finite_points).collect()
}

/// Indices into a batch-flattened tensor (`[B·n, …]`) as a `[len]` index tensor on `device`.
pub fn index_tensor(flat: Vec<i64>, device: &Device) -> Tensor<1, Int> {
    let len = flat.len();
    Tensor::from_data(TensorData::new(flat, [len]), device)
}

/// Per-batch local indices `[B][M]` into clouds of `n` points → one `[B·M]` tensor of indices
/// into the batch-flattened cloud `[B·n]`.
pub fn global_index(local: &[Vec<u32>], n: usize, device: &Device) -> Tensor<1, Int> {
    index_tensor(global_indices(local.iter().map(|r| r.as_slice()), n), device)
}

/// Per-batch local indices into clouds of `n` points → indices into the batch-flattened cloud.
pub fn global_indices<'a>(local: impl IntoIterator<Item = &'a [u32]>, n: usize) -> Vec<i64> {
    local.into_iter().enumerate().flat_map(|(b, row)| offset(b, n, row)).collect()
}

/// Batch element `b`'s local indices into its cloud of `n` points, as indices into the
/// batch-flattened cloud `[B·n]`.
pub fn offset(b: usize, n: usize, local: &[u32]) -> impl Iterator<Item = i64> + '_ {
    local.iter().map(move |&j| (b * n) as i64 + j as i64)
}

/// Rows of `x: [B, N, C]` (flattened to `[B·N, C]`) at `index` → `[B·N', C]`.
pub fn gather_rows(x: Tensor<3>, index: Tensor<1, Int>) -> Tensor<2> {
    let [b, n, c] = x.dims();
    x.reshape([b * n, c]).select(0, index)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clouds_and_global_indices() {
        let device = Device::flex();
        let v = vec![1.0, 2.0, 3.0, f32::NAN, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0, 11.0, f32::INFINITY];
        let t = Tensor::<3>::from_data(TensorData::new(v.clone(), [2, 2, 3]), &device);
        let c = clouds(&t);
        assert_eq!(c, vec![vec![[1.0, 2.0, 3.0], [0.0, 5.0, 6.0]], vec![[7.0, 8.0, 9.0], [10.0, 11.0, 0.0]]]);
        assert!(points(&v)[1][0].is_nan(), "points keeps what was read");
        let idx = global_index(&[vec![1, 0], vec![1]], 2, &device);
        assert_eq!(idx.into_data().convert::<i64>().try_into_vec::<i64>().unwrap(), vec![1, 0, 3]);
    }
}
