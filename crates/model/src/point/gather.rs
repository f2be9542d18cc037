//! Moving between Burn tensors and the CPU neighbour searches of `geom`: clouds read back as
//! point lists, and batch-global index tensors for `select` (whose gradient is a scatter-add,
//! like PointNet++'s grouping operation).

use burn::tensor::{Int, Tensor, TensorData};

/// `[B, N, 3]` → one point list per batch element (non-finite coordinates become 0, so a
/// diverged step is still searchable; the loss check reports the divergence).
pub fn clouds(points: &Tensor<3>) -> Vec<Vec<[f32; 3]>> {
    let [b, n, _] = points.dims();
    let v = points.clone().into_data().convert::<f32>().try_to_vec::<f32>().expect("f32 after convert");
    let fin = |x: f32| if x.is_finite() { x } else { 0.0 };
    (0..b)
        .map(|i| v[i * n * 3..(i + 1) * n * 3].chunks_exact(3).map(|c| [fin(c[0]), fin(c[1]), fin(c[2])]).collect())
        .collect()
}

/// Per-batch local indices `[B][M]` into clouds of `n` points → one `[B·M]` tensor of indices
/// into the batch-flattened cloud `[B·n]`.
pub fn global_index(local: &[Vec<u32>], n: usize, device: &burn::tensor::Device) -> Tensor<1, Int> {
    let flat: Vec<i64> =
        local.iter().enumerate().flat_map(|(b, row)| row.iter().map(move |&j| (b * n) as i64 + j as i64)).collect();
    let len = flat.len();
    Tensor::from_data(TensorData::new(flat, [len]), device)
}

/// Rows of `x: [B, N, C]` (flattened to `[B·N, C]`) at `index` → `[B·N', C]`.
pub fn gather_rows(x: Tensor<3>, index: Tensor<1, Int>) -> Tensor<2> {
    let [b, n, c] = x.dims();
    x.reshape([b * n, c]).select(0, index)
}
