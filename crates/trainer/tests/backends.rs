//! Forward + backward on every compiled backend, checked against values computed here by plain
//! loops, and across backends: flex and ndarray always, wgpu on a software adapter (Mesa
//! lavapipe) when the crate is built with `--features wgpu`.
//!
//! The graph: `y = conv2d(x, w)` (3×3, padding 1), `z = flatten(y) @ m`, `g = gather(z, idx)`,
//! `loss = Σ g ⊙ c`. Its gradients are computed by hand below from the definitions.

use burn::tensor::module::conv2d;
use burn::tensor::ops::ConvOptions;
use burn::tensor::{Device, Int, Tensor, TensorData};
use trainer::DeviceSpec;

const H: usize = 4;
const W: usize = 5;
const CO: usize = 2;
const J: usize = 3;

fn x_values() -> Vec<f32> {
    (0..H * W).map(|i| (i as f32 * 0.37).sin()).collect()
}
fn w_values() -> Vec<f32> {
    (0..CO * 9).map(|i| (i as f32 * 0.61).cos() * 0.5).collect()
}
fn m_values() -> Vec<f32> {
    (0..H * W * J).map(|i| ((i * 7 % 11) as f32 - 5.0) * 0.1).collect()
}
/// Gather indices along dim 1 of z `[CO, J]`, with a repeat (its gradient must accumulate).
const IDX: [[i64; 2]; CO] = [[2, 0], [1, 1]];
const COEF: [[f32; 2]; CO] = [[1.0, 10.0], [100.0, 1000.0]];

/// Forward and gradients computed here, from the definitions.
struct Reference {
    loss: f32,
    dx: Vec<f32>,
    dw: Vec<f32>,
    dm: Vec<f32>,
}

fn reference() -> Reference {
    let (x, w, m) = (x_values(), w_values(), m_values());
    let xat = |r: isize, c: isize| {
        if r < 0 || c < 0 || r >= H as isize || c >= W as isize { 0.0 } else { x[r as usize * W + c as usize] }
    };
    // y[o, r, c] = Σ_kh,kw w[o, kh, kw] · x[r + kh − 1, c + kw − 1]
    let mut y = [0.0f32; CO * H * W];
    for o in 0..CO {
        for r in 0..H {
            for c in 0..W {
                y[o * H * W + r * W + c] = (0..9)
                    .map(|t| w[o * 9 + t] * xat(r as isize + (t / 3) as isize - 1, c as isize + (t % 3) as isize - 1))
                    .sum();
            }
        }
    }
    // z[o, j] = Σ_p y[o, p] · m[p, j]
    let z: Vec<f32> =
        (0..CO * J).map(|oj| (0..H * W).map(|p| y[oj / J * H * W + p] * m[p * J + oj % J]).sum()).collect();
    // loss = Σ_o Σ_s c[o, s] · z[o, idx[o, s]]; dz accumulates repeated indices.
    let mut loss = 0.0;
    let mut dz = [0.0f32; CO * J];
    for o in 0..CO {
        for s in 0..2 {
            loss += COEF[o][s] * z[o * J + IDX[o][s] as usize];
            dz[o * J + IDX[o][s] as usize] += COEF[o][s];
        }
    }
    let dy: Vec<f32> =
        (0..CO * H * W).map(|op| (0..J).map(|j| dz[op / (H * W) * J + j] * m[op % (H * W) * J + j]).sum()).collect();
    let dm: Vec<f32> =
        (0..H * W * J).map(|pj| (0..CO).map(|o| y[o * H * W + pj / J] * dz[o * J + pj % J]).sum()).collect();
    let mut dx = vec![0.0f32; H * W];
    let mut dw = vec![0.0f32; CO * 9];
    for o in 0..CO {
        for r in 0..H {
            for c in 0..W {
                let g = dy[o * H * W + r * W + c];
                for t in 0..9 {
                    let (rr, cc) = (r as isize + (t / 3) as isize - 1, c as isize + (t % 3) as isize - 1);
                    dw[o * 9 + t] += g * xat(rr, cc);
                    if rr >= 0 && cc >= 0 && rr < H as isize && cc < W as isize {
                        dx[rr as usize * W + cc as usize] += g * w[o * 9 + t];
                    }
                }
            }
        }
    }
    Reference { loss, dx, dw, dm }
}

/// The same graph with Burn on `device` (autodiff enabled here).
fn run(device: &Device) -> Reference {
    let device = device.clone().autodiff();
    let x = Tensor::<4>::from_data(TensorData::new(x_values(), [1, 1, H, W]), &device).require_grad();
    let w = Tensor::<4>::from_data(TensorData::new(w_values(), [CO, 1, 3, 3]), &device).require_grad();
    let m = Tensor::<2>::from_data(TensorData::new(m_values(), [H * W, J]), &device).require_grad();
    let idx = Tensor::<2, Int>::from_data(TensorData::new(IDX.concat(), [CO, 2]), &device);
    let coef = Tensor::<2>::from_data(TensorData::new(COEF.concat(), [CO, 2]), &device);

    let y = conv2d(x.clone(), w.clone(), None, ConvOptions::new([1, 1], [1, 1], [1, 1], 1)); // [1, CO, H, W]
    let z = y.reshape([CO, H * W]).matmul(m.clone()); // [CO, J]
    let g = z.gather(1, idx); // [CO, 2]
    let loss = (g * coef).sum(); // [1]
    let grads = loss.backward();
    let host = |t: Tensor<4>| t.into_data().try_to_vec::<f32>().unwrap();
    Reference {
        loss: loss.into_data().try_to_vec::<f32>().unwrap()[0],
        dx: host(x.grad(&grads).expect("x has a gradient")),
        dw: host(w.grad(&grads).expect("w has a gradient")),
        dm: m.grad(&grads).expect("m has a gradient").into_data().try_to_vec::<f32>().unwrap(),
    }
}

fn assert_close(what: &str, got: &[f32], want: &[f32]) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        let tol = 1e-4 * (1.0 + w.abs());
        assert!((g - w).abs() <= tol, "{what}[{i}]: {g} vs {w}");
    }
}

fn check(name: &str, got: &Reference, want: &Reference) {
    assert_close(&format!("{name} loss"), &[got.loss], &[want.loss]);
    assert_close(&format!("{name} dL/dx"), &got.dx, &want.dx);
    assert_close(&format!("{name} dL/dw"), &got.dw, &want.dw);
    assert_close(&format!("{name} dL/dm"), &got.dm, &want.dm);
}

#[test]
fn gather_gradient_accumulates_repeated_indices() {
    // A hand-checkable case: v = [1, 2, 3], gather [2, 0, 2], weights [1, 10, 100]
    // → loss = 3·1 + 1·10 + 3·100 = 313, dL/dv = [10, 0, 101].
    let device = Device::flex().autodiff();
    let v = Tensor::<2>::from_data(TensorData::new(vec![1.0f32, 2.0, 3.0], [1, 3]), &device).require_grad();
    let idx = Tensor::<2, Int>::from_data(TensorData::new(vec![2i64, 0, 2], [1, 3]), &device);
    let c = Tensor::<2>::from_data(TensorData::new(vec![1.0f32, 10.0, 100.0], [1, 3]), &device);
    let loss = (v.clone().gather(1, idx) * c).sum();
    let grads = loss.backward();
    assert_eq!(loss.into_data().try_to_vec::<f32>().unwrap(), vec![313.0]);
    assert_eq!(v.grad(&grads).unwrap().into_data().try_to_vec::<f32>().unwrap(), vec![10.0, 0.0, 101.0]);
}

#[test]
fn flex_matches_hand_computed_gradients() {
    check("flex", &run(&DeviceSpec::Flex.device().unwrap()), &reference());
}

#[test]
fn ndarray_matches_hand_computed_gradients() {
    check("ndarray", &run(&DeviceSpec::NdArray.device().unwrap()), &reference());
}

#[test]
fn cpu_backends_agree() {
    let flex = run(&Device::flex());
    let nd = run(&DeviceSpec::NdArray.device().unwrap());
    check("ndarray vs flex", &nd, &flex);
}

/// The GPU code path on a software Vulkan adapter. `scripts/test.sh` runs it with lavapipe
/// selected (`VK_DRIVER_FILES`); without an adapter wgpu cannot start and the test fails, so the
/// GPU path never silently goes untested where it is built.
#[cfg(feature = "wgpu")]
#[test]
fn wgpu_on_software_adapter_matches_flex_and_ndarray() {
    let wgpu = run(&DeviceSpec::WgpuCpu.device().unwrap());
    check("wgpu-cpu", &wgpu, &reference());
    check("wgpu-cpu vs flex", &wgpu, &run(&Device::flex()));
    check("wgpu-cpu vs ndarray", &wgpu, &run(&DeviceSpec::NdArray.device().unwrap()));
}
