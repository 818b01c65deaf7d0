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

use crate::{Error, Result};
use candle_core::{DType, Device, Tensor};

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

/// The optional evaluation crops of `eval_mask` (`--garg_crop`, `--eigen_crop`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub enum EvalCrop {
    /// No crop: what the official test commands use.
    #[default]
    None,
    /// Rows `[int(0.40810811 H), int(0.99189189 H))`, cols `[int(0.03594771 W), int(0.96405229 W))`.
    Garg,
    /// Rows 45..471, cols 41..601 (clipped to the image), for 480x640 NYU frames.
    Eigen,
}

/// Settings of `eval_metric2`: the depth range `(min_depth, max_depth)` (both strict) and crop.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EvalConfig {
    pub min_depth: f64,
    pub max_depth: f64,
    pub crop: EvalCrop,
}

impl EvalConfig {
    /// NYU: `1e-3 < gt < 10`, no crop.
    pub fn nyu() -> Self {
        Self {
            min_depth: EVAL_MIN_DEPTH,
            max_depth: 10.0,
            crop: EvalCrop::None,
        }
    }

    /// KITTI DC: `1e-3 < gt < 80`, no crop.
    pub fn kitti() -> Self {
        Self {
            max_depth: 80.0,
            ..Self::nyu()
        }
    }
}

/// What `eval_metric2` returns (`rmse, mae, delta_125_1`), plus its pixel count.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct EvalMetric2 {
    pub rmse: f64,
    pub mae: f64,
    /// The reference's `delta_125_1`.
    pub delta1: f64,
    /// Pixels inside the mask. When 0, `rmse` is NaN (the reference's 0/0) and the others 0.
    pub num_valid: usize,
}

impl EvalMetric2 {
    /// The names of the values, in the order of [`EvalMetric2::to_array`]; the same names
    /// as [`Metrics::NAMES`] for the same values.
    pub const NAMES: [&'static str; 3] = ["rmse", "mae", "delta1"];

    /// What test_multiDataLoader.py calls each value of [`EvalMetric2::NAMES`].
    pub const REFERENCE_NAMES: [&'static str; 3] = ["rmse", "mae", "delta_125_1"];

    /// The values in the order of [`EvalMetric2::NAMES`].
    pub fn to_array(&self) -> [f64; 3] {
        [self.rmse, self.mae, self.delta1]
    }

    /// The inverse of [`EvalMetric2::to_array`].
    pub fn from_array([rmse, mae, delta1]: [f64; 3], num_valid: usize) -> Self {
        Self {
            rmse,
            mae,
            delta1,
            num_valid,
        }
    }
}

/// `eval_metric2` on one image's flat values (`h * w` of them, row-major).
///
/// Mask: `min_depth < gt < max_depth` (strict) and the crop. rmse = sqrt(sum d^2 / N) (no
/// epsilon), mae = sum |d| / (N + 1e-8), delta1 = share of `max(gt/pred, pred/gt) < 1.25`
/// (no epsilon: a zero prediction gives an infinite ratio, a negative one a hit).
pub fn eval_metric2_values(
    pred: &[f64],
    gt: &[f64],
    (h, w): (usize, usize),
    cfg: &EvalConfig,
) -> Result<EvalMetric2> {
    check_values(pred, gt)?;
    if pred.len() != h * w {
        return Err(Error::BadShape {
            what: "eval_metric2: values".to_string(),
            got: vec![pred.len()],
            why: format!("expected h * w = {h} * {w}"),
        });
    }
    let (rows, cols) = crop_window(cfg.crop, h, w);
    let (mut sq, mut ab, mut hits, mut n) = (0f64, 0f64, 0f64, 0usize);
    for y in rows {
        for x in cols.clone() {
            let (p, g) = (pred[y * w + x], gt[y * w + x]);
            if !(g > cfg.min_depth && g < cfg.max_depth) {
                continue;
            }
            n += 1;
            let d = p - g;
            sq += d * d;
            ab += d.abs();
            hits += f64::from(u8::from((g / p).max(p / g) < 1.25));
        }
    }
    let nf = n as f64;
    Ok(EvalMetric2 {
        rmse: (sq / nf).sqrt(),
        mae: ab / (nf + EPS),
        delta1: hits / (nf + EPS),
        num_valid: n,
    })
}

/// `eval_metric2` (what test_multiDataLoader.py reports) on a single image.
///
/// pred, gt: (1, 1, H, W): the reference squeezes the batch and handles batch size 1 only;
/// use [`eval_metric2_per_image`] for a batch. Errors with [`Error::BadShape`] when B != 1.
pub fn eval_metric2(pred: &Tensor, gt: &Tensor, cfg: &EvalConfig) -> Result<EvalMetric2> {
    if pred.dims().first() != Some(&1) {
        return Err(Error::BadShape {
            what: "eval_metric2: pred".to_string(),
            got: pred.dims().to_vec(),
            why: "the reference handles batch size 1 only; see eval_metric2_per_image".into(),
        });
    }
    let mut all = eval_metric2_per_image(pred, gt, cfg)?;
    all.pop()
        .ok_or_else(|| Error::NoSparsePoints("eval_metric2: empty batch".to_string()))
}

/// `eval_metric2` on each image of a batch, as the test script would with batch size 1.
///
/// pred, gt: (B, 1, H, W). Returns B results.
pub fn eval_metric2_per_image(
    pred: &Tensor,
    gt: &Tensor,
    cfg: &EvalConfig,
) -> Result<Vec<EvalMetric2>> {
    let (b, h, w) = check_shapes(pred, gt)?;
    let p = to_f64_vec(pred)?;
    let g = to_f64_vec(gt)?;
    let cfg = EvalConfig {
        min_depth: in_dtype(cfg.min_depth, gt.dtype())?,
        max_depth: in_dtype(cfg.max_depth, gt.dtype())?,
        crop: cfg.crop,
    };
    let hw = h * w;
    (0..b)
        .map(|i| {
            let r = i * hw..(i + 1) * hw;
            eval_metric2_values(&p[r.clone()], &g[r], (h, w), &cfg)
        })
        .collect()
}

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

/// numpy's `[int(a*H):int(b*H), ...]` windows of `eval_mask`, clipped to the image.
fn crop_window(
    crop: EvalCrop,
    h: usize,
    w: usize,
) -> (std::ops::Range<usize>, std::ops::Range<usize>) {
    let frac = |f: f64, n: usize| ((f * n as f64) as usize).min(n);
    match crop {
        EvalCrop::None => (0..h, 0..w),
        EvalCrop::Garg => (
            frac(0.408_108_11, h)..frac(0.991_891_89, h),
            frac(0.035_947_71, w)..frac(0.964_052_29, w),
        ),
        EvalCrop::Eigen => (45.min(h)..471.min(h), 41.min(w)..601.min(w)),
    }
}

fn masked_sum(p: &[f64], g: &[f64], t: f64, f: impl Fn(f64) -> f64) -> (f64, f64) {
    p.iter()
        .zip(g)
        .filter(|(_, &g)| g > t)
        .fold((0.0, 0.0), |(s, n), (&p, &g)| (s + f(p - g), n + 1.0))
}

/// Shapes checked, values as f64, threshold as the gt dtype sees it.
fn prepare(pred: &Tensor, gt: &Tensor, t_valid: f64) -> Result<(Vec<f64>, Vec<f64>, f64)> {
    check_shapes(pred, gt)?;
    let p = to_f64_vec(pred)?;
    let g = to_f64_vec(gt)?;
    check_values(&p, &g)?;
    Ok((p, g, in_dtype(t_valid, gt.dtype())?))
}

fn check_shapes(pred: &Tensor, gt: &Tensor) -> Result<(usize, usize, usize)> {
    if pred.dims() != gt.dims() {
        return Err(Error::ShapeMismatch {
            what: "metrics: gt vs pred".to_string(),
            expected: pred.dims().to_vec(),
            got: gt.dims().to_vec(),
        });
    }
    match *pred.dims() {
        [b, 1, h, w] => Ok((b, h, w)),
        _ => Err(Error::BadShape {
            what: "metrics: pred".to_string(),
            got: pred.dims().to_vec(),
            why: "expected (B, 1, H, W)".to_string(),
        }),
    }
}

/// Equal lengths and finite values (a NaN would silently poison or vanish from a metric).
fn check_values(pred: &[f64], gt: &[f64]) -> Result<()> {
    if pred.len() != gt.len() {
        return Err(Error::ShapeMismatch {
            what: "metrics: gt vs pred values".to_string(),
            expected: vec![pred.len()],
            got: vec![gt.len()],
        });
    }
    for (what, v) in [("pred", pred), ("gt", gt)] {
        if let Some(index) = v.iter().position(|x| !x.is_finite()) {
            return Err(Error::InvalidDepth {
                what: what.to_string(),
                value: v[index],
                index,
            });
        }
    }
    Ok(())
}

fn to_f64_vec(t: &Tensor) -> Result<Vec<f64>> {
    Ok(t.detach()
        .to_dtype(DType::F64)?
        .flatten_all()?
        .to_vec1::<f64>()?)
}

/// A threshold rounded to `dtype`, as an f32 tensor compared with a Python float sees it.
fn in_dtype(x: f64, dtype: DType) -> Result<f64> {
    if !dtype.is_float() {
        return Ok(x);
    }
    Ok(Tensor::new(x, &Device::Cpu)?
        .to_dtype(dtype)?
        .to_dtype(DType::F64)?
        .to_scalar::<f64>()?)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn t4(v: &[f64], h: usize, w: usize) -> Tensor {
        let b = v.len() / (h * w);
        Tensor::from_vec(v.to_vec(), (b, 1, h, w), &Device::Cpu).unwrap()
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() <= 1e-7 * (1.0 + b.abs())
    }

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
    fn eval_metric2_strict_range_crop_and_batches() {
        let cfg = EvalConfig::nyu();
        // gt 10 (= max) and 1e-3 (= min) are both out: strict bounds.
        let pred = [1.0, 2.0, 0.0, 4.0, 5.0, 6.0];
        let gt = [10.0, 1e-3, 2.0, 2.0, 4.5, 12.0];
        let e = eval_metric2_values(&pred, &gt, (2, 3), &cfg).unwrap();
        assert_eq!(e.num_valid, 3);
        assert!(close(e.rmse, ((4.0 + 4.0 + 0.25) / 3.0f64).sqrt()));
        assert!(close(e.mae, 4.5 / (3.0 + 1e-8)));
        // pred 0: ratio inf (miss); 4/2 miss; 5/4.5 hit.
        assert!(close(e.delta1, 1.0 / (3.0 + 1e-8)));
        // Garg crop of a 2x3 image: rows [0, 1), cols [0, 2).
        let garg = EvalConfig {
            crop: EvalCrop::Garg,
            ..cfg
        };
        assert_eq!(crop_window(EvalCrop::Garg, 2, 3), (0..1, 0..2));
        let e = eval_metric2_values(&pred, &gt, (2, 3), &garg).unwrap();
        assert_eq!(e.num_valid, 0);
        assert_eq!(crop_window(EvalCrop::Eigen, 480, 640), (45..471, 41..601));

        // The tensor API: per image, and B = 1 only for eval_metric2.
        let two = t4(&[pred, pred].concat(), 2, 3);
        let gts = t4(&[gt, [3.0; 6]].concat(), 2, 3);
        let per = eval_metric2_per_image(&two, &gts, &cfg).unwrap();
        assert_eq!(per.len(), 2);
        assert!(close(per[0].rmse, e_rmse(&pred, &gt)));
        assert_eq!(per[1].num_valid, 6);
        assert!(matches!(
            eval_metric2(&two, &gts, &cfg),
            Err(Error::BadShape { .. })
        ));
        let first = eval_metric2(
            &two.narrow(0, 0, 1).unwrap(),
            &gts.narrow(0, 0, 1).unwrap(),
            &cfg,
        );
        assert_eq!(first.unwrap(), per[0]);
    }

    fn e_rmse(pred: &[f64], gt: &[f64]) -> f64 {
        eval_metric2_values(pred, gt, (2, 3), &EvalConfig::nyu())
            .unwrap()
            .rmse
    }

    #[test]
    fn thresholds_compare_in_the_gt_dtype() {
        // f32(1e-3) = 0.00100000005 > 1e-3 in f64, but not above the f32-rounded threshold.
        let pred = Tensor::new(&[[[[1.0f32, 1.0]]]], &Device::Cpu).unwrap();
        let gt = Tensor::new(&[[[[1e-3f32, 2.0]]]], &Device::Cpu).unwrap();
        let e = eval_metric2(&pred, &gt, &EvalConfig::nyu()).unwrap();
        assert_eq!(e.num_valid, 1);
        let e64 = eval_metric2_values(
            &[1.0, 1.0],
            &[1e-3f32 as f64, 2.0],
            (1, 2),
            &EvalConfig::nyu(),
        );
        assert_eq!(e64.unwrap().num_valid, 2);
    }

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
