//! The training loader: batches in a fixed, seeded order, read ahead by worker threads.
//!
//! Burn's multi-threaded `DataLoader` hands out batches in whichever order its workers finish
//! them, so two runs (or a run and its resumption) would see different batch orders and Adam
//! would diverge. Here the epoch order is a permutation drawn from (seed, epoch); the samples
//! of a batch are read in parallel on a pool of `workers` threads, and whole batches are kept
//! `prefetch` ahead on a background thread, always delivered in order. Resuming in the middle of
//! an epoch skips the batches already done.

use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::sync::mpsc::{Receiver, sync_channel};
use std::thread::JoinHandle;

use data::seed::mix;
use data::{DataError, DepthDataset, Sample};
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use rayon::prelude::*;

/// The sample order of `epoch` (0-based): a permutation of `0..n` that depends only on the seed
/// and the epoch.
pub fn epoch_order(n: usize, seed: u64, epoch: usize) -> Vec<usize> {
    let mut order: Vec<usize> = (0..n).collect();
    order.shuffle(&mut StdRng::seed_from_u64(mix(&[seed, 0x5EED_0EDE, epoch as u64])));
    order
}

/// Number of batches of an epoch of `n` samples (the last one may be smaller).
pub fn batches_per_epoch(n: usize, batch_size: usize) -> usize {
    n.div_ceil(batch_size.max(1))
}

/// A batch's index within its epoch and its samples.
pub type LoadedBatch = (usize, Result<Vec<Sample>, DataError>);

/// One epoch's batches, in order, read ahead on background threads. If the reading thread
/// dies (a panic outside a sample's reader, which [`DepthDataset::sample`] catches itself), the
/// iterator ends with a [`DataError::LoaderStopped`] batch instead of ending the epoch early
/// as if it were complete.
pub struct EpochBatches {
    rx: Option<Receiver<LoadedBatch>>,
    handle: Option<JoinHandle<()>>,
    /// The index of the next batch to deliver, and one past the epoch's last.
    next: usize,
    end: usize,
    /// An error batch was delivered (the thread stops after it).
    failed: bool,
}

/// How an epoch is read.
#[derive(Clone, Copy, Debug)]
pub struct LoaderOptions {
    pub batch_size: usize,
    /// Threads reading the samples of a batch (at least one).
    pub workers: usize,
    /// Batches read ahead of the one being trained on (at least one).
    pub prefetch: usize,
    pub seed: u64,
}

impl EpochBatches {
    /// Starts reading `epoch` from batch `skip` on (the batches before it were already trained).
    pub fn start(dataset: Arc<DepthDataset>, epoch: usize, skip: usize, opts: LoaderOptions) -> Self {
        dataset.epoch_handle().store(epoch as u64, Ordering::Relaxed);
        let order = epoch_order(dataset.source().len(), opts.seed, epoch);
        let end = batches_per_epoch(order.len(), opts.batch_size);
        let (tx, rx) = sync_channel(opts.prefetch.max(1));
        let handle = std::thread::Builder::new()
            .name("gaa-loader".into())
            .spawn(move || {
                let pool = match rayon::ThreadPoolBuilder::new()
                    .num_threads(opts.workers.max(1))
                    .thread_name(|i| format!("gaa-loader-{i}"))
                    .build()
                {
                    Ok(p) => p,
                    Err(e) => {
                        let _ = tx.send((skip, Err(DataError::config("data.num_workers", e.to_string()))));
                        return;
                    }
                };
                for (b, chunk) in order.chunks(opts.batch_size.max(1)).enumerate().skip(skip) {
                    let batch: Result<Vec<Sample>, DataError> =
                        pool.install(|| chunk.par_iter().map(|&i| dataset.sample(i)).collect());
                    let failed = batch.is_err();
                    if tx.send((b, batch)).is_err() || failed {
                        return; // the trainer stopped listening, or the error ends the epoch
                    }
                }
            })
            .expect("spawning the loader thread");
        Self { rx: Some(rx), handle: Some(handle), next: skip, end, failed: false }
    }
}

impl Iterator for EpochBatches {
    type Item = LoadedBatch;

    fn next(&mut self) -> Option<Self::Item> {
        match self.rx.as_ref()?.recv() {
            Ok(item) => {
                self.next = item.0 + 1;
                self.failed |= item.1.is_err();
                Some(item)
            }
            Err(_) => {
                // The thread has finished: after the last batch, after an error it sent, or
                // because it died.
                self.rx = None;
                let joined = self.handle.take()?.join();
                let message = match joined {
                    Err(payload) => data::error::panic_message(payload.as_ref()),
                    Ok(()) if self.next < self.end && !self.failed => "it ended without an error".to_string(),
                    Ok(()) => return None,
                };
                Some((self.next, Err(DataError::LoaderStopped { batch: self.next + 1, message })))
            }
        }
    }
}

impl Drop for EpochBatches {
    fn drop(&mut self) {
        self.rx = None; // unblocks the loader thread's send
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use data::synthetic::{SceneConfig, SyntheticScenes};
    use data::{AugmentConfig, PreprocessConfig, SampleSource};

    fn dataset(n: usize) -> Arc<DepthDataset> {
        let scene = SceneConfig { width: 64, height: 48, ..Default::default() };
        let source = Arc::new(SyntheticScenes::new(scene, n, 3));
        let pre = PreprocessConfig { width: 32, height: 16, ..Default::default() };
        Arc::new(DepthDataset::new(source, pre).unwrap().with_augmentation(AugmentConfig::default(), 5).unwrap())
    }

    /// A source whose sample 4 panics even when asked its id, so the panic escapes the
    /// per-sample guard and kills the loader thread.
    struct Broken(Arc<dyn SampleSource>);

    impl SampleSource for Broken {
        fn name(&self) -> String {
            "broken".into()
        }
        fn len(&self) -> usize {
            self.0.len()
        }
        fn id(&self, i: usize) -> String {
            assert!(i != 4, "no id for sample 4");
            self.0.id(i)
        }
        fn load(&self, i: usize) -> Result<Sample, DataError> {
            assert!(i != 4, "sample 4 cannot be read");
            self.0.load(i)
        }
    }

    /// A dead loader thread ends the epoch with an error naming the batch, not silently.
    #[test]
    fn a_dead_loader_thread_is_an_error_not_a_short_epoch() {
        let scene = SceneConfig { width: 32, height: 24, ..Default::default() };
        let source = Arc::new(Broken(Arc::new(SyntheticScenes::new(scene, 6, 3))));
        let pre = PreprocessConfig { width: 16, height: 12, ..Default::default() };
        let ds = Arc::new(DepthDataset::new(source, pre).unwrap());
        let opts = LoaderOptions { batch_size: 1, workers: 1, prefetch: 1, seed: 9 };
        let order = epoch_order(6, 9, 0);
        let at = order.iter().position(|&i| i == 4).unwrap();
        let batches: Vec<LoadedBatch> = EpochBatches::start(ds, 0, 0, opts).collect();
        assert_eq!(batches.len(), at + 1, "the batches before it, then the error");
        let (b, last) = batches.last().unwrap();
        assert_eq!(*b, at);
        let e = last.as_ref().unwrap_err().to_string();
        assert!(e.contains(&format!("batch {}", at + 1)) && e.contains("no id for sample 4"), "{e}");
        assert!(batches[..at].iter().all(|(_, r)| r.is_ok()));
    }

    #[test]
    fn order_is_a_seeded_permutation() {
        let a = epoch_order(50, 1, 0);
        assert_eq!(a, epoch_order(50, 1, 0));
        assert_ne!(a, epoch_order(50, 1, 1));
        assert_ne!(a, epoch_order(50, 2, 0));
        let mut s = a.clone();
        s.sort();
        assert_eq!(s, (0..50).collect::<Vec<_>>());
        assert_eq!(batches_per_epoch(50, 16), 4);
        assert_eq!(batches_per_epoch(48, 16), 3);
    }

    #[test]
    fn batches_arrive_in_order_and_resume_skips() {
        let ds = dataset(7);
        let opts = LoaderOptions { batch_size: 3, workers: 3, prefetch: 2, seed: 9 };
        let ids = |skip| -> Vec<(usize, Vec<String>)> {
            EpochBatches::start(ds.clone(), 1, skip, opts)
                .map(|(b, s)| (b, s.unwrap().into_iter().map(|s| s.id).collect()))
                .collect()
        };
        let all = ids(0);
        assert_eq!(all.iter().map(|(b, _)| *b).collect::<Vec<_>>(), vec![0, 1, 2]);
        assert_eq!(all.iter().map(|(_, v)| v.len()).collect::<Vec<_>>(), vec![3, 3, 1]);
        let order = epoch_order(7, 9, 1);
        let expect: Vec<String> = order.iter().map(|&i| ds.source().id(i)).collect();
        assert_eq!(all.iter().flat_map(|(_, v)| v.clone()).collect::<Vec<_>>(), expect);
        assert_eq!(ids(1), all[1..].to_vec(), "resuming after one batch");
        for _ in 0..3 {
            assert_eq!(ids(0), all, "the same order whatever the worker timing");
        }
        // Dropping a half-read epoch stops the thread.
        let mut it = EpochBatches::start(ds, 0, 0, opts);
        assert!(it.next().is_some());
    }
}
