//! The evaluation loop: every frame is loaded and transformed once, then every setting draws
//! its sparse input and every method predicts; each image is scored with the reference mask
//! `1e-3 < gt < max_depth` and the per-image metrics are averaged (test_multiDataLoader.py).
//!
//! RMSE, MAE and delta1 are `eval_metric2` (what the reference reports); iRMSE, iMAE, REL,
//! delta2 and delta3 are `evaluate_all_metric` on the same pixels.
//!
//! A frame's results are a [`FrameRecord`] (per-image metrics, not means), and a report is
//! always built from records in frame order ([`report_from_records`]): one run, a restarted
//! run that read some records back, and a merge of shards add the same numbers in the same
//! order, so their means are bit-equal. Frames are read, transformed and given their sparse
//! inputs on a reader thread while the predictors run ([`read_ahead`]).

use super::prefetch::{read_ahead, Throughput, READ_AHEAD};
use super::protocol::EvalDataset;
use super::record::{FrameRecord, ImageScores, MethodRecord, SettingRecord, RECORD_FORMAT};
use super::report::{
    EvalReport, MethodResult, ReportHeader, SettingReport, ShardReport, SkippedFrame,
};
use super::run_dir::{RunDir, RunDirError, RunManifest};
use super::settings::Setting;
use crate::datasets::Dataset;
use crate::error::{Error, Result};
use crate::infer::inputs::drop_far_points;
use crate::predictor::{Predictor, Preset};
use crate::progress::frames_bar;
use candle_dprompt::frame::DepthMap;
use candle_dprompt::metrics::{
    eval_metric2_values, evaluate_all_metric_values, EvalConfig, EvalCrop, MetricAccumulator,
    Metrics, EVAL_MIN_DEPTH,
};
use indicatif::ProgressBar;
use std::path::Path;
use std::time::Instant;

/// What to evaluate.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalPlan {
    pub dataset: EvalDataset,
    /// The preset whose max depth the mask uses.
    pub preset: Preset,
    pub settings: Vec<Setting>,
    /// Frame indices of the dataset, in order.
    pub frames: Vec<usize>,
    /// The seed written to the report.
    pub seed: u64,
    /// What a frame that cannot be read or predicted does to the run (`--on-error`).
    pub on_error: OnError,
    /// Sparse points beyond this many metres are dropped, with a warning
    /// (`--max-sparse-depth`).
    pub max_sparse_depth: f32,
}

/// `--on-error`: what a frame that cannot be read, prepared or predicted does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum OnError {
    /// Stop the run with the error (the default).
    #[default]
    Stop,
    /// Leave the frame out, list it with the reason in the report (`skipped_frames` of
    /// eval.json) and count it in the tables; it has no record, so a resumed run tries it
    /// again.
    Skip,
}

/// A frame read on the reader thread, or (with [`OnError::Skip`]) why it could not be.
enum Loaded {
    Frame(PreparedFrame),
    Failed(SkippedFrame),
}

/// The [`SkippedFrame`] of the frame at `position` that failed with `e`.
fn skipped(ds: &SharedDataset, plan: &EvalPlan, position: usize, e: &Error) -> SkippedFrame {
    let id = plan
        .frames
        .get(position)
        .and_then(|&i| ds.id(i).ok())
        .unwrap_or_else(|| format!("#{position}"));
    SkippedFrame {
        position,
        id,
        reason: e.to_string(),
    }
}

/// Frame indices: all, or those whose ids `split` lists (one per line, `#` comments, in the
/// file's order; an unknown id is an error naming it), then the first `limit`.
pub fn select_frames(
    ds: &dyn Dataset,
    split: Option<&Path>,
    limit: Option<usize>,
) -> Result<Vec<usize>> {
    let mut frames: Vec<usize> = match split {
        None => (0..ds.len()).collect(),
        Some(path) => {
            let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
            let ids: Vec<String> = (0..ds.len()).map(|i| ds.id(i)).collect::<Result<_>>()?;
            let mut out = Vec::new();
            for (n, line) in text.lines().enumerate() {
                let id = line.trim();
                if id.is_empty() || id.starts_with('#') {
                    continue;
                }
                let i = ids.iter().position(|x| x == id).ok_or_else(|| {
                    Error::parse(
                        path,
                        n + 1,
                        format!(
                            "frame id {id:?} is not in {} ({} frames; the first is {:?})",
                            ds.name(),
                            ids.len(),
                            ids.first().cloned().unwrap_or_default()
                        ),
                    )
                })?;
                out.push(i);
            }
            out
        }
    };
    if let Some(n) = limit {
        frames.truncate(n);
    }
    if frames.is_empty() {
        return Err(Error::InvalidArgument(format!(
            "{}: no frame to evaluate (check --split and --limit)",
            ds.name()
        )));
    }
    Ok(frames)
}

/// The metric mask of a preset: `1e-3 < gt < max_depth`, thresholds rounded to f32 as the
/// reference compares them with f32 depth.
pub fn mask_config(preset: Preset) -> EvalConfig {
    EvalConfig {
        min_depth: f64::from(EVAL_MIN_DEPTH as f32),
        max_depth: f64::from(preset.max_depth() as f32),
        crop: EvalCrop::None,
    }
}

/// Scores one prediction: `eval_metric2` and `evaluate_all_metric` over the mask.
pub fn score_image(pred: &DepthMap, gt: &DepthMap, cfg: &EvalConfig) -> Result<ImageScores> {
    let p: Vec<f64> = pred.data().iter().map(|&v| f64::from(v)).collect();
    let g: Vec<f64> = gt.data().iter().map(|&v| f64::from(v)).collect();
    let m2 = eval_metric2_values(&p, &g, (gt.height(), gt.width()), cfg)?;
    let masked: Vec<f64> = g
        .iter()
        .map(|&v| {
            if v > cfg.min_depth && v < cfg.max_depth {
                v
            } else {
                0.0
            }
        })
        .collect();
    let all = evaluate_all_metric_values(&p, &masked, cfg.min_depth)?;
    Ok(ImageScores {
        eval_metric2: m2,
        all,
    })
}

/// A dataset the reader thread can load from while the predictors run.
pub type SharedDataset = dyn Dataset + Send + Sync;

/// One frame loaded, transformed and given every setting's sparse input (on the reader
/// thread).
struct PreparedFrame {
    position: usize,
    id: String,
    rgb: crate::io::rgb::RgbImage,
    gt: DepthMap,
    /// One per setting.
    sparse: Vec<DepthMap>,
}

/// Loads frame `position` of `plan` and draws each setting's sparse input.
fn prepare_frame(ds: &SharedDataset, plan: &EvalPlan, position: usize) -> Result<PreparedFrame> {
    let index = *plan.frames.get(position).ok_or_else(|| {
        Error::InvalidArgument(format!(
            "frame position {position} asked of {} frames",
            plan.frames.len()
        ))
    })?;
    let mut sample = plan.dataset.prepare(ds.load(index)?)?;
    let (w, h) = match &sample.gt {
        Some(gt) => (gt.width(), gt.height()),
        None => {
            return Err(Error::InvalidArgument(format!(
                "{}: frame {} has no ground truth to score against ({} needs gt)",
                ds.name(),
                sample.id,
                plan.dataset.name()
            )))
        }
    };
    let mut sparse = Vec::with_capacity(plan.settings.len());
    for setting in &plan.settings {
        sparse.push(match setting.source(&sample)?.resolve(&sample) {
            Ok(s) => {
                let (kept, far) = drop_far_points(s, plan.max_sparse_depth)?;
                if far > 0 {
                    eprintln!(
                        "warning: {}: frame {}: dropped {far} sparse point(s) beyond \
                         --max-sparse-depth {} m",
                        ds.name(),
                        sample.id,
                        plan.max_sparse_depth
                    );
                }
                kept
            }
            // A range cut or a pattern that leaves nothing: an empty input, which methods
            // that need points skip.
            Err(Error::EmptySparse { .. })
            | Err(Error::Depth(candle_dprompt::Error::NoSparsePoints(_))) => DepthMap::zeros(w, h)?,
            Err(e) => return Err(e),
        });
    }
    let gt = sample
        .gt
        .take()
        .ok_or_else(|| Error::InvalidArgument(format!("frame {}: no ground truth", sample.id)))?;
    Ok(PreparedFrame {
        position,
        id: sample.id,
        rgb: sample.rgb,
        gt,
        sparse,
    })
}

/// Runs every method on every setting of `frame` and scores the predictions.
fn score_frame(
    frame: &PreparedFrame,
    plan: &EvalPlan,
    predictors: &[Box<dyn Predictor>],
    cfg: &EvalConfig,
    bar: &ProgressBar,
    what: &str,
) -> Result<FrameRecord> {
    let mut settings = Vec::with_capacity(plan.settings.len());
    for (si, (setting, sparse)) in plan.settings.iter().zip(&frame.sparse).enumerate() {
        // A frame can take long (the model, many settings): say which setting runs.
        bar.set_message(format!(
            "{what} ({}/{}: {})",
            si + 1,
            plan.settings.len(),
            setting.label()
        ));
        let mut methods = Vec::with_capacity(predictors.len());
        for predictor in predictors {
            let scores = match predictor.predict(&frame.rgb, sparse) {
                Ok(pred) => Some(score_image(&pred.depth, &frame.gt, cfg)?),
                Err(Error::EmptySparse { .. })
                | Err(Error::Depth(candle_dprompt::Error::NoSparsePoints(_))) => None,
                Err(e) => return Err(e),
            };
            methods.push(MethodRecord {
                method: predictor.name().to_string(),
                sparse_points: sparse.num_valid(),
                scores,
            });
        }
        settings.push(SettingRecord {
            label: setting.label(),
            methods,
        });
    }
    Ok(FrameRecord {
        format: RECORD_FORMAT.into(),
        position: frame.position,
        id: frame.id.clone(),
        size: (frame.rgb.width(), frame.rgb.height()),
        settings,
    })
}

/// Evaluates the frames at `positions` of `plan.frames`, reading the next ones while the
/// predictors run, and hands each record to `on_record` in order. Returns the throughput of
/// the loop (the predictors are built beforehand, once).
/// With `plan.on_error` [`OnError::Skip`], a frame that fails to load or predict is handed to
/// `on_skip` instead of stopping the loop (writing a record still stops it).
pub fn evaluate_frames(
    ds: &SharedDataset,
    plan: &EvalPlan,
    predictors: &[Box<dyn Predictor>],
    positions: Vec<usize>,
    bar: &ProgressBar,
    mut on_record: impl FnMut(FrameRecord) -> Result<()>,
    mut on_skip: impl FnMut(SkippedFrame),
) -> Result<Throughput> {
    let cfg = mask_config(plan.preset);
    let what = format!("eval {} x {} settings", ds.name(), plan.settings.len());
    let start = Instant::now();
    let mut done = 0;
    let skip = plan.on_error == OnError::Skip;
    read_ahead(
        positions,
        READ_AHEAD,
        |position| match prepare_frame(ds, plan, position) {
            Ok(frame) => Ok(Loaded::Frame(frame)),
            Err(e) if skip => Ok(Loaded::Failed(skipped(ds, plan, position, &e))),
            Err(e) => Err(e),
        },
        |loaded| {
            match loaded {
                Loaded::Frame(frame) => {
                    match score_frame(&frame, plan, predictors, &cfg, bar, &what) {
                        Ok(rec) => {
                            on_record(rec)?;
                            done += 1;
                        }
                        Err(e) if skip => on_skip(skipped(ds, plan, frame.position, &e)),
                        Err(e) => return Err(e),
                    }
                }
                Loaded::Failed(s) => on_skip(s),
            }
            bar.inc(1);
            Ok(())
        },
    )?;
    Ok(Throughput::since(start, done))
}

/// The report of `records` (of one run, sorted by position): the per-image metrics added in
/// frame order. `frame_size` is the first record's.
pub fn report_from_records(
    header: &ReportHeader,
    records: &[FrameRecord],
    shard: Option<ShardReport>,
) -> Result<EvalReport> {
    let cfg = EvalConfig {
        min_depth: header.min_depth,
        max_depth: header.max_depth,
        crop: EvalCrop::None,
    };
    let mut cells: Vec<Vec<Cell>> = header
        .settings
        .iter()
        .map(|_| header.methods.iter().map(|_| Cell::new(cfg)).collect())
        .collect();
    for w in records.windows(2) {
        if w[0].position >= w[1].position {
            return Err(Error::InvalidArgument(format!(
                "frame records out of order: #{} before #{}",
                w[0].position, w[1].position
            )));
        }
    }
    for rec in records {
        if rec.settings.len() != cells.len() {
            return Err(Error::InvalidArgument(format!(
                "frame {:?}: {} settings recorded, the run has {}",
                rec.id,
                rec.settings.len(),
                cells.len()
            )));
        }
        for (row, s) in cells.iter_mut().zip(&rec.settings) {
            if s.methods.len() != row.len() {
                return Err(Error::InvalidArgument(format!(
                    "frame {:?}, {}: {} methods recorded, the run has {}",
                    rec.id,
                    s.label,
                    s.methods.len(),
                    row.len()
                )));
            }
            for (cell, m) in row.iter_mut().zip(&s.methods) {
                cell.add(m);
            }
        }
    }
    let settings = header
        .settings
        .iter()
        .zip(cells)
        .map(|(setting, row)| SettingReport {
            label: setting.label(),
            setting: *setting,
            results: header
                .methods
                .iter()
                .zip(row)
                .map(|(name, cell)| method_result(name, &cell))
                .collect(),
        })
        .collect();
    Ok(EvalReport {
        dataset: header.dataset.clone(),
        reader: header.reader.clone(),
        preset: header.preset.clone(),
        min_depth: header.min_depth,
        max_depth: header.max_depth,
        seed: header.seed,
        frames: records.len(),
        frame_size: records.first().map_or((0, 0), |r| r.size),
        methods: header.methods.clone(),
        settings,
        shard,
        skipped_frames: Vec::new(),
    })
}

/// The report header of `plan` run on `ds` with `predictors`.
pub fn report_header(
    ds: &SharedDataset,
    plan: &EvalPlan,
    predictors: &[Box<dyn Predictor>],
) -> ReportHeader {
    let cfg = mask_config(plan.preset);
    ReportHeader {
        dataset: plan.dataset.name().into(),
        reader: ds.name().into(),
        preset: plan.preset.name().into(),
        min_depth: cfg.min_depth,
        max_depth: cfg.max_depth,
        seed: plan.seed,
        methods: predictors.iter().map(|p| p.name().to_string()).collect(),
        settings: plan.settings.clone(),
    }
}

/// A bar over `len` frames (hidden unless `progress`), `done` of them already finished.
fn eval_bar(
    ds: &SharedDataset,
    plan: &EvalPlan,
    len: usize,
    done: usize,
    progress: bool,
) -> ProgressBar {
    let what = format!("eval {} x {} settings", ds.name(), plan.settings.len());
    let bar = frames_bar(len, &what);
    if !progress {
        bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    bar.set_position(done as u64);
    bar
}

/// Runs `plan` on `ds` with `predictors` (one column each) in memory, every frame. `progress`:
/// show a bar.
pub fn run_eval(
    ds: &SharedDataset,
    plan: &EvalPlan,
    predictors: &[Box<dyn Predictor>],
    progress: bool,
) -> Result<EvalReport> {
    Ok(run_eval_in_memory(ds, plan, predictors, progress)?.report)
}

/// [`run_eval`] with the throughput: every frame, nothing written.
pub fn run_eval_in_memory(
    ds: &SharedDataset,
    plan: &EvalPlan,
    predictors: &[Box<dyn Predictor>],
    progress: bool,
) -> Result<EvalOutcome> {
    let bar = eval_bar(ds, plan, plan.frames.len(), 0, progress);
    let mut records = Vec::with_capacity(plan.frames.len());
    let mut skipped_frames = Vec::new();
    let throughput = evaluate_frames(
        ds,
        plan,
        predictors,
        (0..plan.frames.len()).collect(),
        &bar,
        |r| {
            records.push(r);
            Ok(())
        },
        |s| skipped_frames.push(s),
    )?;
    bar.finish_and_clear();
    let mut report = report_from_records(&report_header(ds, plan, predictors), &records, None)?;
    report.skipped_frames = skipped_frames;
    Ok(EvalOutcome {
        report,
        computed: throughput.frames,
        resumed: 0,
        throughput,
    })
}

/// How a run with an output folder goes.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Show a progress bar.
    pub progress: bool,
    /// Test hook (`DPROMPT_TEST_PAUSE_AFTER_FRAMES`): after writing this many records the
    /// process waits, doing nothing, until it is killed, so a test can interrupt it at a
    /// known point.
    pub pause_after_records: Option<usize>,
}

/// What [`run_eval_into`] did.
#[derive(Debug, Clone)]
pub struct EvalOutcome {
    /// The report of the shard's frames (all frames when unsharded).
    pub report: EvalReport,
    /// Frames evaluated by this process.
    pub computed: usize,
    /// Frames whose records an earlier, interrupted run had written.
    pub resumed: usize,
    /// Of the frames computed.
    pub throughput: Throughput,
}

/// Runs the frames of `manifest.shard` of `plan` with an output folder `dir` ([`RunDir`]):
/// continues a run of the same settings there (skipping its finished frames), writes each
/// frame's record as soon as it is done, and returns the shard's report built from every
/// record. `plan.frames` and `manifest.run.frames` are the same list.
pub fn run_eval_into(
    ds: &SharedDataset,
    plan: &EvalPlan,
    predictors: &[Box<dyn Predictor>],
    dir: &Path,
    manifest: RunManifest,
    opts: &RunOptions,
) -> std::result::Result<EvalOutcome, RunDirError> {
    let shard = manifest.shard;
    let header = manifest.run.header.clone();
    let total = plan.frames.len();
    let (run_dir, mut records) = RunDir::open(dir, manifest)?;
    let resumed = records.len();
    let done: std::collections::HashSet<usize> = records.iter().map(|r| r.position).collect();
    let todo: Vec<usize> = shard
        .positions(total)
        .filter(|p| !done.contains(p))
        .collect();
    let bar = eval_bar(ds, plan, shard.len_of(total), resumed, opts.progress);
    let frames_dir = run_dir.frames_dir();
    let mut written = 0;
    let mut skipped_frames = Vec::new();
    let throughput = evaluate_frames(
        ds,
        plan,
        predictors,
        todo,
        &bar,
        |rec| {
            rec.write(&frames_dir)?;
            records.push(rec);
            written += 1;
            if opts.pause_after_records == Some(written) {
                bar.finish_and_clear();
                loop {
                    std::thread::sleep(std::time::Duration::from_secs(3600));
                }
            }
            Ok(())
        },
        |s| skipped_frames.push(s),
    )?;
    bar.finish_and_clear();
    records.sort_by_key(|r| r.position);
    let shard_report = (!shard.is_whole()).then_some(ShardReport {
        index: shard.index(),
        count: shard.count(),
        frames_total: total,
    });
    let mut report = report_from_records(&header, &records, shard_report)?;
    report.skipped_frames = skipped_frames;
    Ok(EvalOutcome {
        report,
        computed: throughput.frames,
        resumed,
        throughput,
    })
}

/// One method's sums under one setting.
struct Cell {
    acc: MetricAccumulator,
    skipped: usize,
    points: usize,
    calls: usize,
}

impl Cell {
    fn new(cfg: EvalConfig) -> Self {
        Self {
            acc: MetricAccumulator::new(cfg),
            skipped: 0,
            points: 0,
            calls: 0,
        }
    }

    /// Adds one image: a scored prediction (skipped when no pixel is inside the mask), or a
    /// method that refused the input.
    fn add(&mut self, m: &MethodRecord) {
        self.points += m.sparse_points;
        self.calls += 1;
        match &m.scores {
            Some(scores) => {
                self.acc.add_image(&scores.all, &scores.eval_metric2);
                if scores.eval_metric2.num_valid == 0 {
                    self.skipped += 1;
                }
            }
            None => self.skipped += 1,
        }
    }
}

fn method_result(name: &str, cell: &Cell) -> MethodResult {
    let m2 = cell.acc.mean_eval_metric2();
    let all = cell.acc.mean_metrics();
    let metrics = m2.zip(all).map(|(m2, all)| Metrics {
        rmse: m2.rmse,
        mae: m2.mae,
        delta1: m2.delta1,
        num_valid: m2.num_valid,
        ..all
    });
    MethodResult {
        method: name.to_string(),
        images: cell.acc.images().0,
        skipped: cell.skipped,
        mean_sparse_points: if cell.calls > 0 {
            cell.points as f64 / cell.calls as f64
        } else {
            0.0
        },
        metrics,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn score_uses_the_strict_mask() -> Result<()> {
        let cfg = mask_config(Preset::Nyu);
        // gt: 0 (out), 1e-3 (out, strict), 2 (in), 10 (out, strict), 4 (in).
        let gt = DepthMap::new(5, 1, vec![0.0, 1e-3, 2.0, 10.0, 4.0])?;
        let pred = DepthMap::new(5, 1, vec![9.0, 9.0, 3.0, 1.0, 4.0])?;
        let scores = score_image(&pred, &gt, &cfg)?;
        assert_eq!(scores.eval_metric2.num_valid, 2);
        let mut acc = MetricAccumulator::new(cfg);
        acc.add_image(&scores.all, &scores.eval_metric2);
        let m2 = acc
            .mean_eval_metric2()
            .ok_or(Error::InvalidArgument("m2".into()))?;
        let all = acc
            .mean_metrics()
            .ok_or(Error::InvalidArgument("all".into()))?;
        assert!((m2.rmse - (0.5f64).sqrt()).abs() < 1e-9, "{}", m2.rmse);
        assert!((m2.mae - 0.5).abs() < 1e-6);
        assert!((m2.delta1 - 0.5).abs() < 1e-6);
        assert!((all.rel - 0.25).abs() < 1e-6, "{}", all.rel);
        assert!((all.rmse - m2.rmse).abs() < 1e-6);
        Ok(())
    }
}
