//! `dprompt eval`: arguments and the run (open, plan the settings, build the predictors, run
//! into the output folder or in memory, write JSON and CSV), and `dprompt eval merge` (the
//! shards' folders into the whole set's report).
//!
//! `eval` is a command with flags and one optional subcommand, `merge`: clap's
//! `subcommand_negates_reqs` lifts `--dataset` and `--root` for `eval merge`, and
//! `args_conflicts_with_subcommands` keeps the two apart, so `dprompt eval --dataset ...`
//! reads as before.

use super::CommandError;
use crate::datasets::kitti::KittiSparse;
use crate::datasets::kitti_train_val::{KittiCameras, KittiSplit, KittiTrainVal};
use crate::error::Error;
use crate::eval::output::write_report;
use crate::eval::prefetch::timed;
use crate::eval::protocol::{
    DefaultSparsity, EvalDataset, OpenOptions, DEFAULT_LINES, DEFAULT_SAMPLES,
};
use crate::eval::run_dir::{merge as merge_dirs, WeightsId};
use crate::eval::runner::{report_from_records, report_header, select_frames};
use crate::eval::settings::parse_counts;
use crate::eval::shard::parse_shard;
use crate::eval::{
    run_eval_in_memory, run_eval_into, EvalOutcome, EvalPlan, EvalReport, OnError, PointPattern,
    RangeBias, RunManifest, RunOptions, RunPlaces, RunSettings, Setting, Shard, Sparsity,
};
use crate::io::clash::{ensure_writable_dir, InputSet};
use crate::io::velodyne::PixelRounding;
use crate::predictor::{make_predictors, Method, Predictor, PredictorOptions, Preset};
use candle_dprompt::weights::resident::Resident;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// The test hook that pauses a run after N records (see [`RunOptions`]).
pub const PAUSE_ENV: &str = "DPROMPT_TEST_PAUSE_AFTER_FRAMES";

/// Evaluate methods on a dataset with the paper's test protocols.
#[derive(Debug, Clone, clap::Args)]
#[command(
    args_conflicts_with_subcommands = true,
    subcommand_negates_reqs = true,
    disable_help_subcommand = true
)]
pub struct EvalArgs {
    #[command(subcommand)]
    pub command: Option<EvalCommand>,
    /// Dataset layout of --root.
    #[arg(long, value_enum, required = true)]
    pub dataset: Option<EvalDataset>,
    /// Dataset root folder (or one .h5 file for nyu; for kitti with --raw-root, the folder
    /// holding <split>/<drive>/proj_depth/ or data_depth_velodyne/ and data_depth_annotated/).
    #[arg(long, required = true)]
    pub root: Option<PathBuf>,
    /// KITTI raw data root (<date>/<drive>/image_0X/data/, <date>/calib_cam_to_cam.txt): reads
    /// --dataset kitti in its train/val layout, RGB and K from here.
    #[arg(long)]
    pub raw_root: Option<PathBuf>,
    /// Split of the KITTI train/val layout (needs --raw-root) [default: val].
    #[arg(long, value_enum)]
    pub kitti_split: Option<KittiSplit>,
    /// Cameras of the KITTI train/val layout (needs --raw-root) [default: both].
    #[arg(long, value_enum)]
    pub kitti_cameras: Option<KittiCameras>,
    /// Sparse input of the KITTI train/val layout (needs --raw-root): the proj_depth/velodyne_raw
    /// PNG, or the raw scan <date>/<drive>/velodyne_points/data/<frame>.bin projected with
    /// <date>/calib_velo_to_cam.txt [default: velodyne-raw].
    #[arg(long, value_enum)]
    pub kitti_sparse: Option<KittiSparseInput>,
    /// Text file of frame ids to evaluate, one per line (`#` comments), in that order.
    #[arg(long)]
    pub split: Option<PathBuf>,
    /// Points per image drawn from the ground truth, comma-separated (NYUv2 protocol; default
    /// 500,200,100,32,8,4,1 for nyu, tum, arkit).
    #[arg(long)]
    pub samples: Option<String>,
    /// LiDAR lines of 64 kept from the shipped scan, comma-separated (KITTI protocol; default
    /// 64,32,16,8,4,2,1 for kitti).
    #[arg(long)]
    pub lines: Option<String>,
    /// Placement of the --samples points: random (the reference) or a regular grid (Table 4).
    #[arg(long, value_enum, default_value = "random")]
    pub pattern: PointPattern,
    /// Depth range the sparse input is cut to before sampling (Table 5): MIN-MAX metres
    /// (0-3, 30-inf) or under3, over3, under30, over30.
    #[arg(long)]
    pub range: Option<String>,
    /// Evaluate only the first N frames (after --split).
    #[arg(long)]
    pub limit: Option<usize>,
    /// Seed of the random points, the same for every image (the reference's --sample_seed).
    #[arg(long, default_value_t = 77)]
    pub seed: u64,
    /// Methods side by side, comma-separated: nearest, model, foundation.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "model")]
    pub methods: Vec<Method>,
    /// Compare the model, its least-squares-aligned foundation prediction and the
    /// nearest-neighbour fill side by side (--methods model,foundation,nearest; needs --weights).
    #[arg(long, conflicts_with = "methods")]
    pub compare: bool,
    /// Checkpoint for model and foundation (converted .safetensors or the official .tar).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Model preset and metric range (nyu: gt < 10 m, kitti: gt < 80 m); default by dataset.
    #[arg(long, value_parser = crate::preset_arg::parser())]
    pub preset: Option<Preset>,
    /// Units per metre of the folder dataset's 16-bit PNGs (KITTI 256, NYU/ARKit 1000, TUM 5000).
    #[arg(long, default_value_t = 1000.0)]
    pub depth_scale: f32,
    /// Output folder: eval.json, eval.csv, and a record per finished frame (frames/), so that
    /// the same command run again continues an interrupted run (docs/evaluation.md).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Evaluate shard K of N only (0 <= K < N): the frames at positions i with i mod N == K
    /// of the list after --split and --limit. Needs --out; `dprompt eval merge` joins the
    /// shards' folders into the whole set's report.
    #[arg(long, value_name = "K/N", value_parser = parse_shard)]
    pub shard: Option<Shard>,
    /// A frame that cannot be read or predicted: stop the run with its error, or skip it
    /// (listed with the reason in eval.json, counted in the tables, never averaged; a
    /// resumed run tries it again).
    #[arg(long, value_enum, default_value = "stop")]
    pub on_error: OnError,
    /// Sparse points farther than this many metres are dropped (a warning names the frame
    /// and the count) as sensor errors or wrong units; default by preset: twice its depth
    /// range (nyu, tiny 20 m, kitti 160 m). `inf` keeps every point.
    #[arg(long, value_name = "METRES")]
    pub max_sparse_depth: Option<f32>,
    /// The precision the model keeps its weight matrices in: f32, or f16 / bf16 (half the
    /// memory; each layer's matrix is widened for the call that reads it). f16 predicts
    /// within 1e-3 relative RMS of f32 on the test fixtures, bf16 within 8e-3.
    #[arg(long, default_value = "f32", value_parser = crate::predictor::parse_resident)]
    pub resident: Resident,
    #[command(flatten)]
    pub checks: super::InputCheckArgs,
    /// Hide the progress display (bar, spinners).
    #[arg(long)]
    pub quiet: bool,
}

/// The subcommands of `dprompt eval`.
#[derive(Debug, Clone, clap::Subcommand)]
pub enum EvalCommand {
    /// Merge the output folders of a sharded evaluation into the whole set's report.
    ///
    /// The folders are those of `dprompt eval --shard K/N --out DIR`; the merge prints the
    /// table and writes eval.json and eval.csv, the same as one unsharded run's. Shards of
    /// other settings, and frames missing or given twice, are refused with their names.
    Merge(EvalMergeArgs),
}

/// `dprompt eval merge`.
#[derive(Debug, Clone, clap::Args)]
pub struct EvalMergeArgs {
    /// The shards' --out folders, in any order.
    #[arg(required = true, value_name = "SHARD_DIR")]
    pub shards: Vec<PathBuf>,
    /// Folder for the merged eval.json and eval.csv (not one of the shards').
    #[arg(long)]
    pub out: PathBuf,
}

impl EvalArgs {
    /// `--dataset` (clap requires it without a subcommand).
    pub fn dataset(&self) -> Result<EvalDataset, Error> {
        self.dataset
            .ok_or_else(|| Error::InvalidArgument("dprompt eval needs --dataset".into()))
    }

    /// `--root` (clap requires it without a subcommand).
    pub fn root(&self) -> Result<&Path, Error> {
        self.root
            .as_deref()
            .ok_or_else(|| Error::InvalidArgument("dprompt eval needs --root".into()))
    }
}

/// The methods of `--compare`, in table order.
pub const COMPARED: [Method; 3] = [Method::Model, Method::Foundation, Method::Nearest];

/// `--kitti-sparse`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum KittiSparseInput {
    /// `proj_depth/velodyne_raw/image_0X/<frame>.png`.
    VelodyneRaw,
    /// The raw Velodyne scan projected into the camera (nearest pixel centre).
    RawScan,
}

/// The KITTI train/val layout `args` asks for: `None` without --raw-root (then the
/// --kitti-* flags are an error: they would be ignored).
pub fn kitti_train_val(args: &EvalArgs) -> Result<Option<KittiTrainVal>, Error> {
    let Some(raw_root) = &args.raw_root else {
        let given = [
            ("--kitti-split", args.kitti_split.is_some()),
            ("--kitti-cameras", args.kitti_cameras.is_some()),
            ("--kitti-sparse", args.kitti_sparse.is_some()),
        ];
        return match given.iter().find(|(_, set)| *set) {
            Some((flag, _)) => Err(Error::InvalidArgument(format!(
                "{flag} chooses within the KITTI train/val layout, which needs --raw-root <KITTI raw data root>"
            ))),
            None => Ok(None),
        };
    };
    Ok(Some(KittiTrainVal {
        depth_root: args.root()?.to_path_buf(),
        raw_root: raw_root.clone(),
        split: args.kitti_split.unwrap_or(KittiSplit::Val),
        cameras: args.kitti_cameras.unwrap_or(KittiCameras::Both),
        sparse: match args.kitti_sparse.unwrap_or(KittiSparseInput::VelodyneRaw) {
            KittiSparseInput::VelodyneRaw => KittiSparse::VelodyneRaw,
            KittiSparseInput::RawScan => KittiSparse::RawScan(PixelRounding::Round),
        },
    }))
}

/// The settings `args` asks for; `default` is the dataset's when neither --samples nor
/// --lines is given.
pub fn plan_settings(args: &EvalArgs, default: DefaultSparsity) -> Result<Vec<Setting>, Error> {
    let range = args.range.as_deref().map(RangeBias::parse).transpose()?;
    let mut sparsities = Vec::new();
    let samples = args
        .samples
        .as_deref()
        .map(|s| parse_counts("--samples", s))
        .transpose()?;
    let lines = args
        .lines
        .as_deref()
        .map(|s| parse_counts("--lines", s))
        .transpose()?;
    if let Some(l) = lines.iter().flatten().find(|&&l| l > 64) {
        return Err(Error::InvalidArgument(format!(
            "--lines {l}: a scan has 64 lines; ask for 64 or fewer"
        )));
    }
    if lines.is_some() && args.pattern == PointPattern::Grid && samples.is_none() {
        return Err(Error::InvalidArgument(
            "--pattern grid places --samples points; LiDAR lines (--lines) have their own pattern"
                .into(),
        ));
    }
    match (samples, lines) {
        (None, None) => match default {
            DefaultSparsity::Samples => {
                sparsities.extend(DEFAULT_SAMPLES.iter().map(|&n| Sparsity::Points(n)))
            }
            DefaultSparsity::Lines => {
                sparsities.extend(DEFAULT_LINES.iter().map(|&l| Sparsity::Lines(l)))
            }
            DefaultSparsity::Shipped => sparsities.push(Sparsity::Shipped),
        },
        (s, l) => {
            sparsities.extend(s.iter().flatten().map(|&n| Sparsity::Points(n)));
            sparsities.extend(l.iter().flatten().map(|&n| Sparsity::Lines(n)));
        }
    }
    Ok(sparsities
        .into_iter()
        .map(|sparsity| Setting {
            sparsity,
            pattern: args.pattern,
            range,
            seed: args.seed,
        })
        .collect())
}

/// The clap name of a value (`val`, `image02`, `velodyne-raw`).
fn value_name<T: clap::ValueEnum>(v: &T) -> String {
    v.to_possible_value()
        .map(|p| p.get_name().to_string())
        .unwrap_or_default()
}

/// Before any predictor is built or frame read: `--out`'s files (eval.json, eval.csv, the
/// folder itself) are none of the inputs named on the command line (the root when it is a
/// file, --split, --weights), and the folder can be written.
fn check_eval_outputs(dir: &Path, root: &Path, args: &EvalArgs) -> Result<(), Error> {
    let mut inputs = InputSet::new();
    inputs.add("--root", root)?;
    for (what, path) in [
        ("--raw-root", &args.raw_root),
        ("--split", &args.split),
        ("--weights", &args.weights),
    ] {
        if let Some(p) = path {
            inputs.add(what, p)?;
        }
    }
    inputs.check_output("--out", dir)?;
    inputs.check_outputs(
        "report",
        [dir.join("eval.json"), dir.join("eval.csv")]
            .iter()
            .map(PathBuf::as_path),
    )?;
    ensure_writable_dir("--out", dir)
}

/// What `dprompt eval` did.
#[derive(Debug, Clone)]
pub struct EvalSummary {
    pub outcome: EvalOutcome,
    /// Building the predictors (loading the checkpoint once).
    pub load: Duration,
}

/// Runs `dprompt eval` (or `eval merge`, see [`merge`]). With --out, into that folder
/// (continuing a run of the same settings there) and writes eval.json and eval.csv.
pub fn run(args: &EvalArgs) -> Result<EvalSummary, CommandError> {
    args.checks.apply();
    let dataset = args.dataset()?;
    let root = args.root()?;
    let shard = args.shard.unwrap_or_default();
    if !shard.is_whole() && args.out.is_none() {
        return Err(Error::InvalidArgument(format!(
            "--shard {shard} needs --out DIR: the shard's records go there for `dprompt eval merge`"
        ))
        .into());
    }
    if let Some(dir) = &args.out {
        check_eval_outputs(dir, root, args)?;
    }
    let preset = args.preset.unwrap_or(dataset.default_preset());
    // Build the predictors first, so a method that cannot run says so before any data is read.
    let mut methods = if args.compare {
        COMPARED.to_vec()
    } else {
        args.methods.clone()
    };
    // Each method once, in the order given.
    let mut seen = std::collections::HashSet::new();
    methods.retain(|m| seen.insert(*m));
    let opts = PredictorOptions {
        preset,
        weights: args.weights.clone(),
        progress: !args.quiet,
        resident: args.resident,
    };
    let (predictors, load) = timed(|| make_predictors(&methods, &opts));
    let predictors: Vec<Box<dyn Predictor>> = predictors?;
    let open = OpenOptions {
        folder_scale: args.depth_scale,
        kitti_train_val: kitti_train_val(args)?,
    };
    let ds = dataset.open(root, &open)?;
    let frames = select_frames(ds.as_ref(), args.split.as_deref(), args.limit)?;
    let ships_sparse = match (dataset, frames.first()) {
        (EvalDataset::Folder, Some(&first)) => ds.load(first)?.sparse.is_some(),
        _ => false,
    };
    let settings = plan_settings(args, dataset.default_sparsity(ships_sparse))?;
    let plan = EvalPlan {
        dataset,
        preset,
        settings,
        frames,
        seed: args.seed,
        on_error: args.on_error,
        max_sparse_depth: args.max_sparse_depth.unwrap_or(preset.max_sparse_depth()),
    };
    let Some(dir) = &args.out else {
        let outcome = run_eval_in_memory(ds.as_ref(), &plan, &predictors, !args.quiet)?;
        return Ok(EvalSummary { outcome, load });
    };
    let weights = match (&args.weights, methods.iter().any(|m| m.needs_weights())) {
        (Some(w), true) => Some(WeightsId::of_file(w)?),
        _ => None,
    };
    let run_settings = RunSettings {
        header: report_header(ds.as_ref(), &plan, &predictors),
        kitti_train_val: args.raw_root.as_ref().map(|_| {
            format!(
                "split {}, cameras {}, sparse {}",
                value_name(&args.kitti_split.unwrap_or(KittiSplit::Val)),
                value_name(&args.kitti_cameras.unwrap_or(KittiCameras::Both)),
                value_name(&args.kitti_sparse.unwrap_or(KittiSparseInput::VelodyneRaw))
            )
        }),
        depth_scale: (dataset == EvalDataset::Folder).then_some(args.depth_scale),
        limit: args.limit,
        resident: (weights.is_some() && args.resident.is_half())
            .then(|| args.resident.name().to_string()),
        weights,
        frames: plan
            .frames
            .iter()
            .map(|&i| ds.id(i))
            .collect::<Result<_, _>>()?,
    };
    let places = RunPlaces {
        root: RunPlaces::place(root),
        raw_root: args.raw_root.as_deref().map(RunPlaces::place),
        split: args.split.as_deref().map(RunPlaces::place),
        weights: args.weights.as_deref().map(RunPlaces::place),
    };
    let run_opts = RunOptions {
        progress: !args.quiet,
        pause_after_records: std::env::var(PAUSE_ENV)
            .ok()
            .and_then(|v| v.trim().parse().ok()),
    };
    let manifest = RunManifest::new(run_settings, places, shard);
    let outcome = run_eval_into(ds.as_ref(), &plan, &predictors, dir, manifest, &run_opts)?;
    write_report(dir, &outcome.report)?;
    Ok(EvalSummary { outcome, load })
}

/// What `dprompt eval merge` did.
#[derive(Debug, Clone)]
pub struct MergeSummary {
    /// The whole set's report.
    pub report: EvalReport,
    /// The shards merged, in the order given.
    pub shards: Vec<Shard>,
}

/// Runs `dprompt eval merge`: the shards' records, checked, into the whole set's report,
/// written to `--out` as eval.json and eval.csv.
pub fn merge(args: &EvalMergeArgs) -> Result<MergeSummary, CommandError> {
    let merged = merge_dirs(&args.shards, Some(&args.out))?;
    let report = report_from_records(&merged.manifest.run.header, &merged.records, None)?;
    write_report(&args.out, &report)?;
    Ok(MergeSummary {
        report,
        shards: merged.shards,
    })
}
