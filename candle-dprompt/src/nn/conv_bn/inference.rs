//! A [`super::ConvBn`]'s inference form, built once by [`super::ConvBn::prepare_for_inference`]:
//! the BatchNorm folded into the conv, and the fast kernels' weight layout where they apply.

use candle_core::{Result, Tensor};

use crate::nn::activation::Activation;
use crate::nn::fast_conv::{self, PreparedConv};

use super::config::{ConvBnConfig, ConvKind};

/// The eval-mode conv of a prepared layer. It is a snapshot: the values of the layer's
/// parameters when it was built (detached from any autodiff graph).
#[derive(Debug, Clone)]
pub(super) enum InferenceConv {
    /// The fast kernels, with the folded weight and bias in their layout.
    Fast(PreparedConv),
    /// candle's convs with the folded weight and bias (other dtypes or devices, the
    /// `ConvImpl::Candle` choice, geometries the fast kernels lack).
    Folded {
        weight: Tensor,
        bias: Option<Tensor>,
    },
}

impl InferenceConv {
    /// `fast`: the fast kernels' prepared form of `(weight, bias)` where they apply.
    pub(super) fn new(weight: Tensor, bias: Option<Tensor>, fast: Option<PreparedConv>) -> Self {
        match fast {
            Some(p) => Self::Fast(p),
            None => Self::Folded { weight, bias },
        }
    }

    pub(super) fn fast(&self) -> Option<&PreparedConv> {
        match self {
            Self::Fast(p) => Some(p),
            Self::Folded { .. } => None,
        }
    }

    /// `act(conv(x))`.
    pub(super) fn forward(
        &self,
        cfg: &ConvBnConfig,
        x: &Tensor,
        act: Option<Activation>,
    ) -> Result<Tensor> {
        match self {
            Self::Fast(p) => p.forward(x, act),
            Self::Folded { weight, bias } => reference_conv(cfg, x, (weight, bias.as_ref()), act),
        }
    }
}

/// `act(conv(x))` with candle's convs (the references) for `cfg`'s geometry.
pub(super) fn reference_conv(
    cfg: &ConvBnConfig,
    x: &Tensor,
    (w, b): (&Tensor, Option<&Tensor>),
    act: Option<Activation>,
) -> Result<Tensor> {
    let (s, p) = (cfg.stride, cfg.padding);
    let y = match cfg.kind {
        ConvKind::Conv => fast_conv::conv2d_reference(x, w, b, s, p)?,
        ConvKind::Transposed { output_padding } => {
            fast_conv::conv_transpose2d_reference(x, w, b, s, p, output_padding)?
        }
    };
    match act {
        Some(a) => candle_core::Module::forward(&a, &y),
        None => Ok(y),
    }
}
