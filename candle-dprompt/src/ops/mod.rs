//! Custom Candle ops with forward and backward passes, each with a tensor-op reference beside it.

pub mod bilinear;
pub mod deform_sampling;
pub mod l1_normalise;
pub mod propagation;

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
