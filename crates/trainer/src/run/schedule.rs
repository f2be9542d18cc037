//! The paper's learning-rate schedule (docs/usage.md, "Training"): PyTorch's `MultiStepLR`, which burn 0.22 lacks.
//! The rate is `lr · γ^m`, m = the number of milestones already reached; milestones are given
//! in epochs and converted to optimiser steps with the number of batches per epoch (burn's
//! schedulers count steps, not epochs).

use burn::module::ParamGroup;
use burn::optim::LearningRate;
use burn::optim::lr_scheduler::module_lr_scheduler::{ModuleLearningRate, ModuleLrScheduler};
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

/// The rate of each parameter for one step at the scheduled rate `lr`: `lr` for all, except
/// GCMF's ReZero scales, which get `lr · rezero_factor` (`train.rezero_lr_factor`; they are
/// the parameters whose path names [`model::fusion::gcmf::REZERO_FIELD`]).
pub fn parameter_rates(lr: LearningRate, rezero_factor: f64) -> ModuleLearningRate {
    if rezero_factor == 1.0 {
        return lr.into();
    }
    let rezero = ParamGroup::from_predicate(model::fusion::gcmf::REZERO_FIELD);
    // Constant schedules (a rate is one) stepped once: the only public way to build a policy
    // with groups.
    ModuleLrScheduler::new(lr).with_group(rezero, lr * rezero_factor).step()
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

    /// The rate each parameter of a real GAA-TSO (ReZero start, GCMF at all three stages) gets,
    /// found by its path as the optimiser walks the module: ×10 for the three α, the rate
    /// itself for everything else.
    #[test]
    fn rezero_scales_and_only_they_get_the_factor() {
        use burn::module::{Module, ModuleVisitor, Param};
        use burn::tensor::Tensor;
        struct Rates {
            path: Vec<String>,
            policy: ModuleLearningRate,
            seen: Vec<(String, f64)>,
        }
        impl ModuleVisitor for Rates {
            fn enter_module(&mut self, name: &str, _container: &str) {
                self.path.push(name.to_string());
            }
            fn exit_module(&mut self, _name: &str, _container: &str) {
                self.path.pop();
            }
            fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
                let path = self.path.join(".");
                let lr = self.policy.lr_from_param(param.id, Some(&path));
                self.seen.push((path, lr));
            }
        }
        let cfg = model::GaaTsoConfig {
            image: model::image::ImageBranchConfig {
                encoder: model::image::EncoderKind::Msgchn,
                width: 8,
                pretrained: None,
            },
            fusion_start: model::fusion::FusionStart::Rezero,
            ..Default::default()
        };
        let net = cfg.init(&burn::tensor::Device::flex());
        let mut v = Rates { path: vec![], policy: parameter_rates(1e-3, 10.0), seen: vec![] };
        net.visit(&mut v);
        let fast: Vec<&String> = v.seen.iter().filter(|(_, lr)| *lr == 1e-2).map(|(p, _)| p).collect();
        assert_eq!(fast.len(), 3, "one alpha per GCMF stage: {fast:?}");
        assert!(fast.iter().all(|p| p.ends_with(model::fusion::gcmf::REZERO_FIELD)), "{fast:?}");
        assert!(v.seen.iter().all(|(_, lr)| *lr == 1e-2 || *lr == 1e-3));
        assert!(v.seen.len() > 100, "every parameter visited");
        let plain = parameter_rates(1e-3, 1.0);
        assert!(v.seen.len() == 3 + v.seen.iter().filter(|(_, lr)| *lr == 1e-3).count());
        assert_eq!(plain.base(), 1e-3);
    }

    /// The optimiser applies the rates: Adam's first step moves each parameter by its own rate
    /// (times the gradient's sign), so `rezero` moves 10× as far as its sibling.
    #[test]
    fn adam_moves_the_rezero_scale_by_its_own_rate() {
        use burn::module::{Module, Param};
        use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
        use burn::tensor::{Device, Tensor};
        #[derive(Module, Debug)]
        struct Stage {
            rezero: Option<Param<Tensor<1>>>,
            weight: Param<Tensor<1>>,
        }
        #[derive(Module, Debug)]
        struct Net {
            stage: Stage,
        }
        let device = Device::flex().autodiff();
        let net = Net {
            stage: Stage {
                rezero: Some(Param::from_tensor(Tensor::zeros([1], &device))),
                weight: Param::from_tensor(Tensor::zeros([1], &device)),
            },
        };
        let loss = net.stage.rezero.as_ref().unwrap().val().sum() + net.stage.weight.val().sum() * 3.0;
        let grads = GradientsParams::from_grads(loss.backward(), &net);
        let mut optim: ModuleOptimizer = AdamConfig::new().with_epsilon(1e-8).init();
        let net = optim.step(parameter_rates(0.1, 10.0), net, grads);
        let value = |p: &Param<Tensor<1>>| p.val().into_data().try_to_vec::<f32>().unwrap()[0];
        assert!((value(net.stage.rezero.as_ref().unwrap()) + 1.0).abs() < 1e-5);
        assert!((value(&net.stage.weight) + 0.1).abs() < 1e-6);
    }
}
