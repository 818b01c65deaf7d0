//! Custom Candle ops with forward and backward passes, each with a tensor-op reference beside
//! it: the `CustomOp` wrappers (shape and dtype checks, `cpu_fwd` / `bwd`, the fallback to
//! the reference off the CPU) over the loops of [`crate::kernels`].

pub mod attention;
pub mod batch_norm;
pub mod bilinear;
pub mod constant;
pub(crate) mod conv;
pub mod deform_sampling;
pub mod elementwise;
pub mod layer_norm;
pub mod linear;
pub mod softmax;
pub(crate) mod sums;

use candle_core::{bail, Layout, Result};
use std::borrow::Cow;

use crate::kernels::strided_copy::{strided_copy, View4};

/// The values of `data` under `layout` in C order: borrowed when contiguous, gathered
/// otherwise (any rank, strides, offsets and broadcasts; up to four axes by the blocked
/// [`crate::kernels::strided_copy`]).
pub(crate) fn c_order<'a, T: Copy + Send + Sync>(data: &'a [T], layout: &Layout) -> Cow<'a, [T]> {
    if let Some((start, end)) = layout.contiguous_offsets() {
        return Cow::Borrowed(&data[start..end]);
    }
    let view = View4::of(layout.dims(), layout.stride(), layout.start_offset());
    if let Some(view) = view {
        return Cow::Owned(strided_copy(data, view));
    }
    let (dims, stride) = (layout.dims(), layout.stride());
    let n = layout.shape().elem_count();
    let mut out = Vec::with_capacity(n);
    let mut index = vec![0usize; dims.len()];
    let mut offset = layout.start_offset();
    for _ in 0..n {
        out.push(data[offset]);
        for k in (0..dims.len()).rev() {
            index[k] += 1;
            offset += stride[k];
            if index[k] < dims[k] {
                break;
            }
            offset -= stride[k] * dims[k];
            index[k] = 0;
        }
    }
    Cow::Owned(out)
}

/// Whether `t` is a half-precision (f16 / bf16) tensor.
pub(crate) fn is_half(t: &candle_core::Tensor) -> bool {
    matches!(
        t.dtype(),
        candle_core::DType::F16 | candle_core::DType::BF16
    )
}

/// The elements of a contiguous layout in its storage; an error naming `what` otherwise (the
/// ops make their inputs contiguous before they run).
pub(crate) fn contiguous_slice<'a, T>(
    data: &'a [T],
    layout: &Layout,
    what: &str,
) -> Result<&'a [T]> {
    match layout.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => bail!("{what}: inputs must be contiguous, got {layout:?}"),
    }
}

/// A kernel over two operands of one float type, for [`float_pair`].
pub(crate) trait PairKernel {
    fn run<T: crate::kernels::float::CandleScalar>(&self, a: &[T], b: &[T]) -> Vec<T>;
}

/// `kernel` on two f32 or two f64 CPU operands in C order (`what` names the op in the error
/// for any other pair of dtypes).
pub(crate) fn float_pair(
    what: &str,
    (s1, l1): (&candle_core::CpuStorage, &Layout),
    (s2, l2): (&candle_core::CpuStorage, &Layout),
    kernel: &impl PairKernel,
) -> Result<candle_core::CpuStorage> {
    use candle_core::backend::BackendStorage;
    use candle_core::CpuStorage;
    Ok(match (s1, s2) {
        (CpuStorage::F32(a), CpuStorage::F32(b)) => {
            CpuStorage::F32(kernel.run(&c_order(a, l1), &c_order(b, l2)))
        }
        (CpuStorage::F64(a), CpuStorage::F64(b)) => {
            CpuStorage::F64(kernel.run(&c_order(a, l1), &c_order(b, l2)))
        }
        _ => bail!(
            "{what}: unsupported dtypes ({:?}, {:?}); f32 or f64",
            s1.dtype(),
            s2.dtype()
        ),
    })
}

/// [`float_pair`] on two operands of one shape (`what: shapes .. and ..` otherwise).
pub(crate) fn same_shape_pair(
    what: &str,
    a: (&candle_core::CpuStorage, &Layout),
    b: (&candle_core::CpuStorage, &Layout),
    kernel: &impl PairKernel,
) -> Result<candle_core::CpuStorage> {
    if a.1.dims() != b.1.dims() {
        bail!("{what}: shapes {:?} and {:?}", a.1.dims(), b.1.dims());
    }
    float_pair(what, a, b, kernel)
}

/// `t.contiguous()` for a gradient: an f32 / f64 CPU tensor is gathered by
/// [`c_order`]'s blocked copy (candle's strided copy walks one element at a time), as a new
/// tensor that tracks no op; any other by candle.
pub(crate) fn contiguous_gradient(t: &candle_core::Tensor) -> Result<candle_core::Tensor> {
    use candle_core::{CpuStorage, Storage, Tensor};
    if t.is_contiguous() {
        return Ok(t.clone());
    }
    let gathered =
        {
            let (s, l) = t.storage_and_layout();
            match &*s {
                Storage::Cpu(CpuStorage::F32(v)) => Some(c_order(v, l).into_owned())
                    .map(|v| Tensor::from_vec(v, t.shape(), t.device())),
                Storage::Cpu(CpuStorage::F64(v)) => Some(c_order(v, l).into_owned())
                    .map(|v| Tensor::from_vec(v, t.shape(), t.device())),
                _ => None,
            }
        };
    gathered.unwrap_or_else(|| t.contiguous())
}

/// Test support: a tensor of `shape` with values uniform in `[lo, hi)` from a tiny LCG (keeps
/// the unit tests free of RNG crates and reproducible), f64.
#[cfg(test)]
pub(crate) fn test_tensor(shape: &[usize], seed: u64, lo: f64, hi: f64) -> candle_core::Tensor {
    let n: usize = shape.iter().product();
    let mut s = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    let v: Vec<f64> = (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            lo + (hi - lo) * ((s >> 11) as f64 / (1u64 << 53) as f64)
        })
        .collect();
    candle_core::Tensor::from_vec(v, shape, &candle_core::Device::Cpu).expect("test tensor")
}

/// Test support: the largest absolute difference of two tensors of any float dtype, infinite
/// where either side has a NaN (which a tensor `max` would skip).
#[cfg(test)]
pub(crate) fn max_diff(a: &candle_core::Tensor, b: &candle_core::Tensor) -> f64 {
    use candle_core::DType;
    let [a, b] = [a, b].map(|t| t.to_dtype(DType::F64).expect("f64"));
    let diffs = a
        .sub(&b)
        .and_then(|d| d.flatten_all())
        .and_then(|d| d.to_vec1::<f64>())
        .expect("max diff");
    diffs.iter().fold(0.0, |m: f64, &x| {
        if x.is_nan() {
            f64::INFINITY
        } else {
            m.max(x.abs())
        }
    })
}

#[cfg(test)]
mod tests {
    use candle_core::{DType, Device, Tensor};

    /// The blocked gather is candle's `contiguous` value for value (a copy), for permuted,
    /// narrowed and broadcast f32 / f64 views, and tracks no op.
    #[test]
    fn a_contiguous_gradient_is_candles_contiguous_copy() -> candle_core::Result<()> {
        let t = Tensor::randn(0f32, 1.0, (3, 5, 4, 6), &Device::Cpu)?;
        for dtype in [DType::F32, DType::F64] {
            let t = t.to_dtype(dtype)?;
            for v in [
                t.permute((0, 3, 1, 2))?,
                t.permute((3, 0, 1, 2))?,
                t.narrow(2, 1, 2)?,
                t.narrow(0, 1, 1)?.broadcast_as((2, 3, 5, 4, 6))?,
            ] {
                let ours = super::contiguous_gradient(&v)?;
                assert!(ours.is_contiguous());
                assert!(!ours.track_op());
                let (a, b) = (
                    ours.flatten_all()?.to_dtype(DType::F64)?.to_vec1::<f64>()?,
                    v.contiguous()?
                        .flatten_all()?
                        .to_dtype(DType::F64)?
                        .to_vec1::<f64>()?,
                );
                assert_eq!(a, b);
            }
        }
        Ok(())
    }
}
