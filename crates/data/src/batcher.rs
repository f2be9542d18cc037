//! The Burn [`Batcher`] (docs/datasets.md, "The batch"): one tensor per field, each built from a single buffer,
//! plus the point-branch inputs: N back-projected valid raw-depth points per image and N
//! ground-truth points. Runs on the loader's worker threads.

use burn::data::dataloader::batcher::Batcher;
use burn::tensor::{Device, Tensor, TensorData};
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use rand::seq::index::sample as sample_indices;

use crate::sample::Sample;
use crate::seed::mix;

/// N points sampled from one depth map.
#[derive(Clone, Debug, PartialEq)]
pub struct SampledCloud {
    /// `N` points (camera frame, metres); all zero when the map had no valid pixel.
    pub points: Vec<[f32; 3]>,
    /// Pixel index `v·W + u` of each point (0 when there is none).
    pub pixels: Vec<u32>,
    /// Whether the map had at least one valid pixel.
    pub valid: bool,
}

/// Samples `n` of the valid pixels of `depth` uniformly without replacement; when fewer are
/// valid, every valid pixel is taken and the rest are repeats drawn in a shuffled cycle; when
/// none is valid, `n` zero points with `valid = false`.
pub fn sample_cloud(depth: &[f32], s: &Sample, n: usize, rng: &mut StdRng) -> SampledCloud {
    let all = geom::back_project_depth(depth, s.width, s.height, &s.intrinsics, None).unwrap_or_default();
    let m = all.len();
    if m == 0 {
        return SampledCloud { points: vec![[0.0; 3]; n], pixels: vec![0; n], valid: false };
    }
    let chosen: Vec<usize> = if m >= n {
        sample_indices(rng, m, n).into_vec()
    } else {
        let mut order: Vec<usize> = (0..m).collect();
        order.shuffle(rng);
        (0..n).map(|i| order[i % m]).collect()
    };
    SampledCloud {
        points: chosen.iter().map(|&i| all.points[i]).collect(),
        pixels: chosen.iter().map(|&i| all.pixels[i]).collect(),
        valid: true,
    }
}

/// A batch of `B` samples at `H × W`, `N` points per cloud.
#[derive(Clone, Debug)]
pub struct DepthBatch {
    /// `[B, 3, H, W]`, RGB in 0..1.
    pub rgb: Tensor<4>,
    /// `[B, 1, H, W]`, metres, 0 = missing.
    pub raw_depth: Tensor<4>,
    /// `[B, 1, H, W]`, metres, 0 = invalid.
    pub gt_depth: Tensor<4>,
    /// `[B, 1, H, W]`, 1 on transparent/specular object pixels.
    pub mask: Tensor<4>,
    /// `[B, N, 3]` raw-depth points (camera frame).
    pub points: Tensor<3>,
    /// `points` and `gt_points` as drawn, on the host (row-major): the zero-move floor of the
    /// point loss reads them without a device round trip.
    pub points_host: Vec<f32>,
    pub gt_points_host: Vec<f32>,
    /// Per image, whether the raw depth had a valid pixel (else its points are zeros). On the
    /// host: nothing on the device reads it.
    pub points_valid: Vec<bool>,
    /// `[B, N, 3]` ground-truth points for the point loss.
    pub gt_points: Tensor<3>,
    /// Per image, whether the GT had a valid pixel: the point loss skips the others. On the
    /// host, where the loss's neighbour search needs it.
    pub gt_points_valid: Vec<bool>,
    pub ids: Vec<String>,
    /// The intrinsics at `H × W`, for the host-side geometry (back-projection, the neighbour
    /// search); no tensor of them is uploaded, as no device code reads one.
    pub cameras: Vec<geom::Intrinsics>,
}

/// Stacks samples of one size into a [`DepthBatch`].
#[derive(Clone, Debug)]
pub struct DepthBatcher {
    /// Points per cloud (default 2,048).
    pub num_points: usize,
    /// Seed of the point sampling.
    pub seed: u64,
    /// `Some(epoch)` in training: each sample's points are drawn afresh every epoch, from
    /// (seed, epoch, sample id), as PMP-Net re-samples every iteration. `None` (evaluation): the
    /// draw depends only on (seed, sample id), so every evaluation sees the same points. Either
    /// way a draw never depends on the worker or the batch a sample lands in, so `--resume`
    /// repeats it exactly.
    pub epoch: Option<u64>,
    /// `points` sampled from the ground-truth depth instead of the raw depth (the ablation's
    /// oracle row), as a draw of its own, independent of `gt_points`'.
    pub ground_truth_input: bool,
}

impl Default for DepthBatcher {
    fn default() -> Self {
        Self { num_points: 2048, seed: 0, epoch: None, ground_truth_input: false }
    }
}

fn id_hash(id: &str) -> u64 {
    crate::seed::hash_str(id)
}

impl DepthBatcher {
    /// The evaluation batcher: points fixed by (seed, id).
    pub fn fixed(num_points: usize, seed: u64) -> Self {
        Self { num_points, seed, epoch: None, ground_truth_input: false }
    }

    /// The same batcher feeding the point branch a ground-truth cloud when `on`.
    pub fn with_ground_truth_input(self, on: bool) -> Self {
        Self { ground_truth_input: on, ..self }
    }

    /// The same batcher drawing the points of training epoch `epoch` (0-based).
    pub fn for_epoch(&self, epoch: usize) -> Self {
        Self { epoch: Some(epoch as u64), ..self.clone() }
    }

    /// The seed of one sample's draw.
    fn draw_seed(&self, id: &str) -> u64 {
        match self.epoch {
            None => mix(&[self.seed, id_hash(id)]),
            Some(e) => mix(&[self.seed, 0x0E90C, e, id_hash(id)]),
        }
    }

    /// The batch on `device`. Every sample must have the first one's size (the dataset's
    /// preprocessing guarantees it); a mismatch panics with both ids, as it is a programming error.
    pub fn build(&self, items: &[Sample], device: &Device) -> DepthBatch {
        let b = items.len();
        assert!(b > 0, "a batch needs at least one sample");
        let (w, h, n) = (items[0].width, items[0].height, self.num_points);
        let hw = w * h;
        let mut rgb = vec![0f32; b * 3 * hw];
        let mut raw = Vec::with_capacity(b * hw);
        let mut gt = Vec::with_capacity(b * hw);
        let mut mask = Vec::with_capacity(b * hw);
        let mut pts: Vec<f32> = Vec::with_capacity(b * n * 3);
        let mut valid = Vec::with_capacity(b);
        let mut gt_pts: Vec<f32> = Vec::with_capacity(b * n * 3);
        let mut gt_valid = Vec::with_capacity(b);
        for (i, s) in items.iter().enumerate() {
            assert!(
                (s.width, s.height) == (w, h),
                "sample `{}` is {}×{} but `{}` is {w}×{h}: preprocess to one size before batching",
                s.id,
                s.width,
                s.height,
                items[0].id
            );
            // HWC → CHW.
            for (p, px) in s.rgb.chunks_exact(3).enumerate() {
                for c in 0..3 {
                    rgb[(i * 3 + c) * hw + p] = px[c];
                }
            }
            raw.extend_from_slice(&s.raw_depth);
            gt.extend_from_slice(&s.gt_depth);
            mask.extend(s.mask.iter().map(|&m| m as u8 as f32));
            let mut rng = StdRng::seed_from_u64(self.draw_seed(&s.id));
            let input = if self.ground_truth_input { &s.gt_depth } else { &s.raw_depth };
            let cloud = sample_cloud(input, s, n, &mut rng);
            pts.extend(cloud.points.iter().flatten());
            valid.push(cloud.valid);
            let gt_cloud = sample_cloud(&s.gt_depth, s, n, &mut rng);
            gt_pts.extend(gt_cloud.points.iter().flatten());
            gt_valid.push(gt_cloud.valid);
        }
        let t4 = |v: Vec<f32>, c: usize| Tensor::<4>::from_data(TensorData::new(v, [b, c, h, w]), device);
        DepthBatch {
            rgb: t4(rgb, 3),
            raw_depth: t4(raw, 1),
            gt_depth: t4(gt, 1),
            mask: t4(mask, 1),
            points: Tensor::from_data(TensorData::new(pts.clone(), [b, n, 3]), device),
            points_host: pts,
            points_valid: valid,
            gt_points: Tensor::from_data(TensorData::new(gt_pts.clone(), [b, n, 3]), device),
            gt_points_host: gt_pts,
            gt_points_valid: gt_valid,
            ids: items.iter().map(|s| s.id.clone()).collect(),
            cameras: items.iter().map(|s| s.intrinsics).collect(),
        }
    }
}

impl Batcher<Sample, DepthBatch> for DepthBatcher {
    fn batch(&self, items: Vec<Sample>, device: &Device) -> DepthBatch {
        self.build(&items, device)
    }
}

#[cfg(test)]
mod tests {
    use geom::{Intrinsics, Pose};

    use super::*;

    fn sample(id: &str, raw: Vec<f32>) -> Sample {
        let n = raw.len();
        Sample {
            id: id.into(),
            width: n / 2,
            height: 2,
            rgb: (0..n * 3).map(|i| i as f32 / (n * 3) as f32).collect(),
            gt_depth: vec![1.0; n],
            raw_depth: raw,
            mask: (0..n).map(|i| i == 0).collect(),
            intrinsics: Intrinsics::new(10.0, 10.0, 1.0, 0.5).unwrap(),
            pose: Pose::identity(),
        }
    }

    #[test]
    fn fields_are_stacked_channel_first_with_points() {
        let device = Device::flex();
        let a = sample("a", vec![0.5, 0.0, 0.7, 0.0, 0.0, 0.9]);
        let z = sample("z", vec![0.0; 6]);
        let batcher = DepthBatcher::fixed(5, 3);
        let batch = batcher.build(&[a.clone(), z], &device);
        assert_eq!(batch.rgb.dims(), [2, 3, 2, 3]);
        let rgb = batch.rgb.clone().into_data().try_to_vec_as::<f32>().unwrap();
        assert_eq!(rgb[1], a.rgb[3], "channel 0 of pixel 1");
        assert_eq!(rgb[6], a.rgb[1], "channel 1 of pixel 0");
        assert_eq!(batch.points.dims(), [2, 5, 3]);
        assert_eq!(batch.points_valid, vec![true, false]);
        let pts = batch.points.into_data().try_to_vec_as::<f32>().unwrap();
        let mut first: Vec<[u32; 3]> = pts[..15].chunks(3).map(|p| std::array::from_fn(|c| p[c].to_bits())).collect();
        first.sort();
        first.dedup();
        assert_eq!(first.len(), 3, "3 valid pixels: all taken, then repeats");
        let depths: Vec<f32> = pts[..15].chunks(3).map(|p| p[2]).collect();
        assert!([0.5, 0.7, 0.9].iter().all(|z| depths.contains(z)), "{depths:?}");
        assert!(pts[15..].iter().all(|&v| v == 0.0), "an all-zero map gives zero points");
        assert!(pts[..15].chunks(3).all(|p| p[2] > 0.0));
        assert_eq!(batch.mask.into_data().try_to_vec_as::<f32>().unwrap()[..2], [1.0, 0.0]);
        assert_eq!(batch.gt_points_valid, vec![true, true]);
    }

    #[test]
    fn sampling_is_without_replacement_and_reproducible() {
        let s = sample("b", (0..200).map(|i| 0.5 + i as f32 * 0.001).collect());
        let draw = |seed| sample_cloud(&s.raw_depth, &s, 50, &mut StdRng::seed_from_u64(seed));
        let c = draw(1);
        let mut px = c.pixels.clone();
        px.sort();
        px.dedup();
        assert_eq!(px.len(), 50);
        assert_eq!(c, draw(1));
        assert_ne!(c.pixels, draw(2).pixels);
        let device = Device::flex();
        let b = DepthBatcher::fixed(50, 9);
        let p1 = b.build(std::slice::from_ref(&s), &device).points.into_data();
        let p2 = b.build(&[s], &device).points.into_data();
        assert_eq!(p1, p2, "same seed and id, same points, whatever the worker");
    }

    #[test]
    fn training_draws_are_fresh_every_epoch_and_repeat_for_the_same_epoch() {
        let s = sample("c", (0..400).map(|i| 0.5 + i as f32 * 0.001).collect());
        let device = Device::flex();
        let pixels = |b: &DepthBatcher| b.build(std::slice::from_ref(&s), &device).points.into_data();
        let fixed = DepthBatcher::fixed(64, 5);
        let (e0, e1) = (fixed.for_epoch(0), fixed.for_epoch(1));
        assert_ne!(pixels(&e0), pixels(&e1), "a new draw each epoch");
        assert_eq!(pixels(&e1), pixels(&fixed.for_epoch(1)), "equal (seed, epoch, id): equal draw");
        assert_ne!(pixels(&e1), pixels(&DepthBatcher::fixed(64, 6).for_epoch(1)), "the seed matters");
        assert_ne!(pixels(&fixed), pixels(&e0), "evaluation draws are their own");
        assert_eq!(pixels(&fixed), pixels(&DepthBatcher::fixed(64, 5)), "evaluation is fixed");
        let other = sample("d", s.raw_depth.clone());
        let both = e1.build(&[s.clone(), other], &device).points.into_data().try_to_vec_as::<f32>().unwrap();
        assert_ne!(both[..64 * 3], both[64 * 3..], "the sample id matters");
    }

    /// The oracle's batches: the input cloud lies on the ground truth (here 1 m everywhere,
    /// where the raw depth is 0.5–0.7 m), drawn apart from the point loss's cloud.
    #[test]
    fn a_ground_truth_input_cloud_is_sampled_from_the_ground_truth() {
        let device = Device::flex();
        let mut s = sample("e", (0..400).map(|i| 0.5 + i as f32 * 0.0005).collect());
        s.gt_depth = (0..400).map(|i| 1.0 + i as f32 * 0.001).collect();
        let raw = DepthBatcher::fixed(64, 5).build(std::slice::from_ref(&s), &device);
        let oracle = DepthBatcher::fixed(64, 5).with_ground_truth_input(true).build(std::slice::from_ref(&s), &device);
        let z =
            |t: Tensor<3>| t.into_data().try_to_vec_as::<f32>().unwrap().chunks(3).map(|p| p[2]).collect::<Vec<_>>();
        assert!(z(raw.points).iter().all(|&d| d < 0.71));
        let input = z(oracle.points);
        assert!(input.iter().all(|&d| d >= 1.0), "{input:?}");
        assert_ne!(input, z(oracle.gt_points), "an independent draw of the ground truth");
    }
}
