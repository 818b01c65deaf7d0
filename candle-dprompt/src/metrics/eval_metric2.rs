//! `eval_metric2` + `eval_mask` (utils/metric_func.py:190-243): what test_multiDataLoader.py
//! reports per image (RMSE, MAE, delta1 over `min_depth < gt < max_depth` and the optional
//! crop), with its settings ([`EvalConfig`], [`EvalCrop`]).

use super::checks::{check_shapes, check_values, in_dtype, to_f64_vec};
use super::{EPS, EVAL_MIN_DEPTH};
use crate::{Error, Result};
use candle_core::Tensor;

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

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::super::test_support::{close, t4};
    use super::*;
    use candle_core::Device;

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
}
