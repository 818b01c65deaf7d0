//! The fast convolutions' dispatch: the fast kernels (a [`PreparedConv`] laid out for the
//! call) where they apply, candle's ops (the references) otherwise. The one place that
//! choice is made for weights without a prepared form.

use candle_core::{DType, Result, Tensor};

use super::policy::Winograd;
use super::prepared::PreparedConv;
use super::{conv2d_reference, conv_transpose2d_reference};
use crate::nn::activation::Activation;

pub(crate) fn activate(y: Tensor, act: Option<Activation>) -> Result<Tensor> {
    use candle_core::Module;
    match act {
        Some(a) => a.forward(&y),
        None => Ok(y),
    }
}

/// `nn.Conv2d`, fast path: x (B, Cin, H, W), w (Cout, Cin, k, k), b (Cout,) ->
/// (B, Cout, (H + 2p - k) / s + 1, (W + 2p - k) / s + 1).
pub fn conv2d(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    stride: usize,
    padding: usize,
) -> Result<Tensor> {
    conv2d_act(x, w, b, stride, padding, None)
}

/// [`conv2d`] followed by `act`, fused into the same pass where possible.
pub fn conv2d_act(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    stride: usize,
    padding: usize,
    act: Option<Activation>,
) -> Result<Tensor> {
    conv2d_act_with(x, w, b, stride, padding, act, Winograd::default())
}

/// [`conv2d_act`] with the given Winograd policy: the fast kernels (their weight layout built
/// for this call) where they apply, else [`conv2d_reference`]. The one place that choice is
/// made for weights without a [`PreparedConv`].
pub fn conv2d_act_with(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    stride: usize,
    padding: usize,
    act: Option<Activation>,
    winograd: Winograd,
) -> Result<Tensor> {
    match PreparedConv::conv2d_with(w, b, stride, padding, winograd)? {
        Some(p) if p.accepts(x) => p.forward(x, act),
        _ => activate(conv2d_reference(x, w, b, stride, padding)?, act),
    }
}

/// `nn.ConvTranspose2d`, fast path: x (B, Cin, H, W), w (Cin, Cout, k, k), b (Cout,) ->
/// (B, Cout, (H - 1) s - 2p + k + op, (W - 1) s - 2p + k + op).
pub fn conv_transpose2d(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    stride: usize,
    padding: usize,
    output_padding: usize,
) -> Result<Tensor> {
    conv_transpose2d_act(x, w, b, stride, padding, output_padding, None)
}

/// [`conv_transpose2d`] followed by `act`, fused into the same pass where possible.
pub fn conv_transpose2d_act(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    stride: usize,
    padding: usize,
    output_padding: usize,
    act: Option<Activation>,
) -> Result<Tensor> {
    conv_transpose2d_act_with(
        x,
        w,
        b,
        stride,
        padding,
        output_padding,
        act,
        Winograd::default(),
    )
}

/// [`conv_transpose2d_act`] with the given Winograd policy (see [`conv2d_act_with`]).
#[allow(clippy::too_many_arguments)]
pub fn conv_transpose2d_act_with(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    stride: usize,
    padding: usize,
    output_padding: usize,
    act: Option<Activation>,
    winograd: Winograd,
) -> Result<Tensor> {
    let prepared =
        PreparedConv::conv_transpose2d_with(w, b, stride, padding, output_padding, winograd)?;
    match prepared {
        Some(p) if p.accepts(x) => p.forward(x, act),
        _ => activate(
            conv_transpose2d_reference(x, w, b, stride, padding, output_padding)?,
            act,
        ),
    }
}

pub(crate) fn is_cpu_f32(t: &Tensor) -> bool {
    t.device().is_cpu() && t.dtype() == DType::F32
}
