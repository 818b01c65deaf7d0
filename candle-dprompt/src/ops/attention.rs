//! The core of `WindowMSA.forward` (model/ours/mde_encoder_swin.py:160-200) as one fused CPU
//! op with a backward pass: per window and head, `softmax(q * scale @ k^T + bias + mask) @ v`,
//! with [`window_attention_reference`] (batched candle matmuls) beside it.
//!
//! The op reads q, k, v straight from the qkv Linear's output layout `(BW, N, 3, heads, hd)`
//! and writes `(BW, N, heads * hd)`, the layout `proj` takes, so neither the head split nor
//! the head merge is a copy (the kernel: `kernels::attention::window`). Candle's batched
//! matmul would instead call gemm once per (window, head) on 49 x 49 x 32 problems, each with
//! its own thread synchronisation.

use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Tensor, D};

use crate::kernels::attention::window::{self as kernel, Dims};
use crate::ops::softmax::softmax_last_dim;
use crate::ops::sums::sum_leading;

/// Window attention: `qkv` `(BW, N, 3C)` (the qkv Linear's output, channels `[q | k | v]`,
/// each `heads x hd`), `bias` `(heads, N, N)`, `mask` `(nW, N, N)` with `BW` a multiple of
/// `nW` (window `b` uses `mask[b % nW]`; pass zeros of shape `(1, N, N)` for none) ->
/// `(BW, N, C)`. Differentiable in `qkv` and `bias` (the mask is a constant).
pub fn window_attention(
    qkv: &Tensor,
    bias: &Tensor,
    mask: &Tensor,
    num_heads: usize,
    scale: f64,
) -> Result<Tensor> {
    check(qkv, bias, mask, num_heads)?;
    qkv.contiguous()?.apply_op3(
        &bias.contiguous()?,
        &mask.contiguous()?,
        WindowAttention { num_heads, scale },
    )
}

/// The same computation from candle tensor ops (head split, batched matmuls, softmax, head
/// merge); autodiff gives its gradients. The backward pass of [`window_attention`] is this
/// composition differentiated by hand.
pub fn window_attention_reference(
    qkv: &Tensor,
    bias: &Tensor,
    mask: &Tensor,
    num_heads: usize,
    scale: f64,
) -> Result<Tensor> {
    let d = check(qkv, bias, mask, num_heads)?;
    let (q, k, v) = split_heads(qkv, d)?;
    let p = probabilities(&q, &k, bias, mask, d, scale)?;
    merge_heads(&p.matmul(&v)?, d)
}

fn check(qkv: &Tensor, bias: &Tensor, mask: &Tensor, heads: usize) -> Result<Dims> {
    let (bw, n, c3) = qkv.dims3()?;
    let nw = mask.dim(0)?;
    if heads == 0 || c3 % (3 * heads) != 0 {
        bail!(
            "window_attention: qkv {:?} does not split into 3 x {heads} heads",
            qkv.dims()
        );
    }
    if bias.dims() != [heads, n, n] || mask.rank() != 3 || mask.dims()[1..] != [n, n] {
        bail!(
            "window_attention: qkv {:?} needs bias [{heads}, {n}, {n}] and mask [nW, {n}, {n}], \
             got {:?} and {:?}",
            qkv.dims(),
            bias.dims(),
            mask.dims()
        );
    }
    if nw == 0 || bw % nw != 0 {
        bail!("window_attention: {bw} windows are not a multiple of the {nw} masks");
    }
    if qkv.dtype() != bias.dtype() || qkv.dtype() != mask.dtype() {
        bail!(
            "window_attention: dtypes differ: qkv {:?}, bias {:?}, mask {:?}",
            qkv.dtype(),
            bias.dtype(),
            mask.dtype()
        );
    }
    Ok(Dims {
        bw,
        n,
        heads,
        hd: c3 / (3 * heads),
        nw,
    })
}

/// `(BW, N, 3C)` -> q, k, v, each `(BW, heads, N, hd)` contiguous.
fn split_heads(qkv: &Tensor, d: Dims) -> Result<(Tensor, Tensor, Tensor)> {
    let t = qkv
        .reshape((d.bw, d.n, 3, d.heads, d.hd))?
        .permute((2, 0, 3, 1, 4))?
        .contiguous()?;
    Ok((t.get(0)?, t.get(1)?, t.get(2)?))
}

/// `(BW, heads, N, hd)` -> `(BW, N, C)`.
fn merge_heads(x: &Tensor, d: Dims) -> Result<Tensor> {
    x.transpose(1, 2)?.reshape((d.bw, d.n, d.c()))
}

/// `softmax(q * scale @ k^T + bias + mask[b % nW])`, `(BW, heads, N, N)`.
fn probabilities(
    q: &Tensor,
    k: &Tensor,
    bias: &Tensor,
    mask: &Tensor,
    d: Dims,
    scale: f64,
) -> Result<Tensor> {
    let logits = (q * scale)?
        .matmul(&k.t()?)?
        .broadcast_add(&bias.unsqueeze(0)?)?
        .reshape((d.bw / d.nw, d.nw, d.heads, d.n, d.n))?
        .broadcast_add(&mask.unsqueeze(1)?.unsqueeze(0)?)?
        .reshape((d.bw, d.heads, d.n, d.n))?;
    softmax_last_dim(&logits)
}

struct WindowAttention {
    num_heads: usize,
    scale: f64,
}

fn slice<'a, T>(data: &'a [T], layout: &Layout) -> Result<&'a [T]> {
    super::contiguous_slice(data, layout, "window_attention")
}

impl CustomOp3 for WindowAttention {
    fn name(&self) -> &'static str {
        "swin-window-attention"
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
        let (bw, n, c3) = l1.shape().dims3()?;
        let d = Dims {
            bw,
            n,
            heads: self.num_heads,
            hd: c3 / (3 * self.num_heads),
            nw: l3.dims()[0],
        };
        let out = match (s1, s2, s3) {
            (CpuStorage::F32(q), CpuStorage::F32(b), CpuStorage::F32(m)) => CpuStorage::F32(
                kernel::forward(slice(q, l1)?, slice(b, l2)?, slice(m, l3)?, d, self.scale),
            ),
            (CpuStorage::F64(q), CpuStorage::F64(b), CpuStorage::F64(m)) => CpuStorage::F64(
                kernel::forward(slice(q, l1)?, slice(b, l2)?, slice(m, l3)?, d, self.scale),
            ),
            _ => bail!(
                "window_attention: unsupported dtypes ({:?}, {:?}, {:?}); expected all f32 or \
                 all f64",
                s1.dtype(),
                s2.dtype(),
                s3.dtype()
            ),
        };
        Ok((out, Shape::from((bw, n, d.c()))))
    }

    /// With `P` the probabilities and `G` the output gradient (per window and head):
    /// `dV = P^T G`, `dS = P * (G V^T - rowsum(P * G V^T))`, `dQ = scale dS K`,
    /// `dK = dS^T (scale Q)`, `dbias = sum over windows of dS`.
    fn bwd(
        &self,
        qkv: &Tensor,
        bias: &Tensor,
        mask: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let d = check(qkv, bias, mask, self.num_heads)?;
        let (q, k, v) = split_heads(qkv, d)?;
        let qs = (q * self.scale)?;
        let p = probabilities(&qs, &k, bias, mask, d, 1.0)?;
        let g = grad
            .reshape((d.bw, d.n, d.heads, d.hd))?
            .transpose(1, 2)?
            .contiguous()?;
        let dv = p.t()?.matmul(&g)?;
        let dp = g.matmul(&v.t()?)?;
        let ds = (&p * dp.broadcast_sub(&(&dp * &p)?.sum_keepdim(D::Minus1)?)?)?;
        let dq = (ds.matmul(&k)? * self.scale)?;
        let dk = ds.t()?.matmul(&qs)?;
        let dbias = sum_leading(&ds)?;
        let dqkv = Tensor::stack(&[dq, dk, dv], 0)? // (3, BW, heads, N, hd)
            .permute((1, 3, 0, 2, 4))?
            .reshape((d.bw, d.n, 3 * d.c()))?;
        Ok((Some(dqkv), Some(dbias), None))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};

    fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
        (a - b)
            .and_then(|d| d.abs()?.flatten_all()?.max(0)?.to_dtype(DType::F64))
            .and_then(|d| d.to_scalar::<f64>())
            .expect("diff")
    }

    /// Two images of 3 windows of 9 tokens, 2 heads of 4 channels, a -100 mask on some pairs.
    fn inputs(dtype: DType) -> Result<(Tensor, Tensor, Tensor)> {
        let dev = Device::Cpu;
        let qkv = Tensor::randn(0f64, 1.0, (6, 9, 24), &dev)?.to_dtype(dtype)?;
        let bias = Tensor::randn(0f64, 0.5, (2, 9, 9), &dev)?.to_dtype(dtype)?;
        let mask = Tensor::rand(0f64, 1.0, (3, 9, 9), &dev)?
            .lt(0.3)?
            .to_dtype(dtype)?
            .affine(-100.0, 0.0)?;
        Ok((qkv, bias, mask))
    }

    #[test]
    fn fused_forward_matches_reference() -> Result<()> {
        for (dtype, tol) in [(DType::F32, 1e-5), (DType::F64, 1e-13)] {
            let (qkv, bias, mask) = inputs(dtype)?;
            let fast = window_attention(&qkv, &bias, &mask, 2, 0.5)?;
            let slow = window_attention_reference(&qkv, &bias, &mask, 2, 0.5)?;
            let err = max_abs_diff(&fast, &slow);
            assert!(err < tol, "{dtype:?}: {err:e}");
            // No mask.
            let zeros = Tensor::zeros((1, 9, 9), dtype, &Device::Cpu)?;
            let fast = window_attention(&qkv, &bias, &zeros, 2, 0.5)?;
            let slow = window_attention_reference(&qkv, &bias, &zeros, 2, 0.5)?;
            assert!(max_abs_diff(&fast, &slow) < tol);
        }
        Ok(())
    }

    #[test]
    fn every_build_available_here_matches_reference() -> Result<()> {
        use crate::kernels::simd::{forced_level, SimdLevel};
        // The kernel has a baseline and an AVX2 build; each level runs in a one-thread pool
        // (the cap is per thread).
        let builds = forced_level::available()
            .into_iter()
            .filter(|&l| l <= SimdLevel::Avx2);
        for build in builds {
            for (dtype, tol) in [(DType::F32, 1e-5), (DType::F64, 1e-13)] {
                let (qkv, bias, mask) = inputs(dtype)?;
                let op = WindowAttention {
                    num_heads: 2,
                    scale: 0.5,
                };
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(1)
                    .build()
                    .expect("pool");
                let fast =
                    pool.install(|| forced_level::with(build, || qkv.apply_op3(&bias, &mask, op)))?;
                let slow = window_attention_reference(&qkv, &bias, &mask, 2, 0.5)?;
                let err = max_abs_diff(&fast, &slow);
                assert!(err < tol, "{build:?} {dtype:?}: {err:e}");
            }
        }
        Ok(())
    }

    #[test]
    fn backward_matches_reference_autodiff() -> Result<()> {
        let (qkv, bias, mask) = inputs(DType::F64)?;
        let (qkv, bias) = (Var::from_tensor(&qkv)?, Var::from_tensor(&bias)?);
        let proj = Tensor::randn(0f64, 1.0, (6, 9, 8), &Device::Cpu)?;
        let loss = |y: Tensor| (y * &proj).and_then(|t| t.sum_all());
        let gf = loss(window_attention(&qkv, &bias, &mask, 2, 0.7)?)?.backward()?;
        let gr = loss(window_attention_reference(&qkv, &bias, &mask, 2, 0.7)?)?.backward()?;
        for (name, v) in [("qkv", &qkv), ("bias", &bias)] {
            let err = max_abs_diff(
                gf.get(v.as_tensor()).expect("fast grad"),
                gr.get(v.as_tensor()).expect("reference grad"),
            );
            assert!(err < 1e-12, "d/d{name}: {err:e}");
        }
        Ok(())
    }

    #[test]
    fn shape_errors_name_the_inputs() -> Result<()> {
        let (qkv, bias, mask) = inputs(DType::F32)?;
        assert!(window_attention(&qkv, &bias, &mask, 3, 1.0).is_err());
        let four = Tensor::zeros((4, 9, 9), DType::F32, &Device::Cpu)?;
        assert!(window_attention(&qkv, &bias, &four, 2, 1.0).is_err());
        Ok(())
    }
}
