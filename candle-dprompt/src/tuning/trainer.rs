//! The training step of main.py:228-256 (`zero_grad`, `backward`, `step`), generalised to
//! gradient accumulation over micro-batches, on a [`TrainableSet`] of a `VarMap`.
//!
//! With `accumulate = K` the gradients of K micro-batch losses are averaged, then Adam takes
//! one step: for a loss that is a mean over equally sized micro-batches of a model without
//! batch statistics this equals one step on the concatenated batch. The reference loss pools
//! its log term over the whole batch and BatchNorm uses batch statistics, so for the real
//! model K micro-batches of B/K approximate, not reproduce, one batch of B. K = 1 is exactly
//! the reference's step.

use candle_core::Tensor;
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};

use super::adam::{Adam, AdamConfig, LrSchedule};
use super::select::TrainableSet;
use super::{Result, TuningError};

/// Everything that defines a run's optimisation (stored in checkpoints).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainerConfig {
    /// Which variables train.
    pub trainable: TrainableSet,
    /// Adam's hyper-parameters.
    pub adam: AdamConfig,
    /// The epoch-wise lr factor.
    pub schedule: LrSchedule,
    /// Micro-batches per optimizer step (>= 1).
    pub accumulate: usize,
    /// The run's seed (augmentation and sampling are seeded by (seed, step)).
    pub seed: u64,
    /// Whether the steps recompute the prompt encoder segment by segment for the backward
    /// (`tuning::recompute`'s `Recomputed::FoundationAndEncoder`): its gradients differ from
    /// the other graphs' by rounding, so a resumed run must take the same one to continue bit
    /// for bit. Absent in older checkpoints: false.
    #[serde(default)]
    pub encoder_recomputed: bool,
}

impl Default for TrainerConfig {
    fn default() -> Self {
        Self {
            trainable: TrainableSet::Reference,
            adam: AdamConfig::reference(),
            schedule: LrSchedule::reference(),
            accumulate: 1,
            seed: 0,
            encoder_recomputed: false,
        }
    }
}

impl TrainerConfig {
    /// Checks every part.
    pub fn validate(&self) -> Result<()> {
        self.adam.validate()?;
        self.schedule.validate()?;
        if self.accumulate == 0 {
            return Err(TuningError::InvalidConfig("accumulate must be >= 1".into()));
        }
        Ok(())
    }
}

/// What one optimizer step did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepReport {
    /// Optimizer steps taken so far, this one included (1 after the first step).
    pub step: u64,
    /// The epoch it ran in.
    pub epoch: usize,
    /// The mean of the micro-batch losses.
    pub loss: f64,
    /// The learning rate it used.
    pub lr: f64,
}

/// Drives Adam over a trainable set with gradient accumulation.
#[derive(Debug, Clone)]
pub struct Trainer {
    pub(crate) cfg: TrainerConfig,
    pub(crate) adam: Adam,
    pub(crate) step: u64,
    pub(crate) epoch: usize,
    /// Summed gradients of the pending micro-batches (None: no gradient yet).
    pending: Vec<Option<Tensor>>,
    pending_count: usize,
    pending_loss: f64,
    /// Seconds the last optimizer update took (for benchmarks).
    last_update_s: f64,
}

impl Trainer {
    /// A fresh run on the variables of `varmap` that `cfg.trainable` selects.
    pub fn new(varmap: &VarMap, cfg: TrainerConfig) -> Result<Self> {
        let vars = cfg.trainable.select(varmap);
        Self::with_vars(vars, cfg)
    }

    /// A fresh run on an explicit list of named variables (e.g. a custom foundation rule via
    /// [`TrainableSet::select_with`]).
    pub fn with_vars(vars: Vec<(String, candle_core::Var)>, cfg: TrainerConfig) -> Result<Self> {
        cfg.validate()?;
        if vars.is_empty() {
            return Err(TuningError::InvalidConfig(
                "no trainable variable selected".into(),
            ));
        }
        let n = vars.len();
        Ok(Self {
            adam: Adam::new(vars, cfg.adam)?,
            cfg,
            step: 0,
            epoch: 0,
            pending: vec![None; n],
            pending_count: 0,
            pending_loss: 0.0,
            last_update_s: 0.0,
        })
    }

    /// The run's configuration.
    pub fn config(&self) -> &TrainerConfig {
        &self.cfg
    }

    /// The optimizer and its state.
    pub fn adam(&self) -> &Adam {
        &self.adam
    }

    /// The trained `(name, Var)`s, sorted by name.
    pub fn names(&self) -> Vec<&str> {
        self.adam.params().iter().map(|p| p.name.as_str()).collect()
    }

    /// Optimizer steps taken.
    pub fn step(&self) -> u64 {
        self.step
    }

    /// The current epoch (0-based).
    pub fn epoch(&self) -> usize {
        self.epoch
    }

    /// Sets the epoch (the reference calls `scheduler.step()` after each epoch).
    pub fn set_epoch(&mut self, epoch: usize) {
        self.epoch = epoch;
    }

    /// The run's seed.
    pub fn seed(&self) -> u64 {
        self.cfg.seed
    }

    /// The learning rate of the current epoch: `lr * factor(epoch)`.
    pub fn lr(&self) -> f64 {
        self.cfg.adam.lr * self.cfg.schedule.factor(self.epoch)
    }

    /// Seconds the last optimizer update took: averaging the accumulated gradients and Adam's
    /// step (0 before the first step). `dprompt bench train` reports it apart from the
    /// backward.
    pub fn last_update_seconds(&self) -> f64 {
        self.last_update_s
    }

    /// Micro-batches accumulated since the last step.
    pub fn pending(&self) -> usize {
        self.pending_count
    }

    /// The gradients summed over the pending micro-batches, by trained name (`None`: no
    /// gradient reached that variable yet); empty right after a step.
    pub fn accumulated(&self) -> Vec<(&str, Option<&Tensor>)> {
        self.adam
            .params()
            .iter()
            .zip(&self.pending)
            .map(|(p, g)| (p.name.as_str(), g.as_ref()))
            .collect()
    }

    /// Runs backward on one micro-batch loss (a scalar) and accumulates its gradients; after
    /// `accumulate` micro-batches, steps Adam and returns the report.
    pub fn micro_step(&mut self, loss: &Tensor) -> Result<Option<StepReport>> {
        check_scalar(loss)?;
        let grads = loss.backward()?;
        self.micro_step_with(loss, &grads)
    }

    /// [`Self::micro_step`] with the gradients computed by the caller (e.g.
    /// [`super::recomputed_step`]): `loss` is the micro-batch's scalar loss (its value is
    /// logged), `grads` the gradients of its trainable variables.
    pub fn micro_step_with(
        &mut self,
        loss: &Tensor,
        grads: &candle_core::backprop::GradStore,
    ) -> Result<Option<StepReport>> {
        check_scalar(loss)?;
        let value = loss
            .to_dtype(candle_core::DType::F64)?
            .flatten_all()?
            .to_vec1::<f64>()?;
        for (acc, p) in self.pending.iter_mut().zip(self.adam.params()) {
            if let Some(g) = grads.get(p.var.as_tensor()) {
                let g = g.detach();
                *acc = Some(match acc.take() {
                    Some(a) => a.add(&g)?,
                    None => g,
                });
            }
        }
        self.pending_count += 1;
        self.pending_loss += value.first().copied().unwrap_or(f64::NAN);
        if self.pending_count >= self.cfg.accumulate {
            Ok(Some(self.apply()?))
        } else {
            Ok(None)
        }
    }

    /// One optimizer step over `accumulate` micro-batches: `loss_of(i)` computes the loss of
    /// micro-batch i (0-based) as a scalar tensor.
    pub fn train_step<F, E>(&mut self, mut loss_of: F) -> Result<StepReport>
    where
        F: FnMut(usize) -> std::result::Result<Tensor, E>,
        TuningError: From<E>,
    {
        if self.pending_count != 0 {
            return Err(TuningError::PendingMicroBatches {
                pending: self.pending_count,
                what: "train_step starts a new step".into(),
            });
        }
        for i in 0..self.cfg.accumulate {
            let loss = loss_of(i)?;
            if let Some(report) = self.micro_step(&loss)? {
                return Ok(report);
            }
        }
        Err(TuningError::InvalidConfig(
            "accumulation did not complete".into(),
        ))
    }

    /// Averages the pending gradients, steps Adam, clears them.
    fn apply(&mut self) -> Result<StepReport> {
        let t0 = std::time::Instant::now();
        let k = self.pending_count;
        let grads = std::mem::replace(&mut self.pending, vec![None; self.adam.params().len()])
            .into_iter()
            .map(|g| match g {
                Some(g) if k > 1 => g.affine(1.0 / k as f64, 0.0).map(Some),
                g => Ok(g),
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        let lr = self.lr();
        self.adam.step(&grads, lr)?;
        self.last_update_s = t0.elapsed().as_secs_f64();
        self.step += 1;
        let report = StepReport {
            step: self.step,
            epoch: self.epoch,
            loss: self.pending_loss / k as f64,
            lr,
        };
        self.pending_count = 0;
        self.pending_loss = 0.0;
        Ok(report)
    }
}

/// A loss must be a scalar (0-d or one element).
fn check_scalar(loss: &Tensor) -> Result<()> {
    match loss.dims().is_empty() || loss.elem_count() == 1 {
        true => Ok(()),
        false => Err(TuningError::BadInput(format!(
            "loss must be a scalar, got shape {:?}",
            loss.dims()
        ))),
    }
}
