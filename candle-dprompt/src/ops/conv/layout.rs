//! The weight relayout to the conv kernels' (out, kh, kw, in) as a differentiable op: the
//! same as `permute` + `contiguous`, but a cache-friendly copy (`kernels::conv::layout`)
//! instead of candle's strided element-by-element one, which made preparing the official
//! weights take seconds.

use candle_core::{CpuStorage, Layout, Result, Shape, Tensor};

use crate::kernels::conv::layout as kernel;
pub(crate) use crate::kernels::conv::layout::WeightLayout;
use crate::ops::c_order;
use candle_core::backend::BackendStorage;

/// A weight in the kernels' (out, kh, kw, in) layout (differentiable like `permute` +
/// `contiguous`).
pub(crate) fn to_ohwi(w: &Tensor, layout: WeightLayout) -> Result<Tensor> {
    w.apply_op1(ToOhwi(layout))
}

struct ToOhwi(WeightLayout);

impl candle_core::CustomOp1 for ToOhwi {
    fn name(&self) -> &'static str {
        "to-ohwi"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let dims = l.shape().dims4()?;
        let (a, b, kh, kw) = dims;
        let (cout, cin) = match self.0 {
            WeightLayout::Conv => (a, b),
            WeightLayout::Transposed => (b, a),
        };
        // f32, or a half-precision resident weight kept in its own dtype.
        let out = match s {
            CpuStorage::F32(w) => CpuStorage::F32(kernel::to_ohwi(&c_order(w, l), dims, self.0).0),
            CpuStorage::F16(w) => CpuStorage::F16(kernel::to_ohwi(&c_order(w, l), dims, self.0).0),
            CpuStorage::BF16(w) => {
                CpuStorage::BF16(kernel::to_ohwi(&c_order(w, l), dims, self.0).0)
            }
            other => candle_core::bail!(
                "weight relayout: the weight must be f32, f16 or bf16, got {:?}",
                other.dtype()
            ),
        };
        Ok((out, Shape::from((cout, kh, kw, cin))))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        // (out, kh, kw, in) back to the PyTorch layout.
        let g = match self.0 {
            WeightLayout::Conv => grad.permute((0, 3, 1, 2))?,
            WeightLayout::Transposed => grad.permute((3, 0, 1, 2))?,
        };
        Ok(Some(g.contiguous()?))
    }
}
