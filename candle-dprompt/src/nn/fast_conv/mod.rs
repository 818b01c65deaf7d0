//! Fast CPU convolutions for the conv-heavy prompt branch (and any other conv of the model),
//! with the plain candle-op references beside them ([`conv2d_reference`],
//! [`conv_transpose2d_reference`]).
//!
//! candle's CPU `conv2d` (im2col tiles + gemm) and `conv_transpose2d` (a direct loop) leave
//! most of the CPU's throughput unused on the prompt branch's convs. Here:
//! - every conv is a few large gemm calls (the `gemm` crate with its AVX-512 kernels) on
//!   cache-sized blocks ("shift-gemm" on the padded / polyphase input, no im2col);
//! - 3x3 / stride 1 / padding 1 convs run as Winograd F(4x4,3x3) or F(2x2,3x3) (policy
//!   [`Winograd`]), the stride-2 transposed convs as F(2,2) on their four output phases, the
//!   3x3 / stride 2 / padding 1 convs as F(2,2) on their four input phases;
//! - the bias (the folded BatchNorm), the activation and, for a ResNet block's end, the
//!   residual ([`PreparedConv::forward_add_relu`]) are applied as the output is written, into
//!   an output that is not zeroed first;
//! - weights are relaid out (and Winograd-transformed) once per [`PreparedConv`], which
//!   [`crate::nn::conv_bn::ConvBn::prepare_for_inference`] builds for inference.
//!
//! This module is the layer-facing API: the functions below, [`PreparedConv`] (`prepared`; its
//! inference-only paths that read their inputs in place in `in_place`), its preparation
//! policy (`policy`) and the cropped concatenation (`cat`). The ops are in `ops::conv`, the
//! kernels in `kernels::conv`.
//!
//! The fast ops are Candle `CustomOp3`s over `(x, weight, bias)` with a backward pass built
//! from the same ops (input gradient = the transposed conv of the output gradient, and the
//! reverse) and an im2col + gemm weight gradient, so training through them gives the same
//! gradients as candle's ops (tested against candle's autodiff and finite differences). They
//! run for f32 tensors on the CPU; every other case (dtype, device, geometry) goes to the
//! reference. Accuracy against candle's ops (max error / (1 + max |ref|)): under 1e-6 for the
//! direct, F(2x2,3x3) and both F(2,2) phase paths; F(4x4,3x3) about 1e-5 (see [`F4_MAX_CIN`]).

#[cfg(test)]
mod tests;

pub use crate::kernels::conv::winograd::Variant as WinogradVariant;
pub use crate::ops::conv::{
    cat_cropped, conv2d, conv2d_act, conv2d_act_with, conv2d_reference, conv_transpose2d,
    conv_transpose2d_act, conv_transpose2d_act_with, conv_transpose2d_reference, PreparedConv,
    Winograd, F4_MAX_CIN,
};

use candle_core::{Result, Tensor};

use crate::ops::conv::is_cpu_f32;

/// `relu(y + r)` (y, r: same shape), as torchvision's BasicBlock ends. When no gradient is
/// tracked through either (inference) and both are contiguous f32 CPU tensors, `y`'s storage
/// is updated in place instead of allocating two new tensors: `y` must then not be shared
/// (a fresh layer output).
pub fn add_relu(y: Tensor, r: &Tensor) -> Result<Tensor> {
    let in_place = !y.track_op()
        && !r.track_op()
        && y.dims() == r.dims()
        && is_cpu_f32(&y)
        && is_cpu_f32(r)
        && y.is_contiguous()
        && r.is_contiguous();
    if in_place {
        crate::ops::conv::add_relu::add_relu_in_place(&y, r)?;
        Ok(y)
    } else {
        crate::ops::conv::add_relu::add_relu(&y, r)
    }
}
