//! `dprompt`: the command-line tool of candle-dprompt.
//!
//! `bench` times parts of the pipeline; `infer` and `eval` run a predictor (`model`: Depth
//! Prompting, `foundation`: its least-squares-aligned foundation prediction alone, both from
//! the converted checkpoint of `--weights`; `nearest`: the weight-free baseline). A method
//! that needs weights exits with status 2 when `--weights` is missing (see
//! `dprompt_tools::predictor`); other errors exit with status 1. `finetune` trains (few-shot
//! adaptation, or the tiny preset from scratch on synthetic scenes); `demo` runs the
//! committed tiny weights on a synthetic scene they never saw (`--sweep`: on every sensor
//! pattern over N of them).

mod bench;

use anyhow::Context as _;
use clap::{Parser, Subcommand};
use dprompt_tools::commands::{self, CommandError};
use dprompt_tools::memory::huge_blocks::{self, LeanAllocator};

/// The system allocator, but for a lean run's huge blocks (see `configure_allocator`).
#[global_allocator]
static ALLOCATOR: LeanAllocator = LeanAllocator;

#[derive(Parser)]
#[command(
    name = "dprompt",
    version,
    about = "Depth Prompting on Candle: sensor-agnostic depth completion"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Time a part of the pipeline on this machine.
    Bench(bench::BenchArgs),
    /// Dense depth from an RGB image and sparse depth (PNG, .npy, CSV or Velodyne .bin).
    Infer(commands::infer::InferArgs),
    /// Evaluate methods on a dataset with the paper's protocols; tables, JSON and CSV.
    Eval(commands::eval::EvalArgs),
    /// Fine-tune on a few images of a sensor (the paper's Table 3), or train the tiny preset
    /// from scratch on synthetic scenes; checkpoints, loss.csv, loss.png, final weights.
    Finetune(Box<dprompt_tools::finetune::FinetuneArgs>),
    /// Run the tiny model on a synthetic scene it never trained on: a picture (RGB | sparse |
    /// prediction | error) and the metrics of nearest fill, aligned foundation and the model;
    /// with --sweep, every sensor pattern on N held-out scenes (table, sweep.csv, sweep.png).
    /// Default weights: weights/tiny.safetensors (current folder, else the source tree).
    Demo(dprompt_tools::demo::DemoArgs),
}

/// Keeps freed memory in the process: glibc's malloc serves every block above its mmap
/// threshold (128 KiB, rising to 32 MiB) with a fresh mapping and returns freed heap tops to the
/// OS, while a forward frees and reallocates tens-of-megabyte tensors thousands of times, so
/// each reuse faulted in pages the kernel had to zero again (~40% of a 228x304 forward's CPU
/// samples were `clear_page`). With no mmaps and no trimming the heap reaches the forward's
/// peak once and is reused. Measured against mimalloc (which purges freed memory the same way)
/// and glibc's defaults in docs/benchmarks.md ("Allocator").
///
/// `lean` (a half-precision `--resident`: a machine short of memory) keeps that for every block
/// but the huge ones, from [`huge_blocks::HUGE_BLOCK`] up, which glibc maps apart when its heap
/// has no free chunk for them: kept in the heap they fragment it, and at 352x1216 the heap then
/// held 0.2 GB more than the forward ever had live. [`LeanAllocator`] keeps such a mapped block
/// when it is freed, for the next request of about its size, within a bound (see
/// `huge_blocks`), so that it is not faulted in afresh.
fn configure_allocator(lean: bool) {
    if lean {
        huge_blocks::enable();
    }
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator parameters; it is called before any thread starts.
    unsafe {
        match lean {
            // A fixed threshold also stops glibc from raising it by itself.
            true => libc::mallopt(libc::M_MMAP_THRESHOLD, HUGE_BLOCK),
            false => libc::mallopt(libc::M_MMAP_MAX, 0),
        };
        libc::mallopt(libc::M_TRIM_THRESHOLD, libc::c_int::MAX);
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    let _ = lean;
}

/// glibc's mmap threshold in a lean run.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
const HUGE_BLOCK: libc::c_int = huge_blocks::HUGE_BLOCK as libc::c_int;

impl Command {
    /// Whether the command asked for the lean memory of half-precision resident weights.
    fn lean(&self) -> bool {
        match self {
            Command::Bench(a) => a.lean_allocator(),
            Command::Infer(a) => a.resident.is_half(),
            Command::Eval(a) => a.resident.is_half(),
            _ => false,
        }
    }
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    configure_allocator(cli.command.lean());
    match run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", error_chain(&e));
            std::process::ExitCode::FAILURE
        }
    }
}

/// The error and its causes on one line, `context: error: cause`, leaving out a cause whose
/// text the line already holds: an error that prints its source in its own message (as
/// `{path}: {source}` does) and also returns it as its source would otherwise say it twice.
fn error_chain(e: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if text.is_empty() || out.contains(&text) {
            continue;
        }
        if !out.is_empty() {
            out.push_str(": ");
        }
        out.push_str(&text);
    }
    out
}

fn run(cli: Cli) -> anyhow::Result<()> {
    // The library runs past a DPROMPT_SIMD value it does not know (at the CPU's level); the
    // CLI refuses it, so that a typo does not time or run the wrong kernels.
    candle_dprompt::simd::setting()?;
    match cli.command {
        Command::Bench(args) => bench::run(&args),
        Command::Infer(args) => {
            let summary = exit_on(commands::infer::run(&args))
                .with_context(|| format!("dprompt infer --rgb {}", args.rgb.display()))?;
            let run = &summary.run;
            for o in &run.outputs {
                if o.dropped_far > 0 {
                    eprintln!(
                        "warning: {}: dropped {} sparse point(s) beyond {} m \
                         (--max-sparse-depth)",
                        o.stem,
                        o.dropped_far,
                        args.max_sparse_depth
                            .unwrap_or(args.preset.max_sparse_depth())
                    );
                }
                println!(
                    "{}: {}x{}, {} sparse points -> depth {:.3}..{:.3} m, {} files in {}",
                    o.stem,
                    o.size.0,
                    o.size.1,
                    o.sparse_points,
                    o.min,
                    o.max,
                    o.files.len(),
                    args.out.display()
                );
            }
            if args.rgb.is_dir() {
                let shard = match args.shard.filter(|s| !s.is_whole()) {
                    Some(s) => format!(
                        " (shard {s}: {} of {} pairs)",
                        run.outputs.len(),
                        run.pairs_total
                    ),
                    None => String::new(),
                };
                println!(
                    "{}{shard}; predictor built once in {:.1} s",
                    run.throughput.describe(),
                    summary.load.as_secs_f64()
                );
            }
            Ok(())
        }
        Command::Eval(args) => match &args.command {
            Some(commands::eval::EvalCommand::Merge(m)) => {
                let summary = exit_on(commands::eval::merge(m)).with_context(|| {
                    let dirs: Vec<String> =
                        m.shards.iter().map(|d| d.display().to_string()).collect();
                    format!("dprompt eval merge {}", dirs.join(" "))
                })?;
                print!("{}", summary.report.tables());
                let shards: Vec<String> = summary.shards.iter().map(|s| s.to_string()).collect();
                println!(
                    "merged {} frames of shards {}; wrote {} and {}",
                    summary.report.frames,
                    shards.join(", "),
                    m.out.join("eval.json").display(),
                    m.out.join("eval.csv").display()
                );
                Ok(())
            }
            None => {
                let summary = exit_on(commands::eval::run(&args)).with_context(|| {
                    let raw_root = args
                        .raw_root
                        .as_ref()
                        .map(|r| format!(" --raw-root {}", r.display()))
                        .unwrap_or_default();
                    format!(
                        "dprompt eval --dataset {} --root {}{raw_root}",
                        args.dataset.map_or("?", |d| d.name()),
                        args.root
                            .as_deref()
                            .map_or("?".into(), |r| r.display().to_string())
                    )
                })?;
                let outcome = &summary.outcome;
                print!("{}", outcome.report.tables());
                let resumed = match (&args.out, outcome.resumed) {
                    (Some(dir), n) if n > 0 => {
                        format!(", {n} finished earlier (records in {})", dir.display())
                    }
                    _ => String::new(),
                };
                println!(
                    "{}{resumed}; predictors built once in {:.1} s",
                    outcome.throughput.describe(),
                    summary.load.as_secs_f64()
                );
                if let Some(dir) = &args.out {
                    println!(
                        "wrote {} and {}",
                        dir.join("eval.json").display(),
                        dir.join("eval.csv").display()
                    );
                }
                Ok(())
            }
        },
        Command::Finetune(args) => {
            let r = dprompt_tools::finetune::run(&args)
                .with_context(|| format!("dprompt finetune --out {}", args.out.display()))?;
            let last = r.losses.last().map_or(f64::NAN, |l| l.1);
            println!(
                "trained steps {}..{} ({} per epoch) on {} of {} frames in {:.1} s; last loss {:.4}",
                r.start_step + 1,
                r.end_step,
                r.steps_per_epoch,
                r.frames,
                r.source_frames,
                r.seconds,
                last
            );
            println!(
                "wrote {}, {}, {} and {} checkpoint(s) in {}",
                r.weights.display(),
                r.csv.display(),
                r.png.display(),
                r.checkpoints.len(),
                args.run_dir().display()
            );
            Ok(())
        }
        Command::Demo(args) => {
            let r = dprompt_tools::demo::run(&args).context("dprompt demo")?;
            print!("{}", r.table());
            Ok(())
        }
    }
}

/// An unavailable method exits with status 2 and its message; other errors go to anyhow
/// (status 1).
fn exit_on<T>(r: Result<T, CommandError>) -> anyhow::Result<T> {
    match r {
        Ok(v) => Ok(v),
        Err(e @ CommandError::Unavailable { .. }) => {
            eprintln!("error: {e}");
            std::process::exit(e.exit_code());
        }
        Err(CommandError::Failed(e)) => Err(e.into()),
        Err(e @ CommandError::EvalRun(_)) => Err(e.into()),
    }
}
