//! Training checkpoints: model, optimiser, scheduler and loop state (epoch, batch, step, the
//! seed every random draw derives from, the metric history), one folder per checkpoint under
//! `RUN/checkpoints/`:
//!
//! ```text
//! RUN/checkpoints/epoch-0003/{model.bpk, optim.bpk, scheduler.bpk, state.toml, config.toml,
//!                             checksums.json}
//! RUN/checkpoints/step-000123/…      (written on Ctrl-C, mid-epoch)
//! RUN/checkpoints/last.json          {"dir": "epoch-0003"}
//! RUN/checkpoints/best.json          {"dir": "epoch-0002"}  (best validation RMSE)
//! RUN/checkpoints/written.json       {"dirs": ["epoch-0002", "epoch-0003"]}  (what pruning may remove)
//! ```
//!
//! A checkpoint is written into a hidden temporary folder which is then renamed into place, and
//! only then do the pointers (each written atomically) name it: a crash at any point leaves
//! the previous `last.json` naming a complete checkpoint. Checkpoints neither pointer names are
//! removed afterwards, but only those the run itself wrote: `written.json` lists every
//! checkpoint folder this run created (a name enters it before its folder does), and pruning
//! never touches a folder it does not list, whatever its name. `checksums.json`
//! (`infer::checkpoint::manifest`) holds every file's size and CRC-32, and each load checks
//! them, so a damaged file is refused rather than loaded as other weights. Reading a
//! checkpoint's model and config is the inference library's (`infer::checkpoint`); this module
//! writes checkpoints and reads back what only training needs (optimiser, scheduler, state).
//!
//! The RNG state is the seed plus the position (epoch, batch): the epoch order, augmentation,
//! point sampling and PMP-Net's noise are all drawn from generators seeded by them, so nothing
//! else needs saving for a resumed run to repeat the uninterrupted one.

pub mod export;

use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::optim::ModuleOptimizer;
use burn::optim::lr_scheduler::{LrScheduler, LrSchedulerRecord};
use data::io::atomic::{staging_dir, sync_dir, write_bytes_atomic};
pub use infer::checkpoint::{
    CONFIG_FILE, MODEL_FILE, STATE_FILE, load_config, load_model, resolve, set_trust_unverified,
};
use infer::checkpoint::{MANIFEST_FILE, Manifest, Pointer, decode, pointed, read_bytes, read_checked};
use model::GaaTso;
use serde::{Deserialize, Serialize};

use crate::error::TrainError;
use crate::run::history::{EpochRecord, ValRecord};
use crate::run::schedule::MultiStepLr;

const OPTIM_FILE: &str = "optim.bpk";
const SCHEDULER_FILE: &str = "scheduler.bpk";
/// The state file of checkpoints written before `state.toml`; still read. (`state.toml` holds
/// the loop state: its floats are written shortest-round-trip and read back by Rust's correctly
/// rounded parser, so a resumed run continues from bit-identical sums; serde_json's default
/// float parser can be one ulp off, which showed in the resumed losses.)
const OLD_STATE_FILE: &str = "state.json";

/// `--trust-unverified`, flattened into the arguments of every binary that loads checkpoints.
#[derive(Clone, Copy, Debug, Default, clap::Args)]
pub struct TrustArg {
    /// Load checkpoints that have no checksums.json (written by a release before checksums, or
    /// with the file deleted) without verifying their files.
    #[arg(long)]
    pub trust_unverified: bool,
}

impl TrustArg {
    /// Sets the process-wide switch ([`set_trust_unverified`]) as the user asked.
    pub fn apply(self) {
        set_trust_unverified(self.trust_unverified);
    }
}

/// Sums over the batches of the epoch in progress.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RunningLoss {
    pub total: f64,
    pub image: f64,
    pub point: f64,
    /// Sums of [`crate::run::step::StepLosses`]' diagnostics (absent in older checkpoints).
    #[serde(default)]
    pub point_floor: f64,
    #[serde(default)]
    pub neighbours: [f64; 3],
    #[serde(default)]
    pub gates: [f64; 3],
    pub samples: usize,
    pub batches: usize,
    pub seconds: f64,
}

/// The best validation result so far. `rmse` is NaN while no validation has given a score
/// (see [`choose_best`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Best {
    pub epoch: usize,
    pub rmse: f64,
}

/// What an epoch's validation does to the best checkpoint.
#[derive(Clone, Debug, PartialEq)]
pub enum BestChoice {
    /// This epoch's checkpoint becomes the best.
    New(Best),
    /// The best stays where it is.
    Keep,
}

/// The best-checkpoint rule, on the first validation split's object RMSE:
/// - a finite score strictly below the best's replaces it (a tie keeps the earlier epoch);
/// - an epoch without a score — no validation, a split without object pixels (which the
///   TransCG rule scores 0), a NaN — never replaces a scored best; but while no epoch has had a
///   score, the best follows the last validated checkpoint, so `best.json` is never stuck at
///   epoch 1. The second element is a warning to print, for an epoch validated without a score.
pub fn choose_best(epoch: usize, val: Option<&ValRecord>, best: Option<&Best>) -> (BestChoice, Option<String>) {
    let Some(v) = val else { return (BestChoice::Keep, None) };
    let score = Some(v.masked.rmse).filter(|r| r.is_finite() && v.masked_images > 0);
    let scored_best = best.filter(|b| b.rmse.is_finite());
    match (score, scored_best) {
        (Some(r), Some(b)) if r < b.rmse => (BestChoice::New(Best { epoch, rmse: r }), None),
        (Some(_), Some(_)) => (BestChoice::Keep, None),
        (Some(r), None) => (BestChoice::New(Best { epoch, rmse: r }), None),
        (None, found) => {
            let why = if v.masked_images == 0 { "has no object pixels" } else { "gave a non-finite RMSE" };
            let then = if found.is_some() {
                "the best checkpoint stays"
            } else {
                "no epoch has a score yet, so the best checkpoint is the last"
            };
            let warning = format!("epoch {epoch}: validation split {} {why}; {then}", v.split);
            let choice =
                if found.is_some() { BestChoice::Keep } else { BestChoice::New(Best { epoch, rmse: f64::NAN }) };
            (choice, Some(warning))
        }
    }
}

/// Where the loop is.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainState {
    /// The seed all draws derive from (`train.seed`).
    pub seed: u64,
    /// The epoch in progress, from 0; equal to the epochs done when `batch` is 0.
    pub epoch: usize,
    /// Batches of `epoch` already trained.
    pub batch: usize,
    /// Optimiser steps so far.
    pub step: u64,
    pub running: RunningLoss,
    pub best: Option<Best>,
    pub history: Vec<EpochRecord>,
    /// [`data::source::fingerprint`] of the training data the run was trained on (absent in
    /// checkpoints of older releases, which are not checked).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub data_fingerprint: Option<String>,
}

impl TrainState {
    pub fn new(seed: u64) -> Self {
        Self {
            seed,
            epoch: 0,
            batch: 0,
            step: 0,
            running: RunningLoss::default(),
            best: None,
            history: Vec::new(),
            data_fingerprint: None,
        }
    }
}

/// `written.json`: the checkpoint folders this run wrote and has not pruned yet.
#[derive(Default, Serialize, Deserialize)]
struct Written {
    dirs: Vec<String>,
}

const WRITTEN_FILE: &str = "written.json";

/// The checkpoints of one run.
pub struct Checkpoints {
    root: PathBuf,
}

/// What [`Checkpoints::save`] writes.
pub struct Snapshot<'a> {
    pub model: &'a GaaTso,
    pub optim: &'a ModuleOptimizer,
    pub scheduler: &'a MultiStepLr,
    pub state: &'a TrainState,
    pub config_toml: &'a str,
}

fn io(path: &Path, e: impl std::fmt::Display) -> TrainError {
    TrainError::checkpoint(path, e)
}

impl Checkpoints {
    pub fn new(run: &Path) -> Self {
        Self { root: run.join("checkpoints") }
    }

    /// Writes checkpoint `name` and points `last` (and `best` if asked) at it.
    pub fn save(&self, name: &str, snap: &Snapshot, best: bool) -> Result<PathBuf, TrainError> {
        let tmp = staging_dir(&self.root)?;
        // `valid()` first: it folds the batch-norm running statistics that training steps left
        // per thread into the values the record reads.
        let model = snap.model.valid().into_record().into_bytes().map_err(|e| io(tmp.path(), e))?;
        let optim = snap.optim.into_bytes().map_err(|e| io(tmp.path(), e))?;
        let sched = snap.scheduler.to_record().into_bytes().map_err(|e| io(tmp.path(), e))?;
        let state = toml::to_string(snap.state).map_err(|e| io(tmp.path(), format!("writing the state: {e}")))?;
        let mut sums = Manifest::default();
        for (name, bytes) in [
            (MODEL_FILE, &model[..]),
            (OPTIM_FILE, &optim[..]),
            (SCHEDULER_FILE, &sched[..]),
            (STATE_FILE, state.as_bytes()),
            (CONFIG_FILE, snap.config_toml.as_bytes()),
        ] {
            write_bytes_atomic(&tmp.path().join(name), bytes)?;
            sums.add(name, bytes);
        }
        write_bytes_atomic(&tmp.path().join(MANIFEST_FILE), &sums.to_json())?;
        let dir = self.root.join(name);
        let mut written = self.written()?;
        let listed = written.dirs.iter().any(|d| d == name);
        if dir.exists() {
            // Only a checkpoint of this run that no pointer names can share the name (an epoch
            // redone after a crash between its save and its pointer update); anything else there
            // is the user's.
            if !listed {
                return Err(io(
                    &dir,
                    "exists but this run did not write it (it is not in checkpoints/written.json): \
                     move it out of checkpoints/ and resume",
                ));
            }
            std::fs::remove_dir_all(&dir).map_err(|e| io(&dir, e))?;
        }
        if !listed {
            // Listed before the folder exists: a crash in between leaves a name without a
            // folder, which pruning forgets, never a folder of ours that is not listed.
            written.dirs.push(name.to_string());
            self.write_written(&written)?;
        }
        let kept = tmp.keep();
        std::fs::rename(&kept, &dir).map_err(|e| io(&dir, e))?;
        sync_dir(&self.root)?;
        self.point("last", name)?;
        if best {
            self.point("best", name)?;
        }
        self.prune()?;
        Ok(dir)
    }

    fn point(&self, which: &str, name: &str) -> Result<(), TrainError> {
        let json = serde_json::to_vec(&Pointer { dir: name.into() }).expect("plain data");
        write_bytes_atomic(&self.root.join(format!("{which}.json")), &json)?;
        Ok(())
    }

    fn pointed(&self, which: &str) -> Result<Option<PathBuf>, TrainError> {
        Ok(pointed(&self.root, which)?)
    }

    /// The latest checkpoint, if any.
    pub fn last(&self) -> Result<Option<PathBuf>, TrainError> {
        self.pointed("last")
    }

    /// The checkpoint with the best validation RMSE, if any.
    pub fn best(&self) -> Result<Option<PathBuf>, TrainError> {
        self.pointed("best")
    }

    fn written(&self) -> Result<Written, TrainError> {
        let path = self.root.join(WRITTEN_FILE);
        match std::fs::read(&path) {
            Ok(bytes) => serde_json::from_slice(&bytes).map_err(|e| io(&path, format!("unreadable list: {e}"))),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(Written::default()),
            Err(e) => Err(io(&path, e)),
        }
    }

    fn write_written(&self, written: &Written) -> Result<(), TrainError> {
        let json = serde_json::to_vec_pretty(written).expect("plain data");
        write_bytes_atomic(&self.root.join(WRITTEN_FILE), &json)?;
        Ok(())
    }

    /// Removes the checkpoints this run wrote (`written.json`) that no pointer names, and the
    /// staging folders of interrupted writes. A folder the list does not name stays, whatever
    /// its name (`epoch-0099-keep/`, a copy of a checkpoint a user made), and so does every
    /// folder of a run written before the list existed.
    fn prune(&self) -> Result<(), TrainError> {
        let keep: Vec<PathBuf> = [self.last()?, self.best()?].into_iter().flatten().collect();
        let mut written = self.written()?;
        let before = written.dirs.len();
        let mut result = Ok(());
        written.dirs.retain(|name| {
            let path = self.root.join(name);
            if keep.contains(&path) {
                return true;
            }
            if path.is_dir()
                && let Err(e) = std::fs::remove_dir_all(&path)
            {
                result = Err(io(&path, e));
                return true;
            }
            false
        });
        if written.dirs.len() != before {
            self.write_written(&written)?;
        }
        result?;
        // Staging folders: `staging_dir` names them `.writing-` and six random characters.
        let entries = std::fs::read_dir(&self.root).map_err(|e| io(&self.root, e))?;
        for entry in entries.flatten() {
            let path = entry.path();
            let name = entry.file_name().to_string_lossy().into_owned();
            let staging = name
                .strip_prefix(".writing-")
                .is_some_and(|r| r.len() == 6 && r.chars().all(|c| c.is_ascii_alphanumeric()));
            if path.is_dir() && staging {
                std::fs::remove_dir_all(&path).map_err(|e| io(&path, e))?;
            }
        }
        Ok(())
    }
}

pub fn load_state(dir: &Path) -> Result<TrainState, TrainError> {
    let old = dir.join(OLD_STATE_FILE);
    if !dir.join(STATE_FILE).exists() && old.exists() {
        let bytes = read_checked(dir, OLD_STATE_FILE)?;
        return serde_json::from_slice(&bytes).map_err(|e| io(&old, format!("unreadable state: {e}")));
    }
    let path = dir.join(STATE_FILE);
    let text = String::from_utf8(read_checked(dir, STATE_FILE)?).map_err(|e| io(&path, e))?;
    toml::from_str(&text).map_err(|e| io(&path, format!("unreadable state: {e}")))
}

pub fn load_optim(dir: &Path, optim: ModuleOptimizer) -> Result<ModuleOptimizer, TrainError> {
    let path = dir.join(OPTIM_FILE);
    let bytes = read_bytes(dir, OPTIM_FILE)?;
    decode(&path, || optim.from_bytes(bytes).map_err(|e| io(&path, e)))
}

pub fn load_scheduler(dir: &Path, scheduler: &mut MultiStepLr) -> Result<(), TrainError> {
    let path = dir.join(SCHEDULER_FILE);
    let bytes = read_bytes(dir, SCHEDULER_FILE)?;
    let record = decode(&path, || LrSchedulerRecord::from_bytes(bytes).map_err(|e| io(&path, e)))?;
    scheduler.load_record(record);
    Ok(())
}

/// Writes `dir/checksums.json` for the files `names` of `dir`, as [`Checkpoints::save`] does:
/// for the tests that build a checkpoint folder by hand.
#[cfg(test)]
pub(crate) fn write_manifest(dir: &Path, names: &[&str]) {
    let mut sums = Manifest::default();
    for name in names {
        sums.add(name, &std::fs::read(dir.join(name)).expect("a file of the checkpoint"));
    }
    std::fs::write(dir.join(MANIFEST_FILE), sums.to_json()).expect("a writable folder");
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::Metrics;

    /// A resumed run must continue from the very sums it saved: every float comes back bit for
    /// bit, including the value whose JSON read-back was one ulp off.
    #[test]
    fn the_state_file_round_trips_every_float_exactly() {
        let m = Metrics { rmse: 0.1 + 0.2, rel: f64::MIN_POSITIVE, mae: 1.0 / 3.0, ..Default::default() };
        let state = TrainState {
            seed: 7,
            epoch: 1,
            batch: 2,
            step: 5,
            running: RunningLoss {
                total: 3.8759599924087524,
                image: 2.0f64.sqrt(),
                point: 1e-300,
                point_floor: 3.25,
                neighbours: [1.5, 0.0, 7.25],
                gates: [0.125, 0.0, 0.4375],
                samples: 8,
                batches: 2,
                seconds: 0.7,
            },
            best: Some(Best { epoch: 1, rmse: std::f64::consts::PI }),
            history: vec![EpochRecord {
                epoch: 1,
                lr: 2e-3,
                loss: 3.8759599924087524,
                image_loss: 1.7972997426986694,
                point_loss: 629.7745361328125,
                samples: 8,
                seconds: 1.25,
                val: vec![ValRecord { split: "synthetic/s2".into(), masked: m, masked_images: 3, all: m }],
                point_loss_floor: 2.5,
                neighbours: [3.0, 0.0, 0.0],
                gates: [0.5, 0.0, 0.0],
                fusion: crate::run::history::FusionState {
                    stages: vec![crate::run::history::StageFusionState {
                        stage: 2,
                        gcmf_alpha: Some(0.015625),
                        ..Default::default()
                    }],
                },
            }],
            data_fingerprint: Some("8 samples, ids 0123abcd".into()),
        };
        // The state file and a manifest listing it, as `Checkpoints::save` writes them.
        let write = |dir: &Path, name: &str, bytes: &[u8]| {
            std::fs::write(dir.join(name), bytes).unwrap();
            write_manifest(dir, &[name]);
        };
        let dir = tempfile::tempdir().unwrap();
        write(dir.path(), STATE_FILE, toml::to_string(&state).unwrap().as_bytes());
        let back = load_state(dir.path()).unwrap();
        assert_eq!(back, state);
        assert_eq!(back.running.total.to_bits(), 3.8759599924087524f64.to_bits());
        // A checkpoint of an older release (state.json) still loads.
        let old = tempfile::tempdir().unwrap();
        write(old.path(), OLD_STATE_FILE, &serde_json::to_vec(&state).unwrap());
        assert_eq!(load_state(old.path()).unwrap().step, 5);
    }

    /// A loaded model holds its weights in memory: the checkpoint can be pruned (by a trainer
    /// running beside an evaluation) and the model still runs, with the same weights.
    /// A narrow image-only network: checkpoints of it are a few hundred kB.
    fn tiny_model_config() -> model::GaaTsoConfig {
        model::GaaTsoConfig {
            image: model::image::ImageBranchConfig {
                encoder: model::image::EncoderKind::Msgchn,
                width: 8,
                pretrained: None,
            },
            point_branch: false,
            fusion_scales: vec![],
            ..Default::default()
        }
    }

    /// Pruning removes the run's own unpointed checkpoints and nothing else: a user's folder
    /// named like one (`epoch-0099-keep/`, even `step-0000001/`) stays with its files, and a
    /// folder of the user's that has exactly the name of the next checkpoint is refused, not
    /// replaced.
    #[test]
    fn pruning_removes_only_the_checkpoints_this_run_wrote() {
        let device = burn::tensor::Device::flex();
        let model = tiny_model_config().init(&device);
        let optim = burn::optim::AdamConfig::new().init();
        let scheduler = MultiStepLr::new(1e-3, 0.1, &[2], 2);
        let state = TrainState::new(0);
        let snap = Snapshot { model: &model, optim: &optim, scheduler: &scheduler, state: &state, config_toml: "" };
        let run = tempfile::tempdir().unwrap();
        let root = run.path().join("checkpoints");
        for user in ["epoch-0099-keep", "step-0000001", ".writing-mine"] {
            std::fs::create_dir_all(root.join(user)).unwrap();
            std::fs::write(root.join(user).join("notes.txt"), "mine").unwrap();
        }
        let cks = Checkpoints::new(run.path());
        cks.save("epoch-0001", &snap, true).unwrap();
        cks.save("epoch-0002", &snap, false).unwrap();
        cks.save("epoch-0003", &snap, false).unwrap();
        assert!(root.join("epoch-0001").is_dir(), "the best stays");
        assert!(root.join("epoch-0003").is_dir(), "the last stays");
        assert!(!root.join("epoch-0002").exists(), "an unpointed checkpoint of the run goes");
        for user in ["epoch-0099-keep", "step-0000001", ".writing-mine"] {
            assert!(root.join(user).join("notes.txt").is_file(), "{user} was pruned");
        }
        // A leftover staging folder of an interrupted write goes with the next save.
        let leftover = staging_dir(&root).unwrap().keep();
        std::fs::create_dir(root.join("epoch-0004")).unwrap();
        std::fs::write(root.join("epoch-0004/notes.txt"), "mine").unwrap();
        let e = cks.save("epoch-0004", &snap, false).unwrap_err().to_string();
        assert!(e.contains("epoch-0004") && e.contains("did not write it"), "{e}");
        assert!(root.join("epoch-0004/notes.txt").is_file());
        std::fs::remove_dir_all(root.join("epoch-0004")).unwrap();
        cks.save("epoch-0004", &snap, false).unwrap();
        assert!(!leftover.exists(), "the staging leftover stays");
        assert!(!root.join("epoch-0003").exists());
        let listed: Written = serde_json::from_slice(&std::fs::read(root.join(WRITTEN_FILE)).unwrap()).unwrap();
        assert_eq!(listed.dirs, ["epoch-0001", "epoch-0004"]);
    }

    #[test]
    fn a_loaded_model_outlives_its_checkpoint_files() {
        use burn::tensor::{Device, Distribution, Tensor};
        let device = Device::flex();
        device.seed(0xF814); // the same draws in every run
        let cfg = tiny_model_config();
        let trained = cfg.init(&device);
        let dir = tempfile::tempdir().unwrap();
        let ck = dir.path().join("epoch-0001");
        std::fs::create_dir(&ck).unwrap();
        std::fs::write(ck.join(MODEL_FILE), &*trained.clone().into_record().into_bytes().unwrap()).unwrap();
        write_manifest(&ck, &[MODEL_FILE]);
        let loaded = load_model(&ck, cfg.init(&device)).unwrap();
        std::fs::remove_dir_all(&ck).unwrap();
        let rgb = Tensor::<4>::random([1, 3, 16, 16], Distribution::Default, &device);
        let raw = Tensor::<4>::random([1, 1, 16, 16], Distribution::Uniform(0.5, 1.0), &device);
        let points = Tensor::<3>::zeros([1, 8, 3], &device);
        let cams = [geom::Intrinsics { fx: 10.0, fy: 10.0, cx: 8.0, cy: 8.0 }];
        let run = |m: &GaaTso| {
            m.forward(rgb.clone(), raw.clone(), points.clone(), &cams, false)
                .image
                .depth()
                .into_data()
                .try_to_vec::<f32>()
                .unwrap()
        };
        assert_eq!(run(&loaded), run(&trained));
    }

    #[test]
    fn the_best_checkpoint_rule() {
        let v = |rmse: f64, images: usize| ValRecord {
            split: "s".into(),
            masked: Metrics { rmse, ..Default::default() },
            masked_images: images,
            all: Metrics::default(),
        };
        let best = |epoch, rmse| Best { epoch, rmse };
        // The first score, a better one, a tie and a worse one.
        assert_eq!(choose_best(1, Some(&v(0.2, 4)), None).0, BestChoice::New(best(1, 0.2)));
        assert_eq!(choose_best(2, Some(&v(0.1, 4)), Some(&best(1, 0.2))).0, BestChoice::New(best(2, 0.1)));
        assert_eq!(choose_best(3, Some(&v(0.1, 4)), Some(&best(2, 0.1))), (BestChoice::Keep, None));
        assert_eq!(choose_best(3, Some(&v(0.3, 4)), Some(&best(2, 0.1))).0, BestChoice::Keep);
        // No validation this epoch.
        assert_eq!(choose_best(4, None, Some(&best(2, 0.1))), (BestChoice::Keep, None));
        // A split without object pixels scores 0 under the TransCG rule: no score, not a best.
        let (c, w) = choose_best(5, Some(&v(0.0, 0)), Some(&best(2, 0.1)));
        assert_eq!(c, BestChoice::Keep);
        assert!(w.unwrap().contains("no object pixels"));
        // Never a score: the best follows the last checkpoint (not stuck at epoch 1) …
        let (c, w) = choose_best(1, Some(&v(0.0, 0)), None);
        assert!(matches!(c, BestChoice::New(Best { epoch: 1, rmse }) if rmse.is_nan()));
        assert!(w.unwrap().contains("is the last"));
        let (c, _) = choose_best(2, Some(&v(0.0, 0)), Some(&best(1, f64::NAN)));
        assert!(matches!(c, BestChoice::New(Best { epoch: 2, .. })));
        // … until one comes; a NaN score is no score.
        assert_eq!(choose_best(3, Some(&v(0.5, 2)), Some(&best(2, f64::NAN))).0, BestChoice::New(best(3, 0.5)));
        let (c, w) = choose_best(4, Some(&v(f64::NAN, 2)), Some(&best(3, 0.5)));
        assert_eq!(c, BestChoice::Keep);
        assert!(w.unwrap().contains("non-finite"));
    }
}
