//! Half-precision weights widened to f32 for one call of a kernel: the layers that keep their
//! weight matrices in f16 or bf16 (`weights::Resident`) hand them here right before the gemm
//! that reads them, so only one layer's f32 copy exists at a time.
//!
//! Every f16 and bf16 value is exactly an f32 value: widening rounds nothing. The conversion
//! is the `half` crate's slice conversion (F16C instructions where the CPU has them, found by
//! the crate's own run-time check; a shift for bf16), in parallel blocks.

use half::slice::HalfFloatSliceExt;
use rayon::prelude::*;

/// Values per parallel block: large enough that the thread hand-off is negligible.
const BLOCK: usize = 1 << 16;

/// `src` (f16 or bf16) as f32.
pub(crate) fn to_f32<H: Sync>(src: &[H]) -> Vec<f32>
where
    [H]: HalfFloatSliceExt,
{
    let mut out = vec![0f32; src.len()];
    if src.len() <= BLOCK {
        // Small slices (a thread's rows in `linear_half`) stay on this thread.
        src.convert_to_f32_slice(&mut out);
    } else {
        out.par_chunks_mut(BLOCK)
            .zip(src.par_chunks(BLOCK))
            .for_each(|(d, s)| s.convert_to_f32_slice(d));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use half::{bf16, f16};

    #[test]
    fn widening_is_exact_across_blocks() {
        let n = 2 * BLOCK + 77;
        let values: Vec<f32> = (0..n).map(|i| (i as f32 - 5000.0) * 1.37e-3).collect();
        let h: Vec<f16> = values.iter().map(|&v| f16::from_f32(v)).collect();
        let b: Vec<bf16> = values.iter().map(|&v| bf16::from_f32(v)).collect();
        let (wh, wb) = (to_f32(&h), to_f32(&b));
        assert_eq!(wh.len(), n);
        for i in 0..n {
            assert_eq!(wh[i], h[i].to_f32(), "f16 {i}");
            assert_eq!(wb[i], b[i].to_f32(), "bf16 {i}");
        }
        assert!(to_f32::<f16>(&[]).is_empty());
    }
}
