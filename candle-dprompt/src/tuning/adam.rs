//! `torch.optim.Adam` as the reference builds it (main.py:102-105) and its `LambdaLR` schedule
//! driven by `LRFactor` (main.py:107-108, utils/util_func.py:18-32).
//!
//! Reference values (config.py:27-32): lr 0.002, betas (0.9, 0.999), eps 1e-8, weight decay 0
//! (torch's Adam adds `wd * param` to the gradient: L2, not AdamW's decoupled decay), no
//! amsgrad, no warm-up, no gradient clipping. The schedule multiplies the base lr by
//! `gamma[i]` for the first `decay[i]` above the epoch (`--decay 10,15,20,25`,
//! `--gamma 1.0,0.5,0.05,0.001`), the last gamma past the last milestone; the factor is not
//! cumulative, and `scheduler.step()` runs once per epoch (main.py:176), so the lr is a
//! function of the 0-based epoch only.
//!
//! The update follows torch's single-tensor path:
//! `m <- lerp(m, g, 1 - b1)`, `v <- b2 v + (1 - b2) g^2`,
//! `p <- p - (lr / (1 - b1^t)) * m / (sqrt(v) / sqrt(1 - b2^t) + eps)`, with a step count `t`
//! per parameter. A parameter without a gradient is skipped entirely (torch skips
//! `p.grad is None`): its moments and its `t` do not move.

use candle_core::{Tensor, Var};
use serde::{Deserialize, Serialize};

use super::{Result, TuningError};
use crate::kernels::adam as adam_kernel;

/// Adam's hyper-parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AdamConfig {
    /// Base learning rate (config.py:27, `--lr`, 0.002).
    pub lr: f64,
    /// (beta1, beta2) (config.py:30, `--betas`, (0.9, 0.999)).
    pub betas: (f64, f64),
    /// config.py:31, `--epsilon`, 1e-8.
    pub eps: f64,
    /// L2 weight decay added to the gradient (config.py:32, `--wd`, 0).
    pub weight_decay: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        Self::reference()
    }
}

impl AdamConfig {
    /// The reference's defaults.
    pub fn reference() -> Self {
        Self {
            lr: 2e-3,
            betas: (0.9, 0.999),
            eps: 1e-8,
            weight_decay: 0.0,
        }
    }

    /// [`TuningError::InvalidConfig`] for a negative or non-finite value or a beta outside [0, 1).
    pub fn validate(&self) -> Result<()> {
        let (b1, b2) = self.betas;
        let ok = self.lr.is_finite()
            && self.lr >= 0.0
            && self.eps.is_finite()
            && self.eps >= 0.0
            && self.weight_decay.is_finite()
            && self.weight_decay >= 0.0
            && (0.0..1.0).contains(&b1)
            && (0.0..1.0).contains(&b2);
        if ok {
            Ok(())
        } else {
            Err(TuningError::InvalidConfig(format!("AdamConfig {self:?}")))
        }
    }
}

/// The reference's epoch-wise lr factor (`LRFactor` under `LambdaLR`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LrSchedule {
    /// Epoch milestones, increasing (`--decay`).
    pub decay: Vec<usize>,
    /// Factor used while `epoch < decay[i]` (`--gamma`), same length as `decay`.
    pub gamma: Vec<f64>,
}

impl Default for LrSchedule {
    fn default() -> Self {
        Self::reference()
    }
}

impl LrSchedule {
    /// `--decay 10,15,20,25 --gamma 1.0,0.5,0.05,0.001` (config.py:28-29).
    pub fn reference() -> Self {
        Self {
            decay: vec![10, 15, 20, 25],
            gamma: vec![1.0, 0.5, 0.05, 0.001],
        }
    }

    /// A constant factor 1.
    pub fn constant() -> Self {
        Self {
            decay: vec![usize::MAX],
            gamma: vec![1.0],
        }
    }

    /// Parses the CLI strings the reference takes (`"10,15,20,25"`, `"1.0,0.5,0.05,0.001"`).
    pub fn parse(decay: &str, gamma: &str) -> Result<Self> {
        let bad = |w: &str| TuningError::InvalidConfig(format!("lr schedule: cannot parse {w:?}"));
        let decay = decay
            .split(',')
            .map(|s| s.trim().parse::<usize>().map_err(|_| bad(s)))
            .collect::<Result<Vec<_>>>()?;
        let gamma = gamma
            .split(',')
            .map(|s| s.trim().parse::<f64>().map_err(|_| bad(s)))
            .collect::<Result<Vec<_>>>()?;
        let s = Self { decay, gamma };
        s.validate()?;
        Ok(s)
    }

    /// Lengths agree (util_func.py:27 asserts it), at least one entry, finite factors >= 0.
    pub fn validate(&self) -> Result<()> {
        if self.decay.is_empty() || self.decay.len() != self.gamma.len() {
            return Err(TuningError::InvalidConfig(format!(
                "lr schedule: {} milestones and {} factors",
                self.decay.len(),
                self.gamma.len()
            )));
        }
        if self.gamma.iter().any(|g| !g.is_finite() || *g < 0.0) {
            return Err(TuningError::InvalidConfig(format!(
                "lr schedule: factors {:?}",
                self.gamma
            )));
        }
        Ok(())
    }

    /// `get_factor(epoch)`: the first `gamma[i]` with `epoch < decay[i]`, else the last.
    pub fn factor(&self, epoch: usize) -> f64 {
        self.decay
            .iter()
            .zip(&self.gamma)
            .find(|(d, _)| epoch < **d)
            .map(|(_, g)| *g)
            .or_else(|| self.gamma.last().copied())
            .unwrap_or(1.0)
    }
}

/// One parameter's optimizer state: torch's `state[p]` (`step`, `exp_avg`, `exp_avg_sq`).
#[derive(Debug, Clone)]
pub struct ParamState {
    /// The state_dict key.
    pub name: String,
    /// The parameter.
    pub var: Var,
    /// Steps taken with a gradient.
    pub step: u64,
    /// First moment (exp_avg), the parameter's shape and dtype.
    pub m: Tensor,
    /// Second moment (exp_avg_sq).
    pub v: Tensor,
}

/// Adam over a fixed list of named parameters (sorted by name when built from a
/// [`super::TrainableSet`]).
#[derive(Debug, Clone)]
pub struct Adam {
    cfg: AdamConfig,
    params: Vec<ParamState>,
}

impl Adam {
    /// Zero moments and step 0 for every parameter.
    pub fn new(params: Vec<(String, Var)>, cfg: AdamConfig) -> Result<Self> {
        cfg.validate()?;
        let params = params
            .into_iter()
            .map(|(name, var)| {
                let m = var.as_tensor().zeros_like()?;
                let v = m.clone();
                Ok(ParamState {
                    name,
                    var,
                    step: 0,
                    m,
                    v,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { cfg, params })
    }

    /// The hyper-parameters.
    pub fn config(&self) -> &AdamConfig {
        &self.cfg
    }

    /// The state of every parameter, in order.
    pub fn params(&self) -> &[ParamState] {
        &self.params
    }

    /// Mutable state (for restoring a checkpoint).
    pub(crate) fn params_mut(&mut self) -> &mut [ParamState] {
        &mut self.params
    }

    /// One update at learning rate `lr`; `grads[i]` is parameter i's gradient or `None`
    /// (skipped, as torch skips `p.grad is None`).
    pub fn step(&mut self, grads: &[Option<Tensor>], lr: f64) -> Result<()> {
        if grads.len() != self.params.len() {
            return Err(TuningError::BadInput(format!(
                "Adam::step: {} gradients for {} parameters",
                grads.len(),
                self.params.len()
            )));
        }
        let (b1, b2) = self.cfg.betas;
        for (p, g) in self.params.iter_mut().zip(grads) {
            let Some(g) = g else { continue };
            let theta = p.var.as_tensor();
            if g.dims() != theta.dims() {
                return Err(TuningError::BadInput(format!(
                    "Adam::step: {}: gradient {:?} for a parameter {:?}",
                    p.name,
                    g.dims(),
                    theta.dims()
                )));
            }
            let g = g.to_dtype(theta.dtype())?;
            p.step += 1;
            let t = p.step as i32;
            let bc1 = 1.0 - b1.powi(t);
            let bc2_sqrt = (1.0 - b2.powi(t)).sqrt();
            let step_size = lr / bc1;
            let consts = ((b1, b2), (1.0 / bc2_sqrt, self.cfg.eps, step_size));
            let wd = self.cfg.weight_decay;
            let (new, m, v) = match fused_update(theta, &g, (&p.m, &p.v), consts, wd)? {
                Some(updated) => updated,
                None => formula_update(theta, &g, (&p.m, &p.v), consts, wd)?,
            };
            p.var.set(&new.detach())?;
            p.m = m.detach();
            p.v = v.detach();
        }
        Ok(())
    }
}

/// The constants of one step: `(beta1, beta2)` and `(1 / sqrt(1 - beta2^t), eps, lr / (1 -
/// beta1^t))`.
type StepConstants = ((f64, f64), (f64, f64, f64));

/// The update of [`Adam::step`] with candle's ops (any dtype, any device): the new parameter
/// and moments.
fn formula_update(
    theta: &Tensor,
    g: &Tensor,
    (m, v): (&Tensor, &Tensor),
    ((b1, b2), (inv_bias2, eps, step_size)): StepConstants,
    weight_decay: f64,
) -> Result<(Tensor, Tensor, Tensor)> {
    let g = if weight_decay != 0.0 {
        g.add(&theta.affine(weight_decay, 0.0)?)?
    } else {
        g.clone()
    };
    // torch: exp_avg.lerp_(grad, 1 - beta1); exp_avg_sq.mul_(beta2).addcmul_(g, g, 1 - beta2)
    let m = m.add(&g.sub(m)?.affine(1.0 - b1, 0.0)?)?;
    let v = v.affine(b2, 0.0)?.add(&g.sqr()?.affine(1.0 - b2, 0.0)?)?;
    let denom = v.sqrt()?.affine(inv_bias2, eps)?;
    let upd = m.div(&denom)?.affine(step_size, 0.0)?;
    Ok((theta.sub(&upd)?, m, v))
}

/// The update of [`Adam::step`] as one parallel pass (`kernels::adam`: the formula's values
/// bit for bit) for contiguous f32 or f64 CPU tensors: the new parameter and moments; `None`
/// for anything else, which the formula's candle ops then run.
fn fused_update(
    theta: &Tensor,
    g: &Tensor,
    (m, v): (&Tensor, &Tensor),
    consts: StepConstants,
    weight_decay: f64,
) -> Result<Option<(Tensor, Tensor, Tensor)>> {
    use candle_core::{CpuStorage, Device, Shape, Storage};
    /// The update of the contiguous ranges `r` of `data` (theta, g, m, v) as tensors.
    fn run<T: crate::kernels::float::CandleScalar>(
        data: [&[T]; 4],
        r: &[(usize, usize)],
        (consts, weight_decay): (StepConstants, f64),
        (shape, dev): (&Shape, &Device),
    ) -> [candle_core::Result<Tensor>; 3] {
        let [theta, g, m, v]: [&[T]; 4] = std::array::from_fn(|i| &data[i][r[i].0..r[i].1]);
        let k = adam_kernel::AdamStep::new(consts.0, consts.1, weight_decay);
        let (theta, m, v) = adam_kernel::update(theta, g, (m, v), k);
        [theta, m, v].map(|x| Tensor::from_vec(x, shape.clone(), dev))
    }
    let (shape, dev) = (theta.shape().clone(), theta.device().clone());
    let guards = [theta, g, m, v].map(|t| t.storage_and_layout());
    let Some(r) = guards
        .iter()
        .map(|(_, l)| l.contiguous_offsets())
        .collect::<Option<Vec<_>>>()
    else {
        return Ok(None);
    };
    let step = (consts, weight_decay);
    use CpuStorage::{F32, F64};
    let updated = match [&*guards[0].0, &*guards[1].0, &*guards[2].0, &*guards[3].0] {
        [Storage::Cpu(F32(a)), Storage::Cpu(F32(b)), Storage::Cpu(F32(c)), Storage::Cpu(F32(d))] => {
            run([a, b, c, d], &r, step, (&shape, &dev))
        }
        [Storage::Cpu(F64(a)), Storage::Cpu(F64(b)), Storage::Cpu(F64(c)), Storage::Cpu(F64(d))] => {
            run([a, b, c, d], &r, step, (&shape, &dev))
        }
        _ => return Ok(None),
    };
    drop(guards);
    let [theta, m, v] = updated;
    Ok(Some((theta?, m?, v?)))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The one-pass update gives the formula's parameter and moments bit for bit, f32 and
    /// f64, with and without weight decay, over several steps (a length that is not a
    /// multiple of the pass's chunks).
    #[test]
    fn the_fused_update_is_the_formula_bit_for_bit() -> candle_core::Result<()> {
        use candle_core::{DType, Device};
        let dev = Device::Cpu;
        let n = 40_003;
        for dtype in [DType::F32, DType::F64] {
            for wd in [0.0, 0.01] {
                let mut theta = Tensor::randn(0f64, 1.0, n, &dev)?.to_dtype(dtype)?;
                let mut m = theta.zeros_like()?;
                let mut v = theta.zeros_like()?;
                for t in 1..=3i32 {
                    let g = Tensor::randn(0f64, 0.1, n, &dev)?.to_dtype(dtype)?;
                    let (b1, b2, lr) = (0.9f64, 0.999f64, 2e-3);
                    let consts = (
                        (b1, b2),
                        (
                            1.0 / (1.0 - b2.powi(t)).sqrt(),
                            1e-8,
                            lr / (1.0 - b1.powi(t)),
                        ),
                    );
                    let fused = fused_update(&theta, &g, (&m, &v), consts, wd)
                        .expect("fused")
                        .expect("a CPU f32 / f64 update");
                    let want = formula_update(&theta, &g, (&m, &v), consts, wd).expect("formula");
                    let bits = |x: &Tensor| -> candle_core::Result<Vec<u64>> {
                        let x = x.to_dtype(DType::F64)?.to_vec1::<f64>()?;
                        Ok(x.iter().map(|v| v.to_bits()).collect())
                    };
                    for (a, b) in [
                        (&fused.0, &want.0),
                        (&fused.1, &want.1),
                        (&fused.2, &want.2),
                    ] {
                        assert_eq!(bits(a)?, bits(b)?, "{dtype:?} wd {wd} step {t}");
                    }
                    (theta, m, v) = want;
                }
            }
        }
        Ok(())
    }

    #[test]
    fn reference_schedule_factors() {
        let s = LrSchedule::reference();
        let f: Vec<f64> = [0, 9, 10, 14, 15, 19, 20, 24, 25, 99]
            .iter()
            .map(|&e| s.factor(e))
            .collect();
        assert_eq!(
            f,
            vec![1.0, 1.0, 0.5, 0.5, 0.05, 0.05, 0.001, 0.001, 0.001, 0.001]
        );
        assert_eq!(
            LrSchedule::parse("10,15,20,25", "1.0,0.5,0.05,0.001").ok(),
            Some(s)
        );
        assert!(LrSchedule::parse("10,15", "1.0").is_err());
        assert!(LrSchedule::parse("10,x", "1.0,2.0").is_err());
    }
}
