//! The training loop of `dprompt finetune`: frames, model, optimizer (fresh or resumed), one
//! optimizer step after another with a progress bar, checkpoints, the CSV log, the loss plot
//! and the final weights.
//!
//! Everything random is a function of (seed, step): the frame order ([`StepPlan`]), the
//! augmentation and sparsity ([`micro_batch`]); the variables are restored whole from a
//! checkpoint ([`SaveWeights::All`]). So resuming from the checkpoint of step k and running to
//! step n gives the weights of the uninterrupted run to step n, bit for bit.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{DType, Device};
use candle_dprompt::config::DepthPromptConfig;
use candle_dprompt::model::DepthPrompting;
use candle_dprompt::tuning::{AugmentConfig, Checkpoint, Crop, SaveWeights, Trainer};
use candle_nn::VarBuilder;
use indicatif::{ProgressBar, ProgressStyle};

use super::args::{FinetuneArgs, SaveDtype};
use super::batch::{micro_batch, BatchRecipe};
use super::data::load_training_set;
use super::error::{FinetuneError, Result};
use super::log::{write_loss_png, RunLog};
use super::schedule::StepPlan;
use super::step::train_micro_batch;
use super::vars::{build_trainable, save_weights, TrainableModel};
use crate::io::clash::{ensure_writable_dir, parent_dir, InputSet};

/// The `format` metadata of the final weights files.
pub const WEIGHTS_FORMAT: &str = "candle-dprompt-weights/1";

/// What a run did.
#[derive(Debug, Clone, PartialEq)]
pub struct FinetuneReport {
    /// Frames trained on, and how many the source had.
    pub frames: usize,
    pub source_frames: usize,
    /// The optimizer step the run started after (0, or the checkpoint's step).
    pub start_step: u64,
    /// The last optimizer step taken.
    pub end_step: u64,
    /// Steps per epoch.
    pub steps_per_epoch: u64,
    /// `(step, loss)` of every step in the log (earlier runs' included after a resume).
    pub losses: Vec<(u64, f64)>,
    /// The files written.
    pub weights: PathBuf,
    pub csv: PathBuf,
    pub png: PathBuf,
    pub checkpoints: Vec<PathBuf>,
    /// Wall-clock seconds of the run (data, model and training).
    pub seconds: f64,
}

/// The checkpoint file of step `step` in `dir`.
pub fn checkpoint_path(dir: &Path, step: u64) -> PathBuf {
    dir.join(format!("step-{step:06}.safetensors"))
}

fn progress(total: u64, start: u64, quiet: bool) -> ProgressBar {
    let bar = if quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(total)
    };
    if let Ok(style) = ProgressStyle::with_template(
        "finetune [{bar:30}] {pos}/{len} steps, {msg}, {per_sec}, eta {eta}",
    ) {
        bar.set_style(style.progress_chars("=> "));
    }
    bar.set_position(start);
    bar
}

/// Before any frame is read or step taken: the final weights, loss.csv and loss.png are none
/// of the inputs (--init, --resume, compared after symlinks), and their folders can be written.
fn check_outputs(args: &FinetuneArgs) -> Result<()> {
    let mut inputs = InputSet::new();
    for (what, path) in [("--init", &args.init), ("--resume", &args.resume)] {
        if let Some(p) = path {
            inputs.add(what, p)?;
        }
    }
    let run_dir = args.run_dir();
    inputs.check_output("--out", &args.out)?;
    inputs.check_output("--run-dir", &run_dir)?;
    inputs.check_outputs(
        "run log",
        [run_dir.join("loss.csv"), run_dir.join("loss.png")]
            .iter()
            .map(PathBuf::as_path),
    )?;
    ensure_writable_dir("--out's folder", &parent_dir(&args.out))?;
    Ok(ensure_writable_dir("--run-dir", &run_dir)?)
}

/// Runs `dprompt finetune` with the DepthFormer model builder ([`DepthPrompting::new`]) and the
/// preset's network config.
pub fn run(args: &FinetuneArgs) -> Result<FinetuneReport> {
    run_with(args, &args.preset.config(), &|cfg, vb| {
        candle_dprompt::model::DepthPrompting::new(cfg, vb)
    })
}

/// Runs `dprompt finetune` on the model that `build` makes of `cfg` (another foundation, a
/// test model).
pub fn run_with(
    args: &FinetuneArgs,
    cfg: &DepthPromptConfig,
    build: &dyn Fn(
        &DepthPromptConfig,
        VarBuilder<'static>,
    ) -> candle_dprompt::Result<DepthPrompting>,
) -> Result<FinetuneReport> {
    let t0 = Instant::now();
    args.checks.apply();
    check_outputs(args)?;
    let device = Device::Cpu;
    let size = args.train_size()?;
    let source = args.source()?;
    // The flags' settings, checked before any work; on resume `--recompute-encoder auto`
    // then follows the checkpoint (below).
    let mut encoder = args.recompute_encoder.resolve(size, None);
    let tcfg = args.trainer_config(encoder)?;
    let sparsity = args.sparsity();
    if args.sp_max == 0 {
        return Err(FinetuneError::InvalidArgument(
            "--sp-max must be >= 1".into(),
        ));
    }
    let (frames, source_frames) = load_training_set(
        &source,
        args.shots,
        args.seed,
        args.max_sparse_depth
            .unwrap_or(args.preset.max_sparse_depth()),
    )?;
    let plan = StepPlan::new(
        frames.len(),
        args.batch,
        args.accumulate,
        args.epochs,
        args.seed,
    )?;
    let total = args.steps.unwrap_or(plan.total_steps());
    let TrainableModel { model, varmap, .. } =
        build_trainable(cfg, &args.init_from()?, tcfg.trainable, &device, |c, vb| {
            build(c, vb)
        })?;
    let mut trainer = match &args.resume {
        None => Trainer::new(&varmap, tcfg)?,
        Some(path) => {
            let ckpt = Checkpoint::read(path, &device)?;
            encoder = args
                .recompute_encoder
                .resolve(size, Some(ckpt.config.encoder_recomputed));
            let tcfg = args.trainer_config(encoder)?;
            if ckpt.config != tcfg {
                return Err(FinetuneError::InvalidArgument(format!(
                    "--resume {}: the checkpoint was trained with {:?}, these flags give {:?}; \
                     resume with the flags of the original run",
                    path.display(),
                    ckpt.config,
                    tcfg
                )));
            }
            Trainer::from_checkpoint(&varmap, &ckpt)?
        }
    };
    let start = trainer.step();
    if start > total {
        return Err(FinetuneError::InvalidArgument(format!(
            "the checkpoint is at step {start}, past the run's last step {total}"
        )));
    }
    let run_dir = args.run_dir();
    std::fs::create_dir_all(&run_dir).map_err(|e| FinetuneError::io(&run_dir, e))?;
    let csv = run_dir.join("loss.csv");
    let png = run_dir.join("loss.png");
    let mut log = RunLog::open(&csv, args.resume.as_ref().map(|_| start))?;
    let augment = if args.no_augment {
        AugmentConfig {
            crop: Crop::Center {
                height: size.0,
                width: size.1,
            },
            ..AugmentConfig::identity()
        }
    } else {
        args.preset.augment(size)
    };
    let recipe = BatchRecipe {
        augment,
        sparsity,
        sp_max: args.sp_max,
        seed: args.seed,
    };
    let loss_cfg = candle_dprompt::loss::LossConfig::up_to(args.max_depth());
    let every = args.checkpoint_every.unwrap_or(plan.steps_per_epoch());
    if every == 0 {
        return Err(FinetuneError::InvalidArgument(
            "--checkpoint-every must be >= 1".into(),
        ));
    }
    let graph = args.graph(encoder);
    let bar = progress(total, start, args.quiet);
    let mut checkpoints = Vec::new();
    for step in start..total {
        trainer.set_epoch(plan.epoch_of(step));
        let mut report = None;
        for (m, indices) in plan.frames_of_step(step).iter().enumerate() {
            let mb = micro_batch(&frames, indices, &recipe, step, m, &device)?;
            // Dropout masks from (seed, step, micro-batch): a resumed run draws the same ones.
            let dropout_seed = args.seed
                ^ (step as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15)
                ^ (m as u64).wrapping_mul(0xc2b2_ae3d_27d4_eb4f);
            report = train_micro_batch(
                (&model, &varmap),
                &mut trainer,
                &mb,
                dropout_seed,
                &loss_cfg,
                graph,
            )?
            .report;
        }
        let r = report.ok_or_else(|| {
            FinetuneError::InvalidArgument("the accumulation did not complete a step".into())
        })?;
        if !r.loss.is_finite() {
            bar.abandon();
            return Err(FinetuneError::NonFiniteLoss {
                step: r.step,
                loss: r.loss,
            });
        }
        log.write(&r);
        bar.set_message(format!("epoch {} loss {:.4}", r.epoch, r.loss));
        bar.inc(1);
        if r.step % every == 0 || r.step == total {
            let path = checkpoint_path(&run_dir, r.step);
            trainer.save_checkpoint(&varmap, &path, SaveWeights::All)?;
            log.save()?;
            checkpoints.push(path);
        }
    }
    bar.finish_and_clear();
    log.save()?;
    let losses = log.losses();
    if !log.steps.is_empty() {
        let title = format!(
            "dprompt finetune: {} preset, {} steps, seed {}",
            args.preset.name(),
            log.steps.len(),
            args.seed
        );
        write_loss_png(&png, &title, &log.steps)?;
    }
    let dtype = match args.save_dtype {
        SaveDtype::F32 => DType::F32,
        SaveDtype::F16 => DType::F16,
    };
    let mut meta = HashMap::new();
    meta.insert("format".to_string(), WEIGHTS_FORMAT.to_string());
    meta.insert("preset".to_string(), args.preset.name().to_string());
    meta.insert("steps".to_string(), trainer.step().to_string());
    meta.insert("seed".to_string(), args.seed.to_string());
    meta.insert("trained_on".to_string(), format!("{source:?}"));
    meta.insert(
        "train_size".to_string(),
        format!("{}x{} (H x W)", size.0, size.1),
    );
    meta.insert(
        "config".to_string(),
        serde_json::to_string(cfg).map_err(|e| FinetuneError::InvalidArgument(e.to_string()))?,
    );
    save_weights(&varmap, &args.out, dtype, meta)?;
    Ok(FinetuneReport {
        frames: frames.len(),
        source_frames,
        start_step: start,
        end_step: trainer.step(),
        steps_per_epoch: plan.steps_per_epoch(),
        losses,
        weights: args.out.clone(),
        csv,
        png,
        checkpoints,
        seconds: t0.elapsed().as_secs_f64(),
    })
}
