//! The train-mode BatchNorm kernels (`ops::batch_norm`): per-channel batch statistics of a
//! `(B, C, H, W)` map in f64 (two passes: mean, then centred variance, as PyTorch), the
//! normalisation with the activation fused, and its backward, one rayon task per channel.

use crate::kernels::float::Float;
use crate::nn::activation::Activation;
use rayon::prelude::*;

/// The layout of a `(B, C, H, W)` map: `batch` samples of `channels` planes of `plane` values.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Dims {
    pub batch: usize,
    pub channels: usize,
    pub plane: usize,
}

impl Dims {
    /// The values one channel holds (its statistics' count).
    pub fn per_channel(&self) -> usize {
        self.batch * self.plane
    }

    /// The planes of channel `c`, one per sample.
    fn planes<'a, T>(&self, x: &'a [T], c: usize) -> impl Iterator<Item = &'a [T]> {
        let (cs, p) = (self.channels * self.plane, self.plane);
        (0..self.batch).map(move |b| &x[b * cs + c * p..b * cs + (c + 1) * p])
    }
}

/// Per-channel mean and biased variance (f64).
pub(crate) fn channel_stats<T: Float>(x: &[T], d: Dims) -> Vec<(f64, f64)> {
    let n = d.per_channel().max(1) as f64;
    (0..d.channels)
        .into_par_iter()
        .map(|c| {
            let mean = d.planes(x, c).flatten().map(|v| v.to_f64()).sum::<f64>() / n;
            let var = d
                .planes(x, c)
                .flatten()
                .map(|v| (v.to_f64() - mean).powi(2))
                .sum::<f64>()
                / n;
            (mean, var)
        })
        .collect()
}

/// `act((x - mean) * rstd * gamma + beta)` with the per-channel `mean`, `rstd`.
pub(crate) fn forward<T: Float>(
    x: &[T],
    d: Dims,
    (mean, rstd): (&[f64], &[f64]),
    (gamma, beta): (&[T], &[T]),
    act: Option<Activation>,
) -> Vec<T> {
    let mut out = vec![T::zero(); x.len()];
    let p = d.plane;
    out.par_chunks_mut(p.max(1))
        .zip(x.par_chunks(p.max(1)))
        .enumerate()
        .for_each(|(i, (o, x))| {
            let c = i % d.channels;
            let (m, r) = (T::from_f64(mean[c]), T::from_f64(rstd[c]));
            for (o, &x) in o.iter_mut().zip(x) {
                *o = activate(((x - m) * r) * gamma[c] + beta[c], act);
            }
        });
    out
}

fn activate<T: Float>(y: T, act: Option<Activation>) -> T {
    match act {
        None => y,
        Some(Activation::Relu) => y.maximum(T::zero()),
        Some(Activation::LeakyRelu(s)) => match y > T::zero() {
            true => y,
            false => y * T::from_f64(s),
        },
        Some(Activation::Sigmoid) => T::one() / (T::one() + (T::zero() - y).exp()),
    }
}

/// The activation's derivative from its output `y`.
fn derivative<T: Float>(y: T, act: Option<Activation>) -> T {
    match act {
        None => T::one(),
        Some(Activation::Relu) => match y > T::zero() {
            true => T::one(),
            false => T::zero(),
        },
        Some(Activation::LeakyRelu(s)) => match y > T::zero() {
            true => T::one(),
            false => T::from_f64(s),
        },
        Some(Activation::Sigmoid) => y * (T::one() - y),
    }
}

/// What the backward computes: which gradients were asked for.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Wanted {
    pub x: bool,
    pub gamma: bool,
    pub beta: bool,
}

/// What the forward kept for the backward: its input and output, the per-channel
/// statistics, the scale and the fused activation.
pub(crate) struct Saved<'a, T> {
    pub x: &'a [T],
    pub y: &'a [T],
    pub dims: Dims,
    pub mean: &'a [f64],
    pub rstd: &'a [f64],
    pub gamma: &'a [T],
    pub act: Option<Activation>,
}

/// Gradients of x, gamma and beta (those `want`ed) from the output gradient `g`. With `h`
/// the gradient before the activation (its derivative read from the output) and
/// `xhat = (x - mean) * rstd` over the channel's `n` values: `dbeta = sum h`,
/// `dgamma = sum h xhat`, `dx = gamma rstd (h - (dbeta + xhat dgamma) / n)` (the batch
/// statistics depend on x).
pub(crate) fn backward<T: Float>(
    g: &[T],
    s: &Saved<T>,
    want: Wanted,
) -> (Option<Vec<T>>, Vec<f64>, Vec<f64>) {
    let Saved {
        x,
        y,
        dims: d,
        mean,
        rstd,
        gamma,
        act,
    } = *s;
    let n = d.per_channel().max(1) as f64;
    let pre = |gv: T, yv: T| (gv * derivative(yv, act)).to_f64();
    // Per channel: (sum h, sum h xhat).
    let sums: Vec<(f64, f64)> = (0..d.channels)
        .into_par_iter()
        .map(|c| {
            let (m, r) = (mean[c], rstd[c]);
            let mut sh = 0.0;
            let mut shx = 0.0;
            for ((g, x), y) in d.planes(g, c).zip(d.planes(x, c)).zip(d.planes(y, c)) {
                for ((&gv, &xv), &yv) in g.iter().zip(x).zip(y) {
                    let h = pre(gv, yv);
                    sh += h;
                    shx += h * (xv.to_f64() - m) * r;
                }
            }
            (sh, shx)
        })
        .collect();
    let dx = want.x.then(|| {
        let mut dx = vec![T::zero(); x.len()];
        let p = d.plane.max(1);
        dx.par_chunks_mut(p)
            .zip(g.par_chunks(p).zip(x.par_chunks(p)).zip(y.par_chunks(p)))
            .enumerate()
            .for_each(|(i, (o, ((g, x), y)))| {
                let c = i % d.channels;
                let (m, r) = (mean[c], rstd[c]);
                let (sh, shx) = sums[c];
                let k = gamma[c].to_f64() * r;
                for (((o, &gv), &xv), &yv) in o.iter_mut().zip(g).zip(x).zip(y) {
                    let xhat = (xv.to_f64() - m) * r;
                    *o = T::from_f64(k * (pre(gv, yv) - (sh + xhat * shx) / n));
                }
            });
        dx
    });
    let dgamma = match want.gamma {
        true => sums.iter().map(|s| s.1).collect(),
        false => Vec::new(),
    };
    let dbeta = match want.beta {
        true => sums.iter().map(|s| s.0).collect(),
        false => Vec::new(),
    };
    (dx, dgamma, dbeta)
}
