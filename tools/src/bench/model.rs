//! `dprompt bench model`: the whole official model (`DepthPrompting::forward_timed`, the same
//! computation as `forward`), f32, batch 1, eval, over procedural official-size weights:
//! median time per stage and peak RSS per input size.
//!
//! Sizes: 228x304 runs the NYU preset, 1216-wide sizes the KITTI preset (unless `--preset`).
//! Sparse input (the one a PyTorch timing must use too, see docs/benchmarks.md): NYU 500
//! random points; KITTI a LiDAR-like pattern of 64 scan rows in the lower 70% of the frame, 5%
//! of the pixels drawn from them (`sampling::random_points`).
//!
//! `--weights-dtype f16|bf16`: the procedural weights are first written once, in that dtype,
//! to a temporary safetensors file, and every size loads it through the real loader
//! (`DepthCompleter::load`: mmap, key check, conversion to f32), so that path's load time and
//! peak RSS are what is measured. Each size runs in its own child process (see `rss`).

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor};
use candle_dprompt::api::{DepthCompleter, Preset};
use candle_dprompt::config::DepthPromptConfig;
use candle_dprompt::frame::DepthMap;
use candle_dprompt::model::{DepthPrompting, ForwardTimes};
use candle_dprompt::sampling::random_points;
use candle_dprompt::weights::procedural::ProceduralWeights;
use candle_dprompt::weights::recording::RecordingBackend;
use candle_dprompt::weights::resident::{Resident, ResidentBackend};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use super::baseline::{Key, Report};
use super::foundation::median;
use super::rss;
use super::{parse_size, preset_or_by_width, BenchArgs, WeightsDtype};
use dprompt_tools::progress::starting;

/// The env var that hands the children the weights file written by the parent.
const WEIGHTS_ENV: &str = "DPROMPT_BENCH_WEIGHTS";
const SEED: u64 = 1001;

fn preset_for(args: &BenchArgs, w: usize) -> Preset {
    preset_or_by_width(args.preset, w)
}

/// The sizes to run: `--sizes` when given (anything but the shared default), else the
/// preset's test sizes, else all three.
fn sizes(args: &BenchArgs) -> Vec<String> {
    let default = args.sizes == ["228x304", "240x1216"];
    if !default {
        return args.sizes.clone();
    }
    let v: &[&str] = match args.preset {
        Some(Preset::Tiny) => &["64x96"],
        Some(Preset::Nyu) => &["228x304"],
        Some(Preset::Kitti) => &["240x1216", "352x1216"],
        None => &["228x304", "240x1216", "352x1216"],
    };
    v.iter().map(|s| s.to_string()).collect()
}

/// The sparse input at `h x w` for `preset` (the one a PyTorch timing must use too).
pub fn sparse_input(preset: Preset, h: usize, w: usize) -> Result<Tensor> {
    // A smooth dense source, 1-10 m.
    let dense = |valid: &dyn Fn(usize) -> bool| -> Vec<f32> {
        (0..h * w)
            .map(|i| {
                let (y, x) = (i / w, i % w);
                if valid(y) {
                    1.0 + 9.0 * (0.5 * (y as f32 / h as f32) + 0.5 * (x as f32 / w as f32))
                } else {
                    0.0
                }
            })
            .collect()
    };
    let map = match preset {
        Preset::Nyu | Preset::Tiny => {
            random_points(&DepthMap::new(w, h, dense(&|_| true))?, 500, 77)?
        }
        Preset::Kitti => {
            // 64 scan rows evenly spread over the lower 70% of the frame.
            let top = (0.3 * h as f64).round() as usize;
            let rows: Vec<usize> = (0..64).map(|i| top + (i * (h - top)) / 64).collect();
            let src = DepthMap::new(w, h, dense(&|y| rows.contains(&y)))?;
            let n = (0.05 * (h * w) as f64).round() as usize;
            random_points(&src, n, 77)?
        }
    };
    Ok(map.to_tensor(&Device::Cpu)?)
}

/// Writes the procedural weights of the official model (every key it asks for) as `dtype`.
fn write_weights(path: &Path, dtype: DType) -> Result<()> {
    let dev = Device::Cpu;
    let (vb, log) =
        RecordingBackend::var_builder(ProceduralWeights::fixtures(SEED), DType::F32, &dev);
    drop(DepthPrompting::new(&DepthPromptConfig::nyu(), vb).context("recording the keys")?);
    let gen = ProceduralWeights::fixtures(SEED);
    let mut tensors: HashMap<String, Tensor> = HashMap::new();
    for (k, s) in log.shapes() {
        let t = gen.tensor(&k, &s, &dev)?;
        let t = if t.dtype().is_float() {
            t.to_dtype(dtype)?
        } else {
            t
        };
        tensors.insert(k, t);
    }
    candle_core::safetensors::save(&tensors, path)?;
    Ok(())
}

/// The stages printed, as `ForwardTimes` splits a forward, and the whole forward.
pub(super) const STAGES: [&str; 6] = [
    "foundation",
    "least-squares init",
    "prompt encoder",
    "prompt decoder",
    "propagation",
    "total",
];

/// One forward's seconds per [`STAGES`] entry (`wall`: the whole forward, timed around it).
pub(super) fn stage_seconds(t: &ForwardTimes, wall: f64) -> [f64; 6] {
    [
        t.foundation.as_secs_f64(),
        t.align.as_secs_f64(),
        t.prompt_encoder.as_secs_f64(),
        t.prompt_decoder.as_secs_f64(),
        t.propagation.as_secs_f64(),
        wall,
    ]
}

/// The official model of `preset` on the procedural weights, `resident` as asked, prepared as
/// `DepthCompleter` holds it (one copy of the conv weights).
pub(super) fn procedural_model(
    preset: Preset,
    resident: Resident,
    dtype: DType,
) -> Result<DepthPrompting> {
    let dev = Device::Cpu;
    let vb = match resident {
        Resident::F32 => ProceduralWeights::fixtures(SEED).into_var_builder(dtype, &dev),
        half => ResidentBackend::var_builder(ProceduralWeights::fixtures(SEED), half, &dev),
    };
    Ok(DepthPrompting::new(&preset.config(), vb)?.prepare_for_inference_lean()?)
}

pub fn run(args: &BenchArgs, report: &mut Report) -> Result<()> {
    let dtype = match args.dtype.as_str() {
        "f32" => DType::F32,
        "f64" => DType::F64,
        other => bail!("--dtype {other}: the model bench computes in f32 (or f64)"),
    };
    if !rss::is_child() {
        let wd = args.weights_dtype;
        println!(
            "model: DepthPrompting official (DepthFormer + prompt branch, k = 9, 18 steps), \
             procedural official-size weights ({}), compute {dtype:?}, batch 1, eval, {} \
             threads, median of {} runs after one warm-up; one child process per size (its own \
             peak RSS, weights included)",
            match wd {
                WeightsDtype::F32 => "in memory, f32".to_string(),
                other => format!("{} on disk, through DepthCompleter::load", other.name()),
            },
            candle_core::utils::get_num_threads(),
            args.reps
        );
        let mut env = Vec::new();
        let mut file: Option<PathBuf> = None;
        if wd != WeightsDtype::F32 {
            let path = std::env::temp_dir().join(format!(
                "dprompt-bench-{}-{}.safetensors",
                std::process::id(),
                wd.name()
            ));
            let t = Instant::now();
            starting(&format!(
                "writing the procedural weights as {} to {}",
                wd.name(),
                path.display()
            ));
            write_weights(&path, wd.dtype())?;
            let bytes = std::fs::metadata(&path).map(|m| m.len()).ok();
            println!(
                "wrote {} ({}) in {:.1} s",
                path.display(),
                rss::gb(bytes),
                t.elapsed().as_secs_f64()
            );
            env.push((WEIGHTS_ENV, path.display().to_string()));
            file = Some(path);
        }
        let result = sizes(args).iter().try_for_each(|size| {
            report.extend(rss::run_child(size, &env)?);
            anyhow::Ok(())
        });
        if let Some(f) = file {
            let _ = std::fs::remove_file(f);
        }
        result?;
        match args.paired_with {
            None => println!(
                "\n'total' is the whole forward, timed around it; peak RSS is the child's \
                 VmHWM (weights included)."
            ),
            Some(_) => println!(
                "\n'total' is the whole forward, timed around it; each ratio is the median of \
                 the rounds' ratios (no peak RSS: the process holds both models)."
            ),
        }
        return Ok(());
    }

    let dev = Device::Cpu;
    for size in &args.sizes {
        let (h, w) = parse_size(size)?;
        let preset = preset_for(args, w);
        if let Some(other) = args.paired_with {
            if args.weights_dtype != WeightsDtype::F32 {
                bail!("--paired-with builds both models on procedural weights: no --weights-dtype");
            }
            super::model_paired::run(args, (h, w), preset, other, dtype)?;
            continue;
        }
        let load0 = rss::load_average();
        let t0 = Instant::now();
        // Keep the completer (it owns the model) alive for the f16/bf16 path.
        let completer;
        let built;
        let resident = args.resident;
        if resident.is_half() && dtype != DType::F32 {
            bail!("--resident {resident} needs the f32 compute dtype (--dtype f32)");
        }
        let model: &DepthPrompting = match std::env::var_os(WEIGHTS_ENV) {
            Some(path) => {
                starting(&format!(
                    "{h}x{w}: loading the weights file through DepthCompleter::load_resident \
                     ({resident} resident)"
                ));
                completer = DepthCompleter::load_resident(
                    Some(Path::new(&path)),
                    preset,
                    &dev,
                    dtype,
                    resident,
                )
                .context("loading the weights file")?;
                completer.model()
            }
            None => {
                starting(&format!(
                    "{h}x{w}: building the {preset:?} model on procedural weights ({resident} \
                     resident)"
                ));
                built = procedural_model(preset, resident, dtype)?;
                &built
            }
        };
        // The build's transients (f32 values narrowed, BatchNorm folds) go back to the OS.
        dprompt_tools::memory::release_free_memory();
        let build_s = t0.elapsed().as_secs_f64();
        let (rss_built, peak_built) = (rss::current_rss(), rss::peak_rss());
        let rgb = Tensor::randn(0f32, 1.0, (1, 3, h, w), &dev)?.to_dtype(dtype)?;
        let dep = sparse_input(preset, h, w)?.to_dtype(dtype)?;
        let points = dep
            .ne(0.0)?
            .to_dtype(DType::F32)?
            .sum_all()?
            .to_scalar::<f32>()?;
        starting(&format!("{h}x{w}: warm-up forward"));
        // As `dprompt infer` runs a lean forward (`ModelPredictor`).
        let hook = dprompt_tools::memory::lean_stage_hook(resident, h * w);
        let mut between = |stage: &'static str| {
            if let Some(hook) = &hook {
                hook(stage)
            }
        };
        model.forward_observed(&rgb, &dep, false, &mut between)?;
        let rss_warm = rss::current_rss();
        // One more forward, observed: the peak resident memory of each stage (the high-water
        // mark reset as each stage starts, where the kernel allows it).
        let peak_before = rss::peak_rss();
        let mut stage_peaks: Vec<(&'static str, Option<u64>)> = Vec::new();
        dprompt_tools::memory::release_free_memory();
        let resets = rss::reset_peak();
        starting(&format!("{h}x{w}: forward with a peak per stage"));
        model.forward_observed(&rgb, &dep, false, &mut |stage| {
            stage_peaks.push((stage, rss::peak_rss()));
            // What the stage freed goes back, so the next stage's peak is its own (live
            // memory when it starts plus what it adds).
            dprompt_tools::memory::release_free_memory();
            rss::reset_peak();
        })?;
        // The timed forwards' own peak, apart from the warm-up's (and the observed one's).
        rss::reset_peak();
        let mut runs: Vec<ForwardTimes> = Vec::new();
        let mut walls = Vec::new();
        starting(&format!("{h}x{w}: {} timed forwards", args.reps.max(1)));
        for _ in 0..args.reps.max(1) {
            let c = Instant::now();
            let (_, t) = model.forward_observed(&rgb, &dep, false, &mut between)?;
            walls.push(c.elapsed().as_secs_f64());
            runs.push(t);
        }
        let per_run: Vec<[f64; 6]> = runs
            .iter()
            .zip(&walls)
            .map(|(t, &wall)| stage_seconds(t, wall))
            .collect();
        let ours: [f64; 6] =
            std::array::from_fn(|k| median(per_run.iter().map(|s| s[k]).collect()));
        // The whole run's peak: building and the warm-up (before the resets) included.
        let peak = [peak_before, rss::peak_rss()]
            .into_iter()
            .chain(stage_peaks.iter().map(|s| s.1))
            .flatten()
            .max();
        println!(
            "\n{h}x{w} ({preset:?} preset, {points} sparse points): model ready in {build_s:.1} \
             s; load average {load0} (start) / {} (end)",
            rss::load_average()
        );
        println!(
            "  memory: resident {} after building (peak {} so far), {} after the warm-up \
             forward (peak {} so far); peak of the timed forwards {}",
            rss::gb(rss_built),
            rss::gb(peak_built),
            rss::gb(rss_warm),
            rss::gb(peak_before),
            rss::gb(resets.then(rss::peak_rss).flatten())
        );
        if resets {
            let stages: Vec<String> = stage_peaks
                .iter()
                .map(|(s, p)| format!("{s} {}", rss::gb(*p)))
                .collect();
            println!("  peak during each stage: {}", stages.join(", "));
        } else {
            println!("  peak during each stage: n/a (this kernel cannot reset VmHWM)");
        }
        let mut key = Key::new("model", size.as_str()).preset(preset.name());
        let mut variant = Vec::new();
        if args.weights_dtype != WeightsDtype::F32 {
            variant.push(format!("{} weights on disk", args.weights_dtype.name()));
        }
        if resident.is_half() {
            variant.push(format!("{resident} resident"));
        }
        if !variant.is_empty() {
            key = key.variant(variant.join(", "));
        }
        let comparing = report.comparing();
        if comparing {
            println!(
                "  {:<24} {:>9} {:>12} {:>8}",
                "stage",
                "this (s)",
                "baseline (s)",
                report.compare.as_ref().map_or("", |c| c.ratio_title())
            );
        } else {
            println!("  {:<24} {:>9}", "stage", "this (s)");
        }
        for (name, v) in STAGES.into_iter().zip(ours) {
            // The least-squares fit takes about a millisecond: more digits.
            let prec = if name == "least-squares init" { 4 } else { 3 };
            match report.seconds(&key, name, v) {
                Some(p) => println!(
                    "  {name:<24} {v:>9.prec$} {p:>12.prec$} {:>8}",
                    report.ratio(v, p)
                ),
                None if comparing => {
                    println!("  {name:<24} {v:>9.prec$} {:>12} {:>8}", "-", "-")
                }
                None => println!("  {name:<24} {v:>9.prec$}"),
            }
        }
        match report.peak_rss(&key, peak) {
            Some(p) => println!(
                "  {:<24} {:>9} {:>12} {:>8}",
                "peak RSS",
                rss::gb(peak),
                rss::gb(Some(p)),
                report.ratio(peak.unwrap_or(0) as f64, p as f64)
            ),
            None if comparing => println!(
                "  {:<24} {:>9} {:>12} {:>8}",
                "peak RSS",
                rss::gb(peak),
                "-",
                "-"
            ),
            None => println!("  {:<24} {:>9}", "peak RSS", rss::gb(peak)),
        }
    }
    Ok(())
}
