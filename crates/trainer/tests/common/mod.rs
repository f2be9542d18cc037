//! Helpers shared by the trainer's integration tests.

pub mod cli;

use std::sync::Arc;

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::Tensor;
use data::synthetic::{SceneConfig, SyntheticScenes};
use data::{DepthDataset, PreprocessConfig, Sample, SampleSource};

/// Parameter values, flattened in visiting order (only the trained ones if asked).
struct Collect(Vec<f32>, bool);

impl ModuleVisitor for Collect {
    fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
        let t = p.val();
        if !self.1 || t.is_require_grad() {
            self.0.extend(t.try_to_vec_as::<f32>().unwrap());
        }
    }
}

/// All parameter values of a model (the records hold random parameter ids, so two runs' files
/// differ in bytes even when their weights are equal).
#[allow(dead_code)] // used by some of the test files only
pub fn params(m: &model::GaaTso) -> Vec<f32> {
    let mut c = Collect(Vec::new(), false);
    m.visit(&mut c);
    c.0
}

/// The trained parameters of a model on an autodiff device (without the batch-norm running
/// statistics, which are buffers, not gradient targets).
#[allow(dead_code)]
pub fn trained_params(m: &model::GaaTso) -> Vec<f32> {
    let mut c = Collect(Vec::new(), true);
    m.visit(&mut c);
    c.0
}

/// The object-pixel RMSE of the first split in a `metrics.json` written by `gaa-eval`.
#[allow(dead_code)] // used by some of the test files only
pub fn object_rmse(metrics_json: &std::path::Path) -> f64 {
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(metrics_json).unwrap()).unwrap();
    v["splits"][0]["masked"]["rmse"].as_f64().unwrap()
}

/// `n` preprocessed synthetic scenes of 64×48 (scene seed 4), as the loader hands them out.
#[allow(dead_code)]
pub fn synthetic_samples(n: usize) -> Vec<Sample> {
    let scene = SceneConfig { width: 64, height: 48, ..Default::default() };
    let source: Arc<dyn SampleSource> = Arc::new(SyntheticScenes::new(scene, n, 4));
    let ds = DepthDataset::new(source, PreprocessConfig { width: 64, height: 48, ..Default::default() }).unwrap();
    (0..n).map(|i| ds.sample(i).unwrap()).collect()
}
