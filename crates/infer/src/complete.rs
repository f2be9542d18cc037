//! A trained model applied to frames in memory: the network at its training resolution, its
//! outputs brought back to the frame's (the depth bilinearly on smooth surfaces and by the
//! nearest value across depth edges, [`data::upsample`]: no blocks, and no depth invented
//! between a foreground edge and the background behind it; the confidence bilinearly), the
//! sensor's depth kept where asked ([`CompleteOptions`]), and the point cloud from the frame's
//! intrinsics.

use std::path::{Path, PathBuf};

use burn::tensor::Device;
use data::upsample::{DEFAULT_EDGE_JUMP, resize_bilinear, resize_depth_edge_aware};
use data::{DataError, PreprocessConfig, Sample};
use geom::{BackProjected, Intrinsics, Pose};

use crate::error::InferError;
use crate::predict::Predictor;

/// How a completion is brought to the frame's resolution.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CompleteOptions {
    /// Keep the sensor's depth wherever it is valid and within this many metres of the
    /// completion (`--keep-raw M`): the sensor's detail where the network agrees it is right,
    /// the completion where they disagree (glass, metal, holes). `None`: the completion
    /// everywhere.
    pub keep_raw: Option<f32>,
    /// Keep the sensor's valid depth everywhere outside the frame's object mask
    /// (`--keep-raw-outside MASK`; [`Sample::mask`], from a segmentation of the transparent and
    /// specular objects): the completion only on the objects and in the sensor's holes.
    pub keep_raw_outside_mask: bool,
    /// The edge test of the depth upsampling ([`data::upsample::resize_depth_edge_aware`]).
    pub edge_jump: f32,
}

impl Default for CompleteOptions {
    fn default() -> Self {
        Self { keep_raw: None, keep_raw_outside_mask: false, edge_jump: DEFAULT_EDGE_JUMP }
    }
}

/// A completed frame at the frame's resolution, in memory.
#[derive(Clone, Debug)]
pub struct Completion {
    pub width: usize,
    pub height: usize,
    /// `[H, W]`, metres, 0 = none.
    pub depth: Vec<f32>,
    /// `[H, W]`, the final head's confidence, 0..1.
    pub confidence: Vec<f32>,
    /// The completed depth back-projected (camera frame, metres), with each point's pixel.
    pub cloud: BackProjected,
}

/// A trained model ready to complete frames: loaded once, then [`Completer::complete`] per
/// frame, with no file in between (what a ROS node or a Python binding wraps).
///
/// ```no_run
/// use burn::tensor::Device;
/// use geom::Intrinsics;
/// use infer::Completer;
///
/// let (completer, _dir) = Completer::from_checkpoint("runs/quickstart".as_ref(), Device::flex())?;
/// let (w, h) = (640, 480);
/// let rgb = vec![0.5f32; w * h * 3]; // [H, W, 3], 0..1
/// let depth = vec![1.0f32; w * h]; // [H, W], metres, 0 = none
/// let k = Intrinsics::new(600.0, 600.0, 320.0, 240.0)?;
/// let done = completer.complete(&rgb, &depth, w, h, k)?;
/// println!("{} points, depth at the centre {} m", done.cloud.len(), done.depth[240 * w + 320]);
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub struct Completer {
    predictor: Predictor,
    preprocess: PreprocessConfig,
    pub options: CompleteOptions,
}

impl Completer {
    pub fn new(predictor: Predictor, preprocess: PreprocessConfig) -> Self {
        Self { predictor, preprocess, options: CompleteOptions::default() }
    }

    /// The preprocessing of the model's training (its input size and depth range).
    pub fn preprocess(&self) -> &PreprocessConfig {
        &self.preprocess
    }

    /// The model of a checkpoint (or of a run folder's best checkpoint) with its training's
    /// preprocessing; also returns the checkpoint folder used.
    pub fn from_checkpoint(path: &Path, device: Device) -> Result<(Self, PathBuf), InferError> {
        let (predictor, cfg, dir) = Predictor::from_checkpoint(path, device)?;
        Ok((Self::new(predictor, cfg.data.preprocess), dir))
    }

    /// Completes one frame: `rgb` `[H, W, 3]` in 0..1, `depth` `[H, W]` in metres (0, NaN or
    /// negative = none), `intrinsics` at this resolution (checked against it:
    /// [`Intrinsics::check_frame`]). The frame's id is `frame`: PMP-Net's input cloud is drawn
    /// from the model's seed and the id, as `gaa-infer` draws it for a file named `frame.*`.
    pub fn complete(
        &self,
        rgb: &[f32],
        depth: &[f32],
        width: usize,
        height: usize,
        intrinsics: Intrinsics,
    ) -> Result<Completion, InferError> {
        self.complete_with(rgb, depth, None, width, height, intrinsics, &self.options)
    }

    /// [`Completer::complete`] with `options` instead of [`Completer::options`], and the
    /// frame's object mask (`[H, W]`, for [`CompleteOptions::keep_raw_outside_mask`]; none:
    /// no object pixel).
    #[allow(clippy::too_many_arguments)]
    pub fn complete_with(
        &self,
        rgb: &[f32],
        depth: &[f32],
        mask: Option<&[bool]>,
        width: usize,
        height: usize,
        intrinsics: Intrinsics,
        options: &CompleteOptions,
    ) -> Result<Completion, InferError> {
        // Intrinsics of another resolution would give a cloud at the wrong scale.
        intrinsics.check_frame(width, height).map_err(|e| DataError::config("intrinsics", e))?;
        let n = width * height;
        let frame = Sample {
            id: "frame".into(),
            width,
            height,
            rgb: rgb.to_vec(),
            raw_depth: depth.to_vec(),
            gt_depth: vec![0.0; n],
            mask: mask.map_or_else(|| vec![false; n], <[bool]>::to_vec),
            intrinsics,
            pose: Pose::identity(),
        }
        .validated()?;
        self.complete_sample_with(&frame, options)
    }

    /// As [`Completer::complete`], on a frame read by [`crate::frames::read_frame`].
    pub fn complete_sample(&self, frame: &Sample) -> Result<Completion, InferError> {
        self.complete_sample_with(frame, &self.options)
    }

    /// [`Completer::complete_sample`] with `options` instead of [`Completer::options`].
    pub fn complete_sample_with(&self, frame: &Sample, options: &CompleteOptions) -> Result<Completion, InferError> {
        let (w, h) = (frame.width, frame.height);
        let input = self.preprocess.apply(frame.clone())?;
        let pred = self.predictor.predict(std::slice::from_ref(&input))?.remove(0);
        let size = (input.width, input.height);
        let mut depth = resize_depth_edge_aware(&pred.depth, size, (w, h), options.edge_jump);
        let confidence = resize_bilinear(&pred.confidence, size, (w, h));
        if let Some(tol) = options.keep_raw {
            for (z, &raw) in depth.iter_mut().zip(&frame.raw_depth) {
                if raw > 0.0 && (*z - raw).abs() <= tol {
                    *z = raw;
                }
            }
        }
        if options.keep_raw_outside_mask {
            for ((z, &raw), &object) in depth.iter_mut().zip(&frame.raw_depth).zip(&frame.mask) {
                if raw > 0.0 && !object {
                    *z = raw;
                }
            }
        }
        let cloud = geom::back_project_depth(&depth, w, h, &frame.intrinsics, None)?;
        Ok(Completion { width: w, height: h, depth, confidence, cloud })
    }
}
