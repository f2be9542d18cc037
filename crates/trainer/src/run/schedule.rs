//! The paper's learning-rate schedule (docs/usage.md, "Training"): PyTorch's `MultiStepLR`, which burn 0.22 lacks.
//! The rate is `lr · γ^m`, m = the number of milestones already reached; milestones are given
//! in epochs and converted to optimiser steps with the number of batches per epoch (burn's
//! schedulers count steps, not epochs).

use burn::optim::LearningRate;
use burn::optim::lr_scheduler::{LrScheduler, LrSchedulerRecord};

/// `MultiStepLR` as a burn [`LrScheduler`]: its state (the step counter) goes into the
/// checkpoint through [`LrScheduler::to_record`].
#[derive(Clone, Debug, PartialEq)]
pub struct MultiStepLr {
    base: LearningRate,
    gamma: f64,
    /// Milestones in optimiser steps, increasing.
    milestones: Vec<u64>,
    /// Steps taken so far.
    step: u64,
}

impl MultiStepLr {
    /// Milestones in epochs (counted from 0), `steps_per_epoch` ≥ 1.
    pub fn new(base: LearningRate, gamma: f64, milestone_epochs: &[usize], steps_per_epoch: usize) -> Self {
        let spe = steps_per_epoch.max(1) as u64;
        Self { base, gamma, milestones: milestone_epochs.iter().map(|&e| e as u64 * spe).collect(), step: 0 }
    }

    /// The rate the next [`LrScheduler::step`] returns, without advancing.
    pub fn current(&self) -> LearningRate {
        let reached = self.milestones.iter().filter(|&&m| self.step >= m).count();
        self.base * self.gamma.powi(reached as i32)
    }

    /// Steps taken so far.
    pub fn steps_taken(&self) -> u64 {
        self.step
    }
}

const STEP_KEY: &str = "step";

impl LrScheduler for MultiStepLr {
    fn step(&mut self) -> LearningRate {
        let lr = self.current();
        self.step += 1;
        lr
    }

    fn to_record(&self) -> LrSchedulerRecord {
        LrSchedulerRecord::new().with_scalar(STEP_KEY, self.step)
    }

    fn load_record(&mut self, record: LrSchedulerRecord) {
        if let Some(step) = record.scalar::<u64>(STEP_KEY) {
            self.step = step;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_schedule_in_steps() {
        // 3 batches per epoch, milestones at epochs 5, 15, 25, 35.
        let mut s = MultiStepLr::new(1e-3, 0.2, &[5, 15, 25, 35], 3);
        let lrs: Vec<f64> = (0..40 * 3).map(|_| s.step()).collect();
        let at = |epoch: usize| lrs[epoch * 3];
        assert_eq!(at(0), 1e-3);
        assert_eq!(at(4), 1e-3);
        assert_eq!(lrs[5 * 3 - 1], 1e-3, "the last step of epoch 4");
        assert!((at(5) - 2e-4).abs() < 1e-15);
        assert!((at(15) - 4e-5).abs() < 1e-15);
        assert!((at(25) - 8e-6).abs() < 1e-15);
        assert!((at(39) - 1.6e-6).abs() < 1e-15);
    }

    #[test]
    fn record_round_trip_continues_the_schedule() {
        let mut a = MultiStepLr::new(1.0, 0.5, &[1, 2], 2);
        a.step();
        a.step();
        a.step();
        let bytes = a.to_record().into_bytes().unwrap();
        let mut b = MultiStepLr::new(1.0, 0.5, &[1, 2], 2);
        b.load_record(LrSchedulerRecord::from_bytes(bytes).unwrap());
        assert_eq!(b.steps_taken(), 3);
        assert_eq!(a.step(), b.step());
        assert_eq!(b.step(), 0.25);
    }
}
