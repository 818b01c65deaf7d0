//! The per-image means of test_multiDataLoader.py:140-175 (`eval_metric2` and
//! `evaluate_all_metric` per image, then `AverageMeter` over images).

use super::eval_metric2::{eval_metric2_per_image, EvalConfig, EvalMetric2};
use super::{evaluate_all_metric, Metrics, EVAL_VALID_THRESHOLD};
use crate::Result;
use candle_core::Tensor;

/// Per-image means, as test_multiDataLoader.py reports (`AverageMeter.update(v, 1)` per image).
///
/// Each image of each batch is scored alone (`eval_metric2` and `evaluate_all_metric`), then
/// the mean over images is taken. An image without a valid pixel for a metric set is left
/// out of that set's mean and counted in `skipped_*` (the reference would average in a NaN
/// rmse for `eval_metric2`, or zeros for `evaluate_all_metric`).
#[derive(Debug, Clone)]
pub struct MetricAccumulator {
    cfg: EvalConfig,
    t_valid: f64,
    sum_all: [f64; 8],
    n_all: usize,
    skipped_all: usize,
    sum_m2: [f64; 3],
    n_m2: usize,
    skipped_m2: usize,
}

impl MetricAccumulator {
    /// `cfg` for `eval_metric2`; `evaluate_all_metric` uses [`EVAL_VALID_THRESHOLD`].
    pub fn new(cfg: EvalConfig) -> Self {
        Self {
            cfg,
            t_valid: EVAL_VALID_THRESHOLD,
            sum_all: [0.0; 8],
            n_all: 0,
            skipped_all: 0,
            sum_m2: [0.0; 3],
            n_m2: 0,
            skipped_m2: 0,
        }
    }

    /// Scores every image of the batch and adds it. pred, gt: (B, 1, H, W).
    pub fn add_batch(&mut self, pred: &Tensor, gt: &Tensor) -> Result<()> {
        let m2 = eval_metric2_per_image(pred, gt, &self.cfg)?;
        for (i, m2) in m2.iter().enumerate() {
            let p = pred.narrow(0, i, 1)?;
            let g = gt.narrow(0, i, 1)?;
            let all = evaluate_all_metric(&p, &g, self.t_valid)?;
            self.add_image(&all, m2);
        }
        Ok(())
    }

    /// Adds one image's already computed metrics.
    pub fn add_image(&mut self, all: &Metrics, m2: &EvalMetric2) {
        if all.num_valid > 0 {
            for (s, v) in self.sum_all.iter_mut().zip(all.to_array()) {
                *s += v;
            }
            self.n_all += 1;
        } else {
            self.skipped_all += 1;
        }
        if m2.num_valid > 0 {
            for (s, v) in self.sum_m2.iter_mut().zip(m2.to_array()) {
                *s += v;
            }
            self.n_m2 += 1;
        } else {
            self.skipped_m2 += 1;
        }
    }

    /// Images in the `eval_metric2` mean, and images left out of it (no valid pixel).
    pub fn images(&self) -> (usize, usize) {
        (self.n_m2, self.skipped_m2)
    }

    /// Mean of the per-image `eval_metric2` results (`num_valid` = images averaged), or
    /// `None` before any image with a valid pixel.
    pub fn mean_eval_metric2(&self) -> Option<EvalMetric2> {
        let n = self.n_m2 as f64;
        (self.n_m2 > 0).then(|| EvalMetric2::from_array(self.sum_m2.map(|s| s / n), self.n_m2))
    }

    /// Mean of the per-image `evaluate_all_metric` results (`num_valid` = images averaged).
    pub fn mean_metrics(&self) -> Option<Metrics> {
        let n = self.n_all as f64;
        (self.n_all > 0).then(|| Metrics::from_array(self.sum_all.map(|s| s / n), self.n_all))
    }

    /// Images left out of the `evaluate_all_metric` mean.
    pub fn skipped_all(&self) -> usize {
        self.skipped_all
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::super::test_support::{close, t4};
    use super::*;

    #[test]
    fn accumulator_averages_per_image() {
        let cfg = EvalConfig::nyu();
        // Image 0: one valid pixel, error 2; image 1: errors 0, 0, 0, 1. The per-image mean
        // rmse is (2 + 0.5) / 2 = 1.25, the pooled one would be sqrt(5 / 5) = 1.
        let pred = t4(&[3.0, 1.0, 1.0, 1.0, 2.0, 2.0, 2.0, 2.0], 2, 2);
        let gt = t4(&[1.0, 0.0, 0.0, 0.0, 2.0, 2.0, 2.0, 3.0], 2, 2);
        let mut acc = MetricAccumulator::new(cfg);
        acc.add_batch(&pred, &gt).unwrap();
        // One empty image is skipped.
        acc.add_batch(&t4(&[1.0; 4], 2, 2), &t4(&[0.0; 4], 2, 2))
            .unwrap();
        assert_eq!(acc.images(), (2, 1));
        assert_eq!(acc.skipped_all(), 1);
        let m = acc.mean_eval_metric2().unwrap();
        let want_rmse = (2.0 + (1.0f64 / 4.0).sqrt()) / 2.0;
        assert!(close(m.rmse, want_rmse), "{} vs {want_rmse}", m.rmse);
        let want_mae = (2.0 / (1.0 + 1e-8) + 1.0 / (4.0 + 1e-8)) / 2.0;
        assert!(close(m.mae, want_mae));
        let all = acc.mean_metrics().unwrap();
        assert!(close(
            all.rmse,
            (2.0 / (1.0f64 + 1e-8).sqrt() + (1.0 / (4.0f64 + 1e-8)).sqrt()) / 2.0
        ));
        assert!(MetricAccumulator::new(cfg).mean_eval_metric2().is_none());
    }
}
