//! One CSPN propagation step (`CSPNAccelerate`, model/ours/depth_prompt_main.py:12-30) as a
//! `CustomOp3` with forward and backward, and the tensor-op reference it is checked against.
//! The row kernels are in `kernels::propagation::step`.

use super::{check_inputs, contiguous, run3, Kernel3};
use crate::kernels::float::Float;
use crate::kernels::propagation::{step as kernels, Dims};
use candle_core::{bail, CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};

/// One propagation step with a k x k window: `guide` (B, k*k, H, W), `depth` (B, 1, H, W),
/// `depth0` (B, 1, H, W) -> (B, 1, H, W). Differentiable in all three inputs.
///
/// Any finite values are accepted (intermediate depths and affinities may be negative);
/// `k` must be odd, the shapes must agree and the dtypes must be f32 or f64 (all the same).
pub fn step(guide: &Tensor, depth: &Tensor, depth0: &Tensor, kernel: usize) -> Result<Tensor> {
    check_inputs(guide, depth, depth0, kernel)?;
    guide.apply_op3(depth, depth0, PropagationStep { kernel })
}

/// The same step composed from candle tensor ops (pad, narrow, mul, sum): slow, but its
/// gradients come from candle's autodiff, which is what the fast op is checked against.
pub fn step_reference(
    guide: &Tensor,
    depth: &Tensor,
    depth0: &Tensor,
    kernel: usize,
) -> Result<Tensor> {
    check_inputs(guide, depth, depth0, kernel)?;
    let (_, _, h, w) = depth.dims4()?;
    let r = kernel / 2;
    let padded = depth.pad_with_zeros(2, r, r)?.pad_with_zeros(3, r, r)?;
    let centre = kernel * kernel / 2;
    let mut out = guide.narrow(1, centre, 1)?.mul(depth0)?;
    for dy in 0..kernel {
        for dx in 0..kernel {
            let t = dy * kernel + dx;
            if t == centre {
                continue;
            }
            let tap = padded.narrow(2, dy, h)?.narrow(3, dx, w)?;
            out = out.add(&guide.narrow(1, t, 1)?.mul(&tap)?)?;
        }
    }
    Ok(out)
}

/// [`kernels::forward`] for [`run3`].
struct ForwardKernel(Dims);

impl Kernel3 for ForwardKernel {
    fn run<T: Float>(&self, guide: &[T], depth: &[T], depth0: &[T]) -> Result<Vec<T>> {
        Ok(kernels::forward(self.0, guide, depth, depth0))
    }
}

/// [`kernels::guide_grad`] for [`run3`].
struct GuideGradKernel(Dims);

impl Kernel3 for GuideGradKernel {
    fn run<T: Float>(&self, grad: &[T], depth: &[T], depth0: &[T]) -> Result<Vec<T>> {
        Ok(kernels::guide_grad(self.0, grad, depth, depth0))
    }
}

/// Reads the B, k, H, W of a forward call from the guide's layout.
fn dims_from(guide: &Layout, depth: &Layout, kernel: usize) -> Result<Dims> {
    let (b, taps, h, w) = guide.shape().dims4()?;
    if taps != kernel * kernel || depth.dims() != [b, 1, h, w] {
        bail!(
            "propagation: guide {:?} and depth {:?} do not fit k = {kernel}",
            guide.dims(),
            depth.dims()
        );
    }
    Ok(Dims { b, k: kernel, h, w })
}

/// The forward op: (guide, depth, depth0) -> out.
struct PropagationStep {
    kernel: usize,
}

impl CustomOp3 for PropagationStep {
    fn name(&self) -> &'static str {
        "cspn-propagation-step"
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
        let d = dims_from(l1, l2, self.kernel)?;
        let shape = Shape::from((d.b, 1, d.h, d.w));
        let out = run3(
            &ForwardKernel(d),
            "propagation",
            (s1, l1),
            (s2, l2),
            (s3, l3),
        )?;
        Ok((out, shape))
    }

    fn bwd(
        &self,
        guide: &Tensor,
        depth: &Tensor,
        depth0: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let k = self.kernel;
        let grad_guide = grad_res.apply_op3_no_bwd(depth, depth0, &GuideGrad { kernel: k })?;
        let grad_depth = grad_res.apply_op2_no_bwd(guide, &DepthGrad { kernel: k })?;
        let centre = guide.narrow(1, k * k / 2, 1)?.detach();
        let grad_depth0 = grad_res.detach().mul(&centre)?;
        Ok((Some(grad_guide), Some(grad_depth), Some(grad_depth0)))
    }
}

/// (grad_out, depth, depth0) -> grad_guide (B, k*k, H, W).
struct GuideGrad {
    kernel: usize,
}

impl CustomOp3 for GuideGrad {
    fn name(&self) -> &'static str {
        "cspn-propagation-guide-grad"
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
        let (b, _, h, w) = l2.shape().dims4()?;
        let d = Dims {
            b,
            k: self.kernel,
            h,
            w,
        };
        let shape = Shape::from((b, d.taps(), h, w));
        let out = run3(
            &GuideGradKernel(d),
            "propagation backward",
            (s1, l1),
            (s2, l2),
            (s3, l3),
        )?;
        Ok((out, shape))
    }
}

/// (grad_out, guide) -> grad_depth (B, 1, H, W).
struct DepthGrad {
    kernel: usize,
}

impl CustomOp2 for DepthGrad {
    fn name(&self) -> &'static str {
        "cspn-propagation-depth-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let d = dims_from(l2, l1, self.kernel)?;
        let shape = Shape::from((d.b, 1, d.h, d.w));
        fn run<T: Float>(d: Dims, g: (&[T], &Layout), a: (&[T], &Layout)) -> Result<CpuStorage> {
            let (g, a) = (contiguous(g.0, g.1)?, contiguous(a.0, a.1)?);
            Ok(T::to_cpu_storage_owned(kernels::depth_grad(d, &g, &a)))
        }
        let out = match (s1, s2) {
            (CpuStorage::F32(g), CpuStorage::F32(a)) => run(d, (g, l1), (a, l2))?,
            (CpuStorage::F64(g), CpuStorage::F64(a)) => run(d, (g, l1), (a, l2))?,
            _ => bail!("propagation backward: unsupported or mixed dtypes"),
        };
        Ok((out, shape))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};

    fn random(shape: &[usize], seed: u64, dtype: DType) -> Tensor {
        // A tiny LCG keeps these unit tests free of RNG crates and reproducible.
        let n: usize = shape.iter().product();
        let mut s = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let v: Vec<f64> = (0..n)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((s >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
            })
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu)
            .and_then(|t| t.to_dtype(dtype))
            .expect("test tensor")
    }

    use crate::ops::max_diff;

    #[test]
    fn matches_reference_for_many_sizes() {
        for &(b, k, h, w) in &[
            (1, 1, 3, 4),
            (2, 3, 5, 7),
            (1, 5, 2, 9),
            (2, 9, 13, 17),
            (1, 9, 3, 3),
            (1, 7, 1, 1),
        ] {
            let g = random(&[b, k * k, h, w], 1, DType::F64);
            let x = random(&[b, 1, h, w], 2, DType::F64);
            let x0 = random(&[b, 1, h, w], 3, DType::F64);
            let fast = step(&g, &x, &x0, k).expect("fast");
            let slow = step_reference(&g, &x, &x0, k).expect("reference");
            assert!(max_diff(&fast, &slow) < 1e-12, "k={k} {h}x{w}");
        }
    }

    #[test]
    fn backward_matches_reference_autodiff() {
        for &(b, k, h, w) in &[(2, 3, 5, 7), (1, 9, 6, 11), (1, 5, 2, 3)] {
            let g = Var::from_tensor(&random(&[b, k * k, h, w], 4, DType::F64)).expect("var");
            let x = Var::from_tensor(&random(&[b, 1, h, w], 5, DType::F64)).expect("var");
            let x0 = Var::from_tensor(&random(&[b, 1, h, w], 6, DType::F64)).expect("var");
            let weight = random(&[b, 1, h, w], 7, DType::F64);
            let grads = |f: fn(&Tensor, &Tensor, &Tensor, usize) -> Result<Tensor>| {
                let y = f(g.as_tensor(), x.as_tensor(), x0.as_tensor(), k).expect("fwd");
                let gs = y
                    .mul(&weight)
                    .and_then(|y| y.sum_all())
                    .and_then(|l| l.backward())
                    .expect("bwd");
                [g.as_tensor(), x.as_tensor(), x0.as_tensor()]
                    .map(|v| gs.get(v).expect("grad").clone())
            };
            let fast = grads(step);
            let slow = grads(step_reference);
            for (a, b) in fast.iter().zip(slow.iter()) {
                assert!(max_diff(a, b) < 1e-12);
            }
        }
    }

    #[test]
    fn non_contiguous_inputs_give_the_same_result() {
        let (k, h, w) = (3, 6, 5);
        let g = random(&[1, k * k, w, h], 8, DType::F32)
            .transpose(2, 3)
            .expect("t");
        let x = random(&[1, 1, w, h], 9, DType::F32)
            .transpose(2, 3)
            .expect("t");
        let x0 = random(&[2, 1, h, w], 10, DType::F32)
            .narrow(0, 1, 1)
            .expect("n");
        assert!(!g.is_contiguous() && !x.is_contiguous());
        let a = step(&g, &x, &x0, k).expect("strided");
        let b = step(
            &g.contiguous().expect("c"),
            &x.contiguous().expect("c"),
            &x0.contiguous().expect("c"),
            k,
        )
        .expect("contiguous");
        assert_eq!(max_diff(&a, &b), 0.0);
    }

    #[test]
    fn bad_inputs_are_errors() {
        let g = random(&[1, 9, 4, 4], 1, DType::F32);
        let x = random(&[1, 1, 4, 4], 2, DType::F32);
        let err = |r: Result<Tensor>| r.expect_err("should fail").to_string();
        assert!(err(step(&g, &x, &x, 2)).contains("odd"));
        assert!(err(step(&g, &x, &x, 5)).contains("guide"));
        assert!(err(step(&g, &random(&[1, 1, 4, 5], 2, DType::F32), &x, 3)).contains("depth0"));
        assert!(err(step(&g, &random(&[1, 2, 4, 4], 2, DType::F32), &x, 3)).contains("1 channel"));
        assert!(err(step(&g, &x, &x.to_dtype(DType::F64).expect("f64"), 3)).contains("dtypes"));
        let (g16, x16) = (
            g.to_dtype(DType::F16).expect("f16"),
            x.to_dtype(DType::F16).expect("f16"),
        );
        assert!(err(step(&g16, &x16, &x16, 3)).contains("f32"));
    }
}
