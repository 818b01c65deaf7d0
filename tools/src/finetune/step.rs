//! One micro-batch of a training step: the train-mode forward, the reference loss and the
//! gradients, either through one autodiff graph or with the foundation recomputed for its
//! backward (`candle_dprompt::tuning::recomputed_step`: its graph is never held beside the
//! rest's), then the `Trainer`'s accumulation (and Adam's update once a step is complete).

use std::time::Instant;

use candle_dprompt::loss::{loss, LossConfig};
use candle_dprompt::model::DepthPrompting;
use candle_dprompt::tuning::{recomputed_step, StepReport, TrainableSet, Trainer};
use candle_nn::VarMap;

use super::batch::MicroBatch;
use super::error::Result;

/// How the gradients of a step are computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Graph {
    /// One graph through the whole model (fastest, most memory).
    Whole,
    /// The foundation recomputed for its backward: one foundation forward more per step, its
    /// activations never held beside the rest's.
    RecomputeFoundation,
}

impl Graph {
    /// `RecomputeFoundation` unless `keep` or `set` trains nothing in the foundation (then its
    /// forward keeps no graph anyway).
    pub fn choose(keep: bool, set: TrainableSet) -> Self {
        match keep || set == TrainableSet::PromptOnly {
            true => Graph::Whole,
            false => Graph::RecomputeFoundation,
        }
    }
}

/// What one micro-batch did: the trainer's report when it completed a step, and the seconds
/// until the loss was known (the forward) and after (backward and update).
pub struct MicroStep {
    pub report: Option<StepReport>,
    pub forward_s: f64,
    pub backward_s: f64,
}

/// Runs micro-batch `mb` through `model` (train mode, dropout seeded with `dropout_seed`) and
/// hands its gradients to `trainer`.
pub fn train_micro_batch(
    (model, varmap): (&DepthPrompting, &VarMap),
    trainer: &mut Trainer,
    mb: &MicroBatch,
    dropout_seed: u64,
    loss_cfg: &LossConfig,
    graph: Graph,
) -> Result<MicroStep> {
    let t0 = Instant::now();
    let (report, forward_s) = match graph {
        Graph::Whole => {
            model.seed_dropout(dropout_seed);
            let out = model.forward_t(&mb.rgb, &mb.sparse, true)?;
            let l = loss(&out.pred, &out.pred_init, &mb.gt, loss_cfg)?;
            drop(out);
            let forward_s = t0.elapsed().as_secs_f64();
            (trainer.micro_step(&l)?, forward_s)
        }
        Graph::RecomputeFoundation => {
            let mut forward_s = 0.0;
            let step = recomputed_step(
                model,
                varmap,
                (&mb.rgb, &mb.sparse),
                true,
                dropout_seed,
                &mut |out| {
                    let l = loss(&out.pred, &out.pred_init, &mb.gt, loss_cfg);
                    forward_s = t0.elapsed().as_secs_f64();
                    l
                },
            )?;
            (trainer.micro_step_with(&step.loss, &step.grads)?, forward_s)
        }
    };
    Ok(MicroStep {
        report,
        forward_s,
        backward_s: t0.elapsed().as_secs_f64() - forward_s,
    })
}
