//! What every metric checks and converts first: equal (B, 1, H, W) shapes, finite values,
//! the values as f64 and a threshold as the ground truth's dtype sees it.

use crate::{Error, Result};
use candle_core::{DType, Device, Tensor};

/// Shapes checked, values as f64, threshold as the gt dtype sees it.
pub(super) fn prepare(
    pred: &Tensor,
    gt: &Tensor,
    t_valid: f64,
) -> Result<(Vec<f64>, Vec<f64>, f64)> {
    check_shapes(pred, gt)?;
    let p = to_f64_vec(pred)?;
    let g = to_f64_vec(gt)?;
    check_values(&p, &g)?;
    Ok((p, g, in_dtype(t_valid, gt.dtype())?))
}

pub(super) fn check_shapes(pred: &Tensor, gt: &Tensor) -> Result<(usize, usize, usize)> {
    if pred.dims() != gt.dims() {
        return Err(Error::ShapeMismatch {
            what: "metrics: gt vs pred".to_string(),
            expected: pred.dims().to_vec(),
            got: gt.dims().to_vec(),
        });
    }
    match *pred.dims() {
        [b, 1, h, w] => Ok((b, h, w)),
        _ => Err(Error::BadShape {
            what: "metrics: pred".to_string(),
            got: pred.dims().to_vec(),
            why: "expected (B, 1, H, W)".to_string(),
        }),
    }
}

/// Equal lengths and finite values (a NaN would silently poison or vanish from a metric).
pub(super) fn check_values(pred: &[f64], gt: &[f64]) -> Result<()> {
    if pred.len() != gt.len() {
        return Err(Error::ShapeMismatch {
            what: "metrics: gt vs pred values".to_string(),
            expected: vec![pred.len()],
            got: vec![gt.len()],
        });
    }
    for (what, v) in [("pred", pred), ("gt", gt)] {
        if let Some(index) = v.iter().position(|x| !x.is_finite()) {
            return Err(Error::InvalidDepth {
                what: what.to_string(),
                value: v[index],
                index,
            });
        }
    }
    Ok(())
}

pub(super) fn to_f64_vec(t: &Tensor) -> Result<Vec<f64>> {
    Ok(t.detach()
        .to_dtype(DType::F64)?
        .flatten_all()?
        .to_vec1::<f64>()?)
}

/// A threshold rounded to `dtype`, as an f32 tensor compared with a Python float sees it.
pub(super) fn in_dtype(x: f64, dtype: DType) -> Result<f64> {
    if !dtype.is_float() {
        return Ok(x);
    }
    Ok(Tensor::new(x, &Device::Cpu)?
        .to_dtype(dtype)?
        .to_dtype(DType::F64)?
        .to_scalar::<f64>()?)
}
