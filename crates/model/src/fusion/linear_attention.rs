//! Linear attention as LoFTR implements it (`linear_attention.py`, after Katharopoulos et al.,
//! "Transformers are RNNs"), used by GCMF (paper §III-E) for both self- and cross-attention.

use crate::ops::Policy;
use burn::tensor::Tensor;

/// The feature map `φ(x) = elu(x) + 1` (positive, so the normaliser never vanishes). With Burn's
/// ops it is `exp(min(x, 0)) + max(x, 0)`: the same function in four element-wise passes instead
/// of the six of `elu` (mask, exp, −1, ·α, select) and `+ 1`; in training on flex one host step
/// (`crate::activation::phi`).
pub fn phi<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    crate::activation::phi(x, Policy::Host)
}

/// GCMF's attention kernel:
/// `out_l = Σ_s (φ(q_l)·φ(k_s)) v_s / (φ(q_l)·Σ_s φ(k_s) + 1e-6)`, per head.
///
/// `q: [N, L, H, D]`, `k, v: [N, S, H, D]` → `[N, L, H, D]`. Cost O((L + S)·H·D²): usable at
/// full resolution. (LoFTR divides V by S and multiplies the result by S to avoid fp16
/// overflow; in f32 that is the identity and is left out.)
///
/// With one query per row (`L = 1`, GCMF's cross-attention: a pixel against its K aggregated
/// features) the same sum is taken in the other order, `Σ_s a_s v_s / (Σ_s a_s + 1e-6)` with
/// `a_s = φ(q)·φ(k_s)`: element-wise products and sums over `[N, S, H, D]` instead of
/// `N·H` tiny `D × S × D` matrix products (docs/design.md, "Fusion cost").
pub fn linear_attention(q: Tensor<4>, k: Tensor<4>, v: Tensor<4>) -> Tensor<4> {
    if q.dims()[1] == 1 {
        return single_query(phi(q), phi(k), v);
    }
    let q = phi(q).swap_dims(1, 2); // [N, H, L, D]
    let k = phi(k).swap_dims(1, 2); // [N, H, S, D]
    let v = v.swap_dims(1, 2); // [N, H, S, D]
    let kv = k.clone().swap_dims(2, 3).matmul(v); // [N, H, D, D]: Σ_s k_s ⊗ v_s
    let k_sum = k.sum_dim(2).swap_dims(2, 3); // [N, H, D, 1]
    let z = (q.clone().matmul(k_sum) + 1e-6).recip(); // [N, H, L, 1]
    (q.matmul(kv) * z).swap_dims(1, 2) // [N, L, H, D]
}

/// [`linear_attention`] for `L = 1` on the feature-mapped `q: [N, 1, H, D]`, `k: [N, S, H, D]`
/// and `v: [N, S, H, D]` → `[N, 1, H, D]`.
fn single_query(q: Tensor<4>, k: Tensor<4>, v: Tensor<4>) -> Tensor<4> {
    let a = (k * q).sum_dim(3); // [N, S, H, 1]: φ(q)·φ(k_s) per head
    let num = (v * a.clone()).sum_dim(1); // [N, 1, H, D]
    num / (a.sum_dim(1) + 1e-6) // [N, 1, H, 1] broadcast over D
}

#[cfg(test)]
mod tests {
    use burn::tensor::{Device, TensorData};

    use super::*;

    fn t(v: Vec<f32>, shape: [usize; 4], device: &Device) -> Tensor<4> {
        Tensor::from_data(TensorData::new(v, shape), device)
    }

    /// The formula evaluated directly, token by token, on values chosen by hand.
    #[test]
    fn equals_the_formula_on_a_tiny_input() {
        let device = Device::flex();
        // One head, D = 2, one query, two keys. φ of positive values is x + 1, of negative e^x.
        let q = t(vec![1.0, 0.0], [1, 1, 1, 2], &device); // φ = (2, 1)
        let k = t(vec![0.0, 1.0, 2.0, -1.0], [1, 2, 1, 2], &device); // φ = (1, 2), (3, e⁻¹)
        let v = t(vec![10.0, 20.0, 30.0, 40.0], [1, 2, 1, 2], &device);
        let out = linear_attention(q, k, v).into_data().try_to_vec::<f32>().unwrap();
        let e = (-1f32).exp();
        let (a1, a2) = (2.0 * 1.0 + 1.0 * 2.0, 2.0 * 3.0 + 1.0 * e); // φ(q)·φ(k_s) = 4, 6 + e⁻¹
        let want = [(a1 * 10.0 + a2 * 30.0) / (a1 + a2 + 1e-6), (a1 * 20.0 + a2 * 40.0) / (a1 + a2 + 1e-6)];
        for (o, w) in out.iter().zip(want) {
            assert!((o - w).abs() < 1e-4, "{out:?} vs {want:?}");
        }
    }

    /// The single-query order equals the matrix-product order (the general path, taken with
    /// a duplicated query row), values and gradients.
    #[test]
    fn the_single_query_order_equals_the_matrix_product_order() {
        let device = Device::flex().autodiff();
        let val = |n: usize, seed: usize| -> Vec<f32> {
            (0..n).map(|i| (((i + seed) * 7919 % 23) as f32 - 11.0) / 6.0).collect()
        };
        let (n, s, h, d) = (5, 16, 4, 8);
        let q = t(val(n * h * d, 1), [n, 1, h, d], &device).require_grad();
        let k = t(val(n * s * h * d, 2), [n, s, h, d], &device).require_grad();
        let v = t(val(n * s * h * d, 3), [n, s, h, d], &device).require_grad();
        let fast = linear_attention(q.clone(), k.clone(), v.clone()); // [N, 1, H, D]
        // L = 2 takes the matrix-product path; each row is the one query.
        let general = linear_attention(Tensor::cat(vec![q.clone(), q.clone()], 1), k.clone(), v.clone());
        let general = general.slice([0..n, 0..1, 0..h, 0..d]);
        let close = |a: Tensor<4>, b: Tensor<4>| {
            let (a, b) = (a.into_data().try_to_vec::<f32>().unwrap(), b.into_data().try_to_vec::<f32>().unwrap());
            for (x, y) in a.iter().zip(&b) {
                assert!((x - y).abs() <= 1e-5 * (1.0 + y.abs()), "{x} vs {y}");
            }
        };
        close(fast.clone(), general.clone());
        let weights = t(val(n * h * d, 4), [n, 1, h, d], &device);
        let gf = (fast * weights.clone()).sum().backward();
        let gg = (general * weights).sum().backward();
        for x in [&q, &k, &v] {
            close(x.grad(&gf).unwrap(), x.grad(&gg).unwrap());
        }
    }

    #[test]
    fn phi_is_elu_plus_one_and_so_is_its_gradient() {
        let device = Device::flex().autodiff();
        let xs: Vec<f32> = (0..41).map(|i| (i as f32 - 20.0) / 4.0).collect();
        let x = Tensor::<1>::from_data(TensorData::new(xs.clone(), [41]), &device).require_grad();
        let y = phi(x.clone());
        let g = x.grad(&y.clone().sum().backward()).unwrap().into_data().try_to_vec::<f32>().unwrap();
        let y = y.into_data().try_to_vec::<f32>().unwrap();
        for ((&x, y), g) in xs.iter().zip(y).zip(g) {
            let (want, dwant) = if x > 0.0 { (x + 1.0, 1.0) } else { (x.exp(), x.exp()) };
            assert!((y - want).abs() <= 1e-6 * want, "φ({x}) = {y}, want {want}");
            // At 0 both one-sided slopes are 1.
            assert!((g - dwant).abs() <= 1e-6, "φ'({x}) = {g}, want {dwant}");
        }
    }

    #[test]
    fn permuting_keys_and_values_together_changes_nothing() {
        let device = Device::flex();
        let q = t((0..2 * 3 * 2 * 4).map(|i| ((i * 37 % 11) as f32 - 5.0) / 4.0).collect(), [2, 3, 2, 4], &device);
        let kv: Vec<f32> = (0..2 * 5 * 2 * 4).map(|i| ((i * 53 % 13) as f32 - 6.0) / 5.0).collect();
        let k = t(kv.clone(), [2, 5, 2, 4], &device);
        let v = t(kv.iter().map(|x| x * 2.0 + 1.0).collect(), [2, 5, 2, 4], &device);
        let perm = burn::tensor::Tensor::<1, burn::tensor::Int>::from_data(
            TensorData::new(vec![3i64, 0, 4, 2, 1], [5]),
            &device,
        );
        let a = linear_attention(q.clone(), k.clone(), v.clone()).into_data().try_to_vec::<f32>().unwrap();
        let b = linear_attention(q.clone(), k.select(1, perm.clone()), v.select(1, perm))
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-5);
        }
        // Permuting the queries permutes the output rows the same way.
        let qp =
            burn::tensor::Tensor::<1, burn::tensor::Int>::from_data(TensorData::new(vec![2i64, 0, 1], [3]), &device);
        let c = linear_attention(
            q.select(1, qp.clone()),
            t(kv.clone(), [2, 5, 2, 4], &device),
            t(kv.iter().map(|x| x * 2.0 + 1.0).collect(), [2, 5, 2, 4], &device),
        );
        let c = c.into_data().try_to_vec::<f32>().unwrap();
        let row = |v: &[f32], n: usize, l: usize| v[(n * 3 + l) * 8..(n * 3 + l + 1) * 8].to_vec();
        for n in 0..2 {
            for (dst, src) in [(0, 2), (1, 0), (2, 1)] {
                assert_eq!(row(&c, n, dst), row(&a, n, src));
            }
        }
    }
}
