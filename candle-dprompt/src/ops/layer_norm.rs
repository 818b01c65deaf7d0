//! LayerNorm over the last dim (`nn.LayerNorm`) as a CPU op with a backward pass, and the
//! tensor-op reference beside it. The kernel (`kernels::norms::layer_norm`) accumulates the
//! statistics in f64, two passes (mean, then centred variance), as PyTorch.
//!
//! Why not candle-nn's: `candle_nn::ops::layer_norm` has no backward (bias tuning trains the
//! biases in front of every LayerNorm), computes `E[x^2] - E[x]^2` in f32 even for f64
//! inputs, and the composed `layer_norm_slow` makes ~10 passes over the data. The backward
//! ([`layer_norm_backward_reference`]'s candle-op formula, which recomputes the statistics in
//! the input's dtype) runs as one parallel pass over the rows that repeats each of those ops'
//! roundings (`kernels::norms::layer_norm::layer_norm_backward`): the same values, bit for bit,
//! without its sixteen single-threaded passes and their temporaries.

use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Storage, Tensor, D};

use super::{c_order, contiguous_slice as slice};
use crate::kernels::norms::layer_norm as kernel;
use crate::kernels::norms::layer_norm::{layer_norm_backward, LayerNormGrads};
use crate::ops::sums::sum_leading;

/// LayerNorm over the last dim: `x` (..., C), `weight` (C), `bias` (C) -> (..., C).
/// `y = (x - mean) / sqrt(var + eps) * weight + bias` with the biased variance, as PyTorch.
/// Differentiable in all three inputs.
pub fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<Tensor> {
    let c = x.dim(D::Minus1)?;
    if weight.dims() != [c] || bias.dims() != [c] {
        bail!(
            "layer_norm: input {:?} needs weight and bias of shape [{c}], got {:?} and {:?}",
            x.dims(),
            weight.dims(),
            bias.dims()
        );
    }
    x.contiguous()?.apply_op3(
        &weight.contiguous()?,
        &bias.contiguous()?,
        LayerNormOp { eps },
    )
}

/// The same LayerNorm composed from tensor ops (two-pass), for tests; autodiff gives its
/// gradients.
pub fn layer_norm_reference(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    eps: f64,
) -> Result<Tensor> {
    let mean = x.mean_keepdim(D::Minus1)?;
    let xc = x.broadcast_sub(&mean)?;
    let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
    xc.broadcast_div(&(var + eps)?.sqrt()?)?
        .broadcast_mul(weight)?
        .broadcast_add(bias)
}

struct LayerNormOp {
    eps: f64,
}

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "swin-layer-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let out = match (s1, s2, s3) {
            (CpuStorage::F32(x), CpuStorage::F32(w), CpuStorage::F32(b)) => {
                CpuStorage::F32(kernel(
                    slice(x, l1, "layer_norm")?,
                    slice(w, l2, "layer_norm")?,
                    slice(b, l3, "layer_norm")?,
                    self.eps,
                ))
            }
            (CpuStorage::F64(x), CpuStorage::F64(w), CpuStorage::F64(b)) => {
                CpuStorage::F64(kernel(
                    slice(x, l1, "layer_norm")?,
                    slice(w, l2, "layer_norm")?,
                    slice(b, l3, "layer_norm")?,
                    self.eps,
                ))
            }
            _ => bail!(
                "layer_norm: unsupported dtypes ({:?}, {:?}, {:?}); expected all f32 or all f64",
                s1.dtype(),
                s2.dtype(),
                s3.dtype()
            ),
        };
        Ok((out, l1.shape().clone()))
    }

    /// With `xhat = (x - mean) * rstd` and `gw = grad * weight`:
    /// `dx = rstd * (gw - mean(gw) - xhat * mean(gw * xhat))`, `dweight = sum(grad * xhat)`,
    /// `dbias = sum(grad)`, the sums over every leading dim; an input that tracks no op (a
    /// frozen weight) gets no gradient. On the CPU in one pass over the rows
    /// (`kernels::norms::layer_norm::layer_norm_backward`), [`layer_norm_backward_reference`]'s
    /// values bit for bit.
    fn bwd(
        &self,
        x: &Tensor,
        weight: &Tensor,
        bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let c = weight.dim(0)?;
        let g2 = grad.reshape(((), c))?;
        let dbias = match bias.track_op() {
            true => Some(sum_leading(&g2)?),
            false => None,
        };
        let wanted = (x.track_op(), weight.track_op());
        if wanted == (false, false) {
            return Ok((None, None, dbias));
        }
        let Some(grads) = by_kernel(x, weight, grad, self.eps, wanted)? else {
            let (dx, dweight) = layer_norm_backward_reference(x, weight, grad, self.eps, wanted)?;
            return Ok((dx, dweight, dbias));
        };
        let (dx, grad_xhat) = grads;
        let dweight = match grad_xhat {
            Some(p) => Some(sum_leading(&p.reshape(((), c))?)?),
            None => None,
        };
        Ok((dx, dweight, dbias))
    }
}

/// The input gradient and the rows `grad * xhat` from the kernel, for f32 / f64 CPU tensors
/// (`None` for any other).
type KernelGrads = (Option<Tensor>, Option<Tensor>);

fn by_kernel(
    x: &Tensor,
    weight: &Tensor,
    grad: &Tensor,
    eps: f64,
    wanted: (bool, bool),
) -> Result<Option<KernelGrads>> {
    if x.dims() != grad.dims() {
        bail!(
            "layer_norm: gradient {:?} for input {:?}",
            grad.dims(),
            x.dims()
        );
    }
    let x_t = x;
    let (xs, xl) = x.storage_and_layout();
    let (ws, wl) = weight.storage_and_layout();
    let (gs, gl) = grad.storage_and_layout();
    fn tensors<T: candle_core::WithDType>(g: LayerNormGrads<T>, x: &Tensor) -> Result<KernelGrads> {
        let make = |v: Option<Vec<T>>| {
            v.map(|v| Tensor::from_vec(v, x.shape(), x.device()))
                .transpose()
        };
        Ok((make(g.dx)?, make(g.grad_xhat)?))
    }
    match (&*xs, &*ws, &*gs) {
        (
            Storage::Cpu(CpuStorage::F32(xv)),
            Storage::Cpu(CpuStorage::F32(wv)),
            Storage::Cpu(CpuStorage::F32(gv)),
        ) => {
            let (x, w, g) = (c_order(xv, xl), c_order(wv, wl), c_order(gv, gl));
            tensors(layer_norm_backward(&x, &w, &g, eps, wanted), x_t).map(Some)
        }
        (
            Storage::Cpu(CpuStorage::F64(xv)),
            Storage::Cpu(CpuStorage::F64(wv)),
            Storage::Cpu(CpuStorage::F64(gv)),
        ) => {
            let (x, w, g) = (c_order(xv, xl), c_order(wv, wl), c_order(gv, gl));
            tensors(layer_norm_backward(&x, &w, &g, eps, wanted), x_t).map(Some)
        }
        _ => Ok(None),
    }
}

/// The gradients of `x` and `weight` (where `wanted`) of LayerNorm with candle's ops, the
/// statistics recomputed in the input's dtype.
pub fn layer_norm_backward_reference(
    x: &Tensor,
    weight: &Tensor,
    grad: &Tensor,
    eps: f64,
    (want_dx, want_dweight): (bool, bool),
) -> Result<(Option<Tensor>, Option<Tensor>)> {
    let c = weight.dim(0)?;
    let g2 = grad.reshape(((), c))?;
    let x2 = x.reshape(((), c))?;
    let mean = x2.mean_keepdim(1)?;
    let xc = x2.broadcast_sub(&mean)?;
    let rstd = (xc.sqr()?.mean_keepdim(1)? + eps)?.sqrt()?.recip()?;
    let xhat = xc.broadcast_mul(&rstd)?;
    let dweight = match want_dweight {
        true => Some(sum_leading(&(&g2 * &xhat)?)?),
        false => None,
    };
    let dx = match want_dx {
        true => {
            let gw = g2.broadcast_mul(weight)?;
            let a = gw.mean_keepdim(1)?;
            let bb = (&gw * &xhat)?.mean_keepdim(1)?;
            let dx = gw
                .broadcast_sub(&a)?
                .sub(&xhat.broadcast_mul(&bb)?)?
                .broadcast_mul(&rstd)?;
            Some(dx.reshape(x.shape())?)
        }
        false => None,
    };
    Ok((dx, dweight))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};

    fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
        (a - b)
            .and_then(|d| d.abs())
            .and_then(|d| d.flatten_all())
            .and_then(|d| d.max(0))
            .and_then(|d| d.to_dtype(DType::F64))
            .and_then(|d| d.to_scalar::<f64>())
            .expect("max abs diff")
    }

    fn inputs(dtype: DType) -> Result<(Tensor, Tensor, Tensor)> {
        let dev = Device::Cpu;
        // Rows with a large common offset: the E[x^2] - E[x]^2 formula loses digits there.
        let x = (Tensor::randn(0f64, 1.0, (3, 5, 37), &dev)? + 50.0)?.to_dtype(dtype)?;
        let w = Tensor::randn(1f64, 0.2, 37, &dev)?.to_dtype(dtype)?;
        let b = Tensor::randn(0f64, 0.2, 37, &dev)?.to_dtype(dtype)?;
        Ok((x, w, b))
    }

    #[test]
    fn layer_norm_matches_reference_f32_f64() -> Result<()> {
        for (dtype, tol) in [(DType::F32, 2e-5), (DType::F64, 1e-12)] {
            let (x, w, b) = inputs(dtype)?;
            let fast = layer_norm(&x, &w, &b, 1e-5)?;
            // The reference in f64 from the same inputs is the ground truth for both.
            let want = layer_norm_reference(
                &x.to_dtype(DType::F64)?,
                &w.to_dtype(DType::F64)?,
                &b.to_dtype(DType::F64)?,
                1e-5,
            )?;
            let err = max_abs_diff(&fast.to_dtype(DType::F64)?, &want);
            assert!(err < tol, "{dtype:?}: max abs err {err:e}");
        }
        Ok(())
    }

    #[test]
    fn layer_norm_backward_matches_reference_autodiff() -> Result<()> {
        let (x, w, b) = inputs(DType::F64)?;
        let (x, w, b) = (
            Var::from_tensor(&x)?,
            Var::from_tensor(&w)?,
            Var::from_tensor(&b)?,
        );
        let proj = Tensor::randn(0f64, 1.0, x.dims(), &Device::Cpu)?;
        let loss = |y: Tensor| (y * &proj).and_then(|t| t.sum_all());
        let g_fast = loss(layer_norm(&x, &w, &b, 1e-5)?)?.backward()?;
        let g_ref = loss(layer_norm_reference(&x, &w, &b, 1e-5)?)?.backward()?;
        for (name, v) in [("x", &x), ("weight", &w), ("bias", &b)] {
            let (a, e) = (
                g_fast.get(v.as_tensor()).expect("fast grad"),
                g_ref.get(v.as_tensor()).expect("ref grad"),
            );
            let err = max_abs_diff(a, e);
            assert!(err < 1e-10, "d/d{name}: max abs err {err:e}");
        }
        Ok(())
    }

    /// The one-pass backward gives the candle-op formula's gradients bit for bit, in f32 and
    /// f64, for each set of inputs that want one and a transposed upstream gradient.
    #[test]
    fn layer_norm_backward_is_the_candle_formula_bit_for_bit() -> Result<()> {
        fn bits(t: &Option<Tensor>) -> Result<Vec<u64>> {
            let t = t.as_ref().expect("a gradient");
            let v = t.flatten_all()?.to_dtype(DType::F64)?.to_vec1::<f64>()?;
            Ok(v.iter().map(|v| v.to_bits()).collect())
        }
        for dtype in [DType::F32, DType::F64] {
            let (x, w, b) = inputs(dtype)?;
            let up = Tensor::randn(0f64, 1.0, (37, 5, 3), &Device::Cpu)?
                .to_dtype(dtype)?
                .permute((2, 1, 0))?;
            for (track_x, track_w) in [(true, true), (true, false), (false, true)] {
                let track = |t: &Tensor, yes: bool| -> Result<Tensor> {
                    match yes {
                        true => Ok(Var::from_tensor(t)?.as_tensor().clone()),
                        false => Ok(t.clone()),
                    }
                };
                let (xt, wt, bt) = (track(&x, track_x)?, track(&w, track_w)?, track(&b, true)?);
                let grads = (layer_norm(&xt, &wt, &bt, 1e-5)? * &up)?
                    .sum_all()?
                    .backward()?;
                let (dx, dw) =
                    layer_norm_backward_reference(&x, &w, &up, 1e-5, (track_x, track_w))?;
                if track_x {
                    assert_eq!(bits(&grads.get(&xt).cloned())?, bits(&dx)?, "{dtype:?} dx");
                } else {
                    assert!(grads.get(&xt).is_none());
                }
                if track_w {
                    assert_eq!(bits(&grads.get(&wt).cloned())?, bits(&dw)?, "{dtype:?} dw");
                } else {
                    assert!(grads.get(&wt).is_none());
                }
            }
        }
        Ok(())
    }
}
