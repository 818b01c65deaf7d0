//! The training loss: the reference's L1+L2 + SILog-on-init, and the paper's formulation.
//!
//! Port of `Loss` in loss/l1l2loss_siloginit2.py (the whole file, lines 10-36). Default
//! ([`LossKind::Reference`]), exactly as the code:
//!
//! ```text
//! gt, pred, init <- clamp(., min_depth, max_depth)       (zero gradient where clamped)
//! mask_b         = gt > min_depth                         (per pixel)
//! valid          = min_depth < gt <= max_depth            (on the CLAMPED gt, so = mask)
//! g              = log(init) - log(gt) over valid, pooled over the whole batch (N values)
//! silog          = sqrt(var_unbiased(g) + 0.15 * mean(g)^2)
//! loss_b         = 0.1 * (sum_mask (pred-gt)^2 + sum_mask |pred-gt|) / (count_b + 1e-8) + silog
//! loss           = mean_b loss_b
//! ```
//!
//! The upper bound of `valid` is vacuous: the code tests `gt <= max_depth` after clamping gt
//! to max_depth, so ground truth beyond the range takes part (clamped to max_depth).
//! `init` is `output['pred_init']`, the raw, unscaled foundation-model depth.
//!
//! Everything is built from Candle ops with a backward pass, masks are multiplications and
//! counts are constants, so `loss.backward()` gives torch's gradients. Two gradient details
//! follow torch rather than Candle: the clamp passes the gradient where `min <= x <= max`
//! (Candle's `clamp` halves it at a tie), and `|x|` has gradient 0 at 0 (Candle's `abs` says 1).

use crate::{Error, Result};
use candle_core::{DType, Tensor};

/// Weight of the L1+L2 term in the reference (`* 0.1`, line 34).
pub const REFERENCE_L1L2_WEIGHT: f64 = 0.1;
/// The reference's `0.15 * mean(g)^2` (line 27), i.e. a variance focus of 0.85.
pub const REFERENCE_MEAN_WEIGHT: f64 = 0.15;
/// The paper's lambda in Eigen et al.'s scale-invariant loss.
pub const PAPER_LAMBDA: f64 = 0.85;
/// The paper's weight of the scale-invariant term.
pub const PAPER_SI_WEIGHT: f64 = 0.1;
/// Added to each sample's valid count before dividing (line 34).
pub const COUNT_EPS: f64 = 1e-8;

/// Which formulation of the loss.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub enum LossKind {
    /// loss/l1l2loss_siloginit2.py as written (see the module doc). Default.
    #[default]
    Reference,
    /// The paper's `L_comb + 0.1 * L_SI`, with the same clamps and masks as the code:
    /// `L_comb = mean_b [(sum_mask (pred-gt)^2 + sum_mask |pred-gt|) / (count_b + 1e-8)]`
    /// (L2 + L1, each a mean over the sample's valid pixels, no 0.1) and
    /// `L_SI = mean(g^2) - 0.85 * mean(g)^2` on the same pooled `g = log init - log gt` as the
    /// code. This is Eigen et al.'s scale-invariant error as published, **without a square
    /// root** (the sqrt and the 0.15 = 1 - 0.85 weighting are the code's BTS-style "SILog").
    /// Written from a summary of the paper's formula, not its text; the released checkpoints
    /// were trained with `Reference`.
    Paper,
}

/// Loss settings: the clamp range (`args.min_depth`, `args.max_depth`) and the formulation.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LossConfig {
    pub min_depth: f64,
    pub max_depth: f64,
    pub kind: LossKind,
}

impl Default for LossConfig {
    fn default() -> Self {
        Self::nyu()
    }
}

impl LossConfig {
    /// NYU-v2: depth in [1e-3, 10] m, the reference loss.
    pub fn nyu() -> Self {
        Self {
            min_depth: 1e-3,
            max_depth: 10.0,
            kind: LossKind::Reference,
        }
    }

    /// The reference loss over [1e-3, `max_depth`] m.
    pub fn up_to(max_depth: f64) -> Self {
        Self {
            max_depth,
            ..Self::nyu()
        }
    }

    /// KITTI DC: depth in [1e-3, 80] m, the reference loss.
    pub fn kitti() -> Self {
        Self {
            max_depth: 80.0,
            ..Self::nyu()
        }
    }

    /// `0 < min_depth < max_depth`, both finite (the log needs a positive lower clamp).
    pub fn validate(&self) -> Result<()> {
        let ok = self.min_depth.is_finite()
            && self.max_depth.is_finite()
            && self.min_depth > 0.0
            && self.min_depth < self.max_depth;
        if ok {
            Ok(())
        } else {
            Err(Error::InvalidConfig(format!(
                "loss: need 0 < min_depth < max_depth (finite), got [{}, {}]",
                self.min_depth, self.max_depth
            )))
        }
    }
}

/// The loss and its parts (all differentiable tensors in the inputs' dtype).
#[derive(Debug, Clone)]
pub struct LossTerms {
    /// Scalar, shape `[]`: what to call `backward()` on.
    pub total: Tensor,
    /// (B,): each sample's L1+L2 term (weighted as the kind says).
    pub per_sample: Tensor,
    /// Scalar: the (pooled) log term, unweighted (`sqrt(..)` or Eigen's `L_SI`).
    pub log_term: Tensor,
    /// Per sample, the number of pixels with `gt > min_depth`.
    pub counts: Vec<usize>,
    /// The number of pixels in the pooled log term.
    pub num_log_valid: usize,
}

/// The training loss, a scalar tensor `[]`; see the module doc and [`LossKind`].
///
/// pred: (B, C, H, W) final prediction; init: (B, C, H, W) the unscaled foundation depth
/// (`output['pred_init']`); gt: (B, C, H, W), 0 = no ground truth. C is 1 in the model.
///
/// Errors: [`Error::ShapeMismatch`]/[`Error::BadShape`] for shapes, [`Error::InvalidDepth`] for
/// a NaN or infinite value (gt may be negative: it is clamped and masked out like 0),
/// [`Error::InvalidConfig`] for a bad config, and [`Error::NoSparsePoints`] when the batch has
/// too few valid ground-truth pixels for the log term: fewer than 2 for
/// [`LossKind::Reference`] (torch's unbiased variance is NaN there), none for
/// [`LossKind::Paper`]. A sample without valid pixels is fine (its L1+L2 term is 0).
/// When the reference's `var + 0.15 mean^2` is exactly 0 (`init == gt` on every valid pixel),
/// the sqrt term is 0 with zero gradient, where torch's gradient would be NaN.
pub fn loss(pred: &Tensor, init: &Tensor, gt: &Tensor, cfg: &LossConfig) -> Result<Tensor> {
    Ok(loss_terms(pred, init, gt, cfg)?.total)
}

/// The loss with its parts; shapes and errors as [`loss`].
pub fn loss_terms(
    pred: &Tensor,
    init: &Tensor,
    gt: &Tensor,
    cfg: &LossConfig,
) -> Result<LossTerms> {
    cfg.validate()?;
    check_inputs(pred, init, gt)?;
    let (lo, hi) = (cfg.min_depth, cfg.max_depth);
    let dtype = pred.dtype();
    let device = pred.device();
    let b = pred.dims()[0];

    let gt_c = gt.detach().to_dtype(dtype)?.clamp(lo, hi)?;
    let pred_c = clamp(pred, lo, hi)?;
    let init_c = clamp(&init.to_dtype(dtype)?, lo, hi)?;

    // mask: gt > min (line 20); valid: min < gt <= max on the clamped gt (line 25).
    let mask = gt_c.gt(lo)?.to_dtype(dtype)?;
    let valid = gt_c.gt(lo)?.mul(&gt_c.le(hi)?)?.to_dtype(dtype)?;
    let counts: Vec<f64> = mask
        .sum((1, 2, 3))?
        .to_dtype(DType::F64)?
        .to_vec1::<f64>()?;
    let n = valid.sum_all()?.to_dtype(DType::F64)?.to_scalar::<f64>()?;
    let needed = match cfg.kind {
        LossKind::Reference => 2.0,
        LossKind::Paper => 1.0,
    };
    if n < needed {
        return Err(Error::NoSparsePoints(format!(
            "loss: {n} ground-truth pixel(s) in (min_depth, max_depth] over the batch; \
             the {:?} log term needs at least {needed}",
            cfg.kind
        )));
    }

    // Per-sample L1 + L2 over the mask.
    let diff = (&pred_c - &gt_c)?;
    let sq = diff.sqr()?.mul(&mask)?.sum((1, 2, 3))?;
    let ab = abs(&diff)?.mul(&mask)?.sum((1, 2, 3))?;
    let denom: Vec<f64> = counts.iter().map(|c| c + COUNT_EPS).collect();
    let denom = Tensor::from_vec(denom, b, device)?.to_dtype(dtype)?;
    let l1l2 = (sq + ab)?.div(&denom)?;

    // Pooled log differences; masked-out pixels contribute exact zeros.
    let g = (init_c.log()? - gt_c.log()?)?.mul(&valid)?;
    let mean = (g.sum_all()? / n)?;
    let (per_sample, log_term, total) = match cfg.kind {
        LossKind::Reference => {
            let centred = g.broadcast_sub(&mean)?.mul(&valid)?;
            let var = (centred.sqr()?.sum_all()? / (n - 1.0))?;
            let dg = (var + (mean.sqr()? * REFERENCE_MEAN_WEIGHT)?)?;
            let dg_value = dg.to_dtype(DType::F64)?.to_scalar::<f64>()?;
            let silog = if dg_value > 0.0 {
                dg.sqrt()?
            } else {
                // Value 0, gradient 0, still on the graph (every input gets a gradient).
                // (`affine(0, 0)` would be pruned from the graph by Candle's backprop.)
                dg.mul(&dg.zeros_like()?)?
            };
            let per_sample = (l1l2 * REFERENCE_L1L2_WEIGHT)?;
            let total = per_sample.broadcast_add(&silog)?.mean(0)?;
            (per_sample, silog, total)
        }
        LossKind::Paper => {
            let mean_sq = (g.sqr()?.sum_all()? / n)?;
            let si = (mean_sq - (mean.sqr()? * PAPER_LAMBDA)?)?;
            let total = (l1l2.mean(0)? + (&si * PAPER_SI_WEIGHT)?)?;
            (l1l2, si, total)
        }
    };
    Ok(LossTerms {
        total,
        per_sample,
        log_term,
        counts: counts.iter().map(|&c| c as usize).collect(),
        num_log_valid: n as usize,
    })
}

/// `clamp(x, min, max)` with torch's gradient: 1 where `min <= x <= max` (ties included),
/// 0 where the value was clamped. x: any shape.
pub fn clamp(x: &Tensor, min: f64, max: f64) -> candle_core::Result<Tensor> {
    let inside = x.ge(min)?.mul(&x.le(max)?)?;
    let clamped = x.detach().clamp(min, max)?;
    inside.where_cond(x, &clamped)
}

/// `|x|` with torch's gradient `sign(x)` (0 at 0). x: any shape.
pub fn abs(x: &Tensor) -> candle_core::Result<Tensor> {
    x.mul(&x.detach().sign()?)
}

/// Same 4-D shape for all three, float dtype, finite values.
fn check_inputs(pred: &Tensor, init: &Tensor, gt: &Tensor) -> Result<()> {
    if pred.rank() != 4 {
        return Err(Error::BadShape {
            what: "loss: pred".to_string(),
            got: pred.dims().to_vec(),
            why: "expected (B, C, H, W)".to_string(),
        });
    }
    for (what, t) in [("loss: init vs pred", init), ("loss: gt vs pred", gt)] {
        if t.dims() != pred.dims() {
            return Err(Error::ShapeMismatch {
                what: what.to_string(),
                expected: pred.dims().to_vec(),
                got: t.dims().to_vec(),
            });
        }
    }
    if !pred.dtype().is_float() {
        return Err(Error::Candle(candle_core::Error::UnsupportedDTypeForOp(
            pred.dtype(),
            "loss",
        )));
    }
    for (what, t) in [("pred", pred), ("init", init), ("gt", gt)] {
        let values = t
            .detach()
            .to_dtype(DType::F64)?
            .flatten_all()?
            .to_vec1::<f64>()?;
        if let Some(index) = values.iter().position(|v| !v.is_finite()) {
            return Err(Error::InvalidDepth {
                what: what.to_string(),
                value: values[index],
                index,
            });
        }
    }
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn t(v: &[f64], dims: (usize, usize, usize, usize)) -> Tensor {
        Tensor::from_vec(v.to_vec(), dims, &Device::Cpu).unwrap()
    }

    fn scalar(x: &Tensor) -> f64 {
        x.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
    }

    /// The reference formula written out in plain f64 loops, as an independent oracle.
    fn oracle(pred: &[f64], init: &[f64], gt: &[f64], b: usize, cfg: &LossConfig) -> f64 {
        let (lo, hi) = (cfg.min_depth, cfg.max_depth);
        let c = |x: f64| x.max(lo).min(hi);
        let hw = pred.len() / b;
        let mut g = Vec::new();
        let mut terms = Vec::new();
        for s in 0..b {
            let (mut acc, mut cnt) = (0.0, 0.0);
            for i in s * hw..(s + 1) * hw {
                let (p, q, y) = (c(pred[i]), c(init[i]), c(gt[i]));
                if y > lo {
                    acc += (p - y).powi(2) + (p - y).abs();
                    cnt += 1.0;
                    g.push(q.ln() - y.ln());
                }
            }
            terms.push((acc, cnt));
        }
        let n = g.len() as f64;
        let mean = g.iter().sum::<f64>() / n;
        match cfg.kind {
            LossKind::Reference => {
                let var = g.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
                let silog = (var + 0.15 * mean * mean).sqrt();
                terms
                    .iter()
                    .map(|(a, k)| a * 0.1 / (k + 1e-8) + silog)
                    .sum::<f64>()
                    / b as f64
            }
            LossKind::Paper => {
                let ms = g.iter().map(|x| x * x).sum::<f64>() / n;
                let comb = terms.iter().map(|(a, k)| a / (k + 1e-8)).sum::<f64>() / b as f64;
                comb + 0.1 * (ms - 0.85 * mean * mean)
            }
        }
    }

    /// A random case: gt with zeros and values beyond max, pred with negatives.
    fn random_case(seed: u64, n: usize, max: f64) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut gt = Vec::with_capacity(n);
        let (mut pred, mut init) = (Vec::with_capacity(n), Vec::with_capacity(n));
        for _ in 0..n {
            let u: f64 = rng.random();
            gt.push(if u < 0.3 {
                0.0
            } else {
                rng.random_range(0.1..1.2 * max)
            });
            pred.push(rng.random_range(-0.2 * max..1.2 * max));
            init.push(rng.random_range(0.05..1.1 * max));
        }
        (pred, init, gt)
    }

    #[test]
    fn matches_plain_f64_oracle_for_both_kinds() {
        let (pred, init, gt) = random_case(7, 2 * 5 * 6, 10.0);
        for kind in [LossKind::Reference, LossKind::Paper] {
            let cfg = LossConfig {
                kind,
                ..LossConfig::nyu()
            };
            let dims = (2, 1, 5, 6);
            let got = loss(&t(&pred, dims), &t(&init, dims), &t(&gt, dims), &cfg).unwrap();
            assert_eq!(got.dims(), &[] as &[usize]);
            let want = oracle(&pred, &init, &gt, 2, &cfg);
            assert!(
                (scalar(&got) - want).abs() < 1e-12 * (1.0 + want.abs()),
                "{kind:?}"
            );
        }
    }

    #[test]
    fn gradient_matches_finite_differences_in_f64() {
        let cfg = LossConfig {
            max_depth: 4.0,
            ..LossConfig::nyu()
        };
        let dims = (2, 1, 3, 4);
        let (mut pred, mut init, gt) = random_case(11, 24, 4.0);
        // Keep every value away from the kinks (clamp bounds, pred == gt) so FD is valid.
        for i in 0..24 {
            for v in [&mut pred[i], &mut init[i]] {
                if (*v - 1e-3).abs() < 1e-3 || (*v - 4.0).abs() < 1e-3 {
                    *v += 0.01;
                }
            }
            if (pred[i] - gt[i].clamp(1e-3, 4.0)).abs() < 1e-3 {
                pred[i] += 0.01;
            }
        }
        for kind in [LossKind::Reference, LossKind::Paper] {
            let cfg = LossConfig { kind, ..cfg };
            let pv = Var::from_tensor(&t(&pred, dims)).unwrap();
            let iv = Var::from_tensor(&t(&init, dims)).unwrap();
            let l = loss(pv.as_tensor(), iv.as_tensor(), &t(&gt, dims), &cfg).unwrap();
            let grads = l.backward().unwrap();
            for (var, base, is_pred) in [(&pv, &pred, true), (&iv, &init, false)] {
                let g: Vec<f64> = grads
                    .get(var.as_tensor())
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1()
                    .unwrap();
                let eps = 1e-6;
                for i in 0..24 {
                    let mut plus = base.clone();
                    let mut minus = base.clone();
                    plus[i] += eps;
                    minus[i] -= eps;
                    let f = |v: &Vec<f64>| {
                        let (p, q) = if is_pred { (v, &init) } else { (&pred, v) };
                        oracle(p, q, &gt, 2, &cfg)
                    };
                    let fd = (f(&plus) - f(&minus)) / (2.0 * eps);
                    assert!(
                        (g[i] - fd).abs() < 1e-6 * (1.0 + fd.abs()),
                        "{kind:?} {} [{i}]: autodiff {} vs fd {fd}",
                        if is_pred { "pred" } else { "init" },
                        g[i]
                    );
                }
            }
        }
    }

    #[test]
    fn clamp_and_abs_have_torch_gradients() {
        let x = Var::from_tensor(&t(&[1e-3, 10.0, 5.0, -1.0, 11.0, 0.0], (1, 1, 1, 6))).unwrap();
        let y = clamp(x.as_tensor(), 1e-3, 10.0).unwrap();
        let yv: Vec<f64> = y.flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(yv, vec![1e-3, 10.0, 5.0, 1e-3, 10.0, 1e-3]);
        let g = y.sum_all().unwrap().backward().unwrap();
        let gv: Vec<f64> = g
            .get(x.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(gv, vec![1.0, 1.0, 1.0, 0.0, 0.0, 0.0]);

        let z = Var::from_tensor(&t(&[-2.0, 0.0, 3.0], (1, 1, 1, 3))).unwrap();
        let a = abs(z.as_tensor()).unwrap();
        let av: Vec<f64> = a.flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(av, vec![2.0, 0.0, 3.0]);
        let g = a.sum_all().unwrap().backward().unwrap();
        let gv: Vec<f64> = g
            .get(z.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(gv, vec![-1.0, 0.0, 1.0]);
    }

    #[test]
    fn clamped_gt_beyond_max_still_counts_and_empty_batches_are_errors() {
        let dims = (1, 1, 1, 3);
        let cfg = LossConfig::nyu();
        // gt 20 > max 10 is clamped to 10 and stays valid (the code's vacuous upper bound).
        let terms = loss_terms(
            &t(&[5.0, 5.0, 5.0], dims),
            &t(&[5.0, 5.0, 5.0], dims),
            &t(&[20.0, 4.0, 0.0], dims),
            &cfg,
        )
        .unwrap();
        assert_eq!((terms.counts.clone(), terms.num_log_valid), (vec![2], 2));
        let pv = [5.0, 5.0, 5.0];
        let want = oracle(&pv, &pv, &[20.0, 4.0, 0.0], 1, &cfg);
        assert!((scalar(&terms.total) - want).abs() < 1e-12);

        let one = loss(
            &t(&pv, dims),
            &t(&pv, dims),
            &t(&[3.0, 0.0, 0.0], dims),
            &cfg,
        );
        assert!(matches!(one, Err(Error::NoSparsePoints(_))));
        let paper = LossConfig {
            kind: LossKind::Paper,
            ..cfg
        };
        let one = loss(
            &t(&pv, dims),
            &t(&pv, dims),
            &t(&[3.0, 0.0, 0.0], dims),
            &paper,
        );
        assert!(scalar(&one.unwrap()).is_finite());
        let none = loss(&t(&pv, dims), &t(&pv, dims), &t(&[0.0; 3], dims), &paper);
        assert!(matches!(none, Err(Error::NoSparsePoints(_))));
    }

    #[test]
    fn perfect_init_gives_zero_log_term_with_finite_gradient() {
        let dims = (1, 1, 1, 4);
        let gt = t(&[1.0, 2.0, 3.0, 0.0], dims);
        let iv = Var::from_tensor(&gt).unwrap();
        let pred = t(&[1.5, 2.0, 2.0, 1.0], dims);
        let terms = loss_terms(&pred, iv.as_tensor(), &gt, &LossConfig::nyu()).unwrap();
        assert_eq!(scalar(&terms.log_term), 0.0);
        let g = terms.total.backward().unwrap();
        let gv: Vec<f64> = g
            .get(iv.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert!(gv.iter().all(|v| *v == 0.0), "{gv:?}");
    }

    #[test]
    fn rejects_bad_inputs_and_configs() {
        let dims = (1, 1, 2, 2);
        let ok = t(&[1.0, 2.0, 3.0, 4.0], dims);
        let nan = t(&[1.0, f64::NAN, 3.0, 4.0], dims);
        let cfg = LossConfig::kitti();
        assert_eq!(cfg.max_depth, 80.0);
        assert!(matches!(
            loss(&ok, &nan, &ok, &cfg),
            Err(Error::InvalidDepth { index: 1, ref what, .. }) if what == "init"
        ));
        let other = ok.reshape((1, 1, 4, 1)).unwrap();
        assert!(matches!(
            loss(&ok, &ok, &other, &cfg),
            Err(Error::ShapeMismatch { .. })
        ));
        let flat = ok.flatten_all().unwrap();
        assert!(matches!(
            loss(&flat, &flat, &flat, &cfg),
            Err(Error::BadShape { .. })
        ));
        let bad = LossConfig {
            min_depth: 0.0,
            ..cfg
        };
        assert!(matches!(
            loss(&ok, &ok, &ok, &bad),
            Err(Error::InvalidConfig(_))
        ));
    }
}
