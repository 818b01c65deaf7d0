//! `dprompt infer`: dense depth for one (RGB, sparse) pair or a folder of them, written as
//! 16-bit PNG, `.npy`, a colourised PNG and optionally a PLY.
//!
//! Files: [`inputs`] (reading and checking the pair, pairing folders by stem), [`outputs`]
//! (writing one prediction).

pub mod inputs;
pub mod outputs;

use crate::error::Result;
use crate::predictor::Predictor;
use crate::progress::{frames_bar, steps_spinner};
use candle_dprompt::frame::Intrinsics;
use inputs::{pair_folders, read_input, SparseOptions};
use outputs::{write_outputs, OutputOptions};
use std::path::{Path, PathBuf};

/// Everything one `infer` run needs besides the predictor.
#[derive(Debug, Clone, PartialEq)]
pub struct InferJob {
    /// An image, or a folder of images.
    pub rgb: PathBuf,
    /// A sparse file, or a folder of them paired with the images by stem.
    pub sparse: PathBuf,
    pub out: PathBuf,
    pub sparse_options: SparseOptions,
    /// Write a PLY; intrinsics from the flags, else from the scan's calibration.
    pub ply: bool,
    pub intrinsics: Option<Intrinsics>,
    pub save_confidence: bool,
    pub save_foundation: bool,
}

/// What one pair produced.
#[derive(Debug, Clone, PartialEq)]
pub struct InferOutput {
    pub stem: String,
    /// (W, H) of the input and of every output.
    pub size: (usize, usize),
    pub sparse_points: usize,
    /// Range of the dense depth, metres.
    pub min: f32,
    pub max: f32,
    pub files: Vec<PathBuf>,
}

/// The pairs of a job: one, or those of two folders.
pub fn job_pairs(job: &InferJob) -> Result<Vec<(PathBuf, PathBuf)>> {
    if job.rgb.is_dir() {
        if !job.sparse.is_dir() {
            return Err(crate::Error::InvalidArgument(format!(
                "--rgb {} is a folder, so --sparse must be a folder too (got {})",
                job.rgb.display(),
                job.sparse.display()
            )));
        }
        pair_folders(&job.rgb, &job.sparse)
    } else {
        Ok(vec![(job.rgb.clone(), job.sparse.clone())])
    }
}

/// Runs `predictor` on every pair of `job`. `progress`: a bar over the pairs of a batch, a
/// spinner naming the step (read, predict, write) for a single pair.
pub fn run_infer(
    job: &InferJob,
    predictor: &dyn Predictor,
    progress: bool,
) -> Result<Vec<InferOutput>> {
    let pairs = job_pairs(job)?;
    let what = format!("infer ({})", predictor.name());
    let bar = if pairs.len() == 1 {
        steps_spinner(&what, progress)
    } else {
        let bar = frames_bar(pairs.len(), &what);
        if !progress {
            bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
        }
        bar
    };
    let mut outs = Vec::with_capacity(pairs.len());
    for (rgb_path, sparse_path) in &pairs {
        let step = |s: &str| bar.set_message(format!("{what}: {s}"));
        outs.push(infer_one(job, predictor, rgb_path, sparse_path, &step)?);
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(outs)
}

/// One pair; `step` is told each step as it starts.
fn infer_one(
    job: &InferJob,
    predictor: &dyn Predictor,
    rgb_path: &Path,
    sparse_path: &Path,
    step: &dyn Fn(&str),
) -> Result<InferOutput> {
    step("reading the inputs");
    let input = read_input(rgb_path, sparse_path, &job.sparse_options)?;
    let ply = if job.ply {
        Some(job.intrinsics.or(input.intrinsics).ok_or_else(|| {
            crate::Error::InvalidArgument(
                "--ply needs intrinsics: pass --fx --fy --cx --cy (or a Velodyne .bin with --calib)"
                    .into(),
            )
        })?)
    } else {
        None
    };
    step(&format!("running {} on {}", predictor.name(), input.stem));
    let pred = predictor.predict(&input.rgb, &input.sparse)?;
    let opts = OutputOptions {
        depth_scale: job.sparse_options.depth_scale,
        ply,
        save_confidence: job.save_confidence,
        save_foundation: job.save_foundation,
    };
    step("writing the outputs");
    let files = write_outputs(&job.out, &input.stem, &input.rgb, &pred, &opts)?;
    let d = pred.depth.data();
    Ok(InferOutput {
        stem: input.stem,
        size: (pred.depth.width(), pred.depth.height()),
        sparse_points: input.sparse.num_valid(),
        min: d.iter().copied().fold(f32::INFINITY, f32::min),
        max: d.iter().copied().fold(f32::NEG_INFINITY, f32::max),
        files,
    })
}
