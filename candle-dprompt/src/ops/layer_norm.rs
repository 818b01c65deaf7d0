//! LayerNorm over the last dim (`nn.LayerNorm`) as a CPU op with a backward pass, and the
//! tensor-op reference beside it. The kernel (`kernels::norms::layer_norm`) accumulates the
//! statistics in f64, two passes (mean, then centred variance), as PyTorch.
//!
//! Why not candle-nn's: `candle_nn::ops::layer_norm` has no backward (bias tuning trains the
//! biases in front of every LayerNorm), computes `E[x^2] - E[x]^2` in f32 even for f64
//! inputs, and the composed `layer_norm_slow` makes ~10 passes over the data. The backward is
//! composed from tensor ops (not fused).

use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Tensor, D};

use super::contiguous_slice as slice;
use crate::kernels::norms::layer_norm as kernel;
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
    /// frozen weight) gets no gradient.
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
        if !x.track_op() && !weight.track_op() {
            return Ok((None, None, dbias));
        }
        let x2 = x.reshape(((), c))?;
        let mean = x2.mean_keepdim(1)?;
        let xc = x2.broadcast_sub(&mean)?;
        let rstd = (xc.sqr()?.mean_keepdim(1)? + self.eps)?.sqrt()?.recip()?;
        let xhat = xc.broadcast_mul(&rstd)?;
        let dweight = match weight.track_op() {
            true => Some(sum_leading(&(&g2 * &xhat)?)?),
            false => None,
        };
        let dx = match x.track_op() {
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
        Ok((dx, dweight, dbias))
    }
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
}
