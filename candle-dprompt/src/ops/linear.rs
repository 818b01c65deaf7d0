//! `nn.Linear`'s product over 2-D inputs, `y = x @ W^T + b`, as one custom op with a backward
//! pass ([`linear`]) that calls gemm directly (`kernels::linear`: the bias fused in, the
//! orientation chosen by the token count). The weight stays as loaded, `(out, in)`, so a
//! `Var` weight trains as usual. The layer over inputs of any rank is `nn::linear::Linear`.

use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};

use super::contiguous_slice;
use crate::kernels::linear as kernel;
use crate::ops::sums::sum_leading;

/// `x @ w^T + bias`: `x` `(M, K)`, `w` `(N, K)`, `bias` `(N,)` -> `(M, N)`, f32 or f64.
/// With f32 `x` and `bias`, `w` may be f16 or bf16 (a half-precision resident weight): it is
/// widened for this call only. Differentiable in all three (inputs that track no op, such as frozen weights, get no
/// gradient, which skips their product in the backward pass).
pub fn linear(x: &Tensor, w: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    let (_, k) = x.dims2()?;
    let (n, k2) = w.dims2()?;
    let bias = match bias {
        Some(b) => b.clone(),
        None => Tensor::zeros(n, x.dtype(), w.device())?,
    };
    if k != k2 || bias.dims() != [n] {
        bail!(
            "linear: x {:?}, weight {:?} and bias {:?} do not fit",
            x.dims(),
            w.dims(),
            bias.dims()
        );
    }
    x.contiguous()?
        .apply_op3(&w.contiguous()?, &bias.contiguous()?, LinearOp)
}

struct LinearOp;

fn slice<'a, T>(data: &'a [T], layout: &Layout) -> Result<&'a [T]> {
    contiguous_slice(data, layout, "linear")
}

impl CustomOp3 for LinearOp {
    fn name(&self) -> &'static str {
        "swin-linear"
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
        let (m, k) = l1.shape().dims2()?;
        let n = l3.shape().elem_count();
        let out = match (s1, s2, s3) {
            (CpuStorage::F32(x), CpuStorage::F32(w), CpuStorage::F32(b)) => CpuStorage::F32(
                kernel::linear(slice(x, l1)?, slice(w, l2)?, slice(b, l3)?, m, k),
            ),
            (CpuStorage::F64(x), CpuStorage::F64(w), CpuStorage::F64(b)) => CpuStorage::F64(
                kernel::linear(slice(x, l1)?, slice(w, l2)?, slice(b, l3)?, m, k),
            ),
            (CpuStorage::F32(x), CpuStorage::F16(w), CpuStorage::F32(b)) => CpuStorage::F32(
                kernel::linear_half(slice(x, l1)?, slice(w, l2)?, slice(b, l3)?, m, k),
            ),
            (CpuStorage::F32(x), CpuStorage::BF16(w), CpuStorage::F32(b)) => CpuStorage::F32(
                kernel::linear_half(slice(x, l1)?, slice(w, l2)?, slice(b, l3)?, m, k),
            ),
            _ => bail!(
                "linear: unsupported dtypes ({:?}, {:?}, {:?}); expected all f32, all f64, or \
                 f32 with an f16 / bf16 weight",
                s1.dtype(),
                s2.dtype(),
                s3.dtype()
            ),
        };
        Ok((out, Shape::from((m, n))))
    }

    /// `dx = g @ w`, `dw = g^T @ x`, `dbias = sum_rows g`; an input that tracks no op (a
    /// frozen weight, a constant input) gets no gradient, which skips its product.
    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let dx = if x.track_op() {
            // A half-precision resident weight is widened for the product.
            Some(g.matmul(&w.to_dtype(g.dtype())?)?)
        } else {
            None
        };
        let dw = if w.track_op() {
            Some(g.t()?.matmul(x)?)
        } else {
            None
        };
        let db = if bias.track_op() {
            Some(sum_leading(g)?)
        } else {
            None
        };
        Ok((dx, dw, db))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    #[test]
    fn empty_products_are_the_bias() -> Result<()> {
        let dev = Device::Cpu;
        let b = Tensor::new(&[1f32, 2., 3.], &dev)?;
        let y = linear(
            &Tensor::zeros((2, 0), DType::F32, &dev)?,
            &Tensor::zeros((3, 0), DType::F32, &dev)?,
            Some(&b),
        )?;
        assert_eq!(y.to_vec2::<f32>()?, vec![vec![1., 2., 3.]; 2]);
        let y = linear(
            &Tensor::zeros((0, 4), DType::F32, &dev)?,
            &Tensor::zeros((3, 4), DType::F32, &dev)?,
            Some(&b),
        )?;
        assert_eq!(y.dims(), &[0, 3]);
        Ok(())
    }
}
