//! What a weights file's tensors hold, checked before the model uses them: a tensor the model
//! asks for must be stored as a float type it accepts ([`is_model_float`]: F32, F16, BF16,
//! F64; an I32 tensor would otherwise be converted to numbers and used), and, unless the scan
//! is turned off ([`set_value_scan`]), hold no NaN or infinity ([`count_non_finite`]).
//!
//! The scan reads each tensor's stored bits once (the exponent field of every element) from
//! the memory map: on the official-size NYU file (1.31 GB of f32, warm in the page cache) it
//! took 0.33 s of one core, and `DepthCompleter::load` 2.46 s with it against 2.21 s without
//! (docs/input-safety.md has the measurement and how to repeat it).

use std::sync::atomic::{AtomicBool, Ordering};

use candle_core::DType;

static SCAN: AtomicBool = AtomicBool::new(true);

/// Turns the NaN/infinity scan of the weights read from now on on or off (on by default; the
/// CLI's `--skip-weight-scan` turns it off). The dtype check always runs.
pub fn set_value_scan(on: bool) {
    SCAN.store(on, Ordering::Relaxed);
}

/// Whether weights are scanned for NaN and infinity ([`set_value_scan`]).
pub fn value_scan() -> bool {
    SCAN.load(Ordering::Relaxed)
}

/// The stored dtypes a model's weights may have (converted to the compute dtype on load).
pub fn is_model_float(dtype: DType) -> bool {
    matches!(dtype, DType::F32 | DType::F16 | DType::BF16 | DType::F64)
}

/// `(count, first flat index)` of the NaN and infinite elements of little-endian `bytes`
/// stored as the float `dtype`; `None` when every element is finite (or `dtype` is not a
/// float). An element is non-finite when its exponent bits are all ones.
pub fn count_non_finite(dtype: DType, bytes: &[u8]) -> Option<(usize, usize)> {
    fn scan<const N: usize>(bytes: &[u8], bad: impl Fn([u8; N]) -> bool) -> Option<(usize, usize)> {
        let mut count = 0usize;
        let mut first = None;
        for (i, c) in bytes.chunks_exact(N).enumerate() {
            let mut a = [0u8; N];
            a.copy_from_slice(c);
            if bad(a) {
                count += 1;
                first.get_or_insert(i);
            }
        }
        first.map(|f| (count, f))
    }
    match dtype {
        DType::F32 => scan::<4>(bytes, |a| {
            u32::from_le_bytes(a) & 0x7f80_0000 == 0x7f80_0000
        }),
        DType::F64 => scan::<8>(bytes, |a| {
            u64::from_le_bytes(a) & 0x7ff0_0000_0000_0000 == 0x7ff0_0000_0000_0000
        }),
        DType::F16 => scan::<2>(bytes, |a| u16::from_le_bytes(a) & 0x7c00 == 0x7c00),
        DType::BF16 => scan::<2>(bytes, |a| u16::from_le_bytes(a) & 0x7f80 == 0x7f80),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn non_finite_elements_are_counted_in_every_float_type() {
        let f32s: Vec<u8> = [1.0f32, f32::NAN, 3.0, f32::INFINITY, -0.0, f32::MAX]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        assert_eq!(count_non_finite(DType::F32, &f32s), Some((2, 1)));
        let f64s: Vec<u8> = [f64::NEG_INFINITY, 2.0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        assert_eq!(count_non_finite(DType::F64, &f64s), Some((1, 0)));
        let f16s: Vec<u8> = [0x3c00u16, 0x7c00, 0x7e00, 0x7bff]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        assert_eq!(count_non_finite(DType::F16, &f16s), Some((2, 1)));
        let bf16s: Vec<u8> = [0x3f80u16, 0x7f7f, 0xff80]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        assert_eq!(count_non_finite(DType::BF16, &bf16s), Some((1, 2)));
        assert_eq!(count_non_finite(DType::F32, &1.5f32.to_le_bytes()), None);
        assert!(is_model_float(DType::BF16) && !is_model_float(DType::I32));
    }
}
