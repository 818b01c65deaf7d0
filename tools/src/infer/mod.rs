//! `dprompt infer`: dense depth for one (RGB, sparse) pair or a folder of them, written as
//! 16-bit PNG, `.npy`, a colourised PNG and optionally a PLY.
//!
//! Files: [`inputs`] (reading and checking the pair, pairing folders by stem), [`outputs`]
//! (writing one prediction).
//!
//! A folder runs as a pipeline of three threads: a reader decodes the next pairs (a queue of
//! [`READ_AHEAD`]) while the predictor runs on the calling thread, and a writer encodes the
//! finished predictions (PNG, `.npy`, colourised PNG) behind it, so the predictor waits for
//! neither. `--shard K/N` keeps the pairs at positions `i mod N == K` of the stem-sorted list.

pub mod inputs;
pub mod outputs;

use crate::datasets::files::stem;
use crate::error::{Error, Result};
use crate::eval::prefetch::{read_ahead, Throughput, READ_AHEAD};
use crate::eval::shard::Shard;
use crate::io::clash::{ensure_writable_dir, InputSet};
use crate::predictor::{Prediction, Predictor};
use crate::progress::{frames_bar, steps_spinner};
use candle_dprompt::frame::Intrinsics;
use indicatif::ProgressBar;
use inputs::{pair_folders, read_input, InferInput, SparseOptions};
use outputs::{planned_outputs, write_outputs, OutputOptions};
use std::path::{Path, PathBuf};
use std::time::Instant;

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
    /// The part of a folder to run (`--shard K/N`); [`Shard::WHOLE`] for all of it.
    pub shard: Shard,
}

/// What one pair produced.
#[derive(Debug, Clone, PartialEq)]
pub struct InferOutput {
    pub stem: String,
    /// (W, H) of the input and of every output.
    pub size: (usize, usize),
    pub sparse_points: usize,
    /// Sparse points dropped for lying beyond `--max-sparse-depth`.
    pub dropped_far: usize,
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

/// Refuses a job whose outputs would overwrite one of its inputs (the images, the sparse
/// files, the calibration, the weights, compared after symlinks: [`crate::io::clash`]), and
/// makes sure `--out` can be written, before any pair is read or predicted.
pub fn check_outputs(job: &InferJob, weights: Option<&Path>) -> Result<()> {
    let pairs = job_pairs(job)?;
    let mut inputs = InputSet::new();
    for (rgb, sparse) in &pairs {
        inputs.add("--rgb", rgb)?;
        inputs.add("--sparse", sparse)?;
    }
    if let Some(calib) = &job.sparse_options.calib {
        if calib.is_dir() {
            inputs.add_dir_files("--calib", calib)?;
        }
    }
    if let Some(w) = weights {
        inputs.add("--weights", w)?;
    }
    for (rgb, _) in &pairs {
        let planned = planned_outputs(
            &job.out,
            &stem(rgb),
            job.ply,
            job.save_confidence,
            job.save_foundation,
        );
        inputs.check_outputs("output", planned.iter().map(PathBuf::as_path))?;
    }
    ensure_writable_dir("--out", &job.out)
}

/// What [`run_infer`] did.
#[derive(Debug, Clone, PartialEq)]
pub struct InferRun {
    /// One per pair run, in stem order.
    pub outputs: Vec<InferOutput>,
    /// Pairs of the whole folder (every shard).
    pub pairs_total: usize,
    /// Of the pairs run (reading, predicting and writing them).
    pub throughput: Throughput,
}

/// Runs `predictor` on every pair of `job` (of its shard, for a folder). `progress`: a bar
/// over the pairs of a folder, a spinner naming the step (read, predict, write) for a single
/// pair.
pub fn run_infer(job: &InferJob, predictor: &dyn Predictor, progress: bool) -> Result<InferRun> {
    let all = job_pairs(job)?;
    let pairs_total = all.len();
    let what = format!("infer ({})", predictor.name());
    let start = Instant::now();
    if !job.rgb.is_dir() {
        if !job.shard.is_whole() {
            return Err(Error::InvalidArgument(format!(
                "--shard {} splits a folder of frames; --rgb {} is one file",
                job.shard,
                job.rgb.display()
            )));
        }
        let bar = steps_spinner(&what, progress);
        let mut outputs = Vec::with_capacity(1);
        for (rgb_path, sparse_path) in &all {
            let step = |s: &str| bar.set_message(format!("{what}: {s}"));
            outputs.push(infer_one(job, predictor, rgb_path, sparse_path, &step)?);
        }
        bar.finish_and_clear();
        return Ok(InferRun {
            throughput: Throughput::since(start, outputs.len()),
            outputs,
            pairs_total,
        });
    }
    let pairs: Vec<(PathBuf, PathBuf)> = all
        .into_iter()
        .enumerate()
        .filter(|(i, _)| job.shard.contains(*i))
        .map(|(_, p)| p)
        .collect();
    let bar = frames_bar(pairs.len(), &what);
    if !progress {
        bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let outputs = infer_pipelined(job, predictor, pairs, &bar)?;
    bar.finish_and_clear();
    Ok(InferRun {
        throughput: Throughput::since(start, outputs.len()),
        outputs,
        pairs_total,
    })
}

/// A prediction on its way to the writer.
struct Finished {
    input: InferInput,
    ply: Option<Intrinsics>,
    pred: Prediction,
}

/// The pairs of a folder: read on one thread, predicted on this one, written on a third.
/// The first error (in pair order where both sides fail) stops all three.
fn infer_pipelined(
    job: &InferJob,
    predictor: &dyn Predictor,
    pairs: Vec<(PathBuf, PathBuf)>,
    bar: &ProgressBar,
) -> Result<Vec<InferOutput>> {
    let (to_writer, finished) = std::sync::mpsc::sync_channel::<Finished>(READ_AHEAD);
    std::thread::scope(|scope| {
        let writer = scope.spawn(move || -> Result<Vec<InferOutput>> {
            let mut outs = Vec::new();
            for f in finished {
                outs.push(write_one(job, &f.input, f.ply, &f.pred)?);
                bar.inc(1);
            }
            Ok(outs)
        });
        let predicted = read_ahead(
            pairs,
            READ_AHEAD,
            |(rgb, sparse)| read_input(&rgb, &sparse, &job.sparse_options),
            |input| {
                let ply = ply_intrinsics(job, &input)?;
                bar.set_message(format!("infer ({}): {}", predictor.name(), input.stem));
                let pred = predictor.predict(&input.rgb, &input.sparse)?;
                // A closed queue: the writer stopped on an error, which it returns.
                to_writer
                    .send(Finished { input, ply, pred })
                    .map_err(|_| Error::InvalidArgument("the output writer stopped".into()))
            },
        );
        // No more predictions: the writer finishes the queue and returns.
        drop(to_writer);
        let written = match writer.join() {
            Ok(w) => w,
            Err(panic) => std::panic::resume_unwind(panic),
        };
        match (predicted, written) {
            // The writer's error is of an earlier pair than the one predicted when it stopped.
            (_, Err(e)) | (Err(e), Ok(_)) => Err(e),
            (Ok(()), Ok(outs)) => Ok(outs),
        }
    })
}

/// The intrinsics of `--ply`: the flags', else the input's (a scan's calibration).
fn ply_intrinsics(job: &InferJob, input: &InferInput) -> Result<Option<Intrinsics>> {
    if !job.ply {
        return Ok(None);
    }
    job.intrinsics
        .or(input.intrinsics)
        .map(Some)
        .ok_or_else(|| {
            Error::InvalidArgument(
            "--ply needs intrinsics: pass --fx --fy --cx --cy (or a Velodyne .bin with --calib)"
                .into(),
        )
        })
}

/// Writes one prediction's files and describes them.
fn write_one(
    job: &InferJob,
    input: &InferInput,
    ply: Option<Intrinsics>,
    pred: &Prediction,
) -> Result<InferOutput> {
    let opts = OutputOptions {
        depth_scale: job.sparse_options.depth_scale,
        ply,
        save_confidence: job.save_confidence,
        save_foundation: job.save_foundation,
    };
    let files = write_outputs(&job.out, &input.stem, &input.rgb, pred, &opts)?;
    let d = pred.depth.data();
    Ok(InferOutput {
        stem: input.stem.clone(),
        size: (pred.depth.width(), pred.depth.height()),
        sparse_points: input.sparse.num_valid(),
        dropped_far: input.dropped_far,
        min: d.iter().copied().fold(f32::INFINITY, f32::min),
        max: d.iter().copied().fold(f32::NEG_INFINITY, f32::max),
        files,
    })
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
    let ply = ply_intrinsics(job, &input)?;
    step(&format!("running {} on {}", predictor.name(), input.stem));
    let pred = predictor.predict(&input.rgb, &input.sparse)?;
    step("writing the outputs");
    write_one(job, &input, ply, &pred)
}
