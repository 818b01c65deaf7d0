//! The bias-gradient sums of the backward passes (`sum(0)`, `sum((0, 2, 3))`): for f32 CPU
//! tensors by [`crate::kernels::sums`] (candle's values bit for bit, in a fraction of its
//! time: its generic reduction divides every element's index), else candle's own. The
//! results track no op: they are gradients, not differentiated again.

use candle_core::{CpuStorage, DType, Result, Storage, Tensor};

use crate::kernels::sums as kernel;
use crate::ops::c_order;

/// `t.sum(0)`.
pub(crate) fn sum_leading(t: &Tensor) -> Result<Tensor> {
    let dims = t.dims();
    let Some(&rows) = dims.first() else {
        return t.sum(0);
    };
    let cols = t.elem_count() / rows.max(1);
    match by_kernel(t, |v| kernel::sum_rows(v, rows, cols)) {
        Some(out) => Tensor::from_vec(out, &dims[1..], t.device()),
        None => t.sum(0),
    }
}

/// `t.sum((0, 2, 3))` of a 4-D tensor.
pub(crate) fn sum_channels(t: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = t.dims4()?;
    match by_kernel(t, |v| kernel::sum_channels(v, b, c, h * w)) {
        Some(out) => Tensor::from_vec(out, c, t.device()),
        None => t.sum((0, 2, 3)),
    }
}

/// `sum` on the values of an f32 CPU tensor in C order; `None` for any other tensor.
fn by_kernel(t: &Tensor, sum: impl FnOnce(&[f32]) -> Vec<f32>) -> Option<Vec<f32>> {
    if t.dtype() != DType::F32 {
        return None;
    }
    let (s, l) = t.storage_and_layout();
    match &*s {
        Storage::Cpu(CpuStorage::F32(v)) => Some(sum(&c_order(v, l))),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{DType, Device, Tensor};

    use super::*;

    /// candle's sums bit for bit, for contiguous and permuted inputs; other dtypes go to
    /// candle.
    #[test]
    fn the_sums_are_candles_for_every_layout() -> Result<()> {
        let dev = Device::Cpu;
        let t = Tensor::randn(0f32, 3.0, (3, 40, 21, 17), &dev)?;
        for x in [t.clone(), t.permute((0, 1, 3, 2))?, t.narrow(3, 2, 9)?] {
            for (a, b) in [
                (sum_channels(&x)?, x.sum((0, 2, 3))?),
                (sum_leading(&x)?, x.sum(0)?),
                (sum_leading(&x.flatten_to(1)?)?, x.flatten_to(1)?.sum(0)?),
            ] {
                assert_eq!(a.dims(), b.dims());
                let (a, b) = (
                    a.flatten_all()?.to_vec1::<f32>()?,
                    b.flatten_all()?.to_vec1::<f32>()?,
                );
                assert!(a.iter().zip(&b).all(|(p, q)| p.to_bits() == q.to_bits()));
            }
        }
        let d = t.to_dtype(DType::F64)?;
        assert_eq!(sum_channels(&d)?.dtype(), DType::F64);
        Ok(())
    }
}
