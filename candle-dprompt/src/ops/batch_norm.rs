//! Train-mode BatchNorm (`nn.BatchNorm2d` in `model.train()`) with the activation after it
//! fused, as one op with a backward pass: [`batch_norm_train`]. Kernels:
//! `kernels::norms::batch_norm`.
//!
//! Why not candle-nn's: `BatchNorm::forward_train` composes ~8 tensor ops (a transposed copy,
//! the centred map, its square, the division, the scale, the shift, the copy back, then the
//! activation), and the autodiff graph keeps every one of them alive until the backward: at
//! 228x304 the prompt branch's conv_bn_relu layers held 3.6 GB that way. This op keeps its
//! input and its output (the activation's derivative is read from it) and the per-channel
//! statistics, and runs in three passes forward and two backward.

use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, CustomOp3, DType, Layout, Result, Shape, Tensor};

use super::contiguous_slice as slice;
use crate::kernels::norms::batch_norm::{self as kernel, Dims, Saved, Wanted};
use crate::nn::activation::Activation;

/// The batch statistics of one call, per channel: mean and biased variance (f64).
#[derive(Debug, Clone)]
pub struct BatchStats {
    pub mean: Vec<f64>,
    pub var: Vec<f64>,
    /// Values per channel (B * H * W).
    pub count: usize,
}

/// `act(BatchNorm(x))` with the batch statistics: `x` (B, C, H, W), `gamma`, `beta` (C,);
/// `act` one whose derivative the output gives (ReLU, LeakyReLU with a positive slope,
/// sigmoid) or none. Returns the output and the statistics (for the running averages).
/// Differentiable in all three inputs (an input that tracks no op gets no gradient). f32 or
/// f64, on the CPU. Errors on fewer than two values per channel (PyTorch's "expected more
/// than 1 value per channel when training").
pub fn batch_norm_train(
    x: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    eps: f64,
    act: Option<Activation>,
) -> Result<(Tensor, BatchStats)> {
    let (b, c, h, w) = x.dims4()?;
    if gamma.dims() != [c] || beta.dims() != [c] {
        bail!(
            "batch_norm_train: input {:?} needs weight and bias of shape [{c}], got {:?} and {:?}",
            x.dims(),
            gamma.dims(),
            beta.dims()
        );
    }
    if b * h * w < 2 {
        bail!(
            "batch_norm_train: input {:?} has {} value per channel, training needs at least 2",
            x.dims(),
            b * h * w
        );
    }
    if let Some(Activation::LeakyRelu(s)) = act {
        if !(s > 0.0 && s.is_finite()) {
            bail!("batch_norm_train: LeakyReLU slope {s} cannot be fused (needs > 0)");
        }
    }
    let x = x.contiguous()?;
    let d = Dims {
        batch: b,
        channels: c,
        plane: h * w,
    };
    let stats = {
        let (s, l) = x.storage_and_layout();
        match &*s {
            candle_core::Storage::Cpu(CpuStorage::F32(v)) => {
                kernel::channel_stats(slice(v, l, "batch_norm_train")?, d)
            }
            candle_core::Storage::Cpu(CpuStorage::F64(v)) => {
                kernel::channel_stats(slice(v, l, "batch_norm_train")?, d)
            }
            _ => bail!(
                "batch_norm_train: expected an f32 or f64 CPU tensor, got {:?} on {:?}",
                x.dtype(),
                x.device().location()
            ),
        }
    };
    let (mean, var): (Vec<f64>, Vec<f64>) = stats.into_iter().unzip();
    let rstd = var.iter().map(|v| 1.0 / (v + eps).sqrt()).collect();
    let op = BatchNormOp {
        dims: d,
        mean: mean.clone(),
        rstd,
        act,
    };
    let y = x.apply_op3(&gamma.contiguous()?, &beta.contiguous()?, op)?;
    Ok((
        y,
        BatchStats {
            mean,
            var,
            count: b * h * w,
        },
    ))
}

struct BatchNormOp {
    dims: Dims,
    mean: Vec<f64>,
    rstd: Vec<f64>,
    act: Option<Activation>,
}

impl BatchNormOp {
    /// The backward on one element type: `[grad, x, y, gamma]` with their layouts; the input
    /// gradient as a tensor of `shape` on `dev`, the per-channel sums in f64.
    #[allow(clippy::type_complexity)]
    fn backward_of<T: crate::kernels::float::Float>(
        &self,
        data: [&[T]; 4],
        layouts: [&Layout; 4],
        want: Wanted,
        (shape, dev): (&Shape, &candle_core::Device),
    ) -> Result<(Option<Tensor>, Vec<f64>, Vec<f64>)> {
        let what = "batch_norm_train backward";
        let [g, x, y, w] = [0, 1, 2, 3].map(|i| slice(data[i], layouts[i], what));
        let saved = Saved {
            x: x?,
            y: y?,
            dims: self.dims,
            mean: &self.mean,
            rstd: &self.rstd,
            gamma: w?,
            act: self.act,
        };
        let (dx, dg, db) = kernel::backward(g?, &saved, want);
        let dx = dx
            .map(|v| Tensor::from_vec(v, shape.clone(), dev))
            .transpose()?;
        Ok((dx, dg, db))
    }
}

impl CustomOp3 for BatchNormOp {
    fn name(&self) -> &'static str {
        "batch-norm-train"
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
        let stats = (&self.mean[..], &self.rstd[..]);
        let what = "batch_norm_train";
        let out = match (s1, s2, s3) {
            (CpuStorage::F32(x), CpuStorage::F32(g), CpuStorage::F32(b)) => {
                CpuStorage::F32(kernel::forward(
                    slice(x, l1, what)?,
                    self.dims,
                    stats,
                    (slice(g, l2, what)?, slice(b, l3, what)?),
                    self.act,
                ))
            }
            (CpuStorage::F64(x), CpuStorage::F64(g), CpuStorage::F64(b)) => {
                CpuStorage::F64(kernel::forward(
                    slice(x, l1, what)?,
                    self.dims,
                    stats,
                    (slice(g, l2, what)?, slice(b, l3, what)?),
                    self.act,
                ))
            }
            _ => bail!(
                "batch_norm_train: unsupported dtypes ({:?}, {:?}, {:?}); expected all f32 or \
                 all f64",
                s1.dtype(),
                s2.dtype(),
                s3.dtype()
            ),
        };
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        beta: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let want = Wanted {
            x: x.track_op(),
            gamma: gamma.track_op(),
            beta: beta.track_op(),
        };
        let grad = grad.contiguous()?;
        let (shape, dev) = (x.shape().clone(), x.device().clone());
        let (gs, gl) = grad.storage_and_layout();
        let (xs, xl) = x.storage_and_layout();
        let (ys, yl) = res.storage_and_layout();
        let (ws, wl) = gamma.storage_and_layout();
        let what = "batch_norm_train backward";
        use candle_core::Storage::Cpu;
        let layouts = [gl, xl, yl, wl];
        let (dx, dgamma, dbeta) = match (&*gs, &*xs, &*ys, &*ws) {
            (
                Cpu(CpuStorage::F32(g)),
                Cpu(CpuStorage::F32(x)),
                Cpu(CpuStorage::F32(y)),
                Cpu(CpuStorage::F32(w)),
            ) => self.backward_of([g, x, y, w], layouts, want, (&shape, &dev))?,
            (
                Cpu(CpuStorage::F64(g)),
                Cpu(CpuStorage::F64(x)),
                Cpu(CpuStorage::F64(y)),
                Cpu(CpuStorage::F64(w)),
            ) => self.backward_of([g, x, y, w], layouts, want, (&shape, &dev))?,
            _ => bail!("{what}: expected f32 or f64 CPU tensors"),
        };
        drop((gs, xs, ys, ws));
        let per_channel = |v: Vec<f64>, wanted: bool| -> Result<Option<Tensor>> {
            match wanted {
                true => Tensor::from_vec(v, gamma.elem_count(), &dev)?
                    .to_dtype(gamma.dtype())
                    .map(Some),
                false => Ok(None),
            }
        };
        Ok((
            dx,
            per_channel(dgamma, want.gamma)?,
            per_channel(dbeta, want.beta)?,
        ))
    }
}

/// The same train-mode BatchNorm composed from tensor ops (as `candle_nn::BatchNorm` does it),
/// for tests; autodiff gives its gradients.
pub fn batch_norm_train_reference(
    x: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    eps: f64,
    act: Option<Activation>,
) -> Result<Tensor> {
    use candle_core::Module;
    let c = x.dim(1)?;
    let mean = x.mean_keepdim((0, 2, 3))?;
    let xc = x.broadcast_sub(&mean)?;
    let var = xc.sqr()?.mean_keepdim((0, 2, 3))?;
    let y = xc
        .broadcast_div(&(var + eps)?.sqrt()?)?
        .broadcast_mul(&gamma.reshape((1, c, 1, 1))?)?
        .broadcast_add(&beta.reshape((1, c, 1, 1))?)?;
    match act {
        Some(a) => a.forward(&y),
        None => Ok(y),
    }
}

/// Whether [`batch_norm_train`] runs on `x`.
pub(crate) fn supports(x: &Tensor) -> bool {
    x.device().is_cpu() && matches!(x.dtype(), DType::F32 | DType::F64) && x.rank() == 4
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::{max_diff, test_tensor};
    use candle_core::Var;

    fn rel(a: &Tensor, b: &Tensor) -> f64 {
        let scale = b
            .abs()
            .and_then(|t| {
                t.flatten_all()?
                    .max(0)?
                    .to_dtype(DType::F64)?
                    .to_scalar::<f64>()
            })
            .expect("scale");
        max_diff(a, b) / scale.max(1e-30)
    }

    #[test]
    fn matches_the_composed_reference_and_its_gradients() -> Result<()> {
        let acts = [
            None,
            Some(Activation::Relu),
            Some(Activation::LeakyRelu(0.2)),
            Some(Activation::Sigmoid),
        ];
        for (dtype, tol) in [(DType::F64, 1e-11), (DType::F32, 2e-5)] {
            for (i, act) in acts.into_iter().enumerate() {
                let x = Var::from_tensor(
                    &test_tensor(&[2, 3, 5, 7], 11 + i as u64, -2.0, 3.0).to_dtype(dtype)?,
                )?;
                let g = Var::from_tensor(&test_tensor(&[3], 3, 0.5, 1.5).to_dtype(dtype)?)?;
                let b = Var::from_tensor(&test_tensor(&[3], 4, -0.5, 0.5).to_dtype(dtype)?)?;
                let up = test_tensor(&[2, 3, 5, 7], 5, -1.0, 1.0).to_dtype(dtype)?;
                let (y, stats) = batch_norm_train(&x, &g, &b, 1e-5, act)?;
                let r = batch_norm_train_reference(&x, &g, &b, 1e-5, act)?;
                assert!(
                    rel(&y, &r) < tol,
                    "{act:?} {dtype:?} forward {}",
                    rel(&y, &r)
                );
                assert_eq!(stats.count, 70);
                let gy = (y * &up)?.sum_all()?.backward()?;
                let gr = (r * &up)?.sum_all()?.backward()?;
                for (name, v) in [("x", &x), ("gamma", &g), ("beta", &b)] {
                    let (a, e) = (gy.get(v).expect("grad"), gr.get(v).expect("grad"));
                    assert!(rel(a, e) < tol, "{act:?} {dtype:?} d{name}: {}", rel(a, e));
                }
            }
        }
        Ok(())
    }

    #[test]
    fn inputs_that_track_nothing_get_no_gradient_and_bad_inputs_are_refused() -> Result<()> {
        let x = Var::from_tensor(&test_tensor(&[1, 2, 3, 3], 1, -1.0, 1.0))?;
        let g = test_tensor(&[2], 2, 0.5, 1.5);
        let b = Var::from_tensor(&test_tensor(&[2], 3, -0.5, 0.5))?;
        let (y, _) = batch_norm_train(&x, &g, &b, 1e-5, Some(Activation::Relu))?;
        let grads = y.sum_all()?.backward()?;
        assert!(grads.get(&g).is_none());
        assert!(grads.get(&x).is_some() && grads.get(&b).is_some());
        let one = test_tensor(&[1, 2, 1, 1], 1, -1.0, 1.0);
        let err = batch_norm_train(&one, &g, &b, 1e-5, None).expect_err("one value");
        assert!(err.to_string().contains("at least 2"), "{err}");
        let err = batch_norm_train(&x, &test_tensor(&[3], 2, 0.5, 1.5), &b, 1e-5, None)
            .expect_err("shape");
        assert!(err.to_string().contains("shape [2]"), "{err}");
        Ok(())
    }
}
