//! `relu(y + r)`, the end of a ResNet BasicBlock (`nn::fast_conv::add_relu`): in place at
//! inference ([`add_relu_in_place`], no backward: used only where nothing is tracked), and as
//! one differentiable op in training ([`add_relu`]).

use candle_core::{bail, CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use crate::kernels::float::CandleScalar;
use crate::ops::{c_order, same_shape_pair, PairKernel};

use crate::kernels::conv as kernels;

/// `y <- relu(y + r)` in `y`'s storage: both contiguous f32 CPU tensors of one shape, `y` not
/// shared and neither tracked (the caller checks).
pub(crate) fn add_relu_in_place(y: &Tensor, r: &Tensor) -> Result<()> {
    y.inplace_op2(r, &AddReluInPlace)
}

/// `dst = max(dst + src, 0)` in place (no backward: used only where nothing is tracked).
struct AddReluInPlace;

impl candle_core::InplaceOp2 for AddReluInPlace {
    fn name(&self) -> &'static str {
        "add-relu-in-place"
    }

    fn cpu_fwd(
        &self,
        dst: &mut CpuStorage,
        dl: &Layout,
        src: &CpuStorage,
        sl: &Layout,
    ) -> Result<()> {
        let (CpuStorage::F32(d), CpuStorage::F32(s)) = (dst, src) else {
            bail!("add_relu: f32 only")
        };
        let (Some((d0, d1)), Some((s0, s1))) = (dl.contiguous_offsets(), sl.contiguous_offsets())
        else {
            bail!("add_relu: contiguous tensors only")
        };
        if d1 - d0 != s1 - s0 {
            bail!("add_relu: sizes differ")
        }
        kernels::add_relu_slices(&mut d[d0..d1], &s[s0..s1]);
        Ok(())
    }
}

/// `relu(y + r)` for two tensors of one shape, differentiable in both: candle's `add` then
/// `relu` (`(y + r).max(0)`, the same roundings) as one node. candle's pair was two nodes,
/// each of whose inputs got a zeroed gradient and an add, and `relu`'s backward four more
/// passes (`zeros_like`, `ge`, `to_dtype`, `mul`); here the backward recomputes `y + r` from
/// the inputs (which the graph keeps anyway) and gives both `grad * (y + r >= 0)`, candle's
/// values. Off the CPU, or for other dtypes, candle's two ops.
pub(crate) fn add_relu(y: &Tensor, r: &Tensor) -> Result<Tensor> {
    let fused = y.dims() == r.dims()
        && y.dtype() == r.dtype()
        && matches!(y.dtype(), candle_core::DType::F32 | candle_core::DType::F64)
        && y.device().is_cpu()
        && r.device().is_cpu();
    match fused {
        true => y.apply_op2(r, AddRelu),
        false => y.add(r)?.relu(),
    }
}

/// Elements per rayon task.
const CHUNK: usize = 1 << 15;

struct AddRelu;

impl PairKernel for AddRelu {
    /// `(y + r).max(0)`, candle's `add` then `relu`.
    fn run<T: CandleScalar>(&self, y: &[T], r: &[T]) -> Vec<T> {
        let mut out = vec![T::zero(); y.len()];
        out.par_chunks_mut(CHUNK)
            .zip(y.par_chunks(CHUNK).zip(r.par_chunks(CHUNK)))
            .for_each(|(o, (y, r))| {
                for ((o, &y), &r) in o.iter_mut().zip(y).zip(r) {
                    *o = (y + r).candle_max(T::zero());
                }
            });
        out
    }
}

impl CustomOp2 for AddRelu {
    fn name(&self) -> &'static str {
        "add-relu"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let out = same_shape_pair("add_relu", (s1, l1), (s2, l2), self)?;
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        y: &Tensor,
        r: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        fn run<T: CandleScalar>(y: &[T], r: &[T], g: &[T]) -> Vec<T> {
            let mut out = vec![T::zero(); y.len()];
            out.par_chunks_mut(CHUNK)
                .zip(
                    y.par_chunks(CHUNK)
                        .zip(r.par_chunks(CHUNK).zip(g.par_chunks(CHUNK))),
                )
                .for_each(|(o, (y, (r, g)))| {
                    for (((o, &y), &r), &g) in o.iter_mut().zip(y).zip(r).zip(g) {
                        // candle's relu gradient: the mask `arg >= 0` as 1 or 0, times `grad`.
                        let mask = if y + r >= T::zero() {
                            T::one()
                        } else {
                            T::zero()
                        };
                        *o = g * mask;
                    }
                });
            out
        }
        if !y.track_op() && !r.track_op() {
            return Ok((None, None));
        }
        if grad.dims() != y.dims() {
            bail!("add_relu: gradient {:?} for {:?}", grad.dims(), y.dims());
        }
        let d = {
            let (ys, yl) = y.storage_and_layout();
            let (rs, rl) = r.storage_and_layout();
            let (gs, gl) = grad.storage_and_layout();
            use candle_core::Storage::Cpu;
            match (&*ys, &*rs, &*gs) {
                (Cpu(CpuStorage::F32(a)), Cpu(CpuStorage::F32(b)), Cpu(CpuStorage::F32(g))) => {
                    let v = run(&c_order(a, yl), &c_order(b, rl), &c_order(g, gl));
                    Tensor::from_vec(v, y.shape(), y.device())?
                }
                (Cpu(CpuStorage::F64(a)), Cpu(CpuStorage::F64(b)), Cpu(CpuStorage::F64(g))) => {
                    let v = run(&c_order(a, yl), &c_order(b, rl), &c_order(g, gl));
                    Tensor::from_vec(v, y.shape(), y.device())?
                }
                _ => bail!("add_relu: the gradient's dtype {:?} differs", grad.dtype()),
            }
        };
        Ok((y.track_op().then(|| d.clone()), r.track_op().then_some(d)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};

    /// Values and both gradients equal candle's `(y + r).relu()` (zeros, sums exactly 0, NaN
    /// and a transposed input included), f32 and f64; an input that tracks nothing gets none.
    #[test]
    fn the_fused_add_relu_is_candles_add_then_relu() -> Result<()> {
        let dev = Device::Cpu;
        let mut yv = Tensor::randn(0f64, 1.0, 6 * 50, &dev)?.to_vec1::<f64>()?;
        let mut rv = Tensor::randn(0f64, 1.0, 6 * 50, &dev)?.to_vec1::<f64>()?;
        for (i, (a, b)) in [
            (0.0, 0.0),
            (-0.0, 0.0),
            (1.5, -1.5),
            (-2.0, 2.0),
            (f64::NAN, 1.0),
        ]
        .into_iter()
        .enumerate()
        {
            (yv[i], rv[i]) = (a, b);
        }
        let y = Tensor::from_vec(yv, (6, 50), &dev)?;
        let r = Tensor::from_vec(rv, (50, 6), &dev)?.t()?;
        let up = Tensor::randn(0f64, 1.0, (6, 50), &dev)?;
        let vals = |t: &Tensor| -> Result<Vec<f64>> {
            t.flatten_all()?.to_dtype(DType::F64)?.to_vec1::<f64>()
        };
        let same = |a: &[f64], b: &[f64]| {
            a.iter()
                .zip(b)
                .all(|(a, b)| a.to_bits() == b.to_bits() || (a == b) || (a.is_nan() && b.is_nan()))
        };
        for dtype in [DType::F32, DType::F64] {
            let (yv, rv) = (
                Var::from_tensor(&y.to_dtype(dtype)?)?,
                Var::from_tensor(&r.to_dtype(dtype)?.t()?.contiguous()?.t()?)?,
            );
            let up = up.to_dtype(dtype)?;
            let ours = add_relu(yv.as_tensor(), rv.as_tensor())?;
            let theirs = yv.as_tensor().add(rv.as_tensor())?.relu()?;
            assert!(same(&vals(&ours)?, &vals(&theirs)?), "{dtype:?} values");
            let go = (ours * &up)?.sum_all()?.backward()?;
            let gt = (theirs * &up)?.sum_all()?.backward()?;
            for v in [yv.as_tensor(), rv.as_tensor()] {
                let (a, b) = (go.get(v).expect("ours"), gt.get(v).expect("candle's"));
                assert!(same(&vals(a)?, &vals(b)?), "{dtype:?} gradient");
            }
            let frozen = r.to_dtype(dtype)?;
            let g = add_relu(yv.as_tensor(), &frozen)?.sum_all()?.backward()?;
            assert!(g.get(yv.as_tensor()).is_some() && g.get(&frozen).is_none());
        }
        assert!(add_relu(&y, &y.narrow(1, 0, 5)?).is_err());
        Ok(())
    }
}
