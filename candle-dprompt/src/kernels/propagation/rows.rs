//! Row primitives of the propagation kernels: `out += a * b`, `out = a * b` and the
//! re-imposition over slices; a multiply and an add, each rounded, at every level.

use crate::kernels::float::Float;
use crate::kernels::simd::multiversion;

multiversion! {
    #[simd(avx2)]
    /// `out[i] += a[i] * b[i]` over the common length.
    #[inline]
    pub(crate) fn fma<T: Float>(out: &mut [T], a: &[T], b: &[T]) {
        for ((o, &x), &y) in out.iter_mut().zip(a).zip(b) {
            *o += x * y;
        }
    }
}

multiversion! {
    #[simd(avx2)]
    /// `out[i] = a[i] * b[i]` over the common length.
    #[inline]
    pub(crate) fn mul<T: Float>(out: &mut [T], a: &[T], b: &[T]) {
        for ((o, &x), &y) in out.iter_mut().zip(a).zip(b) {
            *o = x * y;
        }
    }
}

/// `out[i] = imposed[i] + keep[i] * out[i]`: the sparse re-imposition, in place.
pub(crate) fn reimpose_in_place<T: Float>(out: &mut [T], imposed: &[T], keep: &[T]) {
    for ((o, &a), &k) in out.iter_mut().zip(imposed).zip(keep) {
        *o = a + k * *o;
    }
}

/// `out = imposed + keep * x`, elementwise.
pub(crate) fn reimpose<T: Float>(out: &mut [T], imposed: &[T], keep: &[T], x: &[T]) {
    out.copy_from_slice(imposed);
    fma(out, keep, x);
}
