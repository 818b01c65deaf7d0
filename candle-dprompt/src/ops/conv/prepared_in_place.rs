//! The inference-only paths of [`PreparedConv`] that read their inputs in place (no
//! backward): a conv over a cropped concatenation, and a conv with a ResNet block's residual
//! and ReLU fused. Each checks when it applies and returns `None` otherwise, for the caller
//! to take the tracked path.

use candle_core::{Result, Tensor};

use super::cat::cat_target;
use super::{activate, is_cpu_f32, PreparedConv};
use crate::nn::activation::Activation;
use crate::ops::conv::in_place::{conv_add_relu, conv_cat};
use crate::ops::conv::{fusable, Geom};

impl PreparedConv {
    /// `act(conv(cat_cropped(parts)) + b)` for inference, reading the parts in place: no
    /// concatenated copy is made (see [`super::cat_cropped`] for the crop rule). There is no
    /// backward: `None` (the caller then concatenates) where a part or the weight tracks
    /// gradients, a part is not a contiguous f32 CPU tensor, or the input does not fit. The
    /// weight may be a half-precision resident one.
    pub fn forward_cat(
        &self,
        parts: &[&Tensor],
        act: Option<Activation>,
    ) -> Result<Option<Tensor>> {
        let (bsz, h, w) = cat_target(parts)?;
        let channels: usize = parts.iter().map(|t| t.dim(1)).sum::<Result<usize>>()?;
        let fits = match self.geom {
            Geom::Conv { padding, .. } => h + 2 * padding >= self.k && w + 2 * padding >= self.k,
            Geom::TransposedS2K3 { .. } => true,
        };
        let in_place = channels == self.cin
            && fits
            && !self.weight.track_op()
            && !self.bias.track_op()
            && self.weight.device().is_cpu()
            && is_cpu_f32(&self.bias)
            && parts
                .iter()
                .all(|t| is_cpu_f32(t) && t.is_contiguous() && !t.track_op());
        if !in_place {
            return Ok(None);
        }
        let fused = fusable(act);
        let y = conv_cat(
            &self.op(fused),
            self.k,
            parts,
            (bsz, h, w),
            &self.weight,
            &self.bias,
        )?;
        if fused.is_none() {
            activate(y, act).map(Some)
        } else {
            Ok(Some(y))
        }
    }

    /// `relu(conv(x) + b + residual)` for inference, as a ResNet BasicBlock ends: the
    /// residual is added and the ReLU applied as the conv's output is written, instead of in
    /// a second pass over the map ([`crate::nn::fast_conv::add_relu`]). There is no backward: `None` (the caller
    /// then adds) where `x`, `residual` or the weight tracks gradients, `x` or `residual` is
    /// not a contiguous f32 CPU tensor, `residual` does not have the output's shape, or the
    /// input does not fit.
    pub fn forward_add_relu(&self, x: &Tensor, residual: &Tensor) -> Result<Option<Tensor>> {
        let in_place = self.accepts(x)
            && !x.track_op()
            && !residual.track_op()
            && !self.weight.track_op()
            && !self.bias.track_op()
            && x.is_contiguous()
            && is_cpu_f32(residual)
            && residual.is_contiguous()
            && self.weight.device().is_cpu()
            && is_cpu_f32(&self.bias);
        if !in_place {
            return Ok(None);
        }
        let op = self.op(Some(Activation::Relu));
        conv_add_relu(&op, self.k, x, residual, &self.weight, &self.bias)
    }
}
