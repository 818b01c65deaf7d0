//! The configuration of a [`super::ConvBn`]: which conv, its geometry, its BatchNorm and
//! activation, and which implementation runs it.

use candle_core::{bail, Result};

use crate::nn::activation::Activation;
use crate::nn::fast_conv::Winograd;

/// BatchNorm2d settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BnConfig {
    pub eps: f64,
    /// Weight of the batch statistics in the running-statistics update (train mode).
    pub momentum: f64,
}

impl Default for BnConfig {
    /// PyTorch's defaults: eps 1e-5, momentum 0.1.
    fn default() -> Self {
        Self {
            eps: 1e-5,
            momentum: 0.1,
        }
    }
}

/// Which convolution.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConvKind {
    /// `nn.Conv2d`: weight `(out, in, k, k)`.
    Conv,
    /// `nn.ConvTranspose2d` with this `output_padding`: weight `(in, out, k, k)`.
    Transposed { output_padding: usize },
}

/// Which implementation runs the convolution (both give the same function and gradients).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConvImpl {
    /// [`crate::nn::fast_conv`]: gemm-based kernels on the CPU for f32, else candle's ops; the
    /// 3x3 stride-1 convs as Winograd per the policy.
    Fast(Winograd),
    /// candle's `conv2d` / `conv_transpose2d`.
    Candle,
}

impl Default for ConvImpl {
    /// `Fast(Winograd::Auto)`.
    fn default() -> Self {
        ConvImpl::Fast(Winograd::default())
    }
}

/// A conv (square kernel, same stride/padding on both axes, no dilation, no groups), then an
/// optional BatchNorm2d, then an optional activation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConvBnConfig {
    pub in_channels: usize,
    pub out_channels: usize,
    pub kernel: usize,
    pub stride: usize,
    pub padding: usize,
    pub kind: ConvKind,
    /// Whether the conv has a bias (common.py: `bias = not bn`).
    pub conv_bias: bool,
    pub bn: Option<BnConfig>,
    pub activation: Option<Activation>,
}

impl ConvBnConfig {
    /// A plain `nn.Conv2d(in, out, kernel, stride, padding)` with bias.
    pub fn conv(
        in_channels: usize,
        out_channels: usize,
        kernel: usize,
        stride: usize,
        padding: usize,
    ) -> Self {
        Self {
            in_channels,
            out_channels,
            kernel,
            stride,
            padding,
            kind: ConvKind::Conv,
            conv_bias: true,
            bn: None,
            activation: None,
        }
    }

    /// A plain `nn.ConvTranspose2d(in, out, kernel, stride, padding, output_padding)` with bias.
    pub fn conv_transpose(
        in_channels: usize,
        out_channels: usize,
        kernel: usize,
        stride: usize,
        padding: usize,
        output_padding: usize,
    ) -> Self {
        Self {
            kind: ConvKind::Transposed { output_padding },
            ..Self::conv(in_channels, out_channels, kernel, stride, padding)
        }
    }

    /// Adds a BatchNorm2d and removes the conv bias (common.py's `bias=not bn`, torchvision).
    pub fn with_bn(self, bn: BnConfig) -> Self {
        Self {
            bn: Some(bn),
            conv_bias: false,
            ..self
        }
    }

    /// Sets the activation.
    pub fn with_activation(self, activation: Activation) -> Self {
        Self {
            activation: Some(activation),
            ..self
        }
    }

    /// Sets whether the conv has a bias (e.g. mmcv `ConvModule(bias=True)` with a norm).
    pub fn with_conv_bias(self, conv_bias: bool) -> Self {
        Self { conv_bias, ..self }
    }

    /// The conv weight's shape as PyTorch stores it.
    pub fn weight_shape(&self) -> (usize, usize, usize, usize) {
        let k = self.kernel;
        match self.kind {
            ConvKind::Conv => (self.out_channels, self.in_channels, k, k),
            ConvKind::Transposed { .. } => (self.in_channels, self.out_channels, k, k),
        }
    }

    /// The output size of an `h x w` input.
    pub fn output_hw(&self, h: usize, w: usize) -> Result<(usize, usize)> {
        let (k, s, p) = (self.kernel, self.stride, self.padding);
        let f = |n: usize| -> Option<usize> {
            match self.kind {
                ConvKind::Conv => (n + 2 * p).checked_sub(k).map(|v| v / s + 1),
                ConvKind::Transposed { output_padding } => {
                    ((n.checked_sub(1)? * s) + k + output_padding).checked_sub(2 * p)
                }
            }
        };
        match (f(h), f(w)) {
            (Some(a), Some(b)) if a > 0 && b > 0 => Ok((a, b)),
            _ => bail!("conv {self:?}: input {h}x{w} is too small"),
        }
    }

    pub(super) fn validate(&self) -> Result<()> {
        let ok = self.in_channels > 0
            && self.out_channels > 0
            && self.kernel > 0
            && self.stride > 0
            && match self.kind {
                ConvKind::Conv => true,
                // PyTorch: output_padding < stride (dilation 1).
                ConvKind::Transposed { output_padding } => output_padding < self.stride,
            };
        if !ok {
            bail!("impossible conv config {self:?}")
        }
        Ok(())
    }
}
