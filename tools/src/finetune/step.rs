//! One micro-batch of a training step: the train-mode forward, the reference loss and the
//! gradients, either through one autodiff graph or with the foundation and the prompt encoder
//! recomputed for the backward (`candle_dprompt::tuning::recomputed_step`: their graphs are
//! never held beside the rest's), then the `Trainer`'s accumulation (and Adam's update once a step is complete).

use std::time::Instant;

use candle_dprompt::loss::{loss, LossConfig};
use candle_dprompt::model::DepthPrompting;
use candle_dprompt::tuning::{recomputed_step, Recomputed, StepReport, TrainableSet, Trainer};
use candle_nn::VarMap;

use super::batch::MicroBatch;
use super::error::Result;

/// How the gradients of a step are computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Graph {
    /// One graph through the whole model (fastest, most memory).
    Whole,
    /// The foundation (and with `FoundationAndEncoder` the prompt encoder) recomputed segment
    /// by segment for the backward (`recomputed_step`): one forward of them more per step,
    /// their activations never held beside the rest's, one segment's at a time.
    Recompute(Recomputed),
}

impl Graph {
    /// `Recompute` unless `one_graph` or `set` trains nothing in the foundation (whose
    /// recomputation would then only cost time: its forward keeps no graph anyway); the
    /// encoder too with `encoder`.
    pub fn choose(one_graph: bool, encoder: bool, set: TrainableSet) -> Self {
        match (one_graph || set == TrainableSet::PromptOnly, encoder) {
            (true, _) => Graph::Whole,
            (false, false) => Graph::Recompute(Recomputed::Foundation),
            (false, true) => Graph::Recompute(Recomputed::FoundationAndEncoder),
        }
    }

    /// What `bench train` calls it.
    pub fn describe(self) -> &'static str {
        match self {
            Graph::Whole => "one graph",
            Graph::Recompute(Recomputed::Foundation) => "foundation recomputed for the backward",
            Graph::Recompute(Recomputed::FoundationAndEncoder) => {
                "foundation and prompt encoder recomputed for the backward"
            }
        }
    }
}

/// Whether the prompt encoder is recomputed for the backward too (`--recompute-encoder`):
/// `auto` (the default) from [`LARGE_CROP_PIXELS`] pixels of training crop, or as the
/// checkpoint a run resumes from was trained.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum EncoderRecompute {
    Auto,
    On,
    Off,
}

/// Training crops from this many pixels are "large": `--recompute-encoder auto` recomputes the
/// encoder and the recomputing step returns freed memory between its passes. At 240x1216
/// (291,840 pixels, the KITTI crop) the encoder's full-resolution maps held 2.2 GB of a
/// bias-tuning step's 9.9 GB peak, and recomputing them cost no measurable time (29.1 s either
/// way, docs/benchmarks.md); at 228x304 (69,312, NYU) the step keeps well within its memory
/// and the extra encoder forward is a few percent of it.
pub const LARGE_CROP_PIXELS: usize = 150_000;

impl EncoderRecompute {
    /// Whether to recompute it for a crop of `size` (H, W); `resumed`: what the checkpoint
    /// a run resumes from did (which `auto` follows, so that the run continues exactly).
    pub fn resolve(self, (h, w): (usize, usize), resumed: Option<bool>) -> bool {
        match self {
            EncoderRecompute::On => true,
            EncoderRecompute::Off => false,
            EncoderRecompute::Auto => resumed.unwrap_or(h * w >= LARGE_CROP_PIXELS),
        }
    }
}

/// What one micro-batch did: the trainer's report when it completed a step, and the seconds
/// until the loss was known (the forward) and after (backward and update).
pub struct MicroStep {
    pub report: Option<StepReport>,
    pub forward_s: f64,
    /// The backward alone (the gradients, recomputation included).
    pub backward_s: f64,
    /// The optimizer's update when this micro-batch completed a step, else 0.
    pub update_s: f64,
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
        Graph::Recompute(parts) => {
            let mut forward_s = 0.0;
            // Freed memory back to the OS between the passes at large crops, where it keeps
            // the peak lower (7.1-7.2 GB against 7.4-8.1 at 240x1216); at small ones the
            // step fits its memory and the pages faulted in again would only cost time.
            let (_, _, h, w) = mb.rgb.dims4()?;
            let large = h * w >= LARGE_CROP_PIXELS;
            let step = recomputed_step(
                model,
                varmap,
                (&mb.rgb, &mb.sparse),
                true,
                dropout_seed,
                parts,
                &mut |out| {
                    let l = loss(&out.pred, &out.pred_init, &mb.gt, loss_cfg);
                    forward_s = t0.elapsed().as_secs_f64();
                    l
                },
                &mut || {
                    if large {
                        crate::memory::release_free_memory();
                    }
                },
            )?;
            (trainer.micro_step_with(&step.loss, &step.grads)?, forward_s)
        }
    };
    let update_s = match report {
        Some(_) => trainer.last_update_seconds(),
        None => 0.0,
    };
    Ok(MicroStep {
        report,
        forward_s,
        backward_s: t0.elapsed().as_secs_f64() - forward_s - update_s,
        update_s,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auto_recomputes_the_encoder_at_kitti_crops_and_follows_a_resumed_run() {
        let auto = EncoderRecompute::Auto;
        assert!(auto.resolve((240, 1216), None));
        assert!(!auto.resolve((228, 304), None));
        assert!(!auto.resolve((240, 1216), Some(false)));
        assert!(auto.resolve((228, 304), Some(true)));
        // Explicit choices stand (a resume that disagrees is refused by the caller).
        assert!(EncoderRecompute::On.resolve((64, 64), Some(false)));
        assert!(!EncoderRecompute::Off.resolve((240, 1216), None));
        let kitti = EncoderRecompute::Auto.resolve((240, 1216), None);
        assert_eq!(
            Graph::choose(false, kitti, TrainableSet::Reference),
            Graph::Recompute(Recomputed::FoundationAndEncoder)
        );
    }
}
