//! The k x k stencil row kernels shared by the propagation ops: [`gather_row`] and
//! [`gather_row_padded`] (a step's forward, `gather`), [`scatter_row`] (the transposed step,
//! `scatter`) and [`guide_grad_row`] (the guide gradient over all steps, `guide_grad`).
//!
//! Each kernel computes one output row. Interior columns (where every tap reads inside the
//! row) run in register tiles of `TILE` values accumulated over all taps and stored once; the
//! `r` columns at each edge and the tail take a clipped per-tap path. Each kernel is compiled
//! for AVX-512, AVX2 and the baseline (`kernels::simd::multiversion!`); the SIMD builds take
//! one fused multiply-add per product, the baseline a multiply and an add
//! (`kernels::float::madd`). Every build does the same multiply-adds per element in the same
//! order: the tile width changes which columns share a register, not the arithmetic.

mod gather;
mod guide_grad;
mod scatter;

pub(crate) use gather::{gather_row, gather_row_padded, padded_lead, padded_pitch};
pub(crate) use guide_grad::guide_grad_row;
pub(crate) use scatter::scatter_row;

use super::Dims;
use crate::kernels::float::{madd, Float};
use crate::kernels::simd::SimdLevel;

/// Register tile width: 8 vector registers of accumulators (AVX2: 64 f32 or 32 f64; AVX-512:
/// 128 or 64). AVX-512 halves the loads and multiply-adds issued, which pays where the guide
/// streams fast enough (KITTI widths); at NYU sizes both builds wait on the guide's loads
/// alike (docs/benchmarks.md, "Tuning decisions"). The rest of the interior runs in narrower
/// tiles, and only the edges take the clipped path.
const TILE_F32: usize = 64;
const TILE_F64: usize = 32;
const TILE_F32_512: usize = 128;
const TILE_F64_512: usize = 64;
const SMALL_TILE: usize = 8;

/// The widest register tile of a build for a `T` of `size` bytes: AVX-512's under AVX-512,
/// AVX2's in the AVX2 and baseline builds.
const fn tile(level: SimdLevel, size: usize) -> usize {
    match (level, size) {
        (SimdLevel::Avx512, 4) => TILE_F32_512,
        (SimdLevel::Avx512, _) => TILE_F64_512,
        (_, 4) => TILE_F32,
        _ => TILE_F64,
    }
}

/// Defines `pub(crate) fn $name<T>(args)` running `$impl::<T, TILE, FUSED>(args)` with the
/// tile for `T`'s size and the build: under AVX-512F or AVX2, with FMA (one fused
/// multiply-add per element), when the CPU has them, else the portable build.
macro_rules! kernel {
    ($(#[$doc:meta])* fn $name:ident => $impl:ident($($arg:ident: $ty:ty),* $(,)?)) => {
        $crate::kernels::simd::multiversion! {
            #[simd(avx512, avx2; per_level)]
            $(#[$doc])*
            pub(crate) fn $name<T: Float>($($arg: $ty),*) {
                if std::mem::size_of::<T>() == 4 {
                    $impl::<T, { super::tile(LEVEL, 4) }, { LEVEL.has_fma() }>($($arg),*)
                } else {
                    $impl::<T, { super::tile(LEVEL, 8) }, { LEVEL.has_fma() }>($($arg),*)
                }
            }
        }
    };
}
use kernel;

/// The interior of a row, `[r, w - r)`: the columns that read inside the row for every tap.
fn interior(d: Dims) -> (usize, usize) {
    let r = d.k / 2;
    let lo = r.min(d.w);
    (lo, lo.max(d.w.saturating_sub(r)))
}

/// `lo` rounded up to a multiple of a cache line's worth of `T` (at most `end`): when rows
/// start on cache lines (W * size_of::<T>() a multiple of 64, as at W = 304 and 1216), the
/// tiles' guide and output loads then never split a cache line. The columns skipped take the
/// clipped path, which computes the same values in the same order.
fn aligned<T: Float>(lo: usize, end: usize) -> usize {
    lo.next_multiple_of(64 / std::mem::size_of::<T>()).min(end)
}

/// The clipped columns of tap `dx` within `[a, b)`: `(lo, hi, src_lo)`, source = x + dx - r.
fn clipped(d: Dims, dx: usize, a: usize, b: usize) -> Option<(usize, usize, usize)> {
    let (lo, hi, src_lo) = d.columns(dx)?;
    let (lo2, hi2) = (lo.max(a), hi.min(b));
    (lo2 < hi2).then_some((lo2, hi2, src_lo + (lo2 - lo)))
}

/// `out += a * b`; with `FUSED` as one fused multiply-add per element ([`madd`]).
#[inline(always)]
fn fma_slice<T: Float, const FUSED: bool>(out: &mut [T], a: &[T], b: &[T]) {
    for ((o, &x), &y) in out.iter_mut().zip(a).zip(b) {
        *o = madd::<T, FUSED>(x, y, *o);
    }
}
