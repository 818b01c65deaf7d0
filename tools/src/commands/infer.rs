//! `dprompt infer`: arguments and the run (build the predictor, read, predict, write).

use super::CommandError;
use crate::error::Error;
use crate::eval::prefetch::timed;
use crate::eval::shard::{parse_shard, Shard};
use crate::infer::inputs::SparseOptions;
use crate::infer::{check_outputs, run_infer, InferJob, InferRun};
use crate::io::calib::KittiCamera;
use crate::predictor::{make_predictor, Method, PredictorOptions, Preset};
use candle_dprompt::frame::Intrinsics;
use candle_dprompt::weights::resident::Resident;
use std::path::PathBuf;

/// Dense metric depth from an RGB image and sparse depth (or two folders of them).
#[derive(Debug, Clone, clap::Args)]
pub struct InferArgs {
    /// Model preset.
    #[arg(long, value_parser = crate::preset_arg::parser(), default_value = "nyu")]
    pub preset: Preset,
    /// RGB image (PNG/JPEG), or a folder of them.
    #[arg(long)]
    pub rgb: PathBuf,
    /// Sparse depth: 16-bit PNG, float .npy (m), CSV of x,y,metres or Velodyne .bin; or a
    /// folder of them paired with --rgb by file stem.
    #[arg(long)]
    pub sparse: PathBuf,
    /// Units per metre of 16-bit depth PNGs, in and out (KITTI 256, NYU/ARKit 1000, TUM 5000);
    /// default by preset.
    #[arg(long)]
    pub depth_scale: Option<f32>,
    /// Sparse points farther than this many metres are dropped (and counted in a warning) as
    /// sensor errors or wrong units; default by preset: twice its depth range (nyu, tiny
    /// 20 m, kitti 160 m). `inf` keeps every point.
    #[arg(long, value_name = "METRES")]
    pub max_sparse_depth: Option<f32>,
    /// The precision the model keeps its weight matrices in: f32, or f16 / bf16 (half the
    /// memory; each layer's matrix is widened for the call that reads it). f16 predicts
    /// within 1e-3 relative RMS of f32 on the test fixtures, bf16 within 8e-3.
    #[arg(long, default_value = "f32", value_parser = crate::predictor::parse_resident)]
    pub resident: Resident,
    /// KITTI raw calibration folder (calib_cam_to_cam.txt, calib_velo_to_cam.txt) for .bin scans.
    #[arg(long)]
    pub calib: Option<PathBuf>,
    /// Camera a .bin scan is projected into: 2 (left colour, image_02) or 3 (right, image_03).
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u8).range(2..=3))]
    pub camera: u8,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Method: nearest (weight-free fill), model or foundation (need --weights).
    #[arg(long, value_enum, default_value = "model")]
    pub method: Method,
    /// Checkpoint for model and foundation (converted .safetensors or the official .tar).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Also write a PLY point cloud (needs --fx --fy --cx --cy, or a .bin with --calib).
    #[arg(long)]
    pub ply: bool,
    /// Focal length x in pixels, for --ply.
    #[arg(long)]
    pub fx: Option<f64>,
    /// Focal length y in pixels, for --ply.
    #[arg(long)]
    pub fy: Option<f64>,
    /// Principal point x in pixels, for --ply.
    #[arg(long)]
    pub cx: Option<f64>,
    /// Principal point y in pixels, for --ply.
    #[arg(long)]
    pub cy: Option<f64>,
    /// Also write the confidence map (model only).
    #[arg(long)]
    pub save_confidence: bool,
    /// Also write the aligned foundation prediction (model only).
    #[arg(long)]
    pub save_foundation: bool,
    /// For a folder, run shard K of N only (0 <= K < N): the pairs at positions i with
    /// i mod N == K of the stem-sorted list, so N processes share a folder.
    #[arg(long, value_name = "K/N", value_parser = parse_shard)]
    pub shard: Option<Shard>,
    #[command(flatten)]
    pub checks: super::InputCheckArgs,
    /// Hide the progress display (bar, spinners).
    #[arg(long)]
    pub quiet: bool,
}

/// The intrinsics of --fx --fy --cx --cy: all four or none.
pub fn flag_intrinsics(args: &InferArgs) -> Result<Option<Intrinsics>, Error> {
    match (args.fx, args.fy, args.cx, args.cy) {
        (None, None, None, None) => Ok(None),
        (Some(fx), Some(fy), Some(cx), Some(cy)) => Ok(Some(Intrinsics::new(fx, fy, cx, cy)?)),
        _ => Err(Error::InvalidArgument(
            "give all of --fx --fy --cx --cy, or none".into(),
        )),
    }
}

/// What `dprompt infer` did.
#[derive(Debug, Clone)]
pub struct InferSummary {
    pub run: InferRun,
    /// Building the predictor (loading the checkpoint once).
    pub load: std::time::Duration,
}

/// Runs `dprompt infer`.
pub fn run(args: &InferArgs) -> Result<InferSummary, CommandError> {
    args.checks.apply();
    let depth_scale = args.depth_scale.unwrap_or(args.preset.depth_scale());
    if !(depth_scale.is_finite() && depth_scale > 0.0) {
        return Err(Error::InvalidArgument(format!(
            "--depth-scale {depth_scale}: must be > 0 units per metre"
        ))
        .into());
    }
    let job = InferJob {
        rgb: args.rgb.clone(),
        sparse: args.sparse.clone(),
        out: args.out.clone(),
        sparse_options: SparseOptions {
            depth_scale,
            calib: args.calib.clone(),
            camera: if args.camera == 3 {
                KittiCamera::Image03
            } else {
                KittiCamera::Image02
            },
            max_depth: args
                .max_sparse_depth
                .unwrap_or(args.preset.max_sparse_depth()),
        },
        ply: args.ply,
        intrinsics: flag_intrinsics(args)?,
        save_confidence: args.save_confidence,
        save_foundation: args.save_foundation,
        shard: args.shard.unwrap_or_default(),
    };
    // Before the checkpoint is loaded or any pair read: no output may be an input, and --out
    // must be writable.
    check_outputs(&job, args.weights.as_deref())?;
    let (predictor, load) = timed(|| {
        make_predictor(
            args.method,
            &PredictorOptions {
                preset: args.preset,
                weights: args.weights.clone(),
                progress: !args.quiet,
                resident: args.resident,
            },
        )
    });
    let predictor = predictor?;
    let run = run_infer(&job, predictor.as_ref(), !args.quiet)?;
    Ok(InferSummary { run, load })
}
