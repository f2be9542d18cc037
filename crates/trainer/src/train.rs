//! The training loop behind `gaa-train` (README, "Training"): Adam with the paper's multi-step schedule,
//! validation after each epoch, `metrics.csv` and `loss_curve.png`, checkpoints after each
//! epoch (last and best kept) and on interruption, `--resume` from the last one.
//!
//! Run folder:
//! ```text
//! RUN/config.toml       the resolved config (every default written out)
//! RUN/metrics.csv       one row per epoch
//! RUN/steps.csv         one row per optimiser step (crate::run_record)
//! RUN/run.json          one entry per invocation: version, commit, command, devices, times, end
//! RUN/val_panels/epoch-NNNN/<split>/NNNN.png   the first `train.val_panels` images
//! RUN/loss_curve.png    training loss and validation RMSE per epoch
//! RUN/checkpoints/      see crate::checkpoint
//! ```

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use burn::module::Module;
use burn::optim::AdamConfig;
use burn::optim::lr_scheduler::LrScheduler;
use burn::tensor::Device;
use data::atomic::write_bytes_atomic;
use data::seed::mix;
use data::{DepthBatcher, DepthDataset, SampleSource, open_all};

use crate::checkpoint::{self, BestChoice, Checkpoints, RunningLoss, Snapshot, TrainState, choose_best};
use crate::config::RunConfig;
use crate::device::DeviceSpec;
use crate::error::TrainError;
use crate::eval::{EvalOptions, PredictionSource, evaluate_split};
use crate::history::{EpochRecord, ValRecord, write_csv, write_curve};
use crate::loader::{EpochBatches, LoaderOptions, batches_per_epoch};
use crate::predict::Predictor;
use crate::progress::{ProgressMode, StepReport, TrainProgress};
use crate::run_lock::RunLock;
use crate::run_record::{RunRecord, StepLog, StepRow};
use crate::schedule::MultiStepLr;
use crate::step::{StepContext, gradients, gradients_are_finite};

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

fn config_error(msg: impl Into<String>) -> TrainError {
    TrainError::Config(msg.into())
}

/// The config to use for `--resume`: the run's saved one; a config given on the command line
/// must match it except for `train.epochs` (which may grow to extend a finished run),
/// `train.gradient_checkpointing` (which changes memory, not results) and
/// `train.checkpoint_every_steps` (which changes only how often a checkpoint is saved).
pub fn resume_config(run: &Path, given: Option<RunConfig>) -> Result<RunConfig, TrainError> {
    let saved_path = run.join(checkpoint::CONFIG_FILE);
    let saved = RunConfig::load(&saved_path).map_err(TrainError::Config)?;
    let Some(given) = given else { return Ok(saved) };
    let mut cmp = given.clone();
    cmp.train.epochs = saved.train.epochs;
    cmp.train.gradient_checkpointing = saved.train.gradient_checkpointing;
    cmp.train.checkpoint_every_steps = saved.train.checkpoint_every_steps;
    if cmp != saved {
        let section = if cmp.data != saved.data {
            "data"
        } else if cmp.model != saved.model {
            "model"
        } else {
            "train"
        };
        return Err(config_error(format!(
            "--resume: the config's [{section}] differs from the run's {} (only train.epochs, train.gradient_checkpointing and train.checkpoint_every_steps may change)",
            saved_path.display()
        )));
    }
    Ok(given)
}

/// Saves the checkpoint of an interrupted run (named after its step) and returns the error
/// that reports it.
fn interrupted(cks: &Checkpoints, snap: &Snapshot) -> Result<TrainError, TrainError> {
    let dir = cks.save(&format!("step-{:07}", snap.state.step), snap, false)?;
    Ok(TrainError::Interrupted(dir))
}

/// Trains `cfg` into `opts.out`.
pub fn train(cfg: &RunConfig, opts: &TrainOptions) -> Result<TrainSummary, TrainError> {
    cfg.validate().map_err(TrainError::Config)?;
    // Held until training returns: a second trainer on this folder stops here.
    let _lock = RunLock::acquire(&opts.out)?;
    let mut record = None;
    let result = train_locked(cfg, opts, &mut record);
    if let Some(r) = record {
        r.finish(&result)?;
    }
    result
}

/// [`train`] once the run folder is locked; starts `run.json`'s entry in `record`.
fn train_locked(
    cfg: &RunConfig,
    opts: &TrainOptions,
    record: &mut Option<RunRecord>,
) -> Result<TrainSummary, TrainError> {
    let tc = &cfg.train;
    let cks = Checkpoints::new(&opts.out);
    let resume_from = if opts.resume {
        Some(cks.last()?.ok_or_else(|| {
            config_error(format!("--resume: {} has no checkpoint to resume from", opts.out.display()))
        })?)
    } else {
        if cks.last()?.is_some() {
            return Err(config_error(format!(
                "{} already holds a run: pass --resume to continue it, or choose another --out",
                opts.out.display()
            )));
        }
        None
    };
    let config_toml = cfg.to_toml();
    write_bytes_atomic(&opts.out.join(checkpoint::CONFIG_FILE), config_toml.as_bytes())?;

    // Devices: the first is the main one (model, optimiser, validation).
    if opts.devices.is_empty() {
        return Err(crate::DeviceError::Empty.into());
    }
    let plain: Vec<Device> = opts.devices.iter().map(DeviceSpec::device).collect::<Result<_, _>>()?;
    let devices: Vec<Device> = plain.iter().map(|d| cfg.train.autodiff(d)).collect();

    // Data.
    if cfg.data.train.is_empty() {
        return Err(data::DataError::config("data.train", "no training dataset in the config").into());
    }
    let train_source: Arc<dyn SampleSource> = Arc::from(open_all(&cfg.data.train)?);
    let train_set = Arc::new(
        DepthDataset::new(train_source.clone(), cfg.data.preprocess.clone())?
            .with_augmentation(cfg.data.augment.clone(), tc.seed)?
            .with_on_unreadable(cfg.data.on_unreadable),
    );
    let val_sources: Vec<Arc<dyn SampleSource>> =
        cfg.data.validation().iter().map(|s| s.open().map(Arc::from)).collect::<Result<_, data::DataError>>()?;
    let n = train_source.len();
    let steps_per_epoch = batches_per_epoch(n, tc.batch_size);
    let fingerprint = data::source::fingerprint(train_source.as_ref());

    // Model, optimiser, schedule, state.
    let mut model = cfg.model.init(&devices[0]);
    let mut optim =
        AdamConfig::new().with_beta_1(tc.adam_beta1).with_beta_2(tc.adam_beta2).with_epsilon(tc.adam_epsilon).init();
    let mut scheduler = MultiStepLr::new(tc.lr, tc.lr_gamma, &tc.lr_milestones, steps_per_epoch);
    let mut state = TrainState::new(tc.seed);
    if let Some(dir) = &resume_from {
        state = checkpoint::load_state(dir)?;
        if state.seed != tc.seed {
            return Err(config_error("--resume: train.seed differs from the checkpoint's"));
        }
        if let Some(saved) = state.data_fingerprint.as_ref().filter(|f| **f != fingerprint)
            && !opts.allow_changed_data
        {
            return Err(config_error(format!(
                "--resume: the training data are not those of the checkpoint ({saved} then, {fingerprint} now); \
                 the epoch order and the learning-rate milestones depend on them. Pass --allow-changed-data \
                 to resume anyway"
            )));
        }
        model = checkpoint::load_model(dir, model)?;
        optim = checkpoint::load_optim(dir, optim)?;
        checkpoint::load_scheduler(dir, &mut scheduler)?;
    }
    state.data_fingerprint = Some(fingerprint);
    let descriptions = opts.devices.iter().map(DeviceSpec::describe).collect();
    *record = Some(RunRecord::start(&opts.out, &config_toml, descriptions, state.step)?);
    let mut step_log = StepLog::open(&opts.out, state.step)?;
    let last_name = |dir: &Option<PathBuf>| {
        dir.as_ref().map_or("none (no epoch finished)".to_string(), |d| d.display().to_string())
    };
    let mut last_saved = resume_from.clone();
    let mut best_saved = cks.best()?;

    let mut progress = TrainProgress::new(opts.progress, tc.epochs, steps_per_epoch, opts.log_every);
    train_set.skip_log().set_sink(progress.sink());
    if resume_from.is_some() {
        progress.line(&format!(
            "resuming {} at epoch {}, batch {} (step {})",
            opts.out.display(),
            state.epoch + 1,
            state.batch,
            state.step
        ));
    }
    let batcher = DepthBatcher::fixed(tc.num_points, tc.seed);
    let loader = LoaderOptions {
        batch_size: tc.batch_size,
        workers: cfg.data.num_workers,
        prefetch: tc.prefetch_batches,
        seed: tc.seed,
    };
    let mut steps_this_run = 0u64;
    // What a checkpoint saves, borrowed at the moment it is written.
    macro_rules! snapshot {
        () => {
            Snapshot { model: &model, optim: &optim, scheduler: &scheduler, state: &state, config_toml: &config_toml }
        };
    }

    while state.epoch < tc.epochs {
        let epoch = state.epoch;
        let epoch_batcher = batcher.for_epoch(epoch); // fresh points every epoch
        progress.start_epoch(epoch, state.batch);
        let mut last_lr = scheduler.current();
        let mut tick = Instant::now();
        for (b, samples) in EpochBatches::start(train_set.clone(), epoch, state.batch, loader) {
            let samples = samples?;
            let count = samples.len();
            let ctx = StepContext {
                loss: &tc.loss.image,
                lambda: tc.lambda,
                epoch: epoch + 1,
                batcher: &epoch_batcher,
                seed: mix(&[tc.seed, 0x9015E, epoch as u64, b as u64]),
            };
            let diverged = |what: String| TrainError::NonFinite {
                what,
                epoch: epoch + 1,
                batch: b + 1,
                last: last_name(&last_saved),
            };
            let (grads, losses) = match gradients(&model, samples, &devices, &ctx) {
                Ok(r) => r,
                // The neighbour searches refuse NaN coordinates: the network has diverged.
                Err(TrainError::Geometry(e)) => {
                    return Err(diverged(format!("non-finite values inside the network ({e})")));
                }
                Err(e) => return Err(e),
            };
            if !losses.is_finite() {
                return Err(diverged(format!("non-finite loss ({})", losses.total)));
            }
            if !gradients_are_finite(&model, &grads) {
                return Err(diverged(format!("non-finite gradients (with a finite loss, {})", losses.total)));
            }
            last_lr = scheduler.step();
            model = optim.step_multi(last_lr, model, grads);
            let seconds = tick.elapsed().as_secs_f64();
            tick = Instant::now();
            let r = &mut state.running;
            r.total += losses.total * count as f64;
            r.image += losses.image * count as f64;
            r.point += losses.point * count as f64;
            r.samples += count;
            r.batches += 1;
            r.seconds += seconds;
            state.batch = b + 1;
            state.step += 1;
            steps_this_run += 1;
            step_log.append(&StepRow {
                step: state.step,
                epoch: epoch + 1,
                batch: state.batch,
                loss: losses.total,
                image_loss: losses.image,
                point_loss: losses.point,
                lr: last_lr,
                samples_per_second: count as f64 / seconds.max(1e-9),
            })?;
            progress.step(&StepReport {
                epoch: epoch + 1,
                batch: state.batch,
                step: state.step,
                loss: losses.total,
                lr: last_lr,
                samples_per_second: count as f64 / seconds.max(1e-9),
            });
            let stop = opts.interrupt.load(Ordering::SeqCst) || opts.stop_after_steps == Some(steps_this_run);
            let periodic = tc.checkpoint_every_steps > 0
                && state.step.is_multiple_of(tc.checkpoint_every_steps)
                && state.batch < steps_per_epoch; // an epoch's end saves its own checkpoint
            if periodic && !stop {
                let snap = snapshot!();
                last_saved = Some(cks.save(&format!("step-{:07}", state.step), &snap, false)?);
            }
            if stop {
                let snap = snapshot!();
                progress.clear();
                return Err(interrupted(&cks, &snap)?);
            }
        }

        // The epoch is done: validate, record, checkpoint.
        let validate = (epoch + 1).is_multiple_of(tc.val_every) || epoch + 1 == tc.epochs;
        let mut val = Vec::new();
        if validate && !val_sources.is_empty() {
            let predictor = Predictor::new(model.valid(), plain[0].clone(), tc.num_points, tc.seed);
            let source = PredictionSource::Model(Box::new(predictor));
            let eval = EvalOptions {
                protocol: tc.protocol,
                panels: tc.val_panels,
                progress: false,
                batch_size: tc.batch_size,
                max_images: tc.val_max_images,
                stop: Some(opts.interrupt.clone()),
                save_predictions: None,
            };
            let started = Instant::now();
            for vs in &val_sources {
                progress.validating(epoch + 1, &vs.name());
                let panels = opts.out.join("val_panels").join(format!("epoch-{:04}", epoch + 1));
                let r = match evaluate_split(vs.clone(), &cfg.data.preprocess, &source, &eval, &panels) {
                    Ok(r) => r,
                    // Stopped during validation: the epoch's steps are all done and saved as a
                    // step checkpoint; `--resume` validates the epoch again from there.
                    Err(TrainError::Stopped) => {
                        let snap = snapshot!();
                        progress.clear();
                        return Err(interrupted(&cks, &snap)?);
                    }
                    Err(e) => return Err(e),
                };
                val.push(ValRecord { split: r.split, masked: r.masked, masked_images: r.masked_images, all: r.all });
            }
            progress.validated_for(started.elapsed());
        }
        let r = std::mem::take(&mut state.running);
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
        };
        let (choice, warning) = choose_best(epoch + 1, val.first(), state.best.as_ref());
        if let Some(w) = warning {
            progress.line(&format!("warning: {w}"));
        }
        let is_best = matches!(choice, BestChoice::New(_));
        if let BestChoice::New(b) = choice {
            state.best = Some(b);
        }
        state.history.push(record.clone());
        state.epoch = epoch + 1;
        state.batch = 0;
        state.running = RunningLoss::default();
        let snap = snapshot!();
        let dir = cks.save(&format!("epoch-{:04}", epoch + 1), &snap, is_best)?;
        if is_best {
            best_saved = Some(dir.clone());
        }
        last_saved = Some(dir);
        write_csv(&opts.out.join("metrics.csv"), &state.history)?;
        write_curve(&opts.out.join("loss_curve.png"), &state.history, tc.epochs)?;
        let val_text = val.first().map_or(String::new(), |v| {
            format!(
                "  val {} RMSE {:.4} MAE {:.4} δ1.05 {:.1}%",
                v.split, v.masked.rmse, v.masked.mae, v.masked.delta_105
            )
        });
        progress.line(&format!(
            "epoch {}/{}  loss {:.5}  lr {:.1e}  {:.2} samples/s{val_text}{}",
            epoch + 1,
            tc.epochs,
            record.loss,
            record.lr,
            record.samples as f64 / record.seconds.max(1e-9),
            if is_best { "  (best)" } else { "" }
        ));
        progress.end_epoch(state.epoch);
    }
    progress.clear();
    if let Some(s) = train_set.skip_log().summary() {
        progress.line(&format!("warning: {s}"));
    }
    let last = last_saved.ok_or_else(|| config_error("no epoch was trained"))?;
    Ok(TrainSummary { last, best: best_saved, history: state.history })
}
