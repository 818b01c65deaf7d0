//! Softmax over the last dim (`nn.Softmax(dim=-1)`, max-subtracted) as a CPU op with a
//! backward pass (candle-nn's `softmax_last_dim` has none; bias tuning trains the relative
//! position bias in front of every softmax). Kernel: `kernels::attention::softmax`.

use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, CustomOp1, Layout, Result, Shape, Tensor, D};

use super::contiguous_slice as slice;
use crate::kernels::attention::softmax as kernels;

/// Softmax over the last dim (max-subtracted), differentiable: `x` (..., N) -> (..., N).
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(SoftmaxOp)
}

struct SoftmaxOp;

impl CustomOp1 for SoftmaxOp {
    fn name(&self) -> &'static str {
        "swin-softmax-last-dim"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let n = l.dims().last().copied().unwrap_or(1);
        if n == 0 {
            bail!("softmax: empty last dim in {:?}", l.dims());
        }
        let out = match s {
            CpuStorage::F32(x) => {
                CpuStorage::F32(kernels::softmax_last_dim(slice(x, l, "softmax")?, n))
            }
            CpuStorage::F64(x) => {
                CpuStorage::F64(kernels::softmax_last_dim(slice(x, l, "softmax")?, n))
            }
            _ => bail!("softmax: unsupported dtype {:?}", s.dtype()),
        };
        Ok((out, l.shape().clone()))
    }

    /// `dx = y * (grad - sum(grad * y, -1))`.
    fn bwd(&self, _x: &Tensor, y: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let dot = (grad * y)?.sum_keepdim(D::Minus1)?;
        Ok(Some(grad.broadcast_sub(&dot)?.mul(y)?))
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

    #[test]
    fn softmax_matches_candle_and_backward() -> Result<()> {
        let x = Var::from_tensor(&(Tensor::randn(0f64, 3.0, (4, 6, 49), &Device::Cpu)?))?;
        let proj = Tensor::randn(0f64, 1.0, x.dims(), &Device::Cpu)?;
        let fast = softmax_last_dim(&x)?;
        let slow = candle_nn::ops::softmax(&x, D::Minus1)?;
        assert!(max_abs_diff(&fast, &slow) < 1e-15);
        let gf = (fast * &proj)?.sum_all()?.backward()?;
        let gs = (slow * &proj)?.sum_all()?.backward()?;
        let err = max_abs_diff(
            gf.get(x.as_tensor()).expect("grad"),
            gs.get(x.as_tensor()).expect("grad"),
        );
        assert!(err < 1e-14, "{err:e}");
        // f32 forward too.
        let x32 = x.as_tensor().to_dtype(DType::F32)?;
        let err = max_abs_diff(
            &softmax_last_dim(&x32)?.to_dtype(DType::F64)?,
            &candle_nn::ops::softmax(x.as_tensor(), D::Minus1)?,
        );
        assert!(err < 1e-6, "{err:e}");
        Ok(())
    }
}
