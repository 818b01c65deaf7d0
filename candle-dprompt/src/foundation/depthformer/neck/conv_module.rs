//! mmcv 1.3.13 `ConvModule` as HAHIHeteroNeck builds it (model/ours/mde_neck_hahi.py;
//! mmcv/cnn/bricks/conv_module.py): `Conv2d(bias=False)` (bias `'auto'` turns it off when a
//! norm follows), `BatchNorm2d`, `ReLU`, in that order; keys `conv.weight`, `bn.weight`,
//! `bn.bias`, `bn.running_mean`, `bn.running_var`.
//!
//! A thin wrapper over [`crate::nn::conv_bn::ConvBn`]: eval folds the BN into the conv, train
//! normalises with the batch statistics and updates the running ones (the reference trains
//! with its frozen neck BNs in train mode).

use crate::nn::activation::Activation;
use crate::nn::conv_bn::{BnConfig, ConvBn, ConvBnConfig};
use candle_core::{bail, ModuleT, Result, Tensor};
use candle_nn::VarBuilder;

/// `ConvModule(in, out, kernel, padding=kernel // 2, norm_cfg=BN, act_cfg=ReLU)`.
#[derive(Debug, Clone)]
pub struct ConvModule {
    /// conv + bn + activate, loaded from `conv.*` and `bn.*`.
    pub inner: ConvBn,
}

impl ConvModule {
    /// A `kernel x kernel` stride-1 conv with `padding = kernel / 2` (1x1: 0, 3x3: 1, as in the
    /// neck), from `vb` at the module's prefix.
    pub fn new(
        in_channels: usize,
        out_channels: usize,
        kernel: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        let cfg = ConvBnConfig::conv(in_channels, out_channels, kernel, 1, kernel / 2)
            .with_bn(BnConfig::default())
            .with_activation(Activation::Relu);
        Ok(Self {
            inner: ConvBn::new(cfg, vb.pp("conv"), vb.pp("bn"))?,
        })
    }

    /// Its one layer.
    pub fn conv_layer_mut(&mut self) -> &mut ConvBn {
        &mut self.inner
    }

    /// Its inference form ([`ConvBn::prepare_for_inference`]).
    pub fn prepare_for_inference(&mut self) -> Result<()> {
        self.inner.prepare_for_inference()
    }

    /// The module on `Tensor::cat(parts, 1)` (parts of one batch and size): once prepared
    /// for inference the fast kernels read the parts in place instead of a copy.
    pub fn forward_cat_t(&self, parts: &[&Tensor], train: bool) -> Result<Tensor> {
        let Some(first) = parts.first() else {
            bail!("ConvModule: no input parts")
        };
        let (b, _, h, w) = first.dims4()?;
        for p in parts {
            let (pb, _, ph, pw) = p.dims4()?;
            if (pb, ph, pw) != (b, h, w) {
                bail!(
                    "ConvModule: parts of shapes {:?} and {:?} do not concatenate",
                    first.dims(),
                    p.dims()
                );
            }
        }
        self.inner.forward_cat_t(parts, train)
    }
}

impl ModuleT for ConvModule {
    /// x: (B, in, H, W) -> (B, out, H, W).
    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.inner.forward_t(x, train)
    }
}
