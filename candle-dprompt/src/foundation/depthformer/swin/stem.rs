//! The conv stem of `DepthFormerSwin` (model/ours/mde_encoder_swin.py:872-887, `conv_stem`
//! with `num_stages = 0`): `conv1` (7x7, stride 2, pad 3, no bias), `bn1` (eval: running
//! statistics), ReLU; no max-pool and no res layers. Output: 64 channels at `ceil(H / 2)`.
//!
//! One [`ConvBn`] (`crate::nn::conv_bn`) holds `conv1` and `bn1`: in eval mode the BN is
//! folded into the conv (per call in the plain layer, so a trained `bn1.bias` is seen and gets
//! its gradient; once by [`ConvStem::prepare_for_inference`]) and the conv runs on the fast
//! CPU kernels (gemm, ReLU fused) for f32, on candle's `conv2d` otherwise.

use candle_core::{Module, Result, Tensor};
use candle_nn::{ModuleT, VarBuilder};

use crate::nn::activation::Activation;
use crate::nn::conv_bn::{BnConfig, ConvBn, ConvBnConfig};

#[derive(Debug, Clone)]
pub struct ConvStem {
    /// `conv1` + `bn1` + ReLU.
    pub conv1_bn1: ConvBn,
}

impl ConvStem {
    /// `vb` at `backbone` (the stem's keys are `backbone.conv1.*` and `backbone.bn1.*`).
    pub fn new(
        in_channels: usize,
        out_channels: usize,
        bn_eps: f64,
        vb: VarBuilder,
    ) -> Result<Self> {
        let bn = BnConfig {
            eps: bn_eps,
            ..BnConfig::default()
        };
        let cfg = ConvBnConfig::conv(in_channels, out_channels, 7, 2, 3)
            .with_bn(bn)
            .with_activation(Activation::Relu);
        Ok(Self {
            conv1_bn1: ConvBn::new(cfg, vb.pp("conv1"), vb.pp("bn1"))?,
        })
    }

    /// Its one layer.
    pub fn conv_layer_mut(&mut self) -> &mut ConvBn {
        &mut self.conv1_bn1
    }

    /// Its inference form ([`ConvBn::prepare_for_inference`]).
    pub fn prepare_for_inference(&mut self) -> Result<()> {
        self.conv1_bn1.prepare_for_inference()
    }

    /// The BN folded into the conv: `(weight * s, beta - mean * s)`, `s = gamma / sqrt(var +
    /// eps)`.
    pub fn folded(&self) -> Result<(Tensor, Tensor)> {
        let (w, b) = self.conv1_bn1.eval_params()?;
        match b {
            Some(b) => Ok((w, b)),
            None => candle_core::bail!("ConvStem: folded conv without a bias"),
        }
    }

    /// x: `(B, 3, H, W)` -> `(B, 64, ceil(H/2), ceil(W/2))`; `train`: BatchNorm on the batch
    /// statistics with the running-statistics update (the reference's train mode).
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.conv1_bn1.forward_t(x, train)
    }
}

impl Module for ConvStem {
    /// Eval mode: x `(B, 3, H, W)` -> `(B, 64, ceil(H/2), ceil(W/2))`.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_t(x, false)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::weights::procedural::ProceduralWeights;
    use candle_core::{DType, Device};
    use candle_nn::{BatchNorm, BatchNormConfig};

    /// candle's conv2d then candle-nn's BatchNorm in eval mode, then ReLU: the unfused
    /// reference.
    fn reference(x: &Tensor, vb: VarBuilder) -> Result<Tensor> {
        let w = vb.pp("conv1").get((8, 3, 7, 7), "weight")?;
        let bn: BatchNorm = candle_nn::batch_norm(8, BatchNormConfig::default(), vb.pp("bn1"))?;
        bn.forward_t(&x.conv2d(&w, 3, 2, 1, 1)?, false)?.relu()
    }

    #[test]
    fn fused_stem_equals_conv_then_batch_norm() -> Result<()> {
        let dev = Device::Cpu;
        for (dtype, tol) in [(DType::F64, 1e-12), (DType::F32, 2e-5)] {
            let vb = ProceduralWeights::fixtures(4).into_var_builder(dtype, &dev);
            let stem = ConvStem::new(3, 8, 1e-5, vb.clone())?;
            let x = Tensor::randn(0f64, 1.0, (2, 3, 11, 14), &dev)?.to_dtype(dtype)?;
            let want = reference(&x, vb)?;
            let got = stem.forward(&x)?;
            assert_eq!(got.dims(), &[2, 8, 6, 7]);
            let d = (&got - &want)?
                .abs()?
                .max_all()?
                .to_dtype(DType::F64)?
                .to_scalar::<f64>()?;
            assert!(d < tol, "{dtype:?}: {d}");
        }
        Ok(())
    }
}
