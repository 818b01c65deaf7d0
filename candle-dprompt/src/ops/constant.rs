//! `x + c` and `x * c` where `c` is a constant of the graph (a dropout mask, a positional
//! encoding, the output gradient a recomputed segment's surrogate is weighted by).
//!
//! candle's backward gives both operands of a binary op a gradient, constants included, and a
//! constant's gradient (as large as `x`) stays in the gradient store until the backward ends,
//! since no node ever takes it: at the neck's conv level of a 240x1216 fine-tuning step that
//! was three maps of 150 MB in the segment with the step's highest peak. These ops give `c`
//! no gradient, and compute the same values as candle's `broadcast_add` / `broadcast_mul`
//! (one IEEE operation per element), so nothing else changes. Where `x` tracks no op
//! (inference) or `c` does (a trained positional embedding) they are candle's ops.
//!
//! [`linear_constant_weight`] is candle-nn's `Linear::forward` with a frozen weight: candle's
//! matmul backward also computes the weight's gradient (`x^T @ grad`, a product as large as
//! the forward's) for a weight that tracks nothing; this one computes only the input's.

use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::{float_pair, same_shape_pair, PairKernel};
use crate::kernels::float::CandleScalar;
use crate::ops::sums::sum_leading;

/// `x + c`, `c` broadcast to `x`'s shape; no gradient for `c` when it tracks no op.
pub fn add_constant(x: &Tensor, c: &Tensor) -> Result<Tensor> {
    with_constant(x, c, Kind::Add)
}

/// `x * c`, `c` broadcast to `x`'s shape; no gradient for `c` when it tracks no op.
pub fn mul_constant(x: &Tensor, c: &Tensor) -> Result<Tensor> {
    with_constant(x, c, Kind::Mul)
}

/// `sum(x * c)` over every element, `c` a constant of `x`'s shape: `mul_constant(x, c)` then
/// `sum_all` (the products summed in candle's order, so the same value) as one node, whose
/// backward gives `x` `grad * c` (the same values) and `c` nothing. The pair kept the products
/// alive for the backward and gave them a zeroed gradient and an add, each as large as `x`
/// (the surrogate `sum <output, output gradient>` of a recomputed segment). Where `x` tracks no
/// op or `c` does, or off the CPU: the pair.
pub fn dot_constant(x: &Tensor, c: &Tensor) -> Result<Tensor> {
    let fused = !c.track_op()
        && x.track_op()
        && x.device().is_cpu()
        && x.dims() == c.dims()
        && x.dtype() == c.dtype()
        && matches!(x.dtype(), candle_core::DType::F32 | candle_core::DType::F64);
    match fused {
        true => x.apply_op2(c, DotConstant),
        false => mul_constant(x, c)?.sum_all(),
    }
}

struct DotConstant;

impl PairKernel for DotConstant {
    /// The products, then candle's sum of them.
    fn run<T: CandleScalar>(&self, x: &[T], c: &[T]) -> Vec<T> {
        let products = apply(Kind::Mul, x, c);
        vec![T::candle_sum(&products)]
    }
}

impl CustomOp2 for DotConstant {
    fn name(&self) -> &'static str {
        "dot-constant"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let out = same_shape_pair("dot-constant", (s1, l1), (s2, l2), self)?;
        Ok((out, Shape::from(())))
    }

    fn bwd(
        &self,
        _x: &Tensor,
        c: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        // candle's `sum_all` backward broadcasts `grad`; `mul`'s then multiplies it by `c`.
        Ok((Some(c.broadcast_mul(grad)?), None))
    }
}

/// candle-nn's `Linear::forward` (`x @ w^T`, then `+ bias` broadcast) for `x` `(..., k)`,
/// `w` `(n, k)`: the same calls on the same layouts, so the same values, but with a weight
/// that tracks no op the backward computes no gradient for it (candle's matmul computes both
/// operands'). A tracked weight, or an `x` that is not contiguous or tracks nothing: candle-nn's
/// layer.
pub fn linear_constant_weight(x: &Tensor, w: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    let dims = x.dims();
    let (&k, _) = match dims.split_last() {
        Some(split) => split,
        None => bail!("linear: a scalar input"),
    };
    if w.track_op()
        || !x.track_op()
        || !x.is_contiguous()
        || !x.device().is_cpu()
        || !(2..=4).contains(&dims.len())
    {
        let layer = candle_nn::Linear::new(w.clone(), bias.cloned());
        return candle_core::Module::forward(&layer, x);
    }
    let (_, k2) = w.dims2()?;
    if k != k2 {
        bail!(
            "linear: input {dims:?} and weight {:?} do not fit",
            w.dims()
        );
    }
    // `x` as it is: the op reads it as its `(M, K)` rows (reshapes in the graph would each
    // cost the backward a zeroed gradient and an add).
    let y = x.apply_op1(MatmulConstant { w: w.clone() })?;
    match bias {
        Some(b) => add_bias(&y, b),
        None => Ok(y),
    }
}

/// `y + b` for `y` `(..., n)`, `b` `(n)`: candle's `broadcast_add` (the same one rounding per
/// element), with the bias gradient summed by [`sum_leading`] (candle's sum bit for bit, without
/// its per-element index division, which made the MSDA's bias sums a sixth of the backward's
/// main-thread time at 228x304).
fn add_bias(y: &Tensor, b: &Tensor) -> Result<Tensor> {
    let n = y.dim(candle_core::D::Minus1)?;
    if b.dims() != [n] || !y.device().is_cpu() || !y.is_contiguous() || !b.track_op() {
        return y.broadcast_add(b);
    }
    y.apply_op2(&b.contiguous()?, BiasAdd)
}

struct BiasAdd;

impl PairKernel for BiasAdd {
    /// `y + b` per row of `b.len()`.
    fn run<T: CandleScalar>(&self, y: &[T], b: &[T]) -> Vec<T> {
        let mut out = y.to_vec();
        out.par_chunks_mut(b.len() * (1usize << 15).div_ceil(b.len()))
            .for_each(|o| {
                for row in o.chunks_exact_mut(b.len()) {
                    for (o, &b) in row.iter_mut().zip(b) {
                        *o += b;
                    }
                }
            });
        out
    }
}

impl CustomOp2 for BiasAdd {
    fn name(&self) -> &'static str {
        "add-bias"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let n = l2.shape().elem_count();
        if n == 0 || l1.dims().last() != Some(&n) {
            bail!("add-bias: bias {:?} for {:?}", l2.dims(), l1.dims());
        }
        let out = float_pair("add-bias", (s1, l1), (s2, l2), self)?;
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        _y: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let gb = match b.track_op() {
            true => Some(sum_leading(&grad.reshape(((), b.elem_count()))?)?),
            false => None,
        };
        Ok((Some(grad.clone()), gb))
    }
}

/// `x @ w^T` for 2-D `x`, by candle's own CPU matmul on the layouts candle-nn gives it.
struct MatmulConstant {
    w: Tensor,
}

impl candle_core::CustomOp1 for MatmulConstant {
    fn name(&self) -> &'static str {
        "matmul-constant-weight"
    }

    /// candle-nn's contiguous path: `x` as `(M, K)` rows (the same layout its reshape gives),
    /// times `w^T`, out as `(..., N)`.
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (lead, k) = match l.dims().split_last() {
            Some((&k, lead)) if !lead.is_empty() && l.is_contiguous() => (lead, k),
            _ => bail!("linear: input layout {l:?}, expected contiguous (..., K)"),
        };
        let m: usize = lead.iter().product();
        let rows = Layout::contiguous_with_offset((m, k), l.start_offset());
        let wt = self.w.t()?;
        let n = wt.dim(1)?;
        let (ws, wl) = wt.storage_and_layout();
        let candle_core::Storage::Cpu(ws) = &*ws else {
            bail!("linear: the weight is not on the CPU")
        };
        let out = s.matmul(ws, (1, m, n, k), &rows, wl)?;
        Ok((out, Shape::from([lead, &[n]].concat())))
    }

    /// candle's matmul backward for the input: `grad @ (w^T)^T` on the `(M, N)` rows.
    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let n = self.w.dim(0)?;
        let dx = grad.reshape(((), n))?.matmul(&self.w.t()?.t()?)?;
        Ok(Some(dx.reshape(x.shape())?))
    }
}

#[derive(Debug, Clone, Copy)]
enum Kind {
    Add,
    Mul,
}

fn with_constant(x: &Tensor, c: &Tensor, kind: Kind) -> Result<Tensor> {
    let candle = |x: &Tensor, c: &Tensor| match kind {
        Kind::Add => x.broadcast_add(c),
        Kind::Mul => x.broadcast_mul(c),
    };
    if c.track_op() || !x.track_op() || !x.device().is_cpu() {
        return candle(x, c);
    }
    let c = c.broadcast_as(x.shape())?;
    x.apply_op2(&c, ConstantOp(kind))
}

struct ConstantOp(Kind);

impl PairKernel for ConstantOp {
    fn run<T: CandleScalar>(&self, x: &[T], c: &[T]) -> Vec<T> {
        apply(self.0, x, c)
    }
}

fn apply<T: candle_core::WithDType>(kind: Kind, x: &[T], c: &[T]) -> Vec<T> {
    let mut out = Vec::with_capacity(x.len());
    const CHUNK: usize = 1 << 15;
    out.spare_capacity_mut()[..x.len()]
        .par_chunks_mut(CHUNK)
        .zip(x.par_chunks(CHUNK).zip(c.par_chunks(CHUNK)))
        .for_each(|(o, (x, c))| {
            for ((o, &x), &c) in o.iter_mut().zip(x).zip(c) {
                o.write(match kind {
                    Kind::Add => x + c,
                    Kind::Mul => x * c,
                });
            }
        });
    // SAFETY: every one of the x.len() elements was written above.
    unsafe { out.set_len(x.len()) };
    out
}

impl CustomOp2 for ConstantOp {
    fn name(&self) -> &'static str {
        match self.0 {
            Kind::Add => "add-constant",
            Kind::Mul => "mul-constant",
        }
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let out = same_shape_pair("constant operand", (s1, l1), (s2, l2), self)?;
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        _x: &Tensor,
        c: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let gx = match self.0 {
            Kind::Add => grad.clone(),
            Kind::Mul => grad.mul(c)?,
        };
        Ok((Some(gx), None))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};

    fn bits(t: &Tensor) -> Vec<u64> {
        let v: Vec<f64> = t
            .flatten_all()
            .and_then(|t| t.to_dtype(DType::F64))
            .and_then(|t| t.to_vec1())
            .expect("values");
        v.into_iter().map(f64::to_bits).collect()
    }

    /// Values and the gradient of `x` are candle's bit for bit (f32, a broadcast constant,
    /// more elements than one chunk), the constant gets none, and a tracked `c` still gets its
    /// own (candle's op).
    #[test]
    fn constant_operands_match_candle_and_get_no_gradient() -> Result<()> {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (3, 20000, 2), &dev)?)?;
        let c = Tensor::randn(0f32, 1.0, (1, 20000, 2), &dev)?;
        let upstream = Tensor::randn(0f32, 1.0, (3, 20000, 2), &dev)?;
        for (ours, theirs) in [
            (
                add_constant as fn(&Tensor, &Tensor) -> Result<Tensor>,
                Tensor::broadcast_add as fn(&Tensor, &Tensor) -> Result<Tensor>,
            ),
            (mul_constant, Tensor::broadcast_mul),
        ] {
            let y = ours(x.as_tensor(), &c)?;
            let want = theirs(x.as_tensor(), &c)?;
            assert_eq!(bits(&y), bits(&want));
            let g = y.mul(&upstream)?.sum_all()?.backward()?;
            let gw = want.mul(&upstream)?.sum_all()?.backward()?;
            let gx = g.get(x.as_tensor()).expect("x's gradient");
            assert_eq!(bits(gx), bits(gw.get(x.as_tensor()).expect("candle's")));
            // candle's store holds one more gradient: the constant's (of its broadcast).
            assert!(g.get(&c).is_none(), "the constant got a gradient");
            assert_eq!(g.get_ids().count() + 1, gw.get_ids().count());
            // A tracked c is not a constant: candle's op, both gradients.
            let cv = Var::from_tensor(&c)?;
            let g = ours(x.as_tensor(), cv.as_tensor())?.sum_all()?.backward()?;
            assert!(g.get(cv.as_tensor()).is_some());
        }
        // Outside autodiff: candle's op, the same values.
        let y = mul_constant(&x.as_tensor().detach(), &c)?;
        assert_eq!(bits(&y), bits(&x.as_tensor().broadcast_mul(&c)?));
        Ok(())
    }

    /// candle-nn's `Linear` bit for bit, values and the input's gradient (3-D input, a bias
    /// that trains), with no gradient computed for a frozen weight; a trained weight still
    /// gets one.
    #[test]
    fn a_constant_weight_linear_is_candle_nns_without_the_weight_gradient() -> Result<()> {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (2, 300, 48), &dev)?)?;
        let w = Tensor::randn(0f32, 0.2, (40, 48), &dev)?;
        let b = Var::from_tensor(&Tensor::randn(0f32, 1.0, 40, &dev)?)?;
        let upstream = Tensor::randn(0f32, 1.0, (2, 300, 40), &dev)?;
        let ours = linear_constant_weight(x.as_tensor(), &w, Some(b.as_tensor()))?;
        let layer = candle_nn::Linear::new(w.clone(), Some(b.as_tensor().clone()));
        let theirs = candle_core::Module::forward(&layer, x.as_tensor())?;
        assert_eq!(bits(&ours), bits(&theirs));
        let g = ours.mul(&upstream)?.sum_all()?.backward()?;
        let gw = theirs.mul(&upstream)?.sum_all()?.backward()?;
        for t in [x.as_tensor(), b.as_tensor()] {
            assert_eq!(
                bits(g.get(t).expect("ours")),
                bits(gw.get(t).expect("candle's"))
            );
        }
        // candle's store also holds the weight's (of its transpose).
        assert_eq!(g.get_ids().count() + 1, gw.get_ids().count());
        let wv = Var::from_tensor(&w)?;
        let g = linear_constant_weight(x.as_tensor(), wv.as_tensor(), None)?
            .sum_all()?
            .backward()?;
        assert!(
            g.get(wv.as_tensor()).is_some(),
            "a trained weight lost its gradient"
        );
        // A shape that does not fit is an error.
        assert!(linear_constant_weight(x.as_tensor(), &w.t()?, None).is_err());
        Ok(())
    }

    /// `dot_constant` is `mul_constant` then `sum_all`: the same value and the same gradient
    /// for `x`, bit for bit (f32, f64, a transposed `x`), none for `c`, one node.
    #[test]
    fn a_constant_dot_is_mul_then_sum_all() -> Result<()> {
        let dev = Device::Cpu;
        for dtype in [DType::F32, DType::F64] {
            let base = Tensor::randn(0f64, 1.0, (30, 17), &dev)?.to_dtype(dtype)?;
            let c = Tensor::randn(0f64, 1.0, (17, 30), &dev)?.to_dtype(dtype)?;
            let x = Var::from_tensor(&base)?;
            let xt = x.as_tensor().t()?;
            let ours = (dot_constant(&xt, &c)? * 3.0)?;
            let theirs = (mul_constant(&xt, &c)?.sum_all()? * 3.0)?;
            assert_eq!(ours.dims(), theirs.dims());
            assert_eq!(bits(&ours), bits(&theirs));
            let (go, gt) = (ours.backward()?, theirs.backward()?);
            assert_eq!(
                bits(go.get(x.as_tensor()).expect("ours")),
                bits(gt.get(x.as_tensor()).expect("candle's"))
            );
            assert!(go.get(&c).is_none());
        }
        let x = Var::from_tensor(&Tensor::zeros(3, DType::F32, &dev)?)?;
        assert!(dot_constant(x.as_tensor(), &Tensor::zeros(4, DType::F32, &dev)?).is_err());
        Ok(())
    }
}
