//! Softmax kernels: the row softmax the window attention applies in place, and the softmax
//! over the last dim (`ops::softmax`). Max-subtracted, with [`softmax_exp`] flushing terms
//! below `e^-80` to 0; the maximum and the sum reduce over eight interleaved lanes (a fixed
//! order, the same at every SIMD level), so that the loops vectorise.

use crate::kernels::elementwise::rows_per_task;
use crate::kernels::float::Float;
use crate::kernels::simd::multiversion;
use rayon::prelude::*;

/// `e^d` for a max-subtracted softmax logit `d <= 0`, flushed to 0 below `d = -80`. With
/// the row's maximum contributing 1 to the sum, every probability is then 0 or at least
/// `e^-80 / N`, a normal float: subnormal probabilities (the `-100` mask makes many) cost a
/// microcode assist per multiply in the following product. The flushed terms are below
/// `1.8e-35` of the row sum.
#[inline(always)]
pub(crate) fn softmax_exp<T: Float>(d: T) -> T {
    if d < T::from_f64(-80.0) {
        T::zero()
    } else {
        d.exp()
    }
}

/// Partial results per lane of the reductions below: one AVX2 vector of f32.
const LANES: usize = 8;

/// `max(x)` over eight interleaved partial maxima, so that the loop vectorises (a single
/// running maximum is a serial dependency). `x` must not be empty.
#[inline(always)]
pub(crate) fn max_of<T: Float>(x: &[T]) -> T {
    let mut acc = [x[0]; LANES];
    let mut chunks = x.chunks_exact(LANES);
    for c in &mut chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a = a.maximum(v);
        }
    }
    let tail = chunks.remainder().iter().fold(acc[0], |m, &v| m.maximum(v));
    acc.iter().fold(tail, |m, &v| m.maximum(v))
}

/// `sum(x)` over eight interleaved partial sums (vectorises; the order of the additions
/// differs from a serial sum by rounding only).
#[inline(always)]
pub(crate) fn sum_of<T: Float>(x: &[T]) -> T {
    let mut acc = [T::zero(); LANES];
    let mut chunks = x.chunks_exact(LANES);
    for c in &mut chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a += v;
        }
    }
    let tail = chunks.remainder().iter().fold(T::zero(), |s, &v| s + v);
    acc.iter().fold(tail, |s, &v| s + v)
}

/// Softmax of one row in place: max-subtracted, [`softmax_exp`], normalised. Each step is a
/// separate (vectorising) loop.
#[inline(always)]
pub(crate) fn softmax_in_place<T: Float>(row: &mut [T]) {
    let max = max_of(row);
    for v in row.iter_mut() {
        *v = softmax_exp(*v - max);
    }
    let inv = T::one() / sum_of(row);
    for v in row.iter_mut() {
        *v *= inv;
    }
}

multiversion! {
    #[simd(avx2)]
    /// Softmax of the rows of `x` (each `n` long) into `out`.
    fn softmax_rows<T: Float>(out: &mut [T], x: &[T], n: usize) {
        for (o, x) in out.chunks_exact_mut(n).zip(x.chunks_exact(n)) {
            o.copy_from_slice(x);
            softmax_in_place(o);
        }
    }
}

/// Softmax over rows of `n` (`n >= 1`).
pub(crate) fn softmax_last_dim<T: Float>(x: &[T], n: usize) -> Vec<T> {
    let mut out = vec![T::zero(); x.len()];
    let chunk = rows_per_task(n) * n;
    out.par_chunks_mut(chunk)
        .zip(x.par_chunks(chunk))
        .for_each(|(out, x)| softmax_rows(out, x, n));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lane_reductions() {
        for n in [1usize, 7, 8, 9, 49, 64] {
            let x: Vec<f64> = (0..n).map(|i| ((i * 37) % 11) as f64 - 5.0).collect();
            let want_max = x.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            assert_eq!(max_of(&x), want_max, "n = {n}");
            assert_eq!(sum_of(&x), x.iter().sum::<f64>(), "n = {n}");
        }
    }
}
