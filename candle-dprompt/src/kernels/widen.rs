//! Half-precision weights widened to f32 for one call of a kernel: the layers that keep their
//! weight matrices in f16 or bf16 (`weights::Resident`) hand them here right before the gemm
//! that reads them, so only one layer's f32 copy exists at a time.
//!
//! Every f16 and bf16 value is exactly an f32 value: widening rounds nothing. The conversion
//! is the `half` crate's slice conversion (F16C instructions where the CPU has them, found by
//! the crate's own run-time check; a shift for bf16), in parallel blocks.

use half::slice::HalfFloatSliceExt;
use half::{bf16, f16};
use rayon::prelude::*;

/// Values per parallel block: large enough that the thread hand-off is negligible.
const BLOCK: usize = 1 << 16;

/// `src` as f32.
pub(crate) fn f16_to_f32(src: &[f16]) -> Vec<f32> {
    widen(src, |s, d| s.convert_to_f32_slice(d))
}

/// `src` as f32.
pub(crate) fn bf16_to_f32(src: &[bf16]) -> Vec<f32> {
    widen(src, |s, d| s.convert_to_f32_slice(d))
}

fn widen<H: Sync>(src: &[H], convert: impl Fn(&[H], &mut [f32]) + Sync) -> Vec<f32> {
    let mut out = Vec::with_capacity(src.len());
    // No zero fill first: every element is written by `convert` (one pass over the memory
    // instead of two). Small slices (a thread's rows in `linear_half`) stay on this thread.
    let spare = &mut out.spare_capacity_mut()[..src.len()];
    let convert_uninit = |s: &[H], d: &mut [std::mem::MaybeUninit<f32>]| {
        d.fill(std::mem::MaybeUninit::new(0.0));
        // SAFETY: just initialised; MaybeUninit<f32> has f32's layout.
        let d = unsafe { &mut *(d as *mut [std::mem::MaybeUninit<f32>] as *mut [f32]) };
        convert(s, d)
    };
    if src.len() <= BLOCK {
        convert_uninit(src, spare);
    } else {
        spare
            .par_chunks_mut(BLOCK)
            .zip(src.par_chunks(BLOCK))
            .for_each(|(d, s)| convert_uninit(s, d));
    }
    // SAFETY: every element was written above.
    unsafe { out.set_len(src.len()) };
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn widening_is_exact_across_blocks() {
        let n = 2 * BLOCK + 77;
        let values: Vec<f32> = (0..n).map(|i| (i as f32 - 5000.0) * 1.37e-3).collect();
        let h: Vec<f16> = values.iter().map(|&v| f16::from_f32(v)).collect();
        let b: Vec<bf16> = values.iter().map(|&v| bf16::from_f32(v)).collect();
        let (wh, wb) = (f16_to_f32(&h), bf16_to_f32(&b));
        assert_eq!(wh.len(), n);
        for i in 0..n {
            assert_eq!(wh[i], h[i].to_f32(), "f16 {i}");
            assert_eq!(wb[i], b[i].to_f32(), "bf16 {i}");
        }
        assert!(f16_to_f32(&[]).is_empty());
    }
}
