//! `nn.Linear`'s product over 2-D inputs, `y = x @ W^T + b`, as one custom op with a backward
//! pass ([`linear`]) that calls gemm directly (`kernels::linear`: the bias fused in, the
//! orientation chosen by the token count). The weight stays as loaded, `(out, in)`, so a
//! `Var` weight trains as usual. The layer over inputs of any rank is `nn::linear::Linear`.

use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};

use super::contiguous_slice;
use crate::kernels::linear as kernel;
use crate::ops::sums::sum_leading;

/// `x @ w^T + bias`: `x` `(..., K)`, `w` `(N, K)`, `bias` `(N,)` -> `(..., N)`, f32 or f64,
/// over the rows of every leading dim. Inputs of any rank go in as they are: a reshape to
/// `(M, K)` and back would be two more nodes of the graph, each of which candle's backward
/// makes a zeroed gradient and adds into (at 228x304, reshapes were a fifth of the training
/// step's gradient traffic).
/// With f32 `x` and `bias`, `w` may be f16 or bf16 (a half-precision resident weight): it is
/// widened for this call only. Differentiable in all three (inputs that track no op, such as frozen weights, get no
/// gradient, which skips their product in the backward pass).
pub fn linear(x: &Tensor, w: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    let Some(&k) = x.dims().last() else {
        bail!("linear: a scalar input");
    };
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

/// The leading dims and the last one of an input of rank >= 1.
fn rows_of(dims: &[usize]) -> Result<(&[usize], usize)> {
    match dims.split_last() {
        Some((&k, lead)) => Ok((lead, k)),
        None => bail!("linear: a scalar input"),
    }
}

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
        let (lead, k) = rows_of(l1.dims())?;
        let m: usize = lead.iter().product();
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
        Ok((out, Shape::from([lead, &[n]].concat())))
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
        let (lead, k) = rows_of(x.dims())?;
        let (x2, g2) = (x.reshape(((), k))?, g.reshape(((), w.dim(0)?))?);
        let dx = if x.track_op() {
            // A half-precision resident weight is widened for the product.
            let dx = g2.matmul(&w.to_dtype(g.dtype())?)?;
            Some(dx.reshape([lead, &[k]].concat())?)
        } else {
            None
        };
        let dw = if w.track_op() {
            Some(g2.t()?.matmul(&x2)?)
        } else {
            None
        };
        let db = if bias.track_op() {
            Some(sum_leading(&g2)?)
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

    /// A `(B, N, K)` input gives the rows of the `(B * N, K)` product and the same gradients,
    /// bit for bit, with no reshape in the graph.
    #[test]
    fn any_rank_is_the_rows_product() -> Result<()> {
        use candle_core::Var;
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (2, 7, 5), &dev)?)?;
        let w = Var::from_tensor(&Tensor::randn(0f32, 1.0, (3, 5), &dev)?)?;
        let b = Var::from_tensor(&Tensor::randn(0f32, 1.0, 3, &dev)?)?;
        let up = Tensor::randn(0f32, 1.0, (2, 7, 3), &dev)?;
        let y3 = linear(x.as_tensor(), w.as_tensor(), Some(b.as_tensor()))?;
        let y2 = linear(
            &x.as_tensor().reshape((14, 5))?,
            w.as_tensor(),
            Some(b.as_tensor()),
        )?
        .reshape((2, 7, 3))?;
        assert_eq!(y3.dims(), &[2, 7, 3]);
        let bits = |t: &Tensor| -> Result<Vec<u32>> {
            Ok(t.flatten_all()?
                .to_vec1::<f32>()?
                .iter()
                .map(|v| v.to_bits())
                .collect())
        };
        assert_eq!(bits(&y3)?, bits(&y2)?);
        let g3 = (y3 * &up)?.sum_all()?.backward()?;
        let g2 = (y2 * &up)?.sum_all()?.backward()?;
        for v in [x.as_tensor(), w.as_tensor(), b.as_tensor()] {
            let (a, c) = (g3.get(v).expect("grad"), g2.get(v).expect("grad"));
            assert_eq!(a.dims(), v.dims());
            assert_eq!(bits(a)?, bits(c)?);
        }
        assert!(linear(&Tensor::new(1f32, &dev)?, w.as_tensor(), None).is_err());
        Ok(())
    }
}
