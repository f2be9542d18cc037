//! What `gaa-train` tells the user while it runs: live progress bars on a terminal, plain log
//! lines when stderr goes to a file or a pipe (`nohup`, Slurm, `2>log`), or only the epoch lines
//! with `--quiet`.
//!
//! indicatif draws nothing when stderr is not a terminal, and `MultiProgress::println` then prints
//! nothing either, so the choice is made here rather than left to the bars.

use std::io::IsTerminal;
use std::sync::Arc;
use std::time::{Duration, Instant};

use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};

/// How progress is shown.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ProgressMode {
    /// Live bars on stderr (a terminal); messages are printed above them.
    Bars,
    /// Plain lines on stderr: one every `log_every` steps, one per validation and per epoch.
    Lines,
    /// Only the epoch lines, on stdout (`--quiet`).
    Quiet,
}

impl ProgressMode {
    /// Bars on a terminal, lines otherwise; `Quiet` when asked.
    pub fn detect(quiet: bool) -> Self {
        if quiet {
            Self::Quiet
        } else if std::io::stderr().is_terminal() {
            Self::Bars
        } else {
            Self::Lines
        }
    }
}

/// Where messages go that other threads print while the bars are live (the loader's skip
/// warnings): through the bars, so a warning does not tear a bar apart.
pub type MessageSink = Arc<dyn Fn(&str) + Send + Sync>;

/// One training step as the progress display sees it.
pub struct StepReport {
    /// The epoch in progress, from 1.
    pub epoch: usize,
    /// Batches of this epoch done, from 1.
    pub batch: usize,
    /// Optimiser steps of the run so far.
    pub step: u64,
    pub loss: f64,
    pub lr: f64,
    pub samples_per_second: f64,
}

/// The progress display of one training run.
pub struct TrainProgress {
    mode: ProgressMode,
    multi: MultiProgress,
    epoch_bar: ProgressBar,
    batch_bar: ProgressBar,
    epochs: usize,
    steps_per_epoch: usize,
    log_every: u64,
    /// Steps and time of this invocation, for the ETA of the log lines.
    started: Instant,
    first_step: Option<u64>,
    /// Time spent validating in this invocation, which the step rate must not include.
    validating: Duration,
}

fn bar_style(template: &str) -> ProgressStyle {
    ProgressStyle::with_template(template).expect("static template").progress_chars("=> ")
}

/// `h:mm:ss`.
pub fn clock(d: Duration) -> String {
    let s = d.as_secs();
    format!("{}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
}

impl TrainProgress {
    /// A display for `epochs` epochs of `steps_per_epoch` steps; in `Lines` mode a step line
    /// every `log_every` steps (0: none).
    pub fn new(mode: ProgressMode, epochs: usize, steps_per_epoch: usize, log_every: u64) -> Self {
        let target =
            if mode == ProgressMode::Bars { ProgressDrawTarget::stderr() } else { ProgressDrawTarget::hidden() };
        let multi = MultiProgress::with_draw_target(target);
        let epoch_bar = multi.add(ProgressBar::new(epochs as u64));
        epoch_bar.set_style(bar_style("epoch {pos}/{len} [{bar:24}] {elapsed_precise} (eta {eta}) {msg}"));
        let batch_bar = multi.add(ProgressBar::new(steps_per_epoch as u64));
        batch_bar.set_style(bar_style("batch {pos}/{len} [{bar:24}] {msg}"));
        Self {
            mode,
            multi,
            epoch_bar,
            batch_bar,
            epochs,
            steps_per_epoch,
            log_every,
            started: Instant::now(),
            first_step: None,
            validating: Duration::ZERO,
        }
    }

    pub fn mode(&self) -> ProgressMode {
        self.mode
    }

    /// A message for the user: above the bars, on stderr in `Lines` mode, on stdout in `Quiet`.
    pub fn line(&self, text: &str) {
        match self.mode {
            ProgressMode::Bars => {
                let _ = self.multi.println(text);
            }
            ProgressMode::Lines => eprintln!("{text}"),
            ProgressMode::Quiet => println!("{text}"),
        }
    }

    /// A warning from any thread (stderr in every mode, through the bars when they are live).
    pub fn sink(&self) -> MessageSink {
        let multi = self.multi.clone();
        let bars = self.mode == ProgressMode::Bars;
        Arc::new(move |text: &str| {
            if bars {
                multi.suspend(|| eprintln!("{text}"));
            } else {
                eprintln!("{text}");
            }
        })
    }

    /// The start of an epoch (`epoch` from 0) at batch `batch`.
    pub fn start_epoch(&self, epoch: usize, batch: usize) {
        self.epoch_bar.set_position(epoch as u64);
        self.batch_bar.set_position(batch as u64);
        self.batch_bar.reset_eta();
    }

    /// After each optimiser step.
    pub fn step(&mut self, r: &StepReport) {
        let first = *self.first_step.get_or_insert(r.step - 1);
        self.batch_bar.set_position(r.batch as u64);
        self.batch_bar
            .set_message(format!("loss {:.4}  lr {:.1e}  {:.2} samples/s", r.loss, r.lr, r.samples_per_second));
        if self.mode != ProgressMode::Lines || self.log_every == 0 || !r.step.is_multiple_of(self.log_every) {
            return;
        }
        let done = r.step - first;
        let total = (self.epochs * self.steps_per_epoch) as u64;
        let per_step = self.started.elapsed().saturating_sub(self.validating).as_secs_f64() / done.max(1) as f64;
        let eta = Duration::from_secs_f64(per_step * total.saturating_sub(r.step) as f64);
        eprintln!(
            "epoch {}/{}  batch {}/{}  step {}  loss {:.5}  lr {:.1e}  {:.2} samples/s  eta {}",
            r.epoch,
            self.epochs,
            r.batch,
            self.steps_per_epoch,
            r.step,
            r.loss,
            r.lr,
            r.samples_per_second,
            clock(eta)
        );
    }

    /// Validation of epoch `epoch` (from 1) on `split` begins.
    pub fn validating(&self, epoch: usize, split: &str) {
        self.batch_bar.set_message(format!("validating on {split}"));
        if self.mode == ProgressMode::Lines {
            eprintln!("epoch {epoch}/{}: validating on {split}", self.epochs);
        }
    }

    /// Adds `d` to the validation time (left out of the step rate).
    pub fn validated_for(&mut self, d: Duration) {
        self.validating += d;
    }

    /// After an epoch's checkpoint: `epochs_done` epochs are finished.
    pub fn end_epoch(&self, epochs_done: usize) {
        self.epoch_bar.set_position(epochs_done as u64);
    }

    /// Removes the bars (before a final message or an error).
    pub fn clear(&self) {
        self.multi.clear().ok();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clock_formats_hours_minutes_seconds() {
        assert_eq!(clock(Duration::from_secs(0)), "0:00:00");
        assert_eq!(clock(Duration::from_secs(3725)), "1:02:05");
        assert_eq!(clock(Duration::from_secs(90_061)), "25:01:01");
    }

    #[test]
    fn quiet_wins_over_a_terminal() {
        assert_eq!(ProgressMode::detect(true), ProgressMode::Quiet);
    }
}
