//! Elementwise ops of the Swin blocks with backward passes: the residual add and exact GELU
//! (`nn.GELU()`). Kernels: `kernels::elementwise`.
//!
//! candle's `gelu_erf` calls libm's scalar `erff` and its backward uses `1/sqrt(2 pi)` rounded
//! to six digits; this one vectorises the f32 erf (`kernels::float::erf_f32`) and
//! differentiates with the exact constants ([`gelu_backward_reference`]'s formula, run as one
//! parallel pass with the same roundings and, in f32, the forward's vectorised erf and exp:
//! `kernels::elementwise::gelu_backward`).

use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Storage, Tensor};

use super::{c_order, contiguous_slice as slice};
use crate::kernels::elementwise as kernels;

/// `a + b` for two contiguous tensors of one shape, on rayon (the pool gemm uses) instead of
/// candle's separate elementwise pool; differentiable.
pub fn add(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    if a.dims() != b.dims() {
        bail!("add: shapes {:?} and {:?} differ", a.dims(), b.dims());
    }
    a.contiguous()?.apply_op2(&b.contiguous()?, AddOp)
}

struct AddOp;

impl CustomOp2 for AddOp {
    fn name(&self) -> &'static str {
        "swin-add"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let out = match (s1, s2) {
            (CpuStorage::F32(a), CpuStorage::F32(b)) => {
                CpuStorage::F32(kernels::add(slice(a, l1, "add")?, slice(b, l2, "add")?))
            }
            (CpuStorage::F64(a), CpuStorage::F64(b)) => {
                CpuStorage::F64(kernels::add(slice(a, l1, "add")?, slice(b, l2, "add")?))
            }
            _ => bail!(
                "add: unsupported dtypes ({:?}, {:?})",
                s1.dtype(),
                s2.dtype()
            ),
        };
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        _a: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        Ok((Some(grad.clone()), Some(grad.clone())))
    }
}

/// Exact (erf) GELU, PyTorch's `nn.GELU()`: `x * (1 + erf(x / sqrt 2)) / 2`, differentiable.
pub fn gelu_erf(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(GeluOp)
}

struct GeluOp;

impl CustomOp1 for GeluOp {
    fn name(&self) -> &'static str {
        "swin-gelu-erf"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let out = match s {
            CpuStorage::F32(x) => CpuStorage::F32(kernels::gelu(slice(x, l, "gelu")?)),
            CpuStorage::F64(x) => CpuStorage::F64(kernels::gelu(slice(x, l, "gelu")?)),
            _ => bail!("gelu: unsupported dtype {:?}", s.dtype()),
        };
        Ok((out, l.shape().clone()))
    }

    /// `d/dx = Phi(x) + x * phi(x)`: [`gelu_backward_reference`]'s formula, on the CPU in one
    /// pass (`kernels::elementwise::gelu_backward`: its values in f64, within a few 1e-7 in f32).
    fn bwd(&self, x: &Tensor, _y: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        if x.dims() != grad.dims() {
            bail!("gelu: gradient {:?} for input {:?}", grad.dims(), x.dims());
        }
        let (xs, xl) = x.storage_and_layout();
        let (gs, gl) = grad.storage_and_layout();
        let out = match (&*xs, &*gs) {
            (Storage::Cpu(CpuStorage::F32(xv)), Storage::Cpu(CpuStorage::F32(gv))) => {
                let v = kernels::gelu_backward(&c_order(xv, xl), &c_order(gv, gl));
                Tensor::from_vec(v, x.shape(), x.device())?
            }
            (Storage::Cpu(CpuStorage::F64(xv)), Storage::Cpu(CpuStorage::F64(gv))) => {
                let v = kernels::gelu_backward(&c_order(xv, xl), &c_order(gv, gl));
                Tensor::from_vec(v, x.shape(), x.device())?
            }
            _ => {
                drop((xs, gs));
                gelu_backward_reference(x, grad)?
            }
        };
        Ok(Some(out))
    }
}

/// The input gradient of exact GELU with candle's ops: `grad * (Phi(x) + x * phi(x))` with
/// `Phi(x) = (1 + erf(x / sqrt 2)) / 2` and `phi(x) = exp(-x^2 / 2) / sqrt(2 pi)`.
pub fn gelu_backward_reference(x: &Tensor, grad: &Tensor) -> Result<Tensor> {
    let cdf = ((x * std::f64::consts::FRAC_1_SQRT_2)?.erf()? + 1.0)? * 0.5;
    let inv_sqrt_2pi = 0.5 * std::f64::consts::FRAC_2_SQRT_PI * std::f64::consts::FRAC_1_SQRT_2;
    let pdf = ((x.sqr()? * -0.5)?.exp()? * inv_sqrt_2pi)?;
    let d = (cdf? + (x * pdf)?)?;
    grad.mul(&d)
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
    fn gelu_matches_formula_and_finite_differences() -> Result<()> {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::randn(0f64, 2.0, 1000, &dev)?)?;
        let y = gelu_erf(&x)?;
        let err = max_abs_diff(&y, &x.as_tensor().gelu_erf()?);
        assert!(err < 1e-15, "{err:e}");
        let grad = y.sum_all()?.backward()?;
        let g = grad.get(x.as_tensor()).expect("grad");
        let h = 1e-6;
        let fd =
            ((gelu_erf(&(x.as_tensor() + h)?)? - gelu_erf(&(x.as_tensor() - h)?)?)? / (2.0 * h))?;
        let err = max_abs_diff(g, &fd);
        assert!(err < 1e-8, "{err:e}");
        let x32 = x.as_tensor().to_dtype(DType::F32)?;
        // f32 uses Abramowitz & Stegun's erf (|error| < 1.5e-7, as PyTorch's vectorised erf).
        let err = max_abs_diff(&gelu_erf(&x32)?.to_dtype(DType::F64)?, &y);
        assert!(err < 2e-6, "{err:e}");
        Ok(())
    }

    /// The one-pass backward gives the op-by-op formula's values: in f64 bit for bit (the same
    /// erf and exp), in f32 within the vectorised erf's and exp's error (a few 1e-7 of the
    /// gradient's scale), for a contiguous and a transposed upstream gradient (NaN,
    /// infinities, zeros of both signs, huge and tiny values included).
    #[test]
    fn gelu_backward_is_the_candle_formula() -> Result<()> {
        let dev = Device::Cpu;
        let special = [
            0.0f64,
            -0.0,
            1e-30,
            -1e-30,
            5.0,
            -5.0,
            9.5,
            -9.5,
            40.0,
            -40.0,
            1e30,
            -1e30,
            f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
        ];
        let mut values = Tensor::randn(0f64, 3.0, 6 * 40 - special.len(), &dev)?.to_vec1()?;
        values.extend(special);
        let x = Tensor::from_vec(values, (6, 40), &dev)?;
        let g = Tensor::randn(0f64, 1.0, (40, 6), &dev)?.t()?;
        for dtype in [DType::F32, DType::F64] {
            let (x, g) = (x.to_dtype(dtype)?, g.to_dtype(dtype)?);
            for g in [g.contiguous()?, g.clone()] {
                let xv = Var::from_tensor(&x)?;
                let y = gelu_erf(xv.as_tensor())?;
                let grads = (y * &g)?.sum_all()?.backward()?;
                let fast = grads.get(xv.as_tensor()).expect("grad").flatten_all()?;
                let want = gelu_backward_reference(&x, &g)?.flatten_all()?;
                let (fast, want) = (
                    fast.to_dtype(DType::F64)?.to_vec1::<f64>()?,
                    want.to_dtype(DType::F64)?.to_vec1::<f64>()?,
                );
                let gs = g.flatten_all()?.to_dtype(DType::F64)?.to_vec1::<f64>()?;
                // f64: equal as values (candle's gradient sum `0 + g` makes a -0 a +0); f32:
                // |erf| and |x phi(x)| errors of about 2e-7 and 1e-7, times |g|. NaN where the
                // formula gives NaN.
                let tol = match dtype {
                    DType::F64 => 0.0,
                    _ => 4e-7,
                };
                for ((a, b), g) in fast.iter().zip(&want).zip(&gs) {
                    let ok = (a - b).abs() <= tol * g.abs() || (a.is_nan() && b.is_nan());
                    assert!(ok, "{dtype:?}: {a} vs {b} (upstream {g})");
                }
            }
        }
        Ok(())
    }
}
