//! `dprompt bench train`: seconds per fine-tuning step and peak memory, batch 1, f32, per
//! input size, for the official preset (NYU at NYU sizes, KITTI at 1216-wide ones) or the tiny
//! one (`--preset tiny`).
//!
//! One step is what `dprompt finetune` does per optimizer step: the forward in train mode
//! (BatchNorm batch statistics, seeded dropout), the reference loss, the backward pass and
//! Adam's update of the reference's trainable set (the prompt branch plus the foundation's
//! biases). The frame is one synthetic scene at the input size (a room for NYU and tiny, a
//! street with its 64-line scan for KITTI), with 1..=500 random points (NYU, tiny) or the
//! whole scan (KITTI: the reference's random 1..=64 lines keep no point at all for most line
//! counts, and a step without points is not the one to time), and no augmentation (data
//! work, not training work). Random
//! initialisation: the cost does not depend on the values. Each size runs in its own child
//! process, so its peak RSS is its own (weights, optimizer moments and the autodiff graph).
//!
//! Per size: a warm-up step; one step observed from a trimmed heap (the peak RSS, the
//! resident memory per stage); then `--reps` rounds of one timed step and two eval forwards of
//! the prepared model, the second timed, whose ratios' median is the step / forward figure: on
//! a shared host the speed drifts by tens of percent within a minute, and a ratio of medians
//! taken minutes apart moved with it (4.3x to 6.1x for one binary at 228x304). The rounds hold
//! the prepared model beside the training (about 4 GB more at 240x1216 than the step's peak).

use std::time::Instant;

use anyhow::{Context, Result};
use candle_core::Device;
use candle_dprompt::loss::loss;
use candle_dprompt::loss::LossConfig;
use candle_dprompt::model::DepthPrompting;
use candle_dprompt::synthetic::SceneKind;
use candle_dprompt::tuning::{AugmentConfig, Crop, Trainer, TrainerConfig};
use candle_dprompt::Preset;
use dprompt_tools::finetune::batch::{micro_batch, BatchRecipe, Sparsity};
use dprompt_tools::finetune::data::synthetic_frame;
use dprompt_tools::finetune::step::{train_micro_batch, Graph};
use dprompt_tools::finetune::vars::{build_trainable, InitFrom, DEPTH_HEAD_BIAS};

use super::baseline::{Key, Report, Unit};
use super::foundation::median;
use super::{parse_size, preset_or_by_width, rss, BenchArgs};

const SEED: u64 = 0;

fn preset_for(args: &BenchArgs, w: usize) -> Preset {
    preset_or_by_width(args.preset, w)
}

/// `--sizes` when given, else the preset's training crop (all three presets without one).
fn sizes(args: &BenchArgs) -> Vec<String> {
    if args.sizes != ["228x304", "240x1216"] {
        return args.sizes.clone();
    }
    let crop = |p: Preset| {
        let (h, w) = p.train_size();
        format!("{h}x{w}")
    };
    match args.preset {
        Some(Preset::Tiny) => vec![crop(Preset::Tiny)],
        Some(Preset::Nyu) => vec![crop(Preset::Nyu)],
        Some(Preset::Kitti) => vec![crop(Preset::Kitti)],
        None => vec![crop(Preset::Tiny), crop(Preset::Nyu)],
    }
}

pub fn run(args: &BenchArgs, report: &mut Report) -> Result<()> {
    let sizes = sizes(args);
    if !rss::is_child() {
        println!(
            "train: one fine-tuning step per run (train-mode forward, reference loss, backward, \
             Adam on the reference's trainable set), batch 1, f32, {} threads, synthetic frame, \
             random init; median of {} steps after one warm-up step; one child process per \
             size (its own peak RSS)",
            candle_core::utils::get_num_threads(),
            args.reps.max(1)
        );
        for size in &sizes {
            report.extend(rss::run_child(size, &[])?);
        }
        return Ok(());
    }
    let device = Device::Cpu;
    for size in &sizes {
        let (h, w) = parse_size(size)?;
        let preset = preset_for(args, w);
        let load0 = rss::load_average();
        let t0 = Instant::now();
        let init = InitFrom::Random {
            seed: SEED,
            constants: vec![(DEPTH_HEAD_BIAS.to_string(), 3.0)],
        };
        let tcfg = TrainerConfig::default();
        let built = build_trainable(
            &preset.config(),
            &init,
            tcfg.trainable,
            &device,
            DepthPrompting::new,
        )
        .context("building the model")?;
        let mut trainer = Trainer::new(&built.varmap, tcfg)?;
        let trainable: usize = trainer
            .adam()
            .params()
            .iter()
            .map(|p| p.var.elem_count())
            .sum();
        let (kind, sparsity) = match preset {
            // The street's whole 64-line scan: a random line count that is not a power of
            // two keeps no line under the reference's rule (`sampling::lidar::LineRule`), and
            // without points the prompt branch gets no gradient, which is not the step to time.
            Preset::Kitti => (SceneKind::Outdoor, Sparsity::Scan),
            _ => (SceneKind::Indoor, Sparsity::Points),
        };
        let frames = vec![synthetic_frame(kind, (h, w), SEED)?];
        let recipe = BatchRecipe {
            augment: AugmentConfig {
                crop: Crop::Center {
                    height: h,
                    width: w,
                },
                ..AugmentConfig::identity()
            },
            sparsity,
            sp_max: 500,
            seed: SEED,
        };
        let loss_cfg = LossConfig::up_to(preset.max_depth());
        let build_s = t0.elapsed().as_secs_f64();
        let (mut fwd, mut bwd, mut upd) = (Vec::new(), Vec::new(), Vec::new());
        let graph = Graph::choose(
            args.one_graph,
            args.recompute_encoder.resolve((h, w), None),
            trainer.config().trainable,
        );
        let model = (&built.model, &built.varmap);
        let step_at = |step: u64, trainer: &mut Trainer| -> Result<_> {
            let mb = micro_batch(&frames, &[0], &recipe, step, 0, &device)?;
            let s = train_micro_batch(model, trainer, &mb, SEED ^ step, &loss_cfg, graph)?;
            let report = s.report.context("no optimizer step was taken")?;
            anyhow::ensure!(report.loss.is_finite(), "non-finite loss {}", report.loss);
            Ok(s)
        };
        // The warm-up (first-touch allocations, lazily built weights).
        step_at(0, &mut trainer)?;
        let memory = {
            let mb = micro_batch(&frames, &[0], &recipe, 0, 0, &device)?;
            dprompt_tools::memory::release_free_memory();
            let before = rss::current_rss();
            rss::reset_peak();
            let mut rows = vec![("before the step".to_string(), before)];
            if graph == Graph::Whole {
                built.model.seed_dropout(SEED);
                let mut stages = Vec::new();
                let (out, _) =
                    built
                        .model
                        .forward_observed(&mb.rgb, &mb.sparse, true, &mut |stage| {
                            stages.push((stage, rss::current_rss()));
                        })?;
                let l = loss(&out.pred, &out.pred_init, &mb.gt, &loss_cfg)?;
                drop(out);
                rows.extend(
                    stages
                        .into_iter()
                        .map(|(s, v)| (format!("graph after the {s}"), v)),
                );
                trainer.micro_step(&l)?;
            } else {
                train_micro_batch(model, &mut trainer, &mb, SEED, &loss_cfg, graph)?;
            }
            rows.push(("peak during the step".to_string(), rss::peak_rss()));
            rows
        };
        // The process's peak is that step's: the model, the optimizer and the step.
        let peak = rss::peak_rss();
        // The inference forward the step is compared with, timed in the same rounds: on a
        // shared host the speed drifts by tens of percent within a minute, so a ratio of two
        // medians taken minutes apart says little; each round's ratio sees the same host.
        let inference = InferenceForward::new(&built.varmap, preset, &frames, &recipe)?;
        inference.seconds()?;
        let (mut forwards, mut ratios) = (Vec::new(), Vec::new());
        for step in 1..=args.reps.max(1) as u64 {
            let s = step_at(step, &mut trainer)?;
            // Untimed first: after a step at a large crop (memory handed back between its
            // passes) the first forward faulted in most of its working set again and took 2.6x
            // the forward of a settled heap (240x1216: 14.5-15.9 s against 5.5 s).
            inference.seconds()?;
            let forward = inference.seconds()?;
            fwd.push(s.forward_s);
            bwd.push(s.backward_s);
            upd.push(s.update_s);
            forwards.push(forward);
            ratios.push((s.forward_s + s.backward_s + s.update_s) / forward);
        }
        drop(inference);
        let (f, b, u) = (median(fwd), median(bwd), median(upd));
        println!(
            "\n{h}x{w} ({} preset, {trainable} trainable values): model built in {build_s:.1} s; \
             load average {load0} (start) / {} (end)",
            preset.name(),
            rss::load_average()
        );
        let key = Key::new("train", size.as_str()).preset(preset.name());
        for (name, v) in [
            ("forward + loss (train mode)", f),
            ("backward", b),
            ("Adam update", u),
            ("backward + Adam update", b + u),
            ("one training step", f + b + u),
        ] {
            let note = report.note(&key, name, v, Unit::Seconds);
            println!("  {name:<29} {v:>8.3} s{note}");
        }
        let vs = report.peak_rss(&key, peak).map(|p| {
            let r = report.ratio(peak.unwrap_or(0) as f64, p as f64);
            format!("   baseline {}, ratio {r}", rss::gb(Some(p)))
        });
        println!(
            "  peak RSS                      {:>8}{}",
            rss::gb(peak),
            vs.unwrap_or_default()
        );
        println!("  resident memory in one more step ({}):", graph.describe());
        for (name, v) in memory {
            println!("    {name:<32} {:>8}", rss::gb(v));
        }
        let forward = median(forwards);
        let note = report.note(
            &key,
            "inference forward (prepared, eval)",
            forward,
            Unit::Seconds,
        );
        let rounds = ratios.len();
        println!(
            "  inference forward (prepared)  {forward:>8.3} s{note}   step / forward {:.2}x",
            median(ratios)
        );
        println!(
            "  (each of the {rounds} rounds times one step, then the second of two forwards; the \
             ratio is the median of the rounds' ratios)"
        );
    }
    Ok(())
}

/// The prepared model's eval forward over the training frame (a snapshot of the variables
/// before the timed rounds: the cost does not depend on their values).
struct InferenceForward {
    model: DepthPrompting,
    mb: dprompt_tools::finetune::batch::MicroBatch,
}

impl InferenceForward {
    fn new(
        varmap: &candle_nn::VarMap,
        preset: Preset,
        frames: &[dprompt_tools::finetune::data::TrainFrame],
        recipe: &BatchRecipe,
    ) -> Result<Self> {
        let device = Device::Cpu;
        let vb = candle_nn::VarBuilder::from_varmap(varmap, candle_core::DType::F32, &device);
        let model = DepthPrompting::new(&preset.config(), vb)?.prepare_for_inference_lean()?;
        let mb = micro_batch(frames, &[0], recipe, 0, 0, &device)?;
        Ok(Self { model, mb })
    }

    /// Seconds of one forward.
    fn seconds(&self) -> Result<f64> {
        let t = Instant::now();
        self.model.forward(&self.mb.rgb, &self.mb.sparse)?;
        Ok(t.elapsed().as_secs_f64())
    }
}
