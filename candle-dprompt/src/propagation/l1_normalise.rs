//! `x / sum_c |x_c|` over the channels of a (B, C, H, W) tensor (the propagation guide's
//! normalisation, depth_prompt_main.py:184-185) as one op with its backward.
//!
//! The tensor-op composition [`l1_normalise_reference`] reduces over a non-last dim, which
//! candle does element by element and which dominates its time on the official guide
//! (81 channels); this op does two passes over contiguous rows.
//!
//! Backward, with `s = sum_d |x_d|`, `y = x / s` and `g` the gradient at `y`:
//! `dL/dx_c = (g_c - sign(x_c) * sum_d g_d y_d) / s`, with `sign(0) = 0` as PyTorch's `abs`
//! (candle's takes +1 there).
//!
//! The passes are in `kernels::norms::l1`.

use crate::kernels::float::Float;
use crate::kernels::norms::l1::{self as kernel, Dims};
use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, CustomOp1, Layout, Result, Shape, Storage, Tensor};

/// `x / sum_c |x_c|` over dim 1 of `x` (B, C, H, W); gradients flow to `x`. A pixel whose
/// channels are all zero gives NaN, as the division does in the reference. CPU f32/f64 run
/// the fused op, anything else [`l1_normalise_reference`].
pub fn l1_normalise(x: &Tensor) -> Result<Tensor> {
    let (_, c, _, _) = x.dims4()?;
    let fused = x.device().is_cpu()
        && matches!(x.dtype(), candle_core::DType::F32 | candle_core::DType::F64);
    if !fused || c == 0 {
        return l1_normalise_reference(x);
    }
    x.contiguous()?.apply_op1(L1Normalise)
}

/// [`l1_normalise`] from candle's tensor ops (its autodiff gives the gradient).
pub fn l1_normalise_reference(x: &Tensor) -> Result<Tensor> {
    x.broadcast_div(&x.abs()?.sum_keepdim(1)?)
}

struct L1Normalise;

/// The contiguous slice of a tensor's CPU storage.
fn slice_of<'a, T: Float>(storage: &'a CpuStorage, layout: &Layout) -> Result<&'a [T]> {
    let Some((start, end)) = layout.contiguous_offsets() else {
        bail!("l1_normalise: expected a contiguous input");
    };
    Ok(&storage.as_slice::<T>()?[start..end])
}

fn dims(layout: &Layout) -> Result<Dims> {
    let (b, c, h, w) = layout.shape().dims4()?;
    Ok((b, c, h * w))
}

impl CustomOp1 for L1Normalise {
    fn name(&self) -> &'static str {
        "l1-normalise-channels"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let d = dims(layout)?;
        let out = match storage {
            CpuStorage::F32(_) => {
                CpuStorage::F32(kernel::forward(d, slice_of::<f32>(storage, layout)?))
            }
            CpuStorage::F64(_) => {
                CpuStorage::F64(kernel::forward(d, slice_of::<f64>(storage, layout)?))
            }
            s => bail!("l1_normalise: unsupported dtype {:?}", s.dtype()),
        };
        Ok((out, layout.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, y: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let tensors = [x, y, grad].map(|t| t.contiguous());
        let [x_t, y_t, g_t] = tensors;
        let tensors = [x_t?, y_t?, g_t?];
        let guards = tensors.each_ref().map(|t| t.storage_and_layout());
        let mut cpu = Vec::with_capacity(3);
        for (storage, layout) in &guards {
            let Storage::Cpu(s) = &**storage else {
                bail!("l1_normalise: the fused op runs on the CPU only");
            };
            cpu.push((s, *layout));
        }
        let d = dims(guards[0].1)?;
        let (shape, dev) = (x.shape().clone(), x.device());
        let grad_x = match cpu[0].0 {
            CpuStorage::F32(_) => {
                let [x, y, g] = [0, 1, 2].map(|i| slice_of::<f32>(cpu[i].0, cpu[i].1));
                Tensor::from_vec(kernel::backward(d, x?, y?, g?), shape, dev)?
            }
            CpuStorage::F64(_) => {
                let [x, y, g] = [0, 1, 2].map(|i| slice_of::<f64>(cpu[i].0, cpu[i].1));
                Tensor::from_vec(kernel::backward(d, x?, y?, g?), shape, dev)?
            }
            s => bail!("l1_normalise: unsupported dtype {:?}", s.dtype()),
        };
        Ok(Some(grad_x))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};

    use crate::ops::max_diff as max_abs;

    fn random((b, c, h, w): (usize, usize, usize, usize), seed: u64) -> Tensor {
        crate::ops::test_tensor(&[b, c, h, w], seed, -1.0, 1.0)
    }

    /// Forward and gradient equal the tensor-op composition's (f64 and f32), at sizes of
    /// one, several and partial pixel chunks, non-contiguous inputs included.
    #[test]
    fn matches_the_composition_and_its_gradient() {
        for (i, shape) in [(1, 81, 7, 9), (2, 9, 50, 90), (1, 4, 1, 1), (3, 2, 3, 5)]
            .into_iter()
            .enumerate()
        {
            let x = random(shape, i as u64 + 1);
            let weights = random(shape, i as u64 + 100);
            for dtype in [DType::F64, DType::F32] {
                let x = Var::from_tensor(&x.to_dtype(dtype).expect("dtype")).expect("var");
                let w = weights.to_dtype(dtype).expect("dtype");
                let run = |f: fn(&Tensor) -> Result<Tensor>| {
                    let y = f(x.as_tensor()).expect("forward");
                    let grads = y
                        .mul(&w)
                        .and_then(|l| l.sum_all())
                        .and_then(|l| l.backward());
                    let g = grads
                        .expect("backward")
                        .get(x.as_tensor())
                        .expect("grad")
                        .clone();
                    (y, g)
                };
                let (y, g) = run(l1_normalise);
                let (y_ref, g_ref) = run(l1_normalise_reference);
                let tol = if dtype == DType::F64 { 1e-12 } else { 1e-5 };
                assert!(max_abs(&y, &y_ref) < tol, "{shape:?} {dtype:?} forward");
                assert!(
                    max_abs(&g, &g_ref) < tol * 10.0,
                    "{shape:?} {dtype:?} gradient"
                );
            }
        }
        // A transposed (non-contiguous) view.
        let x = random((1, 5, 6, 4), 9).transpose(2, 3).expect("view");
        let diff = max_abs(
            &l1_normalise(&x).expect("op"),
            &l1_normalise_reference(&x).expect("ref"),
        );
        assert!(diff < 1e-12, "non-contiguous: {diff}");
    }

    /// The gradient against central finite differences (f64).
    #[test]
    fn gradient_matches_finite_differences() {
        let shape = (1, 5, 3, 4);
        let base = random(shape, 3);
        let w = random(shape, 4);
        let loss = |x: &Tensor| -> f64 {
            l1_normalise(x)
                .and_then(|y| y.mul(&w))
                .and_then(|l| l.sum_all())
                .and_then(|l| l.to_scalar::<f64>())
                .expect("loss")
        };
        let var = Var::from_tensor(&base).expect("var");
        let grad = l1_normalise(var.as_tensor())
            .and_then(|y| y.mul(&w))
            .and_then(|l| l.sum_all())
            .and_then(|l| l.backward())
            .expect("backward")
            .get(var.as_tensor())
            .expect("grad")
            .flatten_all()
            .and_then(|g| g.to_vec1::<f64>())
            .expect("grad values");
        let flat = base
            .flatten_all()
            .and_then(|f| f.to_vec1::<f64>())
            .expect("values");
        let eps = 1e-6;
        for i in 0..flat.len() {
            let bumped = |delta: f64| {
                let mut v = flat.clone();
                v[i] += delta;
                Tensor::from_vec(v, shape, &Device::Cpu).expect("bumped")
            };
            let fd = (loss(&bumped(eps)) - loss(&bumped(-eps))) / (2.0 * eps);
            assert!(
                (fd - grad[i]).abs() < 1e-6 * (1.0 + fd.abs()),
                "element {i}: {fd} vs {}",
                grad[i]
            );
        }
    }

    /// A pixel whose channels are all zero gives NaN, as the reference's division does.
    #[test]
    fn an_all_zero_pixel_gives_nan() {
        let x = Tensor::zeros((1, 3, 1, 2), DType::F32, &Device::Cpu).expect("zeros");
        let y = l1_normalise(&x)
            .and_then(|y| y.flatten_all())
            .and_then(|y| y.to_vec1::<f32>());
        assert!(y.expect("values").iter().all(|v| v.is_nan()));
    }
}
