//! The propagation stage of `depthprompting.forward` (model/ours/depth_prompt_main.py:177-198):
//! its settings ([`Propagation`]) and the loop: normalise the affinity, weight the sparse
//! depth by the confidence, then run `steps` CSPN steps from the initial depth D0, re-imposing
//! the sparse points around each step.
//!
//! Semantics kept from the reference (see docs/semantics.md, propagation):
//! - `guide <- guide / sum_t |guide_t|` over all k*k taps, centre included, no epsilon: the
//!   affinities may be negative.
//! - the re-imposed value is `confidence * sparse`, never the raw measurement;
//! - every step anchors on D0 through the centre tap ([`step`]);
//! - only the final depth is clamped at 0; the intermediates are returned unclamped.

use super::l1_normalise::l1_normalise;
use super::ops::propagate;
#[cfg(doc)]
use super::ops::{step, step_reference};
use super::order::PropagationOrder;
use crate::{Error, Result};
use candle_core::{DType, Tensor};

/// The propagation settings. The official ones are [`Propagation::nyu`] and
/// [`Propagation::kitti`]: k = 9, 18 steps, confidence on. `steps = 0` reproduces the
/// reference for datasets it does not propagate on (VOID, SUN RGB-D, nuScenes): `clamp(D0, 0)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Propagation {
    /// Window size k (odd); the guide has k*k channels.
    pub kernel: usize,
    /// Number of propagation steps T.
    pub steps: usize,
    /// Re-imposition order.
    pub order: PropagationOrder,
    /// Whether a confidence map scales the sparse depth (`--conf_prop`).
    pub confidence: bool,
}

/// What the loop returns.
#[derive(Debug, Clone)]
pub struct PropagationOutput {
    /// The final depth `clamp(d_T, min = 0)`: (B, 1, H, W).
    pub depth: Tensor,
    /// `[D0, d_1, ..., d_T]`, unclamped (the reference's `pred_inter`): T + 1 maps (B, 1, H, W).
    pub intermediates: Vec<Tensor>,
    /// The normalised guide actually used (the reference's `guidance`): (B, k*k, H, W).
    pub guide: Tensor,
}

impl Propagation {
    /// NYU / iPad settings of the official model: k 9, 18 steps, propagate then re-impose.
    pub fn nyu() -> Self {
        Self {
            kernel: 9,
            steps: 18,
            order: PropagationOrder::PropagateThenReimpose,
            confidence: true,
        }
    }

    /// KITTI DC settings of the official model: as NYU, but re-impose then propagate.
    pub fn kitti() -> Self {
        Self {
            order: PropagationOrder::ReimposeThenPropagate,
            ..Self::nyu()
        }
    }

    /// Checks that the settings are possible.
    pub fn validate(&self) -> Result<()> {
        if self.kernel == 0 || self.kernel.is_multiple_of(2) {
            return Err(Error::InvalidConfig(format!(
                "propagation kernel must be odd and >= 1, got {}",
                self.kernel
            )));
        }
        Ok(())
    }

    /// Runs the loop with the fused propagation op ([`propagate`]).
    ///
    /// - `guide_raw`: (B, k*k, H, W), the decoder's unnormalised affinity;
    /// - `confidence`: (B, 1, H, W) in (0, 1), required iff `self.confidence`;
    /// - `sparse`: (B, 1, H, W) metres, 0 = no measurement; must be finite and >= 0;
    /// - `depth0`: (B, 1, H, W), the initial (least-squares aligned) depth D0.
    ///
    /// Gradients reach `guide_raw`, `confidence` and `depth0`.
    pub fn forward(
        &self,
        guide_raw: &Tensor,
        confidence: Option<&Tensor>,
        sparse: &Tensor,
        depth0: &Tensor,
    ) -> Result<PropagationOutput> {
        let p = self.prepare(guide_raw, confidence, sparse, depth0)?;
        let stacked = propagate(
            &p.guide,
            depth0,
            &p.imposed,
            &p.keep,
            self.kernel,
            self.steps,
            self.order,
        )?;
        let intermediates = (0..=self.steps)
            .map(|s| stacked.get(s))
            .collect::<candle_core::Result<Vec<_>>>()?;
        let last = stacked.get(self.steps)?;
        // relu == clamp(min = 0), with torch's gradient convention (1 where d >= 0).
        Ok(PropagationOutput {
            depth: last.relu()?,
            intermediates,
            guide: p.guide,
        })
    }

    /// The same loop written step by step: `step_fn` (the [`step`] op or
    /// [`step_reference`]) plus tensor ops for the re-imposition.
    /// Slower than [`Propagation::forward`]; kept as its check.
    pub fn forward_stepwise(
        &self,
        guide_raw: &Tensor,
        confidence: Option<&Tensor>,
        sparse: &Tensor,
        depth0: &Tensor,
        step_fn: StepFn,
    ) -> Result<PropagationOutput> {
        let p = self.prepare(guide_raw, confidence, sparse, depth0)?;
        let reimpose = |d: &Tensor| p.imposed.add(&p.keep.mul(d)?);
        let mut depth = depth0.clone();
        let mut intermediates = Vec::with_capacity(self.steps + 1);
        intermediates.push(depth0.clone());
        for _ in 0..self.steps {
            depth = match self.order {
                PropagationOrder::PropagateThenReimpose => {
                    reimpose(&step_fn(&p.guide, &depth, depth0, self.kernel)?)?
                }
                PropagationOrder::ReimposeThenPropagate => {
                    step_fn(&p.guide, &reimpose(&depth)?, depth0, self.kernel)?
                }
            };
            intermediates.push(depth.clone());
        }
        Ok(PropagationOutput {
            depth: depth.relu()?,
            intermediates,
            guide: p.guide,
        })
    }

    /// Validates the inputs and computes what every step needs.
    fn prepare(
        &self,
        guide_raw: &Tensor,
        confidence: Option<&Tensor>,
        sparse: &Tensor,
        depth0: &Tensor,
    ) -> Result<Prepared> {
        self.validate()?;
        let (b, h, w) = match depth0.dims() {
            &[b, 1, h, w] => (b, h, w),
            d => {
                return Err(Error::BadShape {
                    what: "depth0".into(),
                    got: d.to_vec(),
                    why: "expected (B, 1, H, W)".into(),
                })
            }
        };
        let map = [b, 1, h, w];
        expect_shape("sparse depth", sparse, &map)?;
        expect_shape("guide", guide_raw, &[b, self.kernel * self.kernel, h, w])?;
        check_sparse_depth(sparse)?;
        let sparse_weighted = match (self.confidence, confidence) {
            (true, Some(conf)) => {
                expect_shape("confidence", conf, &map)?;
                sparse.mul(conf)?
            }
            (false, None) => sparse.clone(),
            (true, None) => {
                return Err(Error::InvalidConfig(
                    "propagation has confidence on but no confidence map was given".into(),
                ))
            }
            (false, Some(_)) => {
                return Err(Error::InvalidConfig(
                    "a confidence map was given but propagation has confidence off".into(),
                ))
            }
        };
        // sign(sparse) is 0 or 1 here (negative depth was rejected above).
        let mask = sparse.gt(0.0)?.to_dtype(sparse.dtype())?;
        Ok(Prepared {
            guide: normalise_guide(guide_raw)?,
            imposed: sparse_weighted.mul(&mask)?,
            keep: mask.affine(-1.0, 1.0)?,
        })
    }
}

/// A single-step function: `(guide, depth, depth0, k) -> depth'`.
pub type StepFn = fn(&Tensor, &Tensor, &Tensor, usize) -> candle_core::Result<Tensor>;

/// What every step of the loop reads.
struct Prepared {
    guide: Tensor,
    imposed: Tensor,
    keep: Tensor,
}

fn expect_shape(what: &str, t: &Tensor, want: &[usize]) -> Result<()> {
    if t.dims() != want {
        return Err(Error::ShapeMismatch {
            what: what.into(),
            expected: want.to_vec(),
            got: t.dims().to_vec(),
        });
    }
    Ok(())
}

/// Rejects NaN, infinite and negative sparse depths, naming the first offender.
pub(crate) fn check_sparse_depth(sparse: &Tensor) -> Result<()> {
    let values = sparse
        .flatten_all()?
        .to_dtype(DType::F64)?
        .to_vec1::<f64>()?;
    if let Some((index, &value)) = values
        .iter()
        .enumerate()
        .find(|(_, v)| !v.is_finite() || **v < 0.0)
    {
        return Err(Error::InvalidDepth {
            what: "sparse depth".into(),
            value,
            index,
        });
    }
    Ok(())
}

/// `guide / sum_t |guide_t|` over the channel dim, as a free function for callers that need
/// the normalised guide without running the loop. guide: (B, k*k, H, W).
pub fn normalise_guide(guide_raw: &Tensor) -> candle_core::Result<Tensor> {
    l1_normalise(guide_raw)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn ramp(shape: &[usize], scale: f64, offset: f64) -> Tensor {
        let n: usize = shape.iter().product();
        let v: Vec<f64> = (0..n)
            .map(|i| offset + scale * ((i * 7919) % 97) as f64 / 97.0)
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu).expect("tensor")
    }

    fn sparse(shape: &[usize]) -> Tensor {
        let n: usize = shape.iter().product();
        let v: Vec<f64> = (0..n)
            .map(|i| {
                if i % 5 == 0 {
                    1.0 + i as f64 * 0.01
                } else {
                    0.0
                }
            })
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu).expect("tensor")
    }

    #[test]
    fn nyu_order_leaves_confidence_scaled_points() {
        let (k, h, w) = (3, 5, 6);
        let guide = ramp(&[1, k * k, h, w], 2.0, -1.0);
        let conf = ramp(&[1, 1, h, w], 0.5, 0.25);
        let sp = sparse(&[1, 1, h, w]);
        let d0 = ramp(&[1, 1, h, w], 3.0, 1.0);
        let p = Propagation {
            kernel: k,
            steps: 4,
            ..Propagation::nyu()
        };
        let out = p.forward(&guide, Some(&conf), &sp, &d0).expect("forward");
        assert_eq!(out.intermediates.len(), 5);
        let got = out
            .depth
            .flatten_all()
            .and_then(|t| t.to_vec1::<f64>())
            .expect("v");
        let want = sp
            .mul(&conf)
            .and_then(|t| t.flatten_all())
            .and_then(|t| t.to_vec1::<f64>())
            .expect("v");
        for (i, (g, s)) in got.iter().zip(want.iter()).enumerate() {
            if i % 5 == 0 {
                assert!((g - s.max(0.0)).abs() < 1e-12, "pixel {i}: {g} vs {s}");
            }
        }
    }

    #[test]
    fn zero_steps_is_clamped_depth0() {
        let d0 = ramp(&[1, 1, 3, 4], 2.0, -1.0);
        let p = Propagation {
            steps: 0,
            ..Propagation::kitti()
        };
        let guide = ramp(&[1, 81, 3, 4], 1.0, 0.1);
        let conf = ramp(&[1, 1, 3, 4], 0.5, 0.2);
        let out = p
            .forward(&guide, Some(&conf), &sparse(&[1, 1, 3, 4]), &d0)
            .expect("forward");
        let want = d0.relu().expect("relu");
        let diff = out
            .depth
            .sub(&want)
            .and_then(|t| t.abs())
            .and_then(|t| t.sum_all());
        assert_eq!(diff.and_then(|t| t.to_scalar::<f64>()).expect("s"), 0.0);
    }

    #[test]
    fn bad_sparse_depth_is_a_typed_error() {
        let d0 = ramp(&[1, 1, 3, 4], 1.0, 1.0);
        let guide = ramp(&[1, 9, 3, 4], 1.0, 0.1);
        let p = Propagation {
            kernel: 3,
            confidence: false,
            ..Propagation::nyu()
        };
        for bad in [f64::NAN, f64::INFINITY, -0.5] {
            let mut v = vec![0.0; 12];
            v[7] = bad;
            let sp = Tensor::from_vec(v, (1, 1, 3, 4), &Device::Cpu).expect("t");
            match p.forward(&guide, None, &sp, &d0) {
                Err(Error::InvalidDepth { index: 7, .. }) => {}
                other => panic!("expected InvalidDepth at 7 for {bad}, got {other:?}"),
            }
        }
        let even = Propagation { kernel: 4, ..p };
        assert!(matches!(
            even.forward(&guide, None, &d0, &d0),
            Err(Error::InvalidConfig(_))
        ));
        let wrong = ramp(&[1, 8, 3, 4], 1.0, 0.1);
        assert!(matches!(
            p.forward(&wrong, None, &d0, &d0),
            Err(Error::ShapeMismatch { .. })
        ));
        let conf = ramp(&[1, 1, 3, 4], 0.5, 0.2);
        assert!(matches!(
            p.forward(&guide, Some(&conf), &d0, &d0),
            Err(Error::InvalidConfig(_))
        ));
    }
}
