//! The weight relayouts to the conv kernels' (out, kh, kw, in) as differentiable ops: the
//! same as `permute` (+ `flip`) + `contiguous`, but cache-friendly copies
//! (`kernels::conv::layout`, `kernels::strided_copy`) instead of candle's strided
//! element-by-element one, which made preparing the official weights take seconds.

use candle_core::{CpuStorage, Layout, Result, Shape, Tensor};

use crate::kernels::conv::layout as kernel;
pub(crate) use crate::kernels::conv::layout::WeightLayout;
use crate::kernels::strided_copy::{strided_copy, View4};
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
        // A permuted view (the transposed conv's input gradient hands its weight over as one)
        // is read once through the composed strides, not made contiguous first and then
        // relaid out.
        let view = match l.is_contiguous() {
            true => None,
            false => {
                let st = l.stride();
                let (s_out, s_in) = match self.0 {
                    WeightLayout::Conv => (st[0], st[1]),
                    WeightLayout::Transposed => (st[1], st[0]),
                };
                let strides = [s_out, st[2], st[3], s_in];
                match View4::of(&[cout, kh, kw, cin], &strides, l.start_offset()) {
                    Some(v) => Some(v),
                    None => candle_core::bail!("weight relayout: strides {st:?} out of range"),
                }
            }
        };
        fn relaid<T: Copy + Default + Send + Sync>(
            w: &[T],
            l: &Layout,
            dims: (usize, usize, usize, usize),
            layout: WeightLayout,
            view: Option<View4>,
        ) -> Vec<T> {
            match view {
                Some(v) => strided_copy(w, v),
                None => kernel::to_ohwi(&c_order(w, l), dims, layout).0,
            }
        }
        // f32, or a half-precision resident weight kept in its own dtype.
        let out = match s {
            CpuStorage::F32(w) => CpuStorage::F32(relaid(w, l, dims, self.0, view)),
            CpuStorage::F16(w) => CpuStorage::F16(relaid(w, l, dims, self.0, view)),
            CpuStorage::BF16(w) => CpuStorage::BF16(relaid(w, l, dims, self.0, view)),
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
        Ok(Some(crate::ops::contiguous_gradient(&g)?))
    }
}

/// A stride-1 `ConvTranspose2d` weight `(in, out, k, k)` as the weight of the equivalent conv
/// in the kernels' layout: `(out, k, k, in)` with both kernel axes reversed, `v[o, a, b, i] =
/// w[i, o, k-1-a, k-1-b]`, read from `w`'s layout as it is (the input gradient of a conv
/// passes its weight here as a permuted view) in one blocked copy (differentiable like
/// `flip` + `permute` + `contiguous`, which took four passes of candle's strided copy).
pub(crate) fn to_flipped_ohwi(w: &Tensor) -> Result<Tensor> {
    w.apply_op1(ToFlippedOhwi)
}

struct ToFlippedOhwi;

impl candle_core::CustomOp1 for ToFlippedOhwi {
    fn name(&self) -> &'static str {
        "to-flipped-ohwi"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (cin, cout, kh, kw) = l.shape().dims4()?;
        let st = l.stride();
        let signed = |i: usize| isize::try_from(st[i]).map_err(candle_core::Error::wrap);
        let (s_in, s_out, s_y, s_x) = (signed(0)?, signed(1)?, signed(2)?, signed(3)?);
        // The last tap of each kernel axis first.
        let offset = l.start_offset() as isize + (kh as isize - 1) * s_y + (kw as isize - 1) * s_x;
        let view = View4 {
            dims: [cout, kh, kw, cin],
            strides: [s_out, -s_y, -s_x, s_in],
            offset: usize::try_from(offset).map_err(candle_core::Error::wrap)?,
        };
        let out = match s {
            CpuStorage::F32(w) => CpuStorage::F32(strided_copy(w, view)),
            CpuStorage::F16(w) => CpuStorage::F16(strided_copy(w, view)),
            CpuStorage::BF16(w) => CpuStorage::BF16(strided_copy(w, view)),
            CpuStorage::F64(w) => CpuStorage::F64(strided_copy(w, view)),
            other => candle_core::bail!(
                "flipped weight relayout: the weight must be a float tensor, got {:?}",
                other.dtype()
            ),
        };
        Ok((out, Shape::from((cout, kh, kw, cin))))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        // (out, k, k, in) back to (in, out, k, k), the kernel axes reversed again.
        // (Rarely run: the conv backward that uses this op is not differentiated again.)
        let g = grad.permute((3, 0, 1, 2))?.contiguous()?.flip(&[2, 3])?;
        Ok(Some(g))
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{DType, Device, Tensor, Var};

    use super::*;

    /// `relayout` equals candle's `composed` on every view, f32 and f16 (bit for bit: a pure
    /// copy), and so does its gradient.
    fn assert_relayout_is(
        relayout: impl Fn(&Tensor) -> Result<Tensor>,
        composed: impl Fn(&Tensor) -> Result<Tensor>,
        views: &[Tensor],
    ) -> Result<()> {
        for w in views {
            for dtype in [DType::F32, DType::F16] {
                let w = w.to_dtype(dtype)?;
                let (a, b) = (relayout(&w)?, composed(&w)?);
                assert_eq!(a.dims(), b.dims());
                let diff = (a.to_dtype(DType::F64)? - b.to_dtype(DType::F64)?)?;
                assert_eq!(diff.abs()?.max_all()?.to_scalar::<f64>()?, 0.0);
            }
            let v = Var::from_tensor(&w.contiguous()?)?;
            let up = Tensor::randn(0f32, 1.0, composed(w)?.dims(), w.device())?;
            let ga = (relayout(v.as_tensor())? * &up)?.sum_all()?.backward()?;
            let gb = (composed(v.as_tensor())? * &up)?.sum_all()?.backward()?;
            let (ga, gb) = (ga.get(&v).expect("grad"), gb.get(&v).expect("grad"));
            assert_eq!((ga - gb)?.abs()?.max_all()?.to_scalar::<f32>()?, 0.0);
        }
        Ok(())
    }

    #[test]
    fn the_flipped_relayout_is_candles_composition_and_so_is_its_gradient() -> Result<()> {
        let dev = Device::Cpu;
        // Contiguous and as the conv backward hands it over (a permuted OHWI weight), with an
        // offset.
        let ohwi = Tensor::randn(0f32, 1.0, (1, 19, 3, 3, 21), &dev)?.get(0)?;
        let views = [
            Tensor::randn(0f32, 1.0, (21, 19, 3, 3), &dev)?,
            ohwi.permute((0, 3, 1, 2))?,
            ohwi.permute((0, 3, 1, 2))?.narrow(1, 2, 17)?,
        ];
        // `flip` + `permute` + `contiguous` with candle's ops.
        let composed = |w: &Tensor| {
            w.contiguous()?
                .flip(&[2, 3])?
                .permute((1, 2, 3, 0))?
                .contiguous()
        };
        assert_relayout_is(to_flipped_ohwi, composed, &views)
    }

    /// `to_ohwi` of a contiguous weight and of the permuted views a conv backward hands over
    /// (with an offset, and large enough for the strided copy's far-stride block), both
    /// layouts: candle's `permute` + `contiguous`.
    #[test]
    fn the_relayout_of_any_view_is_candles_permute_and_so_is_its_gradient() -> Result<()> {
        let dev = Device::Cpu;
        let ohwi = Tensor::randn(0f32, 1.0, (1, 37, 3, 3, 300), &dev)?.get(0)?;
        let views = [
            Tensor::randn(0f32, 1.0, (29, 300, 3, 3), &dev)?,
            ohwi.permute((3, 0, 1, 2))?,
            ohwi.permute((3, 0, 1, 2))?.narrow(1, 2, 33)?,
            ohwi.permute((0, 3, 1, 2))?,
        ];
        for layout in [WeightLayout::Conv, WeightLayout::Transposed] {
            let composed = |w: &Tensor| match layout {
                WeightLayout::Conv => w.permute((0, 2, 3, 1))?.contiguous(),
                WeightLayout::Transposed => w.permute((1, 2, 3, 0))?.contiguous(),
            };
            assert_relayout_is(|w| to_ohwi(w, layout), composed, &views)?;
        }
        Ok(())
    }
}
