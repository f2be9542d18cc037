//! The Burn data loader over [`DepthDataset`] and [`DepthBatcher`]: worker threads, batch
//! shapes, reproducible augmentation, and the skip policy for unreadable samples.

use std::collections::BTreeSet;
use std::sync::Arc;

use burn::data::dataloader::DataLoaderBuilder;
use burn::data::dataset::Dataset;
use burn::tensor::Device;
use data::synthetic::{SceneConfig, SyntheticScenes};
use data::{
    AugmentConfig, DataError, DepthBatcher, DepthDataset, OnUnreadable, PreprocessConfig, Sample, SampleSource,
};

fn scenes(n: usize) -> Arc<dyn SampleSource> {
    Arc::new(SyntheticScenes::new(SceneConfig { width: 64, height: 48, ..Default::default() }, n, 5))
}

fn preprocess() -> PreprocessConfig {
    PreprocessConfig { width: 32, height: 24, ..Default::default() }
}

#[test]
fn two_workers_deliver_every_sample_once_in_batches() {
    let dataset = DepthDataset::new(scenes(7), preprocess()).unwrap();
    let loader = DataLoaderBuilder::new(DepthBatcher::fixed(128, 1))
        .batch_size(3)
        .num_workers(2)
        .set_device(Device::flex())
        .build(dataset);
    let mut ids = BTreeSet::new();
    let mut sizes = Vec::new();
    for batch in loader.iter() {
        let batch = batch.unwrap();
        let b = batch.ids.len();
        sizes.push(b);
        assert_eq!(batch.rgb.dims(), [b, 3, 24, 32]);
        assert_eq!(batch.raw_depth.dims(), [b, 1, 24, 32]);
        assert_eq!(batch.points.dims(), [b, 128, 3]);
        assert_eq!(batch.gt_points.dims(), [b, 128, 3]);
        assert_eq!(batch.cameras.len(), b);
        let k = batch.cameras[0];
        assert!(
            (k.fx - SceneConfig { width: 64, height: 48, ..Default::default() }.intrinsics().fx / 2.0).abs() < 1e-4
        );
        ids.extend(batch.ids);
    }
    assert_eq!(ids.len(), 7, "{ids:?}");
    assert_eq!(sizes.iter().sum::<usize>(), 7);
}

#[test]
fn augmentation_is_reproducible_per_epoch() {
    let make =
        || DepthDataset::new(scenes(2), preprocess()).unwrap().with_augmentation(AugmentConfig::default(), 42).unwrap();
    let (a, b) = (make(), make());
    assert_eq!(a.get(1).unwrap(), b.get(1).unwrap(), "same seed, epoch and index");
    let plain = DepthDataset::new(scenes(2), preprocess()).unwrap();
    let first = a.get(1).unwrap();
    let mut changed = first != plain.get(1).unwrap();
    for epoch in 1..6 {
        a.epoch_handle().store(epoch, std::sync::atomic::Ordering::Relaxed);
        changed |= a.get(1).unwrap() != first;
    }
    assert!(changed, "other epochs draw other augmentations");
}

/// Samples 1 and 3 cannot be read.
struct Flaky(Arc<dyn SampleSource>);

impl SampleSource for Flaky {
    fn name(&self) -> String {
        "flaky".into()
    }
    fn len(&self) -> usize {
        self.0.len()
    }
    fn id(&self, i: usize) -> String {
        self.0.id(i)
    }
    fn load(&self, i: usize) -> Result<Sample, DataError> {
        if i == 1 || i == 3 {
            Err(DataError::File { path: format!("/data/{i}.exr").into(), message: "truncated".into() })
        } else {
            self.0.load(i)
        }
    }
}

#[test]
fn unreadable_samples_fail_or_are_skipped_with_a_count() {
    let device = Device::flex();
    let fail = DepthDataset::new(Arc::new(Flaky(scenes(5))), preprocess()).unwrap();
    let loader = DataLoaderBuilder::new(DepthBatcher::default()).batch_size(2).set_device(device.clone()).build(fail);
    let err = loader.iter().find_map(Result::err).expect("the default policy stops on the first unreadable sample");
    assert!(err.to_string().contains("/data/1.exr"), "{err}");

    let skip =
        DepthDataset::new(Arc::new(Flaky(scenes(5))), preprocess()).unwrap().with_on_unreadable(OnUnreadable::Skip);
    let log = skip.skip_log();
    let loader = DataLoaderBuilder::new(DepthBatcher::default()).batch_size(2).set_device(device).build(skip);
    let served: Vec<String> = loader.iter().flat_map(|b| b.unwrap().ids).collect();
    assert_eq!(served.len(), 5, "every slot is filled");
    assert!(!served.iter().any(|id| id.ends_with("000001") || id.ends_with("000003")), "{served:?}");
    assert_eq!(log.count(), 2);
    assert!(log.summary().unwrap().contains('2'));
    assert!(log.entries()[0].1.contains("/data/1.exr"));
}

/// Sample 2's reader panics (a decoder bug met on one file).
struct Panicky(Arc<dyn SampleSource>);

impl SampleSource for Panicky {
    fn name(&self) -> String {
        "panicky".into()
    }
    fn len(&self) -> usize {
        self.0.len()
    }
    fn id(&self, i: usize) -> String {
        self.0.id(i)
    }
    fn load(&self, i: usize) -> Result<Sample, DataError> {
        if i == 2 {
            panic!("index out of bounds in a decoder");
        }
        self.0.load(i)
    }
}

/// A panic while reading one sample is that sample's error, under the same policy as a decode
/// error: named and failing by default, skipped and counted with `skip`.
#[test]
fn a_reader_panic_is_an_unreadable_sample() {
    let fail = DepthDataset::new(Arc::new(Panicky(scenes(4))), preprocess()).unwrap();
    let id = fail.source().id(2);
    let e = fail.sample(2).unwrap_err().to_string();
    assert!(e.contains(&id) && e.contains("panicked") && e.contains("index out of bounds"), "{e}");
    assert!(fail.sample(1).is_ok(), "the other samples still read");
    let skip =
        DepthDataset::new(Arc::new(Panicky(scenes(4))), preprocess()).unwrap().with_on_unreadable(OnUnreadable::Skip);
    let s = skip.sample(2).unwrap();
    assert_ne!(s.id, id);
    assert_eq!(skip.skip_log().count(), 1);
    assert!(skip.skip_log().entries()[0].1.contains("panicked"));
}

#[test]
fn an_all_zero_depth_map_batches_to_zero_points_and_a_flag() {
    struct Empty(Arc<dyn SampleSource>);
    impl SampleSource for Empty {
        fn name(&self) -> String {
            "empty".into()
        }
        fn len(&self) -> usize {
            1
        }
        fn id(&self, i: usize) -> String {
            self.0.id(i)
        }
        fn load(&self, i: usize) -> Result<Sample, DataError> {
            let mut s = self.0.load(i)?;
            s.raw_depth.iter_mut().for_each(|z| *z = 0.0);
            Ok(s)
        }
    }
    let ds = DepthDataset::new(Arc::new(Empty(scenes(1))), preprocess()).unwrap();
    let batch = DepthBatcher::fixed(16, 0).build(&[ds.get(0).unwrap()], &Device::flex());
    assert_eq!(batch.points_valid, vec![false]);
    assert!(batch.points.into_data().try_to_vec_as::<f32>().unwrap().iter().all(|&v| v == 0.0));
    assert_eq!(batch.gt_points_valid, vec![true]);
}
