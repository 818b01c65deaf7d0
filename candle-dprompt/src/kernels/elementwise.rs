//! Elementwise kernels of the Swin blocks (`ops::elementwise`): exact GELU and the residual
//! add, one rayon task per block of elements; and the task sizing that the row kernels of
//! `kernels::norms` and `kernels::attention::softmax` share.

use crate::kernels::float::Float;
use crate::kernels::simd::multiversion;
use rayon::prelude::*;

/// Elements per rayon task (rows are grouped until a task has about this many).
pub(crate) const TASK_ELEMS: usize = 1 << 14;

/// Rows per rayon task for rows of `n` elements.
pub(crate) fn rows_per_task(n: usize) -> usize {
    (TASK_ELEMS / n.max(1)).max(1)
}

/// `a + b` elementwise.
pub(crate) fn add<T: Float>(a: &[T], b: &[T]) -> Vec<T> {
    let mut out = vec![T::zero(); a.len()];
    out.par_chunks_mut(TASK_ELEMS)
        .zip(a.par_chunks(TASK_ELEMS).zip(b.par_chunks(TASK_ELEMS)))
        .for_each(|(o, (a, b))| {
            for ((o, &a), &b) in o.iter_mut().zip(a).zip(b) {
                *o = a + b;
            }
        });
    out
}

multiversion! {
    #[simd(avx2)]
    /// `out = gelu(x)` elementwise.
    fn gelu_slice<T: Float>(out: &mut [T], x: &[T]) {
        let half = T::from_f64(0.5);
        let inv_sqrt2 = T::from_f64(std::f64::consts::FRAC_1_SQRT_2);
        for (o, &x) in out.iter_mut().zip(x) {
            *o = (T::one() + (x * inv_sqrt2).erf()) * half * x;
        }
    }
}

/// Exact (erf) GELU, `x * (1 + erf(x / sqrt 2)) / 2`, elementwise.
pub(crate) fn gelu<T: Float>(x: &[T]) -> Vec<T> {
    let mut out = vec![T::zero(); x.len()];
    out.par_chunks_mut(TASK_ELEMS)
        .zip(x.par_chunks(TASK_ELEMS))
        .for_each(|(o, x)| gelu_slice(o, x));
    out
}

multiversion! {
    #[simd(avx2)]
    /// `out = grad * gelu'(x)` elementwise (see [`gelu_backward`]).
    fn gelu_backward_slice<T: Float>(out: &mut [T], x: &[T], grad: &[T]) {
        let zero = T::zero();
        let one = T::one();
        let half = T::from_f64(0.5);
        let minus_half = T::from_f64(-0.5);
        let inv_sqrt2 = T::from_f64(std::f64::consts::FRAC_1_SQRT_2);
        let inv_sqrt_2pi =
            T::from_f64(0.5 * std::f64::consts::FRAC_2_SQRT_PI * std::f64::consts::FRAC_1_SQRT_2);
        for ((o, &x), &g) in out.iter_mut().zip(x).zip(grad) {
            let erf = (x * inv_sqrt2 + zero).erf();
            let cdf = (erf * one + one) * half + zero;
            let pdf = ((x * x) * minus_half + zero).exp() * inv_sqrt_2pi + zero;
            *o = g * (cdf + x * pdf);
        }
    }
}

/// `grad * gelu'(x)` with `gelu'(x) = Phi(x) + x * phi(x)`, in one parallel pass that repeats,
/// per element, the rounding of each candle op the formula was written with (`affine` as
/// `v * mul + add`, `sqr` as `v * v`; no fused multiply-add), but with this crate's erf and
/// exp ([`Float`]): in f64 those are candle's, so the values are the op-by-op formula's bit for
/// bit; in f32 they are the vectorised ones the forward uses (Abramowitz & Stegun's erf,
/// Cephes' exp), within a few 1e-7 of it. candle's f32 erf is libm's scalar `erff` (with two
/// scalar `expf` calls inside), which made this pass 20-30x the forward's GELU.
pub(crate) fn gelu_backward<T: Float>(x: &[T], grad: &[T]) -> Vec<T> {
    let mut out = vec![T::zero(); x.len()];
    out.par_chunks_mut(TASK_ELEMS)
        .zip(x.par_chunks(TASK_ELEMS).zip(grad.par_chunks(TASK_ELEMS)))
        .for_each(|(o, (x, g))| gelu_backward_slice(o, x, g));
    out
}

/// `off[b, q, h, l, p, xy] += refs[b, q, l, xy]` in place: the sampling locations of the
/// deformable attention from their offsets (`off` is `(rows, heads, levels, points, 2)` with
/// `rows = b * q`, `refs` `(rows, levels, 2)`). One rounding per element, as the broadcast add.
pub(crate) fn add_reference_points<T: Float>(
    off: &mut [T],
    refs: &[T],
    (heads, levels, points): (usize, usize, usize),
) {
    let per_row = heads * levels * points * 2;
    let rows_per = rows_per_task(per_row.max(1));
    off.par_chunks_mut(per_row * rows_per)
        .zip(refs.par_chunks(levels * 2 * rows_per))
        .for_each(|(off, refs)| {
            for (row, r) in off
                .chunks_exact_mut(per_row)
                .zip(refs.chunks_exact(levels * 2))
            {
                for head in row.chunks_exact_mut(levels * points * 2) {
                    for (level, r) in head.chunks_exact_mut(points * 2).zip(r.chunks_exact(2)) {
                        for xy in level.chunks_exact_mut(2) {
                            xy[0] += r[0];
                            xy[1] += r[1];
                        }
                    }
                }
            }
        });
}
