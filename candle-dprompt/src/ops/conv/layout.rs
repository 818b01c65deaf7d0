//! The weight relayout to the conv kernels' (out, kh, kw, in) as a differentiable op: the
//! same as `permute` + `contiguous`, but a cache-friendly copy (`kernels::conv::layout`)
//! instead of candle's strided element-by-element one, which made preparing the official
//! weights take seconds.

use candle_core::{CpuStorage, Layout, Result, Shape, Tensor};

use super::f32_slice;
use crate::kernels::conv::layout as kernel;
pub(crate) use crate::kernels::conv::layout::WeightLayout;
use crate::ops::c_order;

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
        let w = c_order(f32_slice(s, "weight")?, l);
        let (a, b, kh, kw) = l.shape().dims4()?;
        let (out, (cout, cin)) = kernel::to_ohwi(&w, (a, b, kh, kw), self.0);
        Ok((CpuStorage::F32(out), Shape::from((cout, kh, kw, cin))))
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
