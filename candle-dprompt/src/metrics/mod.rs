//! Depth metrics: RMSE, MAE, iRMSE, iMAE, REL, delta1..3, and a per-image accumulator.
//!
//! Port of utils/metric_func.py: `evaluate_all_metric` (lines 7-62), `rmse_eval` (64-83),
//! `mae_eval` (85-103), `eval_metric2` + `eval_mask` (190-243), and of the averaging in
//! test_multiDataLoader.py:140-175 (`eval_metric2` per image, batch size 1, then the mean over
//! images with `AverageMeter`).
//!
//! Values are computed in f64 (the reference works in f32; the differences are rounding).
//! Thresholds are compared in the input tensor's dtype, as PyTorch/NumPy compare an f32 array
//! with a Python float. Every metric pools the pixels it is given: a (B, 1, H, W) batch is one
//! pool, as the reference does for B > 1 (`evaluate_all_metric`, `rmse_eval`, `mae_eval`).
//!
//! Files: here [`Metrics`] and `evaluate_all_metric`, `rmse_eval`, `mae_eval`;
//! `eval_metric2.rs` (the reported per-image metrics, the mask and crops);
//! `accumulator.rs` (the per-image means); `checks.rs` (shapes, finiteness, dtypes).

mod accumulator;
mod checks;
mod eval_metric2;

pub use accumulator::MetricAccumulator;
pub use eval_metric2::{
    eval_metric2, eval_metric2_per_image, eval_metric2_values, EvalConfig, EvalCrop, EvalMetric2,
};

use crate::Result;
use candle_core::Tensor;
use checks::{check_values, prepare};

/// `evaluate_all_metric`'s default `t_valid`: gt pixels above it are scored.
pub const EVAL_VALID_THRESHOLD: f64 = 1e-4;
/// `rmse_eval` / `mae_eval`'s default `t_valid`.
pub const TRAIN_EVAL_THRESHOLD: f64 = 1e-3;
/// `eval_metric2` forces `args.min_depth = 1e-3` (line 191).
pub const EVAL_MIN_DEPTH: f64 = 1e-3;
/// Added to denominators by `evaluate_all_metric`.
const EPS: f64 = 1e-8;

/// The eight values of `evaluate_all_metric`, plus the pixel count they pool.
///
/// The field names are the column names of `dprompt eval`'s `eval.json` / `eval.csv`
/// ([`Metrics::NAMES`]); the reference's names for the deltas are `del_1`, `del_2`, `del_3`
/// ([`Metrics::REFERENCE_NAMES`]).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Metrics {
    /// Metres.
    pub rmse: f64,
    /// Metres.
    pub mae: f64,
    /// 1/m.
    pub irmse: f64,
    /// 1/m.
    pub imae: f64,
    /// Mean of `|pred - gt| / gt`.
    pub rel: f64,
    /// Share of pixels with ratio below 1.25: the reference's `del_1`.
    pub delta1: f64,
    /// Below 1.25^2: `del_2`.
    pub delta2: f64,
    /// Below 1.25^3: `del_3`.
    pub delta3: f64,
    /// Pixels with `gt > t_valid` (of a mean: the images averaged).
    pub num_valid: usize,
}

impl Metrics {
    /// The names of the values, in the order of [`Metrics::to_array`] (the reference's result
    /// order); the column names of `eval.json` and `eval.csv`.
    pub const NAMES: [&'static str; 8] = [
        "rmse", "mae", "irmse", "imae", "rel", "delta1", "delta2", "delta3",
    ];

    /// What utils/metric_func.py calls each value of [`Metrics::NAMES`] (the `metric_name`
    /// of `evaluate_all_metric`, the fixtures' `evaluate_all_metric_order`).
    pub const REFERENCE_NAMES: [&'static str; 8] = [
        "rmse", "mae", "irmse", "imae", "rel", "del_1", "del_2", "del_3",
    ];

    /// The values in the order of [`Metrics::NAMES`].
    pub fn to_array(&self) -> [f64; 8] {
        [
            self.rmse,
            self.mae,
            self.irmse,
            self.imae,
            self.rel,
            self.delta1,
            self.delta2,
            self.delta3,
        ]
    }

    /// The inverse of [`Metrics::to_array`].
    pub fn from_array(v: [f64; 8], num_valid: usize) -> Self {
        let [rmse, mae, irmse, imae, rel, delta1, delta2, delta3] = v;
        Self {
            rmse,
            mae,
            irmse,
            imae,
            rel,
            delta1,
            delta2,
            delta3,
            num_valid,
        }
    }
}

/// `evaluate_all_metric(sample, output, t_valid)` on flat values.
///
/// Over the pixels with `gt > t_valid` (N of them): rmse = sqrt(sum d^2 / (N + 1e-8)),
/// mae = sum |d| / (N + 1e-8); the inverse depths are `1 / (x + 1e-8)`, with the prediction's
/// set to 0 where `pred <= t_valid`; rel = sum(|d| / (gt + 1e-8)) / (N + 1e-8); delta_k is the
/// share of `max(gt / (pred + 1e-8), pred / (gt + 1e-8)) < 1.25^k`. With N = 0 every value
/// is 0 (the reference's `0 / 1e-8`). A negative prediction has a negative ratio and counts
/// as a delta hit, as in the reference.
pub fn evaluate_all_metric_values(pred: &[f64], gt: &[f64], t_valid: f64) -> Result<Metrics> {
    check_values(pred, gt)?;
    let mut s = [0f64; 8];
    let mut n = 0usize;
    for (&p, &g) in pred.iter().zip(gt) {
        if g <= t_valid {
            continue;
        }
        n += 1;
        let d = p - g;
        let p_inv = if p <= t_valid { 0.0 } else { 1.0 / (p + EPS) };
        let g_inv = 1.0 / (g + EPS);
        let di = p_inv - g_inv;
        let ratio = (g / (p + EPS)).max(p / (g + EPS));
        s[0] += d * d;
        s[1] += d.abs();
        s[2] += di * di;
        s[3] += di.abs();
        s[4] += d.abs() / (g + EPS);
        s[5] += f64::from(u8::from(ratio < 1.25));
        s[6] += f64::from(u8::from(ratio < 1.25 * 1.25));
        s[7] += f64::from(u8::from(ratio < 1.25 * 1.25 * 1.25));
    }
    let den = n as f64 + EPS;
    Ok(Metrics {
        rmse: (s[0] / den).sqrt(),
        mae: s[1] / den,
        irmse: (s[2] / den).sqrt(),
        imae: s[3] / den,
        rel: s[4] / den,
        delta1: s[5] / den,
        delta2: s[6] / den,
        delta3: s[7] / den,
        num_valid: n,
    })
}

/// `evaluate_all_metric` on tensors, pooled over the batch.
///
/// pred, gt: (B, 1, H, W), finite. `t_valid`: [`EVAL_VALID_THRESHOLD`] in the reference.
pub fn evaluate_all_metric(pred: &Tensor, gt: &Tensor, t_valid: f64) -> Result<Metrics> {
    let (p, g, t) = prepare(pred, gt, t_valid)?;
    evaluate_all_metric_values(&p, &g, t)
}

/// `rmse_eval`: sqrt(sum d^2 / (N + 1e-8)) over `gt > t_valid`, pooled over the batch.
///
/// pred, gt: (B, 1, H, W). `t_valid`: [`TRAIN_EVAL_THRESHOLD`] in the reference.
pub fn rmse_eval(pred: &Tensor, gt: &Tensor, t_valid: f64) -> Result<f64> {
    let (p, g, t) = prepare(pred, gt, t_valid)?;
    let (sum, n) = masked_sum(&p, &g, t, |d| d * d);
    Ok((sum / (n + EPS)).sqrt())
}

/// `mae_eval`: sum |d| / (N + 1e-8) over `gt > t_valid`, pooled over the batch.
///
/// pred, gt: (B, 1, H, W). `t_valid`: [`TRAIN_EVAL_THRESHOLD`] in the reference.
pub fn mae_eval(pred: &Tensor, gt: &Tensor, t_valid: f64) -> Result<f64> {
    let (p, g, t) = prepare(pred, gt, t_valid)?;
    let (sum, n) = masked_sum(&p, &g, t, f64::abs);
    Ok(sum / (n + EPS))
}

fn masked_sum(p: &[f64], g: &[f64], t: f64, f: impl Fn(f64) -> f64) -> (f64, f64) {
    p.iter()
        .zip(g)
        .filter(|(_, &g)| g > t)
        .fold((0.0, 0.0), |(s, n), (&p, &g)| (s + f(p - g), n + 1.0))
}

/// The two hand-made-array helpers of the metrics' unit tests.
#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod test_support {
    use candle_core::{Device, Tensor};

    pub(super) fn t4(v: &[f64], h: usize, w: usize) -> Tensor {
        let b = v.len() / (h * w);
        Tensor::from_vec(v.to_vec(), (b, 1, h, w), &Device::Cpu).unwrap()
    }

    pub(super) fn close(a: f64, b: f64) -> bool {
        (a - b).abs() <= 1e-7 * (1.0 + b.abs())
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::test_support::{close, t4};
    use super::*;
    use crate::Error;

    #[test]
    fn evaluate_all_metric_by_hand() {
        // gt 0 is masked out; pred 0 has its inverse zeroed and an infinite-ish ratio.
        let pred = [2.0, 0.0, 3.0, 5.0];
        let gt = [1.0, 2.0, 3.0, 0.0];
        let m = evaluate_all_metric(&t4(&pred, 2, 2), &t4(&gt, 2, 2), 1e-4).unwrap();
        assert_eq!(m.num_valid, 3);
        let n: f64 = 3.0 + 1e-8;
        assert!(close(m.rmse, ((1.0 + 4.0 + 0.0) / n).sqrt()));
        assert!(close(m.mae, 3.0 / n));
        // inverse diffs: 1/2 - 1, 0 - 1/2, 0.
        assert!(close(m.irmse, ((0.25 + 0.25) / n).sqrt()));
        assert!(close(m.imae, 1.0 / n));
        assert!(close(m.rel, (1.0 + 1.0) / n));
        // ratios: about 2 (above 1.25^3 = 1.953), 2e8, 1: one hit for every delta.
        assert!(close(m.delta1, 1.0 / n));
        assert!(close(m.delta2, 1.0 / n));
        assert!(close(m.delta3, 1.0 / n));
        // Ratio 1.9 is a delta3 hit only.
        let m = evaluate_all_metric_values(&[1.9], &[1.0], 1e-4).unwrap();
        assert_eq!((m.delta1, m.delta2), (0.0, 0.0));
        assert!(close(m.delta3, 1.0 / (1.0 + 1e-8)));
        // A negative prediction counts as a hit, as in the reference.
        let m = evaluate_all_metric_values(&[-1.0], &[1.0], 1e-4).unwrap();
        assert!(m.delta1 > 0.99);
    }

    #[test]
    fn empty_masks_give_reference_values() {
        let m = evaluate_all_metric_values(&[1.0, 2.0], &[0.0, 0.0], 1e-4).unwrap();
        assert_eq!(m.to_array(), [0.0; 8]);
        let e = eval_metric2_values(&[1.0], &[20.0], (1, 1), &EvalConfig::nyu()).unwrap();
        assert!(e.rmse.is_nan() && e.mae == 0.0 && e.num_valid == 0);
    }

    #[test]
    fn rmse_and_mae_eval_use_their_threshold() {
        let pred = t4(&[1.0, 2.0, 4.0, 9.0], 1, 4);
        let gt = t4(&[1.0, 0.0005, 2.0, 3.0], 1, 4);
        // 0.0005 < 1e-3 is out for rmse_eval but in for evaluate_all_metric's 1e-4.
        let r = rmse_eval(&pred, &gt, TRAIN_EVAL_THRESHOLD).unwrap();
        assert!(close(r, (40.0 / (3.0 + 1e-8f64)).sqrt()));
        let a = mae_eval(&pred, &gt, TRAIN_EVAL_THRESHOLD).unwrap();
        assert!(close(a, 8.0 / (3.0 + 1e-8)));
        let m = evaluate_all_metric(&pred, &gt, EVAL_VALID_THRESHOLD).unwrap();
        assert_eq!(m.num_valid, 4);
    }

    #[test]
    fn rejects_bad_inputs() {
        let ok = t4(&[1.0, 2.0], 1, 2);
        let nan = t4(&[1.0, f64::NAN], 1, 2);
        assert!(matches!(
            evaluate_all_metric(&nan, &ok, 1e-4),
            Err(Error::InvalidDepth { index: 1, ref what, .. }) if what == "pred"
        ));
        let other = t4(&[1.0, 2.0], 2, 1);
        assert!(matches!(
            rmse_eval(&ok, &other, 1e-3),
            Err(Error::ShapeMismatch { .. })
        ));
        let flat = ok.flatten_all().unwrap();
        assert!(matches!(
            mae_eval(&flat, &flat, 1e-3),
            Err(Error::BadShape { .. })
        ));
        assert!(evaluate_all_metric_values(&[1.0], &[1.0, 2.0], 1e-4).is_err());
    }
}
