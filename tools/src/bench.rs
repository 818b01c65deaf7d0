//! `dprompt bench`: wall-clock medians of pipeline stages on this machine, as absolute
//! figures. `--save FILE` writes them as JSON, `--baseline FILE` shows them against such a
//! file measured on the same kind of host (see `baseline` and docs/benchmarks.md).

use anyhow::{Context, Result};
use candle_core::DType;
use candle_dprompt::weights::resident::Resident;
use candle_dprompt::Preset;
use clap::{Args, ValueEnum};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, SystemTime};

mod backbone;
mod baseline;
mod foundation;
mod model;
mod model_paired;
mod msda;
mod neck;
mod prompt;
mod prompt_layers;
mod propagation;
mod rss;
mod train;

use baseline::{BenchFile, Comparison, Host, Report};

#[derive(Args)]
pub struct BenchArgs {
    /// What to time.
    #[arg(value_enum, default_value_t = Stage::Propagation)]
    stage: Stage,
    /// Input sizes as HxW (default: the NYU test crop 228x304 and the KITTI crop 240x1216).
    #[arg(long, value_delimiter = ',', default_values_t = ["228x304".to_string(), "240x1216".to_string()])]
    sizes: Vec<String>,
    /// Propagation steps per timed run.
    #[arg(long, default_value_t = 18)]
    steps: usize,
    /// Propagation window size k.
    #[arg(long, default_value_t = 9)]
    kernel: usize,
    /// Timed repetitions per measurement (the median is reported).
    #[arg(long, default_value_t = 7)]
    reps: usize,
    /// Which implementations to time: the per-step custom op, the fused loop op, and the
    /// tensor-op reference (forward only; about 0.2-0.6 s per run at KITTI size).
    #[arg(long, value_enum, value_delimiter = ',', default_values_t = [Impl::Step, Impl::Fused, Impl::Reference])]
    impls: Vec<Impl>,
    /// Prompt stage: which conv implementations to time (candle's ops take several seconds
    /// per run at KITTI size, so they get at most 3 repetitions).
    #[arg(long, value_enum, value_delimiter = ',', default_values_t = [ConvChoice::Fast, ConvChoice::Candle])]
    conv: Vec<ConvChoice>,
    /// Model and train stages: the preset (default: NYU at 228x304, KITTI at 1216-wide sizes;
    /// without --sizes, model runs nyu at 228x304, kitti at 240x1216 and 352x1216, tiny at
    /// 64x96; train runs each preset at its training crop, tiny and nyu by default).
    #[arg(long, value_parser = dprompt_tools::preset_arg::parser())]
    preset: Option<Preset>,
    /// Worker threads (sets RAYON_NUM_THREADS, which sizes both rayon's global pool and
    /// candle's CPU kernels; default: that variable, else the core count).
    #[arg(long)]
    threads: Option<usize>,
    /// Model stage: the compute dtype (f32; f64 also works).
    #[arg(long, default_value = "f32")]
    dtype: String,
    /// Model stage: the weights' dtype. f32: procedural weights in memory; f16 / bf16: the
    /// weights are written once to a temporary safetensors file in that dtype and loaded
    /// through DepthCompleter::load.
    #[arg(long, value_enum, default_value_t = WeightsDtype::F32)]
    weights_dtype: WeightsDtype,
    /// Model stage: the precision the weight matrices are kept in memory (f32, f16, bf16;
    /// DepthCompleter::load_resident): half precision holds them in half the bytes and
    /// widens one layer's matrix at a time.
    #[arg(long, default_value = "f32", value_parser = parse_resident)]
    resident: Resident,
    /// Model stage: also build the model with this resident precision, in the same process,
    /// and alternate the two models' forwards (the order swapped every round); per stage the
    /// median of the per-round ratios --resident / this, a same-run ratio that a noisy host
    /// does not spoil. Procedural weights only; both models run with the f32 allocator
    /// settings, and the peak RSS holds both.
    #[arg(long, value_name = "RESIDENT", value_parser = parse_resident)]
    paired_with: Option<Resident>,
    /// Prompt stage: also time every layer (convs, concats, residual adds) of the first
    /// --conv choice, medians over --reps forwards.
    #[arg(long)]
    layers: bool,
    /// `train`: one autodiff graph through the whole step instead of recomputing the
    /// foundation for the backward (more memory, one foundation forward less).
    #[arg(long, alias = "keep-foundation-graph")]
    one_graph: bool,
    /// `train`: also recompute the prompt encoder (`dprompt finetune --recompute-encoder`:
    /// `auto`, the default, from 150,000 pixels, e.g. KITTI's 240x1216; the flag alone: `on`).
    #[arg(
        long,
        value_enum,
        num_args = 0..=1,
        default_value = "auto",
        default_missing_value = "on",
        conflicts_with = "one_graph"
    )]
    recompute_encoder: dprompt_tools::finetune::step::EncoderRecompute,
    /// Write this run's figures (medians, peak RSS per size) to FILE as JSON (format
    /// dprompt-bench/1: host, date, label, entries), for a later --baseline.
    #[arg(long, value_name = "FILE")]
    save: Option<PathBuf>,
    /// Show each figure beside the matching one of FILE (same bench, size and part; written
    /// by --save, or by your own script in the same format) and the ratio this / baseline.
    /// No ratios when FILE was measured on another CPU model or SIMD level.
    #[arg(long, value_name = "FILE")]
    baseline: Option<PathBuf>,
    /// With --baseline: print the ratios even when the baseline comes from another kind of
    /// host (marked as not a same-host comparison).
    #[arg(long, requires = "baseline")]
    baseline_any_host: bool,
    /// With --save: the label stored with the figures (default "dprompt <version>").
    #[arg(long, value_name = "TEXT")]
    label: Option<String>,
}

/// `--preset` when given, else by the input width: KITTI for 1216-wide frames, NYU below.
fn preset_or_by_width(preset: Option<Preset>, width: usize) -> Preset {
    match preset {
        Some(p) => p,
        None if width >= 1000 => Preset::Kitti,
        None => Preset::Nyu,
    }
}

impl BenchArgs {
    /// Whether the binary should take the lean allocator settings: a half-precision
    /// `--resident` measured alone (a paired run gives both models the f32 settings).
    pub fn lean_allocator(&self) -> bool {
        self.resident.is_half() && self.paired_with.is_none()
    }
}

fn parse_resident(s: &str) -> Result<Resident, String> {
    s.parse()
        .map_err(|e: candle_dprompt::weights::resident::UnknownResident| e.to_string())
}

#[derive(Clone, Copy, PartialEq, Eq, Debug, ValueEnum)]
enum WeightsDtype {
    F32,
    F16,
    Bf16,
}

impl WeightsDtype {
    fn dtype(self) -> DType {
        match self {
            WeightsDtype::F32 => DType::F32,
            WeightsDtype::F16 => DType::F16,
            WeightsDtype::Bf16 => DType::BF16,
        }
    }

    fn name(self) -> &'static str {
        match self {
            WeightsDtype::F32 => "f32",
            WeightsDtype::F16 => "f16",
            WeightsDtype::Bf16 => "bf16",
        }
    }
}

#[derive(Clone, Copy, PartialEq, Eq, Debug, ValueEnum)]
enum ConvChoice {
    /// `nn::fast_conv` with its default Winograd policy (F(4x4,3x3) up to 256 input
    /// channels, F(2x2,3x3) above).
    Fast,
    /// `nn::fast_conv`, Winograd F(2x2,3x3) for every 3x3 stride-1 conv.
    FastF2,
    /// `nn::fast_conv`, Winograd F(4x4,3x3) for every 3x3 stride-1 conv.
    FastF4,
    /// `nn::fast_conv` without Winograd (direct shift-gemm).
    Direct,
    /// candle's `conv2d` / `conv_transpose2d`.
    Candle,
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Impl {
    /// `propagation::step` applied T times.
    Step,
    /// `propagation::propagate`, the fused T-step loop with re-imposition.
    Fused,
    /// `propagation::step_reference` applied T times.
    Reference,
}

#[derive(Clone, Copy, ValueEnum)]
enum Stage {
    /// T propagation steps (k x k, f32, batch 1): custom op vs tensor-op reference, forward
    /// and backward.
    Propagation,
    /// The depth prompt branch (official widths, procedural weights, f32, batch 1, eval):
    /// encoder on the sparse depth and decoder on image features, forward.
    Prompt,
    /// The HAHI deformable cross-attention (f32, batch 1): sampling op vs tensor-op reference,
    /// forward and backward, and the whole attention module.
    Msda,
    /// The DepthFormer Swin-L backbone with its conv stem (procedural weights, f32, batch 1),
    /// forward only.
    Backbone,
    /// The official HAHI neck (procedural weights, f32, batch 1, eval), forward, and its two
    /// attentions alone.
    Neck,
    /// The DepthFormer foundation (procedural official-size weights, f32, batch 1, eval):
    /// backbone, neck (its two attentions alone), head, peak RSS.
    Foundation,
    /// The whole model (forward_timed = forward): per-stage medians and peak RSS per size;
    /// --weights-dtype f16 times the f16-on-disk load path.
    Model,
    /// One fine-tuning step (train-mode forward, reference loss, backward, Adam on the
    /// reference's trainable set), batch 1, synthetic frame: seconds and peak RSS per size;
    /// --preset tiny|nyu|kitti (default: tiny and nyu at their training crops).
    Train,
}

/// "SIMD: <the level the kernels run at and why>", with a note on gemm when that is below the
/// CPU's level (gemm has no switch: it keeps its own dispatch).
fn simd_line() -> String {
    use candle_dprompt::simd;
    let mut line = format!("SIMD: {}", simd::describe());
    if simd::level_name() != simd::cpu_level_name() {
        line.push_str(
            "; gemm (convs, linears, matmuls) and candle's own CPU kernels have no switch and \
             still use the CPU's",
        );
    }
    line
}

pub fn run(args: &BenchArgs) -> Result<()> {
    if let Some(n) = args.threads {
        anyhow::ensure!(n > 0, "--threads must be at least 1");
        // Before any rayon or candle work: both read it when they first start their pools.
        std::env::set_var("RAYON_NUM_THREADS", n.to_string());
    }
    let child = rss::is_child();
    if let (Some(path), false) = (&args.save, child) {
        // Fail now rather than after the benchmark.
        let dir = match path.parent() {
            Some(d) if !d.as_os_str().is_empty() => d,
            _ => Path::new("."),
        };
        anyhow::ensure!(
            dir.is_dir(),
            "--save {}: the folder {} does not exist",
            path.display(),
            dir.display()
        );
    }
    let host = Host::this(candle_core::utils::get_num_threads());
    let compare = match &args.baseline {
        Some(path) => Some(Comparison::new(
            path.clone(),
            BenchFile::load(path)?,
            &host,
            args.baseline_any_host,
        )),
        None => None,
    };
    if !child {
        println!("{}", simd_line());
    }
    if let (Some(c), false) = (&compare, child) {
        for line in c.banner(&host) {
            println!("{line}");
        }
        println!();
    }
    let mut report = Report::new(compare);
    let r = &mut report;
    match args.stage {
        Stage::Propagation => propagation::run(args, r),
        Stage::Prompt => prompt::run(args, r),
        Stage::Msda => msda::run(args, r),
        Stage::Backbone => backbone::run(args, r),
        Stage::Neck => neck::run(args, r),
        Stage::Foundation => foundation::run(args, r),
        Stage::Model => model::run(args, r),
        Stage::Train => train::run(args, r),
    }?;
    if child {
        // The parent collects the figures (for --save) from the file it named.
        if let Some(path) = std::env::var_os(baseline::RESULTS_ENV) {
            baseline::write_results(Path::new(&path), &report.results)?;
        }
        return Ok(());
    }
    if let Some(c) = &report.compare {
        let n = report.matched();
        if n == 0 {
            println!(
                "\nbaseline: no figure of this run has an entry in {} (same bench, size, part; \
                 preset and variant where both give one)",
                c.path.display()
            );
        } else if c.show {
            println!(
                "\nbaseline: {n} of this run's {} figures matched an entry of {}",
                report.results.entries.len(),
                c.path.display()
            );
        }
    }
    if let Some(path) = &args.save {
        let label = args
            .label
            .clone()
            .unwrap_or_else(|| format!("dprompt {}", env!("CARGO_PKG_VERSION")));
        let (entries, peaks) = (report.results.entries.len(), report.results.peak_rss.len());
        let date = baseline::utc_date(SystemTime::now());
        BenchFile::new(host, date, label, report.results).save(path)?;
        println!(
            "\nsaved {entries} figures and {peaks} peak RSS values to {}",
            path.display()
        );
    }
    Ok(())
}

fn parse_size(s: &str) -> Result<(usize, usize)> {
    let (h, w) = s
        .split_once('x')
        .with_context(|| format!("size '{s}' is not HxW"))?;
    Ok((
        h.trim()
            .parse()
            .with_context(|| format!("height in '{s}'"))?,
        w.trim()
            .parse()
            .with_context(|| format!("width in '{s}'"))?,
    ))
}

/// Median wall time of `reps` runs of `f`, after one warm-up run. Also prints the minimum wall
/// time and the mean CPU time per run (all threads, from `/proc/self/task/*/schedstat`), which
/// vary much less than the median on a shared machine.
fn median_time(reps: usize, mut f: impl FnMut() -> Result<()>) -> Result<Duration> {
    f()?;
    let mut times = Vec::with_capacity(reps);
    let mut cpu = Vec::with_capacity(reps);
    for _ in 0..reps.max(1) {
        let cpu0 = thread_cpu_ns();
        let start = Instant::now();
        f()?;
        times.push(start.elapsed());
        cpu.extend(cpu0.zip(thread_cpu_ns()).map(|(a, b)| b - a));
    }
    times.sort();
    print_spread(times[0], &cpu);
    Ok(times[times.len() / 2])
}

/// Prints the minimum wall time and the minimum and mean CPU time per run (ns per run).
fn print_spread(min: Duration, cpu_ns: &[u64]) {
    let cpu = match (cpu_ns.iter().min(), cpu_ns.len()) {
        (Some(&lo), n) => {
            let mean = cpu_ns.iter().sum::<u64>() as f64 / n as f64;
            format!(
                ", CPU min {:.2} / mean {:.2} ms per run",
                lo as f64 / 1e6,
                mean / 1e6
            )
        }
        _ => String::new(),
    };
    println!("    (wall min {:.2} ms{cpu})", min.as_secs_f64() * 1e3);
}

/// Nanoseconds run by all threads of this process so far (threads that exited are not
/// counted: rayon's pool persists, so differences over a benchmark are exact).
fn thread_cpu_ns() -> Option<u64> {
    let mut total = 0u64;
    for e in std::fs::read_dir("/proc/self/task").ok()? {
        let p = e.ok()?.path().join("schedstat");
        let s = std::fs::read_to_string(p).ok()?;
        total += s.split_whitespace().next()?.parse::<u64>().ok()?;
    }
    Some(total)
}

/// Median of `reps` runs of `timed`, each on a fresh value from the untimed `setup`.
fn median_time_setup<S>(
    reps: usize,
    mut setup: impl FnMut() -> Result<S>,
    mut timed: impl FnMut(S) -> Result<()>,
) -> Result<Duration> {
    timed(setup()?)?;
    let mut times = Vec::with_capacity(reps);
    let mut cpu = Vec::with_capacity(reps);
    for _ in 0..reps.max(1) {
        let input = setup()?;
        let cpu0 = thread_cpu_ns();
        let start = Instant::now();
        timed(input)?;
        times.push(start.elapsed());
        cpu.extend(cpu0.zip(thread_cpu_ns()).map(|(a, b)| b - a));
    }
    times.sort();
    print_spread(times[0], &cpu);
    Ok(times[times.len() / 2])
}

/// Wall-clock median and mean process CPU time (all threads) of a run.
#[derive(Clone, Copy)]
struct Timing {
    wall: f64,
    cpu: Option<f64>,
}

/// This process's user + system CPU seconds so far (Linux `/proc/self/stat`, 10 ms ticks).
fn process_cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    let fields: Vec<&str> = stat.rsplit_once(')')?.1.split_whitespace().collect();
    let ticks = fields.get(11)?.parse::<f64>().ok()? + fields.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

/// [`median_time`] plus the mean CPU time of the timed runs: on a shared machine the wall
/// time depends on the other load, the CPU time much less.
fn timed(reps: usize, mut f: impl FnMut() -> Result<()>) -> Result<Timing> {
    f()?;
    let reps = reps.max(1);
    let mut times = Vec::with_capacity(reps);
    let cpu0 = process_cpu_seconds();
    for _ in 0..reps {
        let start = Instant::now();
        f()?;
        times.push(start.elapsed().as_secs_f64());
    }
    let cpu = cpu0
        .zip(process_cpu_seconds())
        .map(|(a, b)| (b - a) / reps as f64);
    times.sort_by(f64::total_cmp);
    Ok(Timing {
        wall: times[times.len() / 2],
        cpu,
    })
}
