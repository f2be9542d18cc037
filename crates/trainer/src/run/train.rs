//! The training loop behind `gaa-train` (docs/usage.md, "Training"): Adam with the paper's multi-step schedule,
//! validation after each epoch, `metrics.csv` and `loss_curve.png`, checkpoints after each
//! epoch (last and best kept) and on interruption, `--resume` from the last one.
//!
//! Run folder:
//! ```text
//! RUN/config.toml       the resolved config (every default written out)
//! RUN/metrics.csv       one row per epoch
//! RUN/steps.csv         one row per optimiser step (crate::run::record)
//! RUN/run.json          one entry per invocation: version, commit, command, devices, times, end
//! RUN/val_panels/epoch-NNNN/<split>/NNNN.png   the first `train.val_panels` images
//! RUN/loss_curve.png    training loss and validation RMSE per epoch
//! RUN/checkpoints/      see crate::checkpoint
//! ```

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use burn::data::dataset::Dataset;
use burn::module::Module;
use burn::optim::lr_scheduler::LrScheduler;
use burn::optim::{AdamConfig, ModuleOptimizer};
use burn::tensor::Device;
use data::io::atomic::write_bytes_atomic;
use data::seed::mix;
use data::{DepthBatcher, DepthDataset, SampleSource, open_all};
use model::{GaaTso, InputCloud};

use crate::checkpoint::{self, BestChoice, Checkpoints, RunningLoss, Snapshot, TrainState, choose_best};
use crate::config::RunConfig;
use crate::device::DeviceSpec;
use crate::error::TrainError;
use crate::eval::{EvalOptions, PredictionSource, evaluate_split};
use crate::predict::Predictor;
use crate::run::history::{EpochRecord, ValRecord, write_csv, write_curve};
use crate::run::loader::{EpochBatches, LoaderOptions, batches_per_epoch};
use crate::run::lock::RunLock;
use crate::run::progress::{ProgressMode, StepReport, TrainProgress};
use crate::run::record::{RunRecord, StepLog, StepRow};
use crate::run::schedule::MultiStepLr;
use crate::run::step::{StepContext, StepLosses, gradients, gradients_are_finite, single_cloud_warning};
use crate::run::tensorboard::EventWriter;

/// How `gaa-train` runs (everything that is not the config).
pub struct TrainOptions {
    /// The run folder.
    pub out: PathBuf,
    /// One device, or several for data-parallel training (the first is the main one).
    pub devices: Vec<DeviceSpec>,
    /// Continue from the run's last checkpoint.
    pub resume: bool,
    /// Bars, log lines or only the epoch lines ([`ProgressMode::detect`]).
    pub progress: ProgressMode,
    /// In [`ProgressMode::Lines`], a step line every this many steps (0: none).
    pub log_every: u64,
    /// Set by the Ctrl-C handler: the loop saves a checkpoint after the current step and stops.
    pub interrupt: Arc<AtomicBool>,
    /// `--resume` even when the training data's listing differs from the checkpoint's
    /// (`--allow-changed-data`).
    pub allow_changed_data: bool,
    /// Stop as on Ctrl-C after this many steps of this invocation (tests of the interrupted path).
    pub stop_after_steps: Option<u64>,
    /// A new run starts from this whole trained network (`--init-from`: a run folder, a
    /// checkpoint folder or a `gaa-export`ed `.safetensors`), with a new optimiser and schedule.
    pub init_from: Option<PathBuf>,
    /// Also write TensorBoard event files under this folder (`--tensorboard`).
    pub tensorboard: Option<PathBuf>,
}

impl TrainOptions {
    pub fn new(out: PathBuf, devices: Vec<DeviceSpec>) -> Self {
        Self {
            out,
            devices,
            resume: false,
            progress: ProgressMode::detect(false),
            log_every: 100,
            interrupt: Arc::new(AtomicBool::new(false)),
            allow_changed_data: false,
            stop_after_steps: None,
            init_from: None,
            tensorboard: None,
        }
    }
}

/// What a finished run left.
#[derive(Debug)]
pub struct TrainSummary {
    pub last: PathBuf,
    pub best: Option<PathBuf>,
    pub history: Vec<EpochRecord>,
}

fn usage(msg: impl Into<String>) -> TrainError {
    TrainError::Usage(msg.into())
}

/// The config to use for `--resume`: the run's saved one; a config given on the command line
/// must match it except for `train.epochs` (which may grow to extend a finished run),
/// `train.gradient_checkpointing` and `model.gcmf.kept_activations_mib` (which change memory,
/// not results) and `train.checkpoint_every_steps` (which changes only how often a checkpoint
/// is saved).
pub fn resume_config(run: &Path, given: Option<RunConfig>) -> Result<RunConfig, TrainError> {
    let saved_path = run.join(checkpoint::CONFIG_FILE);
    let saved = RunConfig::load(&saved_path)?;
    let Some(given) = given else { return Ok(saved) };
    let mut cmp = given.clone();
    // A dataset that moved (a Slurm job staging its data to a new `$TMPDIR`) is the same
    // data: its `root` may change. That it is the same is checked against the checkpoint's
    // data fingerprint (sample count and ids) when the state is loaded.
    for (now, then) in [
        (&mut cmp.data.train, &saved.data.train),
        (&mut cmp.data.val, &saved.data.val),
        (&mut cmp.data.test, &saved.data.test),
    ] {
        for (a, b) in now.iter_mut().zip(then) {
            let mut b = b.clone();
            if let (Some(root), Some(old)) = (a.root_mut(), b.root_mut()) {
                *root = old.clone();
            }
        }
    }
    cmp.train.epochs = saved.train.epochs;
    cmp.train.gradient_checkpointing = saved.train.gradient_checkpointing;
    cmp.train.checkpoint_every_steps = saved.train.checkpoint_every_steps;
    cmp.model.gcmf.kept_activations_mib = saved.model.gcmf.kept_activations_mib;
    if cmp != saved {
        let section = if cmp.data != saved.data {
            "data"
        } else if cmp.model != saved.model {
            "model"
        } else {
            "train"
        };
        return Err(usage(format!(
            "--resume: the config's [{section}] differs from the run's {} (only train.epochs, train.gradient_checkpointing, train.checkpoint_every_steps, model.gcmf.kept_activations_mib and the datasets' root may change)",
            saved_path.display()
        )));
    }
    Ok(given)
}

/// Trains `cfg` into `opts.out`.
pub fn train(cfg: &RunConfig, opts: &TrainOptions) -> Result<TrainSummary, TrainError> {
    cfg.validate()?;
    // Held until training returns: a second trainer on this folder stops here.
    let _lock = RunLock::acquire(&opts.out)?;
    let mut record = None;
    let result = Run::start_or_resume(cfg, opts, &mut record).and_then(Run::train);
    if let Some(r) = record {
        r.finish(&result)?;
    }
    result
}

/// What one epoch's steps ended with.
enum EpochEnd {
    /// Every step ran; the learning rate of the last one.
    Done(f64),
    /// Ctrl-C, SIGTERM or `--stop-after-steps`: the checkpoint to report.
    Stopped(TrainError),
}

/// A run in progress: its data, devices, model, optimiser, schedule and loop state, and what it
/// writes beside them. [`Run::train`] goes through its phases: [`Run::run_epoch`] (the steps),
/// [`Run::validate`], [`Run::finish_epoch`] (record and checkpoint).
struct Run<'a> {
    cfg: &'a RunConfig,
    opts: &'a TrainOptions,
    cks: Checkpoints,
    config_toml: String,
    /// The devices as named (validation and prediction) and with autodiff (training).
    plain: Vec<Device>,
    devices: Vec<Device>,
    train_set: Arc<DepthDataset>,
    val_sources: Vec<Arc<dyn SampleSource>>,
    steps_per_epoch: usize,
    /// Taken out only for the optimiser step, which consumes it (so its tensors are updated in
    /// place where the backend can).
    model: Option<GaaTso>,
    optim: ModuleOptimizer,
    scheduler: MultiStepLr,
    state: TrainState,
    last_saved: Option<PathBuf>,
    best_saved: Option<PathBuf>,
    progress: TrainProgress,
    step_log: StepLog,
    /// `--tensorboard`'s event file.
    board: Option<EventWriter>,
    steps_this_run: u64,
    /// [`crate::run::step::FAULT_NAN_GRADIENT_ENV`], read once.
    fault_nan_gradient_at: Option<u64>,
}

/// What a resume on another number of devices than the run's last invocation means, if it
/// is one: the batch is split over the devices and their gradients summed, so the step is the
/// same one up to rounding (and, for a network with batch norm, statistics per device share
/// instead of per batch); the run goes on, but does not repeat an uninterrupted run bit for bit.
pub fn device_count_note(before: usize, now: usize) -> Option<String> {
    (before != now && before > 0).then(|| {
        format!(
            "note: resuming on {now} device(s) where the run last trained on {before}: each batch is now split \
             {now} ways, the same step up to rounding (batch-norm statistics per share), so the run goes on but \
             will not repeat an uninterrupted {before}-device run bit for bit"
        )
    })
}

impl<'a> Run<'a> {
    /// Checks the run folder, writes the resolved config, opens devices and data, builds the
    /// model, and with `--resume` loads the last checkpoint; starts `run.json`'s entry.
    fn start_or_resume(
        cfg: &'a RunConfig,
        opts: &'a TrainOptions,
        record: &mut Option<RunRecord>,
    ) -> Result<Self, TrainError> {
        let tc = &cfg.train;
        let cks = Checkpoints::new(&opts.out);
        let resume_from = Self::resume_point(&cks, opts)?;
        let config_toml = cfg.to_toml();
        write_bytes_atomic(&opts.out.join(checkpoint::CONFIG_FILE), config_toml.as_bytes())?;
        let (plain, devices) = Self::open_devices(cfg, opts)?;
        let (train_set, fingerprint) = Self::open_training_data(cfg)?;
        let val_sources: Vec<Arc<dyn SampleSource>> =
            cfg.data.validation().iter().map(|s| s.open().map(Arc::from)).collect::<Result<_, data::DataError>>()?;
        let steps_per_epoch = batches_per_epoch(train_set.len(), tc.batch_size);
        // Seeded, each part from its own sub-seed, so rows of an ablation that share a seed start
        // from the same image weights (a resumed run loads its checkpoint over these).
        let mut model = cfg.model.init_seeded(tc.seed, &devices[0]);
        let mut optim = Self::optimiser(cfg);
        let mut scheduler = MultiStepLr::new(tc.lr, tc.lr_gamma, &tc.lr_milestones, steps_per_epoch);
        let mut state = TrainState::new(tc.seed);
        let pretrained;
        if let Some(dir) = &resume_from {
            pretrained = None; // the checkpoint holds the weights
            state = Self::checked_state(cfg, opts, dir, &fingerprint)?;
            model = checkpoint::load_model(dir, model)?;
            optim = checkpoint::load_optim(dir, optim)?;
            checkpoint::load_scheduler(dir, &mut scheduler)?;
        } else if let Some(source) = &opts.init_from {
            if let Some(p) = &cfg.model.image.pretrained {
                return Err(TrainError::Usage(format!(
                    "--init-from {} gives every weight, and model.image.pretrained = {} the image branch's: \
                     drop one",
                    source.display(),
                    p.display()
                )));
            }
            (model, pretrained) = Self::init_from(source, model)?;
        } else {
            (model, pretrained) = Self::pretrained(cfg, model)?;
        }
        state.data_fingerprint = Some(fingerprint);
        let descriptions = opts.devices.iter().map(DeviceSpec::describe).collect();
        *record = Some(RunRecord::start(&opts.out, &config_toml, descriptions, state.step)?);
        let device_note = resume_from.as_ref().and_then(|_| {
            let before = record.as_ref()?.previous_devices()?.len();
            device_count_note(before, opts.devices.len())
        });
        let run = Self {
            cfg,
            opts,
            model: Some(model),
            optim,
            scheduler,
            step_log: StepLog::open(&opts.out, state.step)?,
            board: opts.tensorboard.as_ref().map(|d| EventWriter::create(d, state.step)).transpose()?,
            state,
            last_saved: resume_from.clone(),
            best_saved: cks.best()?,
            progress: TrainProgress::new(opts.progress, tc.epochs, steps_per_epoch, opts.log_every),
            cks,
            config_toml,
            plain,
            devices,
            train_set,
            val_sources,
            steps_per_epoch,
            steps_this_run: 0,
            fault_nan_gradient_at: crate::run::step::fault_nan_gradient_step(),
        };
        run.train_set.skip_log().set_sink(run.progress.sink());
        if resume_from.is_some() {
            let s = &run.state;
            let at = format!("epoch {}, batch {} (step {})", s.epoch + 1, s.batch, s.step);
            run.progress.line(&format!("resuming {} at {at}", opts.out.display()));
        }
        if let Some(line) = device_note {
            run.progress.line(&line);
        }
        if let Some(line) = pretrained {
            run.progress.line(&line);
        }
        if let Some(w) = single_cloud_warning(&cfg.model, tc.batch_size, run.devices.len()) {
            run.progress.line(&format!("warning: {w}"));
        }
        Ok(run)
    }

    /// A fresh run's image branch from `model.image.pretrained` when set, and the line that says so.
    fn pretrained(cfg: &RunConfig, model: GaaTso) -> Result<(GaaTso, Option<String>), TrainError> {
        let Some(path) = &cfg.model.image.pretrained else { return Ok((model, None)) };
        let (model, s) = model::image::pretrained::load_into_model(model, path)?;
        let notes: String = s.notes.iter().map(|n| format!("; {n}")).collect();
        let line = format!("pretrained: {} tensors from {} ({} skipped{notes})", s.loaded, path.display(), s.skipped);
        Ok((model, Some(line)))
    }

    /// A fresh run's whole network from `--init-from` (a run or checkpoint folder, or an
    /// exported `.safetensors`), and the line that says so. Every tensor must fit the run's
    /// configured model; the errors name the file (and, for an exported file, the tensors).
    fn init_from(source: &Path, model: GaaTso) -> Result<(GaaTso, Option<String>), TrainError> {
        let (model, from) = if infer::exported::is_exported(source) {
            let bytes = std::fs::read(source).map_err(|e| TrainError::checkpoint(source, e))?;
            let store = burn::store::SafetensorsStore::from_bytes(Some(bytes)).skip_enum_variants(true);
            let mut model = model;
            model::weight_check::load_pytorch_named(&mut model, store)
                .map_err(|m| TrainError::checkpoint(source, format!("does not fit the configured model: {m}")))?;
            (model, source.to_path_buf())
        } else {
            let dir = checkpoint::resolve(source)?;
            (checkpoint::load_model(&dir, model)?, dir)
        };
        let n = model.num_params();
        let line = format!("initialised from {} ({n} parameters; new optimiser and schedule)", from.display());
        Ok((model, Some(line)))
    }

    /// Adam with the config's β and ε (PyTorch's defaults unless changed).
    fn optimiser(cfg: &RunConfig) -> ModuleOptimizer {
        let tc = &cfg.train;
        AdamConfig::new().with_beta_1(tc.adam_beta1).with_beta_2(tc.adam_beta2).with_epsilon(tc.adam_epsilon).init()
    }

    /// The checkpoint `--resume` continues from; without `--resume`, a folder holding a run is
    /// refused.
    fn resume_point(cks: &Checkpoints, opts: &TrainOptions) -> Result<Option<PathBuf>, TrainError> {
        if opts.resume {
            let last = cks
                .last()?
                .ok_or_else(|| usage(format!("--resume: {} has no checkpoint to resume from", opts.out.display())))?;
            return Ok(Some(last));
        }
        if cks.last()?.is_some() {
            return Err(usage(format!(
                "{} already holds a run: pass --resume to continue it, or choose another --out",
                opts.out.display()
            )));
        }
        Ok(None)
    }

    /// The training set (augmented, with the unreadable-sample policy) and its fingerprint.
    fn open_training_data(cfg: &RunConfig) -> Result<(Arc<DepthDataset>, String), TrainError> {
        if cfg.data.train.is_empty() {
            return Err(data::DataError::config("data.train", "no training dataset in the config").into());
        }
        let source: Arc<dyn SampleSource> = Arc::from(open_all(&cfg.data.train)?);
        let fingerprint = data::source::fingerprint(source.as_ref());
        let set = DepthDataset::new(source, cfg.data.preprocess.clone())?
            .with_augmentation(cfg.data.augment.clone(), cfg.train.seed)?
            .with_on_unreadable(cfg.data.on_unreadable);
        Ok((Arc::new(set), fingerprint))
    }

    /// The loop state of checkpoint `dir`, once it is known to belong to this config and data.
    fn checked_state(
        cfg: &RunConfig,
        opts: &TrainOptions,
        dir: &Path,
        fingerprint: &str,
    ) -> Result<TrainState, TrainError> {
        let state = checkpoint::load_state(dir)?;
        if state.seed != cfg.train.seed {
            return Err(usage("--resume: train.seed differs from the checkpoint's"));
        }
        if let Some(saved) = state.data_fingerprint.as_ref().filter(|f| *f != fingerprint)
            && !opts.allow_changed_data
        {
            return Err(usage(format!(
                "--resume: the training data are not those of the checkpoint ({saved} then, {fingerprint} now); \
                 the epoch order and the learning-rate milestones depend on them. Pass --allow-changed-data \
                 to resume anyway"
            )));
        }
        Ok(state)
    }

    /// The devices as named and with autodiff; the first is the main one (model, optimiser,
    /// validation).
    fn open_devices(cfg: &RunConfig, opts: &TrainOptions) -> Result<(Vec<Device>, Vec<Device>), TrainError> {
        if opts.devices.is_empty() {
            return Err(crate::DeviceError::Empty.into());
        }
        let plain: Vec<Device> = opts.devices.iter().map(DeviceSpec::device).collect::<Result<_, _>>()?;
        let devices = plain.iter().map(|d| cfg.train.autodiff(d)).collect();
        Ok((plain, devices))
    }

    fn model(&self) -> &GaaTso {
        self.model.as_ref().expect("the model is back after each step")
    }

    /// What a checkpoint saves, borrowed at the moment it is written.
    fn snapshot(&self) -> Snapshot<'_> {
        Snapshot {
            model: self.model(),
            optim: &self.optim,
            scheduler: &self.scheduler,
            state: &self.state,
            config_toml: &self.config_toml,
        }
    }

    /// Saves the checkpoint of an interrupted run (named after its step) and returns the error
    /// that reports it.
    fn interrupted(&mut self) -> Result<TrainError, TrainError> {
        self.progress.clear();
        if let Some(board) = &mut self.board {
            board.flush()?;
        }
        let dir = self.cks.save(&format!("step-{:07}", self.state.step), &self.snapshot(), false)?;
        Ok(TrainError::Interrupted(dir))
    }

    /// The epochs left, each trained, validated and checkpointed.
    fn train(mut self) -> Result<TrainSummary, TrainError> {
        while self.state.epoch < self.cfg.train.epochs {
            let epoch = self.state.epoch;
            let last_lr = match self.run_epoch(epoch)? {
                EpochEnd::Done(lr) => lr,
                EpochEnd::Stopped(e) => return Err(e),
            };
            let val = match self.validate(epoch) {
                // Stopped during validation: the epoch's steps are all done and saved as a step
                // checkpoint; `--resume` validates the epoch again from there.
                Err(TrainError::Stopped) => return Err(self.interrupted()?),
                other => other?,
            };
            self.finish_epoch(epoch, val, last_lr)?;
        }
        self.progress.clear();
        if let Some(s) = self.train_set.skip_log().summary() {
            self.progress.line(&format!("warning: {s}"));
        }
        let last = self.last_saved.ok_or_else(|| usage("no epoch was trained"))?;
        Ok(TrainSummary { last, best: self.best_saved, history: self.state.history })
    }

    /// The steps of epoch `epoch` (from 0) from batch `state.batch` on, with the periodic step
    /// checkpoints.
    fn run_epoch(&mut self, epoch: usize) -> Result<EpochEnd, TrainError> {
        let tc = &self.cfg.train;
        let loader = LoaderOptions {
            batch_size: tc.batch_size,
            workers: self.cfg.data.num_workers,
            prefetch: tc.prefetch_batches,
            seed: tc.seed,
        };
        // Fresh points every epoch.
        let batcher = DepthBatcher::fixed(tc.num_points, tc.seed)
            .with_ground_truth_input(self.cfg.model.input_cloud == InputCloud::GroundTruth)
            .for_epoch(epoch);
        self.progress.start_epoch(epoch, self.state.batch);
        let mut last_lr = self.scheduler.current();
        let mut tick = Instant::now();
        for (b, samples) in EpochBatches::start(self.train_set.clone(), epoch, self.state.batch, loader) {
            let samples = samples?;
            let count = samples.len();
            let ctx = StepContext {
                loss: &tc.loss.image,
                lambda: tc.lambda,
                epoch: epoch + 1,
                batcher: &batcher,
                seed: mix(&[tc.seed, 0x9015E, epoch as u64, b as u64]),
            };
            let (losses, lr) = self.step(samples, &ctx, b)?;
            last_lr = lr;
            let seconds = tick.elapsed().as_secs_f64();
            tick = Instant::now();
            self.record_step(epoch, b, count, seconds, &losses, last_lr)?;
            let stop =
                self.opts.interrupt.load(Ordering::SeqCst) || self.opts.stop_after_steps == Some(self.steps_this_run);
            if stop {
                return Ok(EpochEnd::Stopped(self.interrupted()?));
            }
            let every = tc.checkpoint_every_steps;
            // An epoch's end saves its own checkpoint.
            if every > 0 && self.state.step.is_multiple_of(every) && self.state.batch < self.steps_per_epoch {
                let name = format!("step-{:07}", self.state.step);
                self.last_saved = Some(self.cks.save(&name, &self.snapshot(), false)?);
            }
        }
        Ok(EpochEnd::Done(last_lr))
    }

    /// One optimiser step on batch `b`, with the learning rate it used; a diverged network stops
    /// training with the batch named.
    fn step(
        &mut self,
        samples: Vec<data::Sample>,
        ctx: &StepContext,
        b: usize,
    ) -> Result<(StepLosses, f64), TrainError> {
        let last = self.last_saved.as_ref().map_or("none (no epoch finished)".to_string(), |d| d.display().to_string());
        let diverged =
            |what: String| TrainError::NonFinite { what, epoch: ctx.epoch, batch: b + 1, last: last.clone() };
        let (mut grads, losses) = match gradients(self.model(), samples, &self.devices, ctx) {
            Ok(r) => r,
            // The loss's neighbour search refuses NaN coordinates: the network has diverged.
            Err(TrainError::Model(e @ model::ModelError::NonFinite { .. })) => {
                return Err(diverged(format!("non-finite values inside the network ({e})")));
            }
            Err(TrainError::Geometry(e)) => {
                return Err(diverged(format!("non-finite values inside the network ({e})")));
            }
            Err(e) => return Err(e),
        };
        if self.fault_nan_gradient_at == Some(self.state.step + 1) {
            crate::run::step::poison_gradients(self.model(), &mut grads);
        }
        if !losses.is_finite() {
            return Err(diverged(format!("non-finite loss ({})", losses.total)));
        }
        if !gradients_are_finite(self.model(), &grads) {
            return Err(diverged(format!("non-finite gradients (with a finite loss, {})", losses.total)));
        }
        let lr = self.scheduler.step();
        let rates = crate::run::schedule::parameter_rates(lr, self.cfg.train.rezero_lr_factor);
        let model = self.model.take().expect("a model");
        self.model = Some(self.optim.step_multi(rates, model, grads));
        Ok((losses, lr))
    }

    /// Adds a step to the running sums, `steps.csv` and the progress display.
    fn record_step(
        &mut self,
        epoch: usize,
        b: usize,
        count: usize,
        seconds: f64,
        losses: &StepLosses,
        lr: f64,
    ) -> Result<(), TrainError> {
        let r = &mut self.state.running;
        r.total += losses.total * count as f64;
        r.image += losses.image * count as f64;
        r.point += losses.point * count as f64;
        r.point_floor += losses.point_floor * count as f64;
        for (sum, n) in r.neighbours.iter_mut().zip(losses.neighbours) {
            *sum += n * count as f64;
        }
        for (sum, z) in r.gates.iter_mut().zip(losses.gates) {
            *sum += z * count as f64;
        }
        r.samples += count;
        r.batches += 1;
        r.seconds += seconds;
        self.state.batch = b + 1;
        self.state.step += 1;
        self.steps_this_run += 1;
        let samples_per_second = count as f64 / seconds.max(1e-9);
        self.step_log.append(&StepRow {
            step: self.state.step,
            epoch: epoch + 1,
            batch: self.state.batch,
            loss: losses.total,
            image_loss: losses.image,
            point_loss: losses.point,
            lr,
            samples_per_second,
        })?;
        if let Some(board) = &mut self.board {
            let mut values = vec![("loss/total", losses.total), ("loss/image", losses.image)];
            if self.model.as_ref().is_some_and(|m| m.point.is_some()) {
                values.push(("loss/point", losses.point));
            }
            values.extend([("train/lr", lr), ("train/samples_per_s", samples_per_second)]);
            board.scalars(self.state.step, &values)?;
        }
        self.progress.step(&StepReport {
            epoch: epoch + 1,
            batch: self.state.batch,
            step: self.state.step,
            loss: losses.total,
            lr,
            samples_per_second,
        });
        Ok(())
    }

    /// Validation after epoch `epoch` (from 0) when due: every split, with the training's
    /// predictor and `train.val_panels` pictures under `RUN/val_panels/epoch-NNNN/`.
    fn validate(&mut self, epoch: usize) -> Result<Vec<ValRecord>, TrainError> {
        let tc = &self.cfg.train;
        let due = (epoch + 1).is_multiple_of(tc.val_every) || epoch + 1 == tc.epochs;
        if !due || self.val_sources.is_empty() {
            return Ok(Vec::new());
        }
        let predictor = Predictor::new(self.model().valid(), self.plain[0].clone(), tc.num_points, tc.seed);
        let source = PredictionSource::Model(Box::new(predictor));
        let eval = EvalOptions {
            protocol: tc.protocol,
            panels: tc.val_panels,
            // The same images every validated epoch, to watch the model improve.
            worst_panels: false,
            progress: false,
            batch_size: tc.batch_size,
            max_images: tc.val_max_images,
            stop: Some(self.opts.interrupt.clone()),
            save_predictions: None,
        };
        let panels = self.opts.out.join("val_panels").join(format!("epoch-{:04}", epoch + 1));
        let started = Instant::now();
        let mut val = Vec::new();
        for vs in &self.val_sources {
            self.progress.validating(epoch + 1, &vs.name());
            let r = evaluate_split(vs.clone(), &self.cfg.data.preprocess, &source, &eval, &panels)?;
            val.push(ValRecord { split: r.split, masked: r.masked, masked_images: r.masked_images, all: r.all });
        }
        self.progress.validated_for(started.elapsed());
        Ok(val)
    }

    /// Records epoch `epoch` (from 0), chooses the best checkpoint, saves the epoch's
    /// checkpoint, rewrites `metrics.csv` and `loss_curve.png`, and prints the epoch line.
    fn finish_epoch(&mut self, epoch: usize, val: Vec<ValRecord>, last_lr: f64) -> Result<(), TrainError> {
        let tc = &self.cfg.train;
        let r = std::mem::take(&mut self.state.running);
        let mean = |x: f64| if r.samples > 0 { x / r.samples as f64 } else { 0.0 };
        let record = EpochRecord {
            epoch: epoch + 1,
            lr: last_lr,
            loss: mean(r.total),
            image_loss: mean(r.image),
            point_loss: mean(r.point),
            samples: r.samples,
            seconds: r.seconds,
            val: val.clone(),
            point_loss_floor: mean(r.point_floor),
            neighbours: r.neighbours.map(mean),
            gates: r.gates.map(mean),
            fusion: crate::run::history::FusionState::of(self.model()),
        };
        let (choice, warning) = choose_best(epoch + 1, val.first(), self.state.best.as_ref());
        if let Some(w) = warning {
            self.progress.line(&format!("warning: {w}"));
        }
        let is_best = matches!(choice, BestChoice::New(_));
        if let BestChoice::New(b) = choice {
            self.state.best = Some(b);
        }
        self.state.history.push(record.clone());
        self.state.epoch = epoch + 1;
        self.state.batch = 0;
        self.state.running = RunningLoss::default();
        let dir = self.cks.save(&format!("epoch-{:04}", epoch + 1), &self.snapshot(), is_best)?;
        if is_best {
            self.best_saved = Some(dir.clone());
        }
        self.last_saved = Some(dir);
        if let Some(board) = &mut self.board {
            board.scalars(self.state.step, &epoch_scalars(&record))?;
            board.flush()?;
        }
        write_csv(&self.opts.out.join("metrics.csv"), &self.state.history)?;
        write_curve(&self.opts.out.join("loss_curve.png"), &self.state.history, tc.epochs)?;
        let val_text = val.first().map_or(String::new(), |v| {
            format!(
                "  val {} RMSE {:.4} MAE {:.4} δ1.05 {:.1}%",
                v.split, v.masked.rmse, v.masked.mae, v.masked.delta_105
            )
        });
        self.progress.line(&format!(
            "epoch {}/{}  loss {:.5}  lr {:.1e}  {:.2} samples/s{val_text}{}",
            epoch + 1,
            tc.epochs,
            record.loss,
            record.lr,
            record.samples as f64 / record.seconds.max(1e-9),
            if is_best { "  (best)" } else { "" }
        ));
        if self.model().point.is_some() {
            self.progress.line(&diagnostics_line(&record));
        }
        self.progress.end_epoch(self.state.epoch);
        Ok(())
    }
}

/// An epoch's TensorBoard scalars: its mean losses and each validated split's metrics.
fn epoch_scalars(r: &EpochRecord) -> Vec<(String, f64)> {
    let mut v = vec![("epoch/loss".to_string(), r.loss), ("epoch/image_loss".to_string(), r.image_loss)];
    if r.point_loss_floor > 0.0 || r.point_loss > 0.0 {
        v.push(("epoch/point_loss".to_string(), r.point_loss));
    }
    for s in &r.val {
        let m = s.masked;
        let tags = [
            ("object_rmse", m.rmse),
            ("object_mae", m.mae),
            ("object_rel", m.rel),
            ("object_delta_1.05", m.delta_105),
            ("object_delta_1.10", m.delta_110),
            ("object_delta_1.25", m.delta_125),
            ("all_rmse", s.all.rmse),
        ];
        v.extend(tags.into_iter().map(|(name, value)| (format!("val/{}/{name}", s.split), value)));
    }
    v
}

/// The epoch's point-branch diagnostics: `L_P` beside its zero-move floor, ACA's in-ball
/// neighbours and GCMF's mean update gate per fused stage, and how far the fusion paths have
/// left the identity.
fn diagnostics_line(r: &EpochRecord) -> String {
    let mut s = format!("  L_P {:.3} (zero-move floor {:.3})", r.point_loss, r.point_loss_floor);
    let names = ["1/4", "1/2", "1/1"];
    let fused: Vec<String> =
        r.neighbours.iter().zip(names).filter(|(n, _)| **n > 0.0).map(|(n, name)| format!("{name} {n:.1}")).collect();
    if !fused.is_empty() {
        s += &format!("  ACA in-ball neighbours {}", fused.join(", "));
    }
    let gates: Vec<String> =
        r.gates.iter().zip(names).filter(|(z, _)| **z > 0.0).map(|(z, name)| format!("{name} {z:.3}")).collect();
    if !gates.is_empty() {
        s += &format!("  GCMF mean update gate {}", gates.join(", "));
    }
    let fusion = r.fusion.summary();
    if !fusion.is_empty() {
        s += &format!("  {fusion}");
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The memory knobs may change on `--resume`; the model may not.
    #[test]
    fn a_resume_may_change_the_kept_activations_but_not_the_model() {
        let dir = tempfile::tempdir().unwrap();
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/ablation_starts.toml");
        let saved = RunConfig::load(&path).unwrap();
        std::fs::write(dir.path().join(checkpoint::CONFIG_FILE), saved.to_toml()).unwrap();
        let mut given = saved.clone();
        given.model.gcmf.kept_activations_mib = 0;
        given.train.gradient_checkpointing = !given.train.gradient_checkpointing;
        let cfg = resume_config(dir.path(), Some(given.clone())).expect("memory knobs may change");
        assert_eq!(cfg, given);
        let mut other = saved;
        other.model.gcmf.heads = 2;
        let e = resume_config(dir.path(), Some(other)).unwrap_err();
        assert!(e.to_string().contains("[model]"), "{e}");
    }
}
