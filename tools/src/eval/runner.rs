//! The evaluation loop: every frame is loaded and transformed once, then every setting draws
//! its sparse input and every method predicts; each image is scored with the reference mask
//! `1e-3 < gt < max_depth` and the per-image metrics are averaged (test_multiDataLoader.py).
//!
//! RMSE, MAE and delta1 are `eval_metric2` (what the reference reports); iRMSE, iMAE, REL,
//! delta2 and delta3 are `evaluate_all_metric` on the same pixels.

use super::protocol::EvalDataset;
use super::report::{EvalReport, MethodResult, MetricValues, SettingReport};
use super::settings::Setting;
use crate::datasets::Dataset;
use crate::error::{Error, Result};
use crate::predictor::{Predictor, Preset};
use crate::progress::frames_bar;
use candle_dprompt::frame::DepthMap;
use candle_dprompt::metrics::{
    eval_metric2_values, evaluate_all_metric_values, EvalConfig, EvalCrop, MetricAccumulator,
    EVAL_MIN_DEPTH,
};
use std::path::Path;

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
pub fn score_image(
    pred: &DepthMap,
    gt: &DepthMap,
    cfg: &EvalConfig,
    acc: &mut MetricAccumulator,
) -> Result<bool> {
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
    acc.add_image(&all, &m2);
    Ok(m2.num_valid > 0)
}

struct Cell {
    acc: MetricAccumulator,
    skipped: usize,
    points: usize,
    calls: usize,
}

/// Runs `plan` on `ds` with `predictors` (one column each). `progress`: show a bar.
pub fn run_eval(
    ds: &dyn Dataset,
    plan: &EvalPlan,
    predictors: &[Box<dyn Predictor>],
    progress: bool,
) -> Result<EvalReport> {
    let cfg = mask_config(plan.preset);
    let mut cells: Vec<Vec<Cell>> = plan
        .settings
        .iter()
        .map(|_| {
            predictors
                .iter()
                .map(|_| Cell {
                    acc: MetricAccumulator::new(cfg),
                    skipped: 0,
                    points: 0,
                    calls: 0,
                })
                .collect()
        })
        .collect();
    let what = format!("eval {} x {} settings", ds.name(), plan.settings.len());
    let bar = frames_bar(plan.frames.len(), &what);
    if !progress {
        bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let mut frame_size = (0, 0);
    for (n, &index) in plan.frames.iter().enumerate() {
        let sample = plan.dataset.prepare(ds.load(index)?)?;
        if n == 0 {
            frame_size = (sample.rgb.width(), sample.rgb.height());
        }
        let gt = sample.gt.as_ref().ok_or_else(|| {
            Error::InvalidArgument(format!(
                "{}: frame {} has no ground truth to score against ({} needs gt)",
                ds.name(),
                sample.id,
                plan.dataset.name()
            ))
        })?;
        for (si, setting) in plan.settings.iter().enumerate() {
            // A frame can take long (the model, many settings): say which setting runs.
            bar.set_message(format!(
                "{what} ({}/{}: {})",
                si + 1,
                plan.settings.len(),
                setting.label()
            ));
            let sparse = match setting.source(&sample)?.resolve(&sample) {
                Ok(s) => s,
                // A range cut or a pattern that leaves nothing: an empty input, which methods
                // that need points skip.
                Err(Error::EmptySparse { .. })
                | Err(Error::Depth(candle_dprompt::Error::NoSparsePoints(_))) => {
                    DepthMap::zeros(gt.width(), gt.height())?
                }
                Err(e) => return Err(e),
            };
            for (pi, predictor) in predictors.iter().enumerate() {
                let cell = &mut cells[si][pi];
                cell.points += sparse.num_valid();
                cell.calls += 1;
                match predictor.predict(&sample.rgb, &sparse) {
                    Ok(pred) => {
                        if !score_image(&pred.depth, gt, &cfg, &mut cell.acc)? {
                            cell.skipped += 1;
                        }
                    }
                    Err(Error::EmptySparse { .. })
                    | Err(Error::Depth(candle_dprompt::Error::NoSparsePoints(_))) => {
                        cell.skipped += 1;
                    }
                    Err(e) => return Err(e),
                }
            }
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    let settings = plan
        .settings
        .iter()
        .zip(cells)
        .map(|(setting, row)| SettingReport {
            label: setting.label(),
            setting: *setting,
            results: predictors
                .iter()
                .zip(row)
                .map(|(p, cell)| method_result(p.name(), &cell))
                .collect(),
        })
        .collect();
    Ok(EvalReport {
        dataset: plan.dataset.name().into(),
        reader: ds.name().into(),
        preset: plan.preset.name().into(),
        min_depth: cfg.min_depth,
        max_depth: cfg.max_depth,
        seed: plan.seed,
        frames: plan.frames.len(),
        frame_size,
        methods: predictors.iter().map(|p| p.name().to_string()).collect(),
        settings,
    })
}

fn method_result(name: &str, cell: &Cell) -> MethodResult {
    let m2 = cell.acc.mean_eval_metric2();
    let all = cell.acc.mean_metrics();
    let metrics = m2.zip(all).map(|(m2, all)| MetricValues {
        rmse: m2.rmse,
        mae: m2.mae,
        irmse: all.irmse,
        imae: all.imae,
        rel: all.rel,
        delta1: m2.delta1,
        delta2: all.delta2,
        delta3: all.delta3,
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
        let mut acc = MetricAccumulator::new(cfg);
        assert!(score_image(&pred, &gt, &cfg, &mut acc)?);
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
