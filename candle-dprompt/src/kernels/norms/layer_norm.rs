//! The LayerNorm kernel (`ops::layer_norm`): rows in blocks per rayon task, statistics in f64
//! (two passes: mean, then centred variance, as PyTorch), `(x - mean) * rstd` scaled and
//! shifted with one fused multiply-add.

use crate::kernels::elementwise::rows_per_task;
use crate::kernels::float::{CandleScalar, Float};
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

/// What [`layer_norm_backward`] gives: the input gradient and the rows `grad * xhat` whose
/// column sums are the weight's gradient, each only where asked for.
pub(crate) struct LayerNormGrads<T> {
    pub dx: Option<Vec<T>>,
    pub grad_xhat: Option<Vec<T>>,
}

/// The backward of LayerNorm over rows of `w.len()` with the statistics recomputed as the
/// candle-op formula of `ops::layer_norm` does them (f32 means in candle's row-sum order, not
/// the forward's f64 ones), each element rounded as that formula's ops round it, so that the
/// values are its values bit for bit; rows in parallel. With `xhat = (x - mean) * rstd` and
/// `gw = grad * w`: `dx = ((gw - mean(gw)) - xhat * mean(gw * xhat)) * rstd`.
pub(crate) fn layer_norm_backward<T: CandleScalar>(
    x: &[T],
    w: &[T],
    grad: &[T],
    eps: f64,
    (want_dx, want_grad_xhat): (bool, bool),
) -> LayerNormGrads<T> {
    let n = w.len();
    if n == 0 || x.is_empty() {
        return LayerNormGrads {
            dx: want_dx.then(|| vec![T::zero(); x.len()]),
            grad_xhat: want_grad_xhat.then(|| vec![T::zero(); x.len()]),
        };
    }
    let chunk = rows_per_task(n) * n;
    let mut dx = vec![T::zero(); if want_dx { x.len() } else { 0 }];
    let mut gx = vec![T::zero(); if want_grad_xhat { x.len() } else { 0 }];
    // An output not asked for is one empty chunk per task, so that the zips stay aligned.
    let tasks = x.len().div_ceil(chunk);
    fn chunks<T>(v: &mut [T], chunk: usize, tasks: usize) -> Vec<&mut [T]> {
        match v.is_empty() {
            true => (0..tasks).map(|_| <&mut [T]>::default()).collect(),
            false => v.chunks_mut(chunk).collect(),
        }
    }
    chunks(&mut dx, chunk, tasks)
        .into_par_iter()
        .zip(chunks(&mut gx, chunk, tasks))
        .zip(x.par_chunks(chunk).zip(grad.par_chunks(chunk)))
        .for_each(|((dx, gx), (x, g))| layer_norm_backward_rows(x, w, g, eps, dx, gx));
    LayerNormGrads {
        dx: want_dx.then_some(dx),
        grad_xhat: want_grad_xhat.then_some(gx),
    }
}

fn layer_norm_backward_rows<T: CandleScalar>(
    x: &[T],
    w: &[T],
    g: &[T],
    eps: f64,
    dx: &mut [T],
    gx: &mut [T],
) {
    let n = w.len();
    let (zero, one) = (T::zero(), T::one());
    // `mean_keepdim` is `sum * (1 / n) + 0`, `+ eps` is `v * 1 + eps` (candle's `affine`).
    let inv_n = T::from_f64(1.0 / n as f64);
    let eps = T::from_f64(eps);
    let mean_of = |v: &[T]| T::candle_sum(v) * inv_n + zero;
    let (mut xhat, mut t) = (vec![zero; n], vec![zero; n]);
    for (row, (x, g)) in x.chunks_exact(n).zip(g.chunks_exact(n)).enumerate() {
        let mean = mean_of(x);
        for (c, &x) in xhat.iter_mut().zip(x) {
            *c = x - mean;
        }
        for (s, &c) in t.iter_mut().zip(&xhat) {
            *s = c * c;
        }
        let rstd = (mean_of(&t) * one + eps).candle_sqrt().candle_recip();
        for c in xhat.iter_mut() {
            *c *= rstd;
        }
        let at = row * n..(row + 1) * n;
        if !gx.is_empty() {
            for ((o, &g), &h) in gx[at.clone()].iter_mut().zip(g).zip(&xhat) {
                *o = g * h;
            }
        }
        if dx.is_empty() {
            continue;
        }
        let dx = &mut dx[at];
        for ((o, &g), &w) in dx.iter_mut().zip(g).zip(w) {
            *o = g * w;
        }
        let a = mean_of(dx);
        for ((s, &gw), &h) in t.iter_mut().zip(dx.iter()).zip(&xhat) {
            *s = gw * h;
        }
        let bb = mean_of(&t);
        for (o, &h) in dx.iter_mut().zip(&xhat) {
            *o = ((*o - a) - h * bb) * rstd;
        }
    }
}
