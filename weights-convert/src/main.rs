//! `convert-weights`: PyTorch checkpoint (`.pth`, `.pth.tar`, `.tar`, `.pt`) to safetensors.
//!
//! ```text
//! convert-weights INPUT OUTPUT [--kind depthprompting|depthformer|resnet34]
//!                 [--dtype f32|f16|bf16] [--check nyu|kitti]
//! convert-weights --list INPUT
//! ```

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use clap::{Parser, ValueEnum};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use weights_convert::{DType, Kind, Options, Stage};

/// Convert a PyTorch checkpoint to safetensors without executing anything from it.
#[derive(Debug, Parser)]
#[command(name = "convert-weights", version, about)]
struct Cli {
    /// The PyTorch checkpoint (zip or legacy format).
    input: PathBuf,

    /// The safetensors file to write (replaced atomically).
    #[arg(required_unless_present = "list")]
    output: Option<PathBuf>,

    /// Print every tensor (name, dtype, shape) and the nesting path chosen; write nothing.
    #[arg(long, conflicts_with_all = ["output", "kind", "dtype", "check"])]
    list: bool,

    /// Map a known checkpoint family onto the port's names (default: keep every tensor).
    #[arg(long, value_enum)]
    kind: Option<KindArg>,

    /// Convert floating-point tensors to this dtype (integer buffers stay as they are).
    #[arg(long, value_enum)]
    dtype: Option<DTypeArg>,

    /// Check the output's keys and shapes against the official state_dict of this model
    /// (Depthprompting_depthformer_<nyu|kitti>.tar); write nothing on a mismatch.
    #[arg(long, value_parser = official_model_parser())]
    check: Option<String>,

    /// With --kind, keep num_batches_tracked and relative_position_index.
    #[arg(long)]
    keep_derived: bool,

    /// Where the state dict is, as keys joined by '/' (e.g. model/state_dict); default: found.
    #[arg(long, value_name = "PATH")]
    state_dict_key: Option<String>,

    /// Convert float tensors that hold NaN or infinite values instead of refusing them.
    #[arg(long)]
    allow_non_finite: bool,

    /// Hide the progress bar (it is hidden anyway when stderr is not a terminal).
    #[arg(long)]
    quiet: bool,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum KindArg {
    /// The whole DepthPrompting model (Depthprompting_depthformer_*.tar).
    Depthprompting,
    /// The DepthFormer toolbox checkpoint: backbone, neck, decode_head.
    Depthformer,
    /// torchvision resnet34: layer1..4 become the prompt encoder's conv2..5.
    Resnet34,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum DTypeArg {
    /// 32-bit float.
    F32,
    /// 16-bit float (IEEE half).
    F16,
    /// bfloat16.
    Bf16,
}

/// `--check`'s values: the official models of the key schema, each with its checkpoint.
fn official_model_parser() -> clap::builder::PossibleValuesParser {
    clap::builder::PossibleValuesParser::new(dprompt_schema::OFFICIAL_MODELS.map(|m| {
        clap::builder::PossibleValue::new(m).help(format!(
            "The official {} model (Depthprompting_depthformer_{m}.tar)",
            m.to_uppercase()
        ))
    }))
}

/// A bar over the `total` bytes of a long step (hashing the input, writing the output) for
/// checkpoints of a gigabyte; hidden when stderr is not a terminal or with `--quiet`.
fn bytes_bar(total: u64, what: &'static str, quiet: bool) -> ProgressBar {
    let target = if quiet {
        ProgressDrawTarget::hidden()
    } else {
        ProgressDrawTarget::stderr()
    };
    let bar = ProgressBar::with_draw_target(Some(total), target);
    if let Ok(style) = ProgressStyle::with_template(
        "{msg} [{bar:40}] {bytes}/{total_bytes}, {bytes_per_sec}, eta {eta}",
    ) {
        bar.set_style(style.progress_chars("=> "));
    }
    bar.set_message(what);
    bar
}

fn state_dict_path(cli: &Cli) -> Option<Vec<String>> {
    cli.state_dict_key.as_ref().map(|p| {
        p.split('/')
            .filter(|s| !s.is_empty())
            .map(str::to_string)
            .collect()
    })
}

fn shape(s: &[usize]) -> String {
    if s.is_empty() {
        "scalar".to_string()
    } else {
        s.iter()
            .map(|d| d.to_string())
            .collect::<Vec<_>>()
            .join("x")
    }
}

fn run_list(cli: &Cli) -> Result<()> {
    let l = weights_convert::list(&cli.input, state_dict_path(cli).as_deref())
        .with_context(|| format!("reading {}", cli.input.display()))?;
    println!("# file: {}", cli.input.display());
    println!("# format: {}, pickle protocol {}", l.format, l.protocol);
    println!(
        "# state dict: {} ({} tensors, `module.` stripped from {} keys)",
        l.state_dict_path,
        l.tensors.len(),
        l.stripped
    );
    for o in &l.others {
        println!("# other entry: {o}");
    }
    for (k, what) in &l.non_tensors {
        println!("# non-tensor in state dict: {k}: {what}");
    }
    println!("name\tdtype\tshape\tlayout");
    for t in &l.tensors {
        let layout = if t.contiguous {
            "contiguous"
        } else {
            "strided"
        };
        println!(
            "{}\t{}\t{}\t{layout} (storage {})",
            t.name,
            t.dtype,
            shape(&t.shape),
            t.storage
        );
    }
    Ok(())
}

fn run_convert(cli: &Cli) -> Result<()> {
    let Some(output) = &cli.output else {
        bail!("OUTPUT is required unless --list is given");
    };
    let opts = Options {
        kind: cli.kind.map(|k| match k {
            KindArg::Depthprompting => Kind::DepthPrompting,
            KindArg::Depthformer => Kind::DepthFormer,
            KindArg::Resnet34 => Kind::ResNet34,
        }),
        dtype: cli.dtype.map(|d| match d {
            DTypeArg::F32 => DType::F32,
            DTypeArg::F16 => DType::F16,
            DTypeArg::Bf16 => DType::BF16,
        }),
        check: cli
            .check
            .as_deref()
            .and_then(weights_convert::check::official_model),
        keep_derived: cli.keep_derived,
        state_dict_path: state_dict_path(cli),
        allow_non_finite: cli.allow_non_finite,
    };
    // One bar per step, replaced when the next step starts.
    let mut bar: Option<(Stage, ProgressBar)> = None;
    let mut progress = |stage: Stage, done: u64, total: u64| {
        if bar.as_ref().map(|b| b.0) != Some(stage) {
            if let Some((_, old)) = bar.take() {
                old.finish_and_clear();
            }
            let what = match stage {
                Stage::Hashing => "hashing the input",
                Stage::Writing => "writing the output",
            };
            bar = Some((stage, bytes_bar(total, what, cli.quiet)));
        }
        if let Some((_, b)) = &bar {
            b.set_position(done);
        }
    };
    let converted = weights_convert::convert_observed(&cli.input, output, &opts, &mut progress);
    if let Some((_, b)) = bar {
        b.finish_and_clear();
    }
    let r = converted
        .with_context(|| format!("converting {} to {}", cli.input.display(), output.display()))?;
    eprintln!(
        "read {} ({}, pickle protocol {}, sha256 {})",
        cli.input.display(),
        r.format,
        r.protocol,
        r.sha256
    );
    eprintln!(
        "state dict: {} (`module.` stripped from {} keys)",
        r.state_dict_path, r.stripped
    );
    for o in &r.not_converted {
        eprintln!("not converted: {o}");
    }
    for (k, what) in &r.non_tensors {
        eprintln!("not converted (not a tensor): {k}: {what}");
    }
    let mut reasons: Vec<(&str, usize)> = Vec::new();
    for (_, why) in &r.dropped {
        match reasons.iter_mut().find(|(d, _)| *d == why.describe()) {
            Some((_, n)) => *n += 1,
            None => reasons.push((why.describe(), 1)),
        }
    }
    for (why, n) in reasons {
        eprintln!("dropped {n} tensors: {why}");
    }
    if let Some(model) = opts.check {
        eprintln!("--check {model}: keys and shapes match the official state_dict");
    }
    eprintln!(
        "wrote {} ({} tensors, {} bytes, dtype {})",
        output.display(),
        r.written.len(),
        r.bytes,
        r.metadata.get("dtype").map_or("?", String::as_str)
    );
    Ok(())
}

/// The error and its causes on one line, `context: error: cause`, leaving out a cause whose
/// text the line already holds (an error that prints its source in its own message and also
/// returns it as its source would otherwise say it twice).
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

fn main() -> ExitCode {
    let cli = Cli::parse();
    let res = if cli.list {
        run_list(&cli)
    } else {
        run_convert(&cli)
    };
    match res {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", error_chain(&e));
            ExitCode::FAILURE
        }
    }
}
