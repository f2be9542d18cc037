//! Helpers shared by the model's integration tests.
#![allow(dead_code)]

mod ndarray;
pub mod recompute_check;
pub use ndarray::ndarray_device;

use burn::module::{ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::Tensor;

/// Visits every trainable parameter and records those whose gradient is missing, zero
/// everywhere or not finite (BatchNorm running statistics are not trainable and are skipped).
pub struct GradCheck<'a> {
    pub grads: &'a GradientsParams,
    pub seen: usize,
    pub bad: Vec<String>,
}

impl<'a> GradCheck<'a> {
    pub fn new(grads: &'a GradientsParams) -> Self {
        Self { grads, seen: 0, bad: Vec::new() }
    }
}

impl ModuleVisitor for GradCheck<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if !param.val().is_require_grad() {
            return;
        }
        self.seen += 1;
        match self.grads.get::<D>(param.id) {
            None => self.bad.push(format!("{:?} {:?}: no gradient", param.id, param.val().dims())),
            Some(g) => {
                let v = g.into_data().try_to_vec::<f32>().unwrap();
                if !v.iter().all(|x| x.is_finite()) || v.iter().all(|&x| x == 0.0) {
                    self.bad.push(format!("{:?} {:?}: zero or non-finite gradient", param.id, param.val().dims()));
                }
            }
        }
    }
}

/// Collects the gradient of every trainable parameter, in visiting order (0 values when a
/// parameter has none), to compare two backward passes of the same network.
pub struct GradValues<'a> {
    pub grads: &'a GradientsParams,
    pub values: Vec<Vec<f32>>,
}

impl ModuleVisitor for GradValues<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if param.val().is_require_grad() {
            let g = self.grads.get::<D>(param.id).map(|g| g.into_data().try_to_vec::<f32>().unwrap());
            self.values.push(g.unwrap_or_default());
        }
    }
}
