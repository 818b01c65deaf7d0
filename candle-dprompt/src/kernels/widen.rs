//! Half-precision weights widened to f32 for one call of a kernel: the layers that keep their
//! weight matrices in f16 or bf16 (`weights::Resident`) hand them here right before the gemm
//! that reads them, so only one layer's f32 copy exists at a time.
//!
//! Every f16 and bf16 value is exactly an f32 value: widening rounds nothing. f16 is widened
//! by the F16C instruction, 8 values at a time, where the kernels run at AVX2 or above
//! (`simd::level`; every such CPU has F16C), else by the `half` crate's scalar one; bf16 by a
//! 16-bit shift (a plain loop, vectorised by the compiler). Beyond one block, in parallel
//! blocks. (The `half` crate's own slice conversion calls a function per 8 values.) A new
//! f32 vector is written once, not zeroed first.

use std::mem::MaybeUninit;

use half::{bf16, f16};
use rayon::prelude::*;

#[cfg(target_arch = "x86_64")]
use crate::kernels::simd::{level, SimdLevel};

/// Values per parallel block: large enough that the thread hand-off is negligible.
const BLOCK: usize = 1 << 16;

/// A half-precision weight element: f16 or bf16.
pub(crate) trait Half: Copy + Send + Sync + 'static {
    /// Writes every element of `dst` (the same length as `src`): `src` as f32, on this thread.
    fn widen_run(src: &[Self], dst: &mut [MaybeUninit<f32>]);
}

impl Half for f16 {
    fn widen_run(src: &[f16], dst: &mut [MaybeUninit<f32>]) {
        assert_eq!(src.len(), dst.len(), "widen: lengths");
        #[cfg(target_arch = "x86_64")]
        if level() >= SimdLevel::Avx2 {
            // SAFETY: the level guarantees AVX2 and F16C (`simd::detect`).
            return unsafe { f16_run_f16c(src, dst) };
        }
        for (d, s) in dst.iter_mut().zip(src) {
            d.write(s.to_f32());
        }
    }
}

impl Half for bf16 {
    fn widen_run(src: &[bf16], dst: &mut [MaybeUninit<f32>]) {
        assert_eq!(src.len(), dst.len(), "widen: lengths");
        #[cfg(target_arch = "x86_64")]
        if level() >= SimdLevel::Avx2 {
            // SAFETY: the level guarantees AVX2.
            return unsafe { bf16_run_avx2(src, dst) };
        }
        bf16_run(src, dst);
    }
}

/// f16 to f32 with `vcvtph2ps`, 8 values at a time; the tail one by one.
///
/// # Safety
/// The CPU must have AVX2 and F16C; `dst.len() == src.len()`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,f16c")]
unsafe fn f16_run_f16c(src: &[f16], dst: &mut [MaybeUninit<f32>]) {
    use std::arch::x86_64::{__m128i, _mm256_cvtph_ps, _mm256_storeu_ps, _mm_loadu_si128};
    let (heads, tail) = src.as_chunks::<8>();
    let (out_heads, out_tail) = dst.as_chunks_mut::<8>();
    for (h, o) in heads.iter().zip(out_heads) {
        // SAFETY: 8 f16 (16 bytes) read, 8 f32 (32 bytes) written, both unaligned loads and
        // stores inside the two chunks.
        unsafe {
            _mm256_storeu_ps(
                o.as_mut_ptr().cast::<f32>(),
                _mm256_cvtph_ps(_mm_loadu_si128(h.as_ptr().cast::<__m128i>())),
            )
        };
    }
    for (d, s) in out_tail.iter_mut().zip(tail) {
        d.write(s.to_f32());
    }
}

/// bf16 to f32: the 16 bits are the f32's upper half.
#[inline(always)]
fn bf16_run(src: &[bf16], dst: &mut [MaybeUninit<f32>]) {
    for (d, s) in dst.iter_mut().zip(src) {
        d.write(f32::from_bits(u32::from(s.to_bits()) << 16));
    }
}

/// [`bf16_run`] built with AVX2.
///
/// # Safety
/// The CPU must have AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn bf16_run_avx2(src: &[bf16], dst: &mut [MaybeUninit<f32>]) {
    bf16_run(src, dst)
}

/// `src` (f16 or bf16) as f32, in a new vector (written once, never zeroed first).
pub(crate) fn to_f32<H: Half>(src: &[H]) -> Vec<f32> {
    let mut out = Vec::with_capacity(src.len());
    widen_uninit(src, &mut out.spare_capacity_mut()[..src.len()]);
    // SAFETY: `widen_uninit` wrote every one of the first src.len() elements.
    unsafe { out.set_len(src.len()) };
    out
}

/// `dst = src` widened (the same length): in parallel blocks beyond one block.
pub(crate) fn widen_into<H: Half>(src: &[H], dst: &mut [f32]) {
    // SAFETY: the same memory seen as possibly uninitialised; only f32 values are written to
    // it, so it stays initialised.
    let dst = unsafe { &mut *(dst as *mut [f32] as *mut [MaybeUninit<f32>]) };
    widen_uninit(src, dst);
}

/// Writes every element of `dst` (the same length as `src`), in parallel blocks beyond one.
fn widen_uninit<H: Half>(src: &[H], dst: &mut [MaybeUninit<f32>]) {
    if src.len() <= BLOCK {
        H::widen_run(src, dst);
    } else {
        dst.par_chunks_mut(BLOCK)
            .zip(src.par_chunks(BLOCK))
            .for_each(|(d, s)| H::widen_run(s, d));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use half::{bf16, f16};

    #[test]
    fn widening_is_exact_across_blocks() {
        let n = 2 * BLOCK + 77;
        let mut values: Vec<f32> = (0..n).map(|i| (i as f32 - 5000.0) * 1.37e-3).collect();
        // Special values: infinities, NaN, signed zeros, f16 subnormals and overflow.
        let special = [
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
            -0.0,
            3e-7,
            -6e-8,
            1e6,
        ];
        values[..special.len()].copy_from_slice(&special);
        let h: Vec<f16> = values.iter().map(|&v| f16::from_f32(v)).collect();
        let b: Vec<bf16> = values.iter().map(|&v| bf16::from_f32(v)).collect();
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let want_h: Vec<f32> = h.iter().map(|v| v.to_f32()).collect();
        let want_b: Vec<f32> = b.iter().map(|v| v.to_f32()).collect();
        for lvl in crate::kernels::simd::forced_level::available() {
            // One block, and every tail length, on this thread at this level.
            for len in [BLOCK, 1, 7, 8, 9, 23] {
                let (mut dh, mut db) = (vec![0f32; len], vec![0f32; len]);
                crate::kernels::simd::forced_level::with(lvl, || {
                    widen_into(&h[..len], &mut dh);
                    widen_into(&b[..len], &mut db);
                });
                assert_eq!(bits(&dh), bits(&want_h[..len]), "f16 {lvl:?} {len}");
                assert_eq!(bits(&db), bits(&want_b[..len]), "bf16 {lvl:?} {len}");
            }
        }
        // Across blocks, in parallel.
        assert_eq!(bits(&to_f32(&h)), bits(&want_h));
        assert_eq!(bits(&to_f32(&b)), bits(&want_b));
        assert!(to_f32::<f16>(&[]).is_empty());
    }
}
