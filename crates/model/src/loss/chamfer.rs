//! The squared-L2 Chamfer distance of PMP-Net's training loss (docs/design.md, "Loss"):
//! `CD(P, Q) = mean_i min_j ‖p_i − q_j‖² + mean_j min_i ‖p_i − q_j‖²`, batch-mean.
//!
//! The nearest indices come from `geom` (k-d tree, CPU, no gradient); the distances are
//! recomputed with Burn ops from the gathered points, so gradients reach both clouds.

use burn::tensor::{Tensor, TensorData};
use rayon::prelude::*;

use crate::{ModelError, host};

/// `p: [B, N, 3]`, `q: [B, M, 3]` → `[1]`. Errors only if a cloud holds non-finite values.
pub fn chamfer_sq(p: Tensor<3>, q: Tensor<3>) -> Result<Tensor<1>, ModelError> {
    let b = p.dims()[0];
    chamfer_sq_masked(p, q, &vec![true; b])
}

/// As [`chamfer_sq`], averaged over the samples with `valid[b]` only (0 when none is).
pub fn chamfer_sq_masked(p: Tensor<3>, q: Tensor<3>, valid: &[bool]) -> Result<Tensor<1>, ModelError> {
    let qv = host::read_f32(&q);
    chamfer_sq_against(p, q, &qv, valid)
}

/// As [`chamfer_sq_masked`], with `q` already read back (`q_host`, row-major `[B, M, 3]`): the
/// point loss compares every PMP-Net step with the same GT cloud and reads it once.
pub fn chamfer_sq_against(p: Tensor<3>, q: Tensor<3>, q_host: &[f32], valid: &[bool]) -> Result<Tensor<1>, ModelError> {
    let [b, n, _] = p.dims();
    let m = q.dims()[1];
    let device = p.device();
    let (pv, qv) = (host::read_f32(&p), q_host);
    // The images' searches side by side (each is one k-d tree per direction), joined in order.
    let found: Vec<geom::Correspondences> = (0..b)
        .into_par_iter()
        .map(|i| {
            geom::correspondences(
                &host::points(&pv[i * n * 3..(i + 1) * n * 3]),
                &host::points(&qv[i * m * 3..(i + 1) * m * 3]),
            )
            .map_err(|e| ModelError::NonFinite { at: "the Chamfer loss's clouds", detail: e.to_string() })
        })
        .collect::<Result<_, _>>()?;
    let (mut p_to_q, mut q_to_p) = (Vec::with_capacity(b * n), Vec::with_capacity(b * m));
    for (i, c) in found.iter().enumerate() {
        p_to_q.extend(host::offset(i, m, &c.a_to_b));
        q_to_p.extend(host::offset(i, n, &c.b_to_a));
    }
    let pf = p.reshape([b * n, 3]);
    let qf = q.reshape([b * m, 3]);
    let idx = |v: Vec<i64>| host::index_tensor(v, &device);
    let d_pq = (pf.clone() - qf.clone().select(0, idx(p_to_q))).powi_scalar(2).sum_dim(1).reshape([b, n]).mean_dim(1); // [B, 1]
    let d_qp = (qf - pf.select(0, idx(q_to_p))).powi_scalar(2).sum_dim(1).reshape([b, m]).mean_dim(1);
    let weights: Vec<f32> = valid.iter().map(|&v| v as u8 as f32).collect();
    let count = weights.iter().sum::<f32>().max(1.0);
    let w = Tensor::<2>::from_data(TensorData::new(weights, [b, 1]), &device);
    Ok(((d_pq + d_qp) * w).sum() / count)
}

/// [`chamfer_sq_masked`] on the host, for clouds already there (row-major `[B, N, 3]` and
/// `[B, M, 3]`), without gradients: the point loss's zero-move floor. `f64` sums.
pub fn chamfer_sq_host(p: &[f32], q: &[f32], b: usize, valid: &[bool]) -> Result<f64, ModelError> {
    let (n, m) = (p.len() / (3 * b.max(1)), q.len() / (3 * b.max(1)));
    let mean = |from: &[[f32; 3]], to: &[[f32; 3]], idx: &[u32]| {
        from.iter().zip(idx).map(|(a, &j)| geom::sq_dist(a, &to[j as usize]) as f64).sum::<f64>() / from.len() as f64
    };
    // Per image side by side, added in order.
    let per_image: Vec<f64> = (0..b)
        .into_par_iter()
        .filter(|&i| valid[i])
        .map(|i| {
            let (pi, qi) = (host::points(&p[i * n * 3..(i + 1) * n * 3]), host::points(&q[i * m * 3..(i + 1) * m * 3]));
            let c = geom::correspondences(&pi, &qi)
                .map_err(|e| ModelError::NonFinite { at: "the Chamfer loss's clouds", detail: e.to_string() })?;
            Ok(mean(&pi, &qi, &c.a_to_b) + mean(&qi, &pi, &c.b_to_a))
        })
        .collect::<Result<_, ModelError>>()?;
    Ok(per_image.iter().sum::<f64>() / per_image.len().max(1) as f64)
}

#[cfg(test)]
mod tests {
    use burn::tensor::Device;

    use super::*;

    fn cloud(device: &Device, shift: f32) -> Tensor<3> {
        let v: Vec<f32> =
            (0..2 * 40 * 3).map(|i| ((i * 7919 % 97) as f32 / 97.0) + if i % 3 == 0 { shift } else { 0.0 }).collect();
        Tensor::from_data(TensorData::new(v, [2, 40, 3]), device)
    }

    #[test]
    fn zero_against_itself_and_gradient_moves_a_perturbed_cloud_back() {
        let device = Device::flex().autodiff();
        let target = cloud(&device, 0.0);
        let d = chamfer_sq(target.clone(), target.clone()).unwrap().into_data().try_to_vec::<f32>().unwrap()[0];
        assert_eq!(d, 0.0);
        let mut p = cloud(&device, 0.003).require_grad();
        let start = chamfer_sq(p.clone(), target.clone()).unwrap().into_data().try_to_vec::<f32>().unwrap()[0];
        assert!(start > 0.0);
        for _ in 0..20 {
            let loss = chamfer_sq(p.clone(), target.clone()).unwrap();
            let g = p.grad(&loss.backward()).unwrap();
            // A plain gradient step, outside the graph.
            p = Tensor::from_inner(p.detach().inner() - g.inner() * 10.0).require_grad();
        }
        let end = chamfer_sq(p, target).unwrap().into_data().try_to_vec::<f32>().unwrap()[0];
        assert!(end < start * 0.1, "{start} → {end}");
    }

    #[test]
    fn the_host_chamfer_equals_the_tensor_one() {
        let device = Device::flex();
        let (p, q) = (cloud(&device, 0.01), cloud(&device, -0.02));
        let valid = [true, false];
        let want = chamfer_sq_masked(p.clone(), q.clone(), &valid).unwrap().into_data().try_to_vec::<f32>().unwrap()[0];
        let (pv, qv) = (host::read_f32(&p), host::read_f32(&q));
        let got = chamfer_sq_host(&pv, &qv, 2, &valid).unwrap();
        assert!((got - want as f64).abs() <= 1e-6 * want as f64, "{got} vs {want}");
    }
}
