//! Inference-only runs of a [`ConvOp`] that read their inputs in place, without a backward
//! (`nn::fast_conv::PreparedConv::forward_cat` and `forward_add_relu` check when they apply):
//! a conv over a cropped channel concatenation of several maps, and a conv with the residual
//! added before its ReLU.

use candle_core::{Result, Tensor};

use super::{cpu_f32_contiguous, CallWeight, ConvOp};
use crate::kernels::conv::planes::{Part, Planes};
use crate::kernels::conv::{new_output, Epilogue};
use crate::nn::activation::Activation;

/// `op` (kernel `k`) on the channel concatenation of `parts` (contiguous f32 CPU tensors
/// (B, C_i, H_i, W_i)), each cropped at the bottom/right to `h x w`, with `weight` (Cout, k,
/// k, Cin) and `bias` (Cout,): (B, Cout, Ho, Wo). No concatenated copy is made.
pub(crate) fn conv_cat(
    op: &ConvOp,
    k: usize,
    parts: &[&Tensor],
    (bsz, h, w): (usize, usize, usize),
    weight: &Tensor,
    bias: &Tensor,
) -> Result<Tensor> {
    let guards: Vec<_> = parts.iter().map(|t| t.storage_and_layout()).collect();
    let slices = guards
        .iter()
        .map(|(g, l)| cpu_f32_contiguous(g, l))
        .collect::<Result<Vec<_>>>()?;
    let (wg, wl) = weight.storage_and_layout();
    let (bg, bl) = bias.storage_and_layout();
    let (wts, bias_v) = (
        CallWeight::from_storage(&wg, wl)?,
        cpu_f32_contiguous(&bg, bl)?,
    );
    let cout = bias.dim(0)?;
    let (ho, wo) = op.output_hw(k, h, w);
    let out_n = cout * ho * wo;
    let epi = Epilogue {
        bias: Some(bias_v),
        act: op.act,
        residual: None,
    };
    // The samples' parts, gathered first so that the output is written in one go.
    let samples = (0..bsz)
        .map(|bi| {
            parts
                .iter()
                .zip(&slices)
                .map(|(t, data)| {
                    let (_, channels, ph, pw) = t.dims4()?;
                    let n = channels * ph * pw;
                    Ok(Part {
                        data: &data[bi * n..(bi + 1) * n],
                        channels,
                        ph,
                        pw,
                    })
                })
                .collect::<Result<Vec<_>>>()
        })
        .collect::<Result<Vec<_>>>()?;
    // SAFETY: `sample` writes every element of each sample's output.
    let out = unsafe {
        new_output(bsz * out_n, |out| {
            for (sample, ys) in samples.into_iter().zip(out.chunks_mut(out_n)) {
                op.sample(&Planes::new(sample, h, w), &wts, cout, k, epi, ys);
            }
        })
    };
    drop(wts);
    drop((guards, wg, bg));
    Tensor::from_vec(out, (bsz, cout, ho, wo), weight.device())
}

/// `relu(conv(x) + bias + residual)` by `op` (kernel `k`, its activation ReLU) on a
/// contiguous f32 CPU `x` (B, Cin, H, W), the residual added and the ReLU applied as the
/// output is written; `None` where `residual` (contiguous f32 CPU) does not have the output's
/// shape.
pub(crate) fn conv_add_relu(
    op: &ConvOp,
    k: usize,
    x: &Tensor,
    residual: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
) -> Result<Option<Tensor>> {
    let (bsz, cin, h, w) = x.dims4()?;
    let cout = bias.dim(0)?;
    let (ho, wo) = op.output_hw(k, h, w);
    if residual.dims() != [bsz, cout, ho, wo] {
        return Ok(None);
    }
    let (xg, xl) = x.storage_and_layout();
    let (rg, rl) = residual.storage_and_layout();
    let (wg, wl) = weight.storage_and_layout();
    let (bg, bl) = bias.storage_and_layout();
    let xs = cpu_f32_contiguous(&xg, xl)?;
    let res = cpu_f32_contiguous(&rg, rl)?;
    let (wts, bias_v) = (
        CallWeight::from_storage(&wg, wl)?,
        cpu_f32_contiguous(&bg, bl)?,
    );
    let (in_n, out_n) = (cin * h * w, cout * ho * wo);
    // SAFETY: `sample` writes every element of each sample's output.
    let out = unsafe {
        new_output(bsz * out_n, |out| {
            let samples = xs.chunks(in_n).zip(res.chunks(out_n));
            for ((xs, rs), ys) in samples.zip(out.chunks_mut(out_n)) {
                let epi = Epilogue {
                    bias: Some(bias_v),
                    act: Some(Activation::Relu),
                    residual: Some(rs),
                };
                let x = Planes::contiguous(xs, (cin, h, w));
                op.sample(&x, &wts, cout, k, epi, ys);
            }
        })
    };
    drop(wts);
    drop((xg, rg, wg, bg));
    Tensor::from_vec(out, (bsz, cout, ho, wo), weight.device()).map(Some)
}
