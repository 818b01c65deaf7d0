//! The LayerNorm kernel (`ops::layer_norm`): rows in blocks per rayon task, statistics in f64
//! (two passes: mean, then centred variance, as PyTorch), `(x - mean) * rstd` scaled and
//! shifted with one fused multiply-add.

use crate::kernels::elementwise::rows_per_task;
use crate::kernels::float::Float;
use crate::kernels::simd::multiversion;
use rayon::prelude::*;

multiversion! {
    #[simd(avx2)]
    /// LayerNorm of the rows of `x` (each `w.len()` long) into `out`.
    fn layer_norm_rows<T: Float>(out: &mut [T], x: &[T], w: &[T], b: &[T], eps: f64) {
        let n = w.len();
        for (o, x) in out.chunks_exact_mut(n).zip(x.chunks_exact(n)) {
            let mean = x.iter().map(|v| v.to_f64()).sum::<f64>() / n as f64;
            let var = x
                .iter()
                .map(|v| {
                    let d = v.to_f64() - mean;
                    d * d
                })
                .sum::<f64>()
                / n as f64;
            let rstd = 1.0 / (var + eps).sqrt();
            let (mean, rstd) = (T::from_f64(mean), T::from_f64(rstd));
            for (((o, &x), &w), &b) in o.iter_mut().zip(x).zip(w).zip(b) {
                *o = ((x - mean) * rstd).fma(w, b);
            }
        }
    }
}

/// LayerNorm over rows of `w.len()`: `y = (x - mean) / sqrt(var + eps) * w + b`.
pub(crate) fn layer_norm<T: Float>(x: &[T], w: &[T], b: &[T], eps: f64) -> Vec<T> {
    let n = w.len();
    let mut out = vec![T::zero(); x.len()];
    let chunk = rows_per_task(n) * n;
    out.par_chunks_mut(chunk)
        .zip(x.par_chunks(chunk))
        .for_each(|(out, x)| layer_norm_rows(out, x, w, b, eps));
    out
}
