//! `dprompt bench`: wall-clock medians of pipeline stages, measured in one run so that the
//! ratios between them are meaningful on a noisy machine.

use anyhow::{Context, Result};
use candle_core::{DType, Device, Tensor, Var};
use candle_dprompt::config::DepthPromptConfig;
use candle_dprompt::nn::conv_bn::ConvImpl;
use candle_dprompt::nn::fast_conv::Winograd;
use candle_dprompt::ops::propagation::{
    propagate, propagate_backward, step, step_reference, PropagationOrder,
};
use candle_dprompt::prompt::DepthPrompt;
use candle_dprompt::propagation::StepFn;
use candle_dprompt::weights::procedural::ProceduralWeights;
use clap::{Args, ValueEnum};
use std::time::{Duration, Instant};

mod backbone;
mod foundation;
mod model;
mod msda;
mod neck;
mod prompt_layers;
mod rss;
mod train;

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
    #[arg(long, value_enum)]
    preset: Option<ModelPreset>,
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
    /// Prompt stage: also time every layer (convs, concats, residual adds) of the first
    /// --conv choice, medians over --reps forwards.
    #[arg(long)]
    layers: bool,
}

#[derive(Clone, Copy, PartialEq, Eq, Debug, ValueEnum)]
enum ModelPreset {
    /// `DepthPromptConfig::tiny()` (train stage only).
    Tiny,
    Nyu,
    Kitti,
}

impl ModelPreset {
    /// `--preset` when given, else by the input width: KITTI for 1216-wide frames, NYU below.
    fn or_by_width(preset: Option<ModelPreset>, width: usize) -> ModelPreset {
        match preset {
            Some(p) => p,
            None if width >= 1000 => ModelPreset::Kitti,
            None => ModelPreset::Nyu,
        }
    }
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
    /// `ops::propagation::step` applied T times.
    Step,
    /// `ops::propagation::propagate`, the fused T-step loop with re-imposition.
    Fused,
    /// `ops::propagation::step_reference` applied T times.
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
    /// backbone, neck (its two attentions alone), head, peak RSS, vs PyTorch.
    Foundation,
    /// The whole model (forward_timed = forward): per-stage medians and peak RSS per size, vs
    /// PyTorch; --weights-dtype f16 times the f16-on-disk load path.
    Model,
    /// One fine-tuning step (train-mode forward, reference loss, backward, Adam on the
    /// reference's trainable set), batch 1, synthetic frame: seconds and peak RSS per size;
    /// --preset tiny|nyu|kitti (default: tiny and nyu at their training crops).
    Train,
}

pub fn run(args: &BenchArgs) -> Result<()> {
    if let Some(n) = args.threads {
        anyhow::ensure!(n > 0, "--threads must be at least 1");
        // Before any rayon or candle work: both read it when they first start their pools.
        std::env::set_var("RAYON_NUM_THREADS", n.to_string());
    }
    match args.stage {
        Stage::Propagation => propagation(args),
        Stage::Prompt => prompt(args),
        Stage::Msda => msda::run(args),
        Stage::Backbone => backbone::run(args),
        Stage::Neck => neck::run(args),
        Stage::Foundation => foundation::run(args),
        Stage::Model => model::run(args),
        Stage::Train => train::run(args),
    }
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

/// PyTorch 2.15 CPU times of 18 unfold-based `CSPNAccelerate` steps (k = 9, 2 threads), from
/// `reference/pytorch_cpu_timing.md`, by input size.
fn pytorch_cspn_ms(h: usize, w: usize) -> Option<f64> {
    match (h, w) {
        (228, 304) => Some(164.0),
        (240, 1216) => Some(2390.0),
        (352, 1216) => Some(2710.0),
        _ => None,
    }
}

fn propagation(args: &BenchArgs) -> Result<()> {
    let dev = Device::Cpu;
    let k = args.kernel;
    let steps = args.steps;
    println!(
        "propagation: {steps} steps, k = {k}, f32, batch 1, {} threads, median of {} runs",
        candle_core::utils::get_num_threads(),
        args.reps
    );
    for size in &args.sizes {
        let (h, w) = parse_size(size)?;
        let raw = Tensor::rand(-1f32, 1f32, (1, k * k, h, w), &dev)?;
        let guide = raw.broadcast_div(&raw.abs()?.sum_keepdim(1)?)?;
        let depth0 = Tensor::rand(0f32, 10f32, (1, 1, h, w), &dev)?;
        let mask = Tensor::rand(0f32, 1f32, (1, 1, h, w), &dev)?
            .lt(0.05)?
            .to_dtype(DType::F32)?;
        let imposed = depth0.affine(1.1, 0.0)?.mul(&mask)?;
        let keep = mask.affine(-1.0, 1.0)?;
        let chain = |f: StepFn, g: &Tensor, d0: &Tensor| -> Result<Tensor> {
            let mut d = d0.clone();
            for _ in 0..steps {
                d = f(g, &d, d0, k)?;
            }
            Ok(d)
        };
        let fused = |g: &Tensor, d0: &Tensor| -> Result<Tensor> {
            Ok(propagate(
                g,
                d0,
                &imposed,
                &keep,
                k,
                steps,
                PropagationOrder::PropagateThenReimpose,
            )?
            .get(steps)?)
        };
        let g_var = Var::from_tensor(&guide)?;
        let d_var = Var::from_tensor(&depth0)?;
        let backward = |build: &dyn Fn(&Tensor, &Tensor) -> Result<Tensor>| -> Result<Duration> {
            median_time_setup(
                args.reps,
                || {
                    build(g_var.as_tensor(), d_var.as_tensor())?
                        .sum_all()
                        .map_err(Into::into)
                },
                |loss| {
                    let grads = loss.backward()?;
                    anyhow::ensure!(
                        grads.get(g_var.as_tensor()).is_some(),
                        "no gradient reached the guide"
                    );
                    Ok(())
                },
            )
        };

        let want = |i: Impl| args.impls.contains(&i);
        let step_times = if want(Impl::Step) {
            Some((
                median_time(args.reps, || chain(step, &guide, &depth0).map(drop))?,
                backward(&|g, d0| chain(step, g, d0))?,
            ))
        } else {
            None
        };
        let fused_times = if want(Impl::Fused) {
            Some((
                median_time(args.reps, || fused(&guide, &depth0).map(drop))?,
                backward(&fused)?,
            ))
        } else {
            None
        };
        // The op's own backward, as the autodiff pass above calls it (the loss's gradient:
        // ones on the last step), without candle's gradient store around it.
        let own_backward = if fused_times.is_some() {
            let order = PropagationOrder::PropagateThenReimpose;
            let res = propagate(&guide, &depth0, &imposed, &keep, k, steps, order)?;
            let last = Tensor::ones((1, 1, 1, h, w), DType::F32, &dev)?;
            let grad = Tensor::cat(&[&res.narrow(0, 0, steps)?.zeros_like()?, &last], 0)?;
            Some(median_time(args.reps, || {
                propagate_backward(
                    &guide, &depth0, &imposed, &keep, k, steps, order, &res, &grad,
                )
                .map(drop)
                .map_err(Into::into)
            })?)
        } else {
            None
        };
        // What candle's backward pass itself spends on the guide's gradient (the store's
        // zeros_like plus add, at every op node), inside the backward times above.
        let accumulate = if fused_times.is_some() {
            Some(median_time(args.reps, || {
                guide
                    .zeros_like()?
                    .add(&guide)
                    .map(drop)
                    .map_err(Into::into)
            })?)
        } else {
            None
        };
        let reference = if want(Impl::Reference) {
            Some(median_time(args.reps.min(3), || {
                chain(step_reference, &guide, &depth0).map(drop)
            })?)
        } else {
            None
        };

        let ms = |d: Duration| d.as_secs_f64() * 1e3;
        let pytorch = pytorch_cspn_ms(h, w).filter(|_| steps == 18 && k == 9);
        println!("\n{h}x{w}:");
        let speedup = |fwd: Duration| {
            if let Some(pt) = pytorch {
                println!(
                    "  {:<38} PyTorch's unfold loop / this forward: {:.1}x",
                    "",
                    pt / ms(fwd)
                );
            }
        };
        if let Some((fwd, bwd)) = step_times {
            println!(
                "  {:<38} forward {:>8.1} ms   loss.backward() {:>8.1} ms   bwd/fwd {:>5.2}x",
                "step op x T",
                ms(fwd),
                ms(bwd),
                ms(bwd) / ms(fwd)
            );
            speedup(fwd);
        }
        if let (Some((fwd, autodiff)), Some(own)) = (fused_times, own_backward) {
            println!(
                "  {:<38} forward {:>8.1} ms   op backward {:>8.1} ms   bwd/fwd {:>5.2}x",
                "fused loop (with re-imposition)",
                ms(fwd),
                ms(own),
                ms(own) / ms(fwd)
            );
            speedup(fwd);
            println!(
                "  {:<38} loss.backward() through candle {:.1} ms ({:.2}x the forward): the op's \
                 backward (propagate_backward) plus candle's gradient store and graph nodes",
                "",
                ms(autodiff),
                ms(autodiff) / ms(fwd)
            );
            if let Some(acc) = accumulate {
                println!(
                    "  {:<38} (the store's zeros_like + add of the guide gradient alone: {:.1} ms)",
                    "",
                    ms(acc)
                );
            }
        }
        if let Some(r) = reference {
            println!(
                "  {:<38} forward {:>8.1} ms",
                "tensor-op reference x T",
                ms(r)
            );
            if let Some((fwd, _)) = step_times {
                println!(
                    "  {:<38} reference / step op forward: {:.1}x",
                    "",
                    ms(r) / ms(fwd)
                );
            }
        }
    }
    if args.impls.iter().any(|&i| i != Impl::Reference) {
        println!("\nPyTorch figures: reference/pytorch_cpu_timing.md (18 x CSPNAccelerate, 2 threads, another run on this kind of machine).");
    }
    Ok(())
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

/// PyTorch 2.15 CPU stage times (encoder, decoder) in ms, 2 threads, from
/// `reference/pytorch_cpu_timing.md` (staged re-execution, clean runs, medians).
fn pytorch_prompt_ms(h: usize, w: usize) -> Option<(f64, f64)> {
    match (h, w) {
        (228, 304) => Some((770.0, 610.0)),
        (240, 1216) => Some((5040.0, 3870.0)),
        _ => None,
    }
}

/// Multiply-add FLOPs (2 per MAC) of the branch's convs at `h x w`: (encoder, decoder).
fn prompt_flops(cfg: &DepthPromptConfig, h: usize, w: usize) -> (f64, f64) {
    let conv = |cin: usize, cout: usize, k: usize, (oh, ow): (usize, usize)| {
        2.0 * (cin * cout * k * k * oh * ow) as f64
    };
    let half = |(a, b): (usize, usize)| (a.div_ceil(2), b.div_ceil(2));
    let p = &cfg.prompt;
    let c = p.encoder_channels;
    let mut size = (h, w);
    let mut enc = conv(1, c[0], 3, size);
    let mut cin = c[0];
    let mut fe = vec![size, size];
    for (i, &blocks) in p.blocks.iter().enumerate() {
        let cout = c[i + 1];
        if i > 0 {
            size = half(size);
        }
        enc += conv(cin, cout, 3, size) + conv(cout, cout, 3, size);
        if i > 0 || cin != cout {
            enc += conv(cin, cout, 1, size);
        }
        enc += (blocks - 1) as f64 * 2.0 * conv(cout, cout, 3, size);
        cin = cout;
        if i > 0 {
            fe.push(size);
        }
    }
    for _ in 0..2 {
        size = half(size);
        enc += conv(c[4], c[4], 3, size);
        fe.push(size);
    }
    // fe = [fe1, .., fe7]; dec6 reads fe7's size, dec5 fe6's, ... (convT FLOPs at the input).
    let img = cfg.foundation.feature_channels;
    let d = p.decoder_channels;
    let ins = [
        img[4] + c[4],
        img[3] + d[0] + c[4],
        img[2] + d[1] + c[4],
        img[1] + d[2] + c[3],
        img[0] + d[3] + c[2],
    ];
    let mut dec = 0.0;
    for i in 0..5 {
        dec += conv(ins[i], d[i], 3, fe[6 - i]);
    }
    let full = (h, w);
    dec += conv(d[4] + c[1], p.guide_hidden, 3, full);
    dec += conv(p.guide_hidden + c[0], cfg.guide_channels(), 3, full);
    if cfg.propagation.confidence {
        dec += conv(d[4] + c[1], p.confidence_hidden, 3, full);
        dec += conv(p.confidence_hidden + c[0], 1, 3, full);
    }
    (enc, dec)
}

fn prompt(args: &BenchArgs) -> Result<()> {
    let dev = Device::Cpu;
    let cfg = DepthPromptConfig::nyu();
    let vb = ProceduralWeights::fixtures(1001).into_var_builder(DType::F32, &dev);
    let mut branch = DepthPrompt::new(&cfg, vb).context("building the prompt branch")?;
    println!(
        "prompt branch: official widths, f32, batch 1, eval (BN folded), {} threads, median of \
         {} runs (candle convs: at most 3)",
        candle_core::utils::get_num_threads(),
        args.reps
    );
    for size in &args.sizes {
        let (h, w) = parse_size(size)?;
        // About 5% valid points; the cost does not depend on the values.
        let dep = Tensor::rand(0f32, 1f32, (1, 1, h, w), &dev)?;
        let dep = dep
            .ge(0.95)?
            .to_dtype(DType::F32)?
            .mul(&dep.affine(10.0, 0.0)?)?;
        let mut s = (h, w);
        let mut image = Vec::new();
        for &c in &cfg.foundation.feature_channels {
            s = (s.0.div_ceil(2), s.1.div_ceil(2));
            image.push(Tensor::randn(0f32, 1f32, (1, c, s.0, s.1), &dev)?);
        }
        let (f_enc, f_dec) = prompt_flops(&cfg, h, w);
        println!(
            "\n{h}x{w}: {:.1} GFLOP encoder, {:.1} GFLOP decoder",
            f_enc / 1e9,
            f_dec / 1e9
        );
        let pytorch = pytorch_prompt_ms(h, w);
        for &choice in &args.conv {
            let (imp, reps, name) = match choice {
                ConvChoice::Fast => (ConvImpl::Fast(Winograd::Auto), args.reps, "fast"),
                ConvChoice::FastF2 => (ConvImpl::Fast(Winograd::F2), args.reps, "fast F2"),
                ConvChoice::FastF4 => (ConvImpl::Fast(Winograd::F4), args.reps, "fast F4"),
                ConvChoice::Direct => (ConvImpl::Fast(Winograd::Off), args.reps, "direct"),
                ConvChoice::Candle => (ConvImpl::Candle, args.reps.min(3), "candle"),
            };
            branch.set_impl(imp);
            let enc = branch.encoder.forward_t(&dep, false)?;
            let t_enc = timed(reps, || {
                branch.encoder.forward_t(&dep, false).map(drop)?;
                Ok(())
            })?;
            let t_dec = timed(reps, || {
                branch.decoder.forward_t(&image, &enc, false).map(drop)?;
                Ok(())
            })?;
            let ms = |d: f64| d * 1e3;
            let line = |part: &str, t: Timing, flops: f64, pt: Option<f64>| {
                let ratio = pt
                    .map(|pt| format!("  {:>5.2}x PyTorch's {:>4.0} ms", ms(t.wall) / pt, pt))
                    .unwrap_or_default();
                let cpu = t
                    .cpu
                    .map(|c| {
                        format!(
                            "  | CPU {:>8.1} ms/run ({:>5.1} GFLOP/CPU-s, {:.2} cores busy)",
                            ms(c),
                            flops / c / 1e9,
                            c / t.wall
                        )
                    })
                    .unwrap_or_default();
                println!(
                    "  {name:<9} {part:<8} {:>8.1} ms {:>6.1} GFLOP/s{ratio}{cpu}",
                    ms(t.wall),
                    flops / t.wall / 1e9
                );
            };
            line("encoder", t_enc, f_enc, pytorch.map(|p| p.0));
            line("decoder", t_dec, f_dec, pytorch.map(|p| p.1));
            let total = Timing {
                wall: t_enc.wall + t_dec.wall,
                cpu: t_enc.cpu.zip(t_dec.cpu).map(|(a, b)| a + b),
            };
            line("total", total, f_enc + f_dec, pytorch.map(|p| p.0 + p.1));
            if args.layers && Some(&choice) == args.conv.first() {
                prompt_layers::run(&branch, &dep, &image, reps)?;
            }
        }
    }
    println!(
        "\nPyTorch figures: reference/pytorch_cpu_timing.md (prompt encoder / decoder stages, 2 \
         threads, another run on this kind of machine). Ratio = our time / PyTorch's."
    );
    Ok(())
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
