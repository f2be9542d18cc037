//! A reader as a Burn [`Dataset`]: lazy decode, preprocessing, training augmentation, and the
//! policy for unreadable samples. `get` runs on the data loader's worker threads.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use burn::data::dataset::{Dataset, DatasetError};
use rand::SeedableRng;
use rand::rngs::StdRng;
use serde::{Deserialize, Serialize};

use crate::augment::AugmentConfig;
use crate::error::DataError;
use crate::preprocess::{PreprocessConfig, RangeDrop};
use crate::sample::Sample;
use crate::seed::mix;
use crate::source::SampleSource;

/// What to do with a sample that cannot be read.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OnUnreadable {
    /// Stop with the error (it names the file).
    #[default]
    Fail,
    /// Print a warning once per sample and serve the next readable sample in its place; the
    /// count is in [`SkipLog`]. Only when every sample is unreadable is it an error.
    Skip,
}

/// Where a [`SkipLog`] prints its warnings (stderr unless [`SkipLog::set_sink`] says otherwise,
/// e.g. through live progress bars).
pub type WarningSink = Arc<dyn Fn(&str) + Send + Sync>;

/// The samples skipped so far, each with its error (shared by every loader thread).
#[derive(Default)]
pub struct SkipLog {
    skipped: Mutex<BTreeMap<String, String>>,
    sink: Mutex<Option<WarningSink>>,
}

impl std::fmt::Debug for SkipLog {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SkipLog").field("skipped", &self.skipped).finish_non_exhaustive()
    }
}

impl SkipLog {
    fn record(&self, id: String, error: &DataError) {
        let mut map = self.skipped.lock().unwrap_or_else(|e| e.into_inner());
        if let std::collections::btree_map::Entry::Vacant(slot) = map.entry(id) {
            let warning = format!("warning: skipping unreadable sample `{}`: {error}", slot.key());
            match self.sink.lock().unwrap_or_else(|e| e.into_inner()).as_ref() {
                Some(sink) => sink(&warning),
                None => eprintln!("{warning}"),
            }
            slot.insert(error.to_string());
        }
    }

    /// Sends the warnings to `sink` instead of stderr.
    pub fn set_sink(&self, sink: WarningSink) {
        *self.sink.lock().unwrap_or_else(|e| e.into_inner()) = Some(sink);
    }

    /// Number of distinct samples skipped.
    pub fn count(&self) -> usize {
        self.skipped.lock().unwrap_or_else(|e| e.into_inner()).len()
    }

    /// The skipped sample ids with their errors.
    pub fn entries(&self) -> Vec<(String, String)> {
        self.skipped.lock().unwrap_or_else(|e| e.into_inner()).iter().map(|(a, b)| (a.clone(), b.clone())).collect()
    }

    /// A one-line summary for the end of a run (`None` when nothing was skipped).
    pub fn summary(&self) -> Option<String> {
        let n = self.count();
        (n > 0).then(|| format!("{n} unreadable sample(s) were skipped (see the warnings above)"))
    }
}

/// Preprocessed (and, for training, augmented) samples of one source.
pub struct DepthDataset {
    source: Arc<dyn SampleSource>,
    preprocess: PreprocessConfig,
    augment: Option<AugmentConfig>,
    seed: u64,
    epoch: Arc<AtomicU64>,
    on_unreadable: OnUnreadable,
    skips: Arc<SkipLog>,
    /// [`RangeDrop`] summed over the samples loaded so far: valid, near, far.
    range: Arc<[AtomicU64; 3]>,
}

impl DepthDataset {
    /// An evaluation dataset: preprocessing only.
    pub fn new(source: Arc<dyn SampleSource>, preprocess: PreprocessConfig) -> Result<Self, DataError> {
        preprocess.validate()?;
        Ok(Self {
            source,
            preprocess,
            augment: None,
            seed: 0,
            epoch: Arc::new(AtomicU64::new(0)),
            on_unreadable: OnUnreadable::Fail,
            skips: Arc::new(SkipLog::default()),
            range: Arc::new([AtomicU64::new(0), AtomicU64::new(0), AtomicU64::new(0)]),
        })
    }

    /// Augments every sample, reproducibly from `seed`, the epoch and the sample index.
    pub fn with_augmentation(mut self, augment: AugmentConfig, seed: u64) -> Result<Self, DataError> {
        augment.validate()?;
        self.augment = Some(augment);
        self.seed = seed;
        Ok(self)
    }

    pub fn with_on_unreadable(mut self, policy: OnUnreadable) -> Self {
        self.on_unreadable = policy;
        self
    }

    /// The epoch counter the augmentation seeds from; the trainer sets it before each epoch.
    pub fn epoch_handle(&self) -> Arc<AtomicU64> {
        self.epoch.clone()
    }

    pub fn skip_log(&self) -> Arc<SkipLog> {
        self.skips.clone()
    }

    pub fn source(&self) -> &Arc<dyn SampleSource> {
        &self.source
    }

    /// The raw depth outside the model's range, summed over every sample loaded so far.
    pub fn range_drop(&self) -> RangeDrop {
        let [valid, near, far] = [0, 1, 2].map(|i| self.range[i].load(Ordering::Relaxed));
        RangeDrop { valid, near, far }
    }

    /// [`Self::load_unguarded`], with a panic of the reader turned into
    /// [`DataError::Panicked`] naming the sample, so the unreadable-sample policy applies to it
    /// as to a decode error.
    fn load_one(&self, index: usize) -> Result<Sample, DataError> {
        std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| self.load_unguarded(index))).unwrap_or_else(|p| {
            Err(DataError::Panicked { id: self.source.id(index), message: crate::error::panic_message(p.as_ref()) })
        })
    }

    fn load_unguarded(&self, index: usize) -> Result<Sample, DataError> {
        let frame = self.source.load(index)?;
        let drop = self.preprocess.range_drop(&frame.raw_depth);
        for (sum, n) in self.range.iter().zip([drop.valid, drop.near, drop.far]) {
            sum.fetch_add(n, Ordering::Relaxed);
        }
        let s = self.preprocess.apply(frame)?;
        Ok(match &self.augment {
            Some(aug) => {
                let epoch = self.epoch.load(Ordering::Relaxed);
                let mut rng = StdRng::seed_from_u64(mix(&[self.seed, epoch, index as u64]));
                aug.apply(s, &mut rng)
            }
            None => s,
        })
    }
}

impl DepthDataset {
    /// Sample `index`, preprocessed (and augmented), under the unreadable-sample policy.
    pub fn sample(&self, index: usize) -> Result<Sample, DataError> {
        match self.on_unreadable {
            OnUnreadable::Fail => self.load_one(index),
            OnUnreadable::Skip => {
                let n = self.source.len();
                for step in 0..n {
                    let i = (index + step) % n;
                    match self.load_one(i) {
                        Ok(s) => return Ok(s),
                        Err(e) => self.skips.record(self.source.id(i), &e),
                    }
                }
                Err(DataError::File {
                    path: self.source.name().into(),
                    message: format!("all {n} samples are unreadable"),
                })
            }
        }
    }
}

/// Burn's loaders want the crate-neutral error type; the message (naming the file) is kept.
impl Dataset<Sample> for DepthDataset {
    fn get(&self, index: usize) -> Result<Sample, DatasetError> {
        self.sample(index).map_err(DatasetError::new)
    }

    fn len(&self) -> usize {
        self.source.len()
    }
}
