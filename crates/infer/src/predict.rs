//! A trained model applied to samples: completed depth and confidence, in batches, without
//! autodiff and with PMP-Net's noise off. Used by [`crate::Completer`], training's validation,
//! `gaa-eval --checkpoint` and `gaa-infer`.

use std::path::{Path, PathBuf};

use burn::tensor::{Device, Tensor};
use data::{DepthBatcher, Sample};
use model::{GaaTso, InputCloud};

use crate::checkpoint;
use crate::config::RunConfig;
use crate::error::InferError;

/// One sample's outputs at the sample's size, row-major.
#[derive(Clone, Debug)]
pub struct Prediction {
    /// Metres.
    pub depth: Vec<f32>,
    /// 0..1.
    pub confidence: Vec<f32>,
}

pub struct Predictor {
    model: GaaTso,
    device: Device,
    batcher: DepthBatcher,
    /// Draw PMP-Net's training noise at evaluation too, as PMP-Net's reference does
    /// ([`Predictor::with_pmp_noise`]); off by default.
    pmp_noise: bool,
}

fn host(t: Tensor<4>) -> Result<Vec<f32>, InferError> {
    t.try_to_vec_as::<f32>().map_err(|e| InferError::Readback { what: "the prediction", message: e.to_string() })
}

impl Predictor {
    /// `model` on `device` (a device without autodiff; [`Module::valid`] of a training model
    /// gives one). `seed` fixes the point sampling.
    /// The point branch is fed the cloud the model was trained on (`model.input_cloud`).
    pub fn new(model: GaaTso, device: Device, num_points: usize, seed: u64) -> Self {
        let oracle = model.input_cloud == InputCloud::GroundTruth;
        let batcher = DepthBatcher::fixed(num_points, seed).with_ground_truth_input(oracle);
        Self { model, device, batcher, pmp_noise: false }
    }

    /// With `on`, PMP-Net draws its reference noise (initial states, head noise) at
    /// evaluation as in training, from a generator seeded by (seed, first sample id) before each
    /// batch, so the predictions are still reproducible. A model whose `point.noise` is off, or
    /// without a point branch, is unaffected. This measures the train/test gap that the noise
    /// being off at evaluation opens (docs/results/ablation_v2.md).
    pub fn with_pmp_noise(self, on: bool) -> Self {
        Self { pmp_noise: on, ..self }
    }

    /// The model of a checkpoint (a checkpoint folder or a run folder, see
    /// [`checkpoint::resolve`], or a `.safetensors` file written by `gaa-export`, see
    /// [`crate::exported`]), with the config it was trained with.
    pub fn from_checkpoint(path: &Path, device: Device) -> Result<(Self, RunConfig, PathBuf), InferError> {
        if crate::exported::is_exported(path) {
            let (cfg, model) = crate::exported::load_exported(path, &device)?;
            let p = Self::new(model, device, cfg.train.num_points, cfg.train.seed);
            return Ok((p, cfg, path.to_path_buf()));
        }
        let dir = checkpoint::resolve(path)?;
        let cfg = checkpoint::load_config(&dir)?;
        let model = checkpoint::load_model(&dir, cfg.model.init(&device))?;
        let p = Self::new(model, device, cfg.train.num_points, cfg.train.seed);
        Ok((p, cfg, dir))
    }

    /// The model it runs.
    pub fn model(&self) -> &GaaTso {
        &self.model
    }

    /// Samples of one size (the dataset's preprocessing guarantees it).
    pub fn predict(&self, samples: &[Sample]) -> Result<Vec<Prediction>, InferError> {
        if samples.is_empty() {
            return Ok(Vec::new());
        }
        let b = samples.len();
        let batch = self.batcher.build(samples, &self.device);
        if self.pmp_noise {
            let id = data::seed::hash_str(&samples[0].id);
            self.device.seed(data::seed::mix(&[self.batcher.seed, 0x0015E, id]));
        }
        let out = self.model.forward(batch.rgb, batch.raw_depth, batch.points, &batch.cameras, self.pmp_noise);
        let [_, _, h, w] = out.image.depth().dims();
        let depth = host(out.image.depth())?;
        let conf = host(out.image.confidence())?;
        Ok((0..b)
            .map(|i| Prediction {
                depth: depth[i * h * w..(i + 1) * h * w].to_vec(),
                confidence: conf[i * h * w..(i + 1) * h * w].to_vec(),
            })
            .collect())
    }
}
