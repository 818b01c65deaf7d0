//! The train-mode BatchNorm kernels (`ops::batch_norm`): per-channel batch statistics of a
//! `(B, C, H, W)` map in f64 (two passes: mean, then centred variance, as PyTorch), the
//! normalisation with the activation fused, and its backward. The per-channel sums run one
//! rayon task per [`CHAINED`] channels, the elementwise passes one per plane.

use crate::kernels::float::Float;
use crate::kernels::simd::multiversion;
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

    /// The plane of channel `c` of sample `b`.
    fn plane_of<'a, T>(&self, x: &'a [T], b: usize, c: usize) -> &'a [T] {
        let start = (b * self.channels + c) * self.plane;
        &x[start..start + self.plane]
    }
}

/// Channels whose per-channel sums one task runs side by side. Each sum is a chain of
/// dependent f64 adds, kept in element order (so the values do not depend on it); one chain
/// alone waits on each add's latency, several of different channels overlap.
const CHAINED: usize = 4;

/// The channels of task `t` of the [`CHAINED`]-channel tasks: `CHAINED` indices, the last real
/// channel repeated where the channels run out (its sums computed again, then dropped).
fn chained_channels(t: usize, channels: usize) -> ([usize; CHAINED], usize) {
    let first = t * CHAINED;
    let real = (channels - first).min(CHAINED);
    (std::array::from_fn(|k| first + k.min(real - 1)), real)
}

/// Per-channel mean and biased variance (f64): two passes, each channel's sum in element
/// order from -0 (as `Iterator::sum`).
pub(crate) fn channel_stats<T: Float>(x: &[T], d: Dims) -> Vec<(f64, f64)> {
    let n = d.per_channel().max(1) as f64;
    let tasks: Vec<Vec<(f64, f64)>> = (0..d.channels.div_ceil(CHAINED))
        .into_par_iter()
        .map(|t| {
            let (cs, real) = chained_channels(t, d.channels);
            let mut sums = [-0.0; CHAINED];
            for b in 0..d.batch {
                add_plane_sums(
                    cs.map(|c| d.plane_of(x, b, c)),
                    [0.0; CHAINED],
                    false,
                    &mut sums,
                );
            }
            let mean = sums.map(|s| s / n);
            let mut sq = [-0.0; CHAINED];
            for b in 0..d.batch {
                add_plane_sums(cs.map(|c| d.plane_of(x, b, c)), mean, true, &mut sq);
            }
            (0..real).map(|k| (mean[k], sq[k] / n)).collect()
        })
        .collect();
    tasks.into_iter().flatten().collect()
}

multiversion! {
    #[simd(avx512, avx2)]
    /// `acc[k] += sum_i v_ki` over equally long planes, `v = x` or, with `squared`,
    /// `(x - mean[k])^2`.
    fn add_plane_sums<T: Float>(planes: [&[T]; CHAINED], mean: [f64; CHAINED], squared: bool, acc: &mut [f64; CHAINED]) {
        let len = planes[0].len();
        let [p0, p1, p2, p3] = planes.map(|p| &p[..len]);
        let values = p0.iter().zip(p1).zip(p2).zip(p3);
        match squared {
            false => {
                for (((&a, &b), &c), &d) in values {
                    for (s, v) in acc.iter_mut().zip([a, b, c, d]) {
                        *s += v.to_f64();
                    }
                }
            }
            true => {
                for (((&a, &b), &c), &d) in values {
                    for ((s, v), m) in acc.iter_mut().zip([a, b, c, d]).zip(mean) {
                        *s += (v.to_f64() - m).powi(2);
                    }
                }
            }
        }
    }
}

/// `act((x - mean) * rstd * gamma + beta)` with the per-channel `mean`, `rstd`.
pub(crate) fn forward<T: Float>(
    x: &[T],
    d: Dims,
    stats: (&[f64], &[f64]),
    affine: (&[T], &[T]),
    act: Option<Activation>,
) -> Vec<T> {
    match act {
        None => forward_as(x, d, stats, affine, Identity),
        Some(Activation::Relu) => forward_as(x, d, stats, affine, Relu),
        Some(Activation::LeakyRelu(s)) => forward_as(x, d, stats, affine, Leaky(T::from_f64(s))),
        Some(Activation::Sigmoid) => forward_as(x, d, stats, affine, Sigmoid),
    }
}

fn forward_as<T: Float, A: Fused<T>>(
    x: &[T],
    d: Dims,
    (mean, rstd): (&[f64], &[f64]),
    (gamma, beta): (&[T], &[T]),
    act: A,
) -> Vec<T> {
    let mut out = vec![T::zero(); x.len()];
    let p = d.plane;
    out.par_chunks_mut(p.max(1))
        .zip(x.par_chunks(p.max(1)))
        .enumerate()
        .for_each(|(i, (o, x))| {
            let c = i % d.channels;
            let (m, r) = (T::from_f64(mean[c]), T::from_f64(rstd[c]));
            normalise_plane(o, x, [m, r, gamma[c], beta[c]], act);
        });
    out
}

multiversion! {
    #[simd(avx512, avx2)]
    /// One plane of [`forward`]; `mrgb` = (mean, rstd, gamma, beta) of its channel.
    fn normalise_plane<T: Float, A: Fused<T>>(o: &mut [T], x: &[T], mrgb: [T; 4], act: A) {
        let [m, r, g, b] = mrgb;
        for (o, &x) in o.iter_mut().zip(x) {
            *o = act.apply(((x - m) * r) * g + b);
        }
    }
}

/// The activation fused into the BatchNorm, chosen once per call: a `match` per element kept
/// the passes scalar (an indirect jump in every iteration), 10 ns per value in the backward.
trait Fused<T: Float>: Copy + Send + Sync {
    fn apply(self, y: T) -> T;
    /// The derivative, from the output `y`.
    fn derivative(self, y: T) -> T;
}

#[derive(Clone, Copy)]
struct Identity;
#[derive(Clone, Copy)]
struct Relu;
/// The negative slope, in `T`.
#[derive(Clone, Copy)]
struct Leaky<T>(T);
#[derive(Clone, Copy)]
struct Sigmoid;

impl<T: Float> Fused<T> for Identity {
    #[inline(always)]
    fn apply(self, y: T) -> T {
        y
    }
    #[inline(always)]
    fn derivative(self, _y: T) -> T {
        T::one()
    }
}

impl<T: Float> Fused<T> for Relu {
    #[inline(always)]
    fn apply(self, y: T) -> T {
        y.maximum(T::zero())
    }
    #[inline(always)]
    fn derivative(self, y: T) -> T {
        match y > T::zero() {
            true => T::one(),
            false => T::zero(),
        }
    }
}

impl<T: Float> Fused<T> for Leaky<T> {
    #[inline(always)]
    fn apply(self, y: T) -> T {
        match y > T::zero() {
            true => y,
            false => y * self.0,
        }
    }
    #[inline(always)]
    fn derivative(self, y: T) -> T {
        match y > T::zero() {
            true => T::one(),
            false => self.0,
        }
    }
}

impl<T: Float> Fused<T> for Sigmoid {
    #[inline(always)]
    fn apply(self, y: T) -> T {
        T::one() / (T::one() + (T::zero() - y).exp())
    }
    #[inline(always)]
    fn derivative(self, y: T) -> T {
        y * (T::one() - y)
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
    match s.act {
        None => backward_as(g, s, want, Identity),
        Some(Activation::Relu) => backward_as(g, s, want, Relu),
        Some(Activation::LeakyRelu(slope)) => backward_as(g, s, want, Leaky(T::from_f64(slope))),
        Some(Activation::Sigmoid) => backward_as(g, s, want, Sigmoid),
    }
}

fn backward_as<T: Float, A: Fused<T>>(
    g: &[T],
    s: &Saved<T>,
    want: Wanted,
    act: A,
) -> (Option<Vec<T>>, Vec<f64>, Vec<f64>) {
    let Saved {
        x,
        y,
        dims: d,
        mean,
        rstd,
        gamma,
        ..
    } = *s;
    let n = d.per_channel().max(1) as f64;
    // Per channel: (sum h, sum h xhat), each a sum in element order.
    let tasks: Vec<Vec<(f64, f64)>> = (0..d.channels.div_ceil(CHAINED))
        .into_par_iter()
        .map(|t| {
            let (cs, real) = chained_channels(t, d.channels);
            let mut acc = [[0.0, 0.0]; CHAINED];
            let mr = cs.map(|c| [mean[c], rstd[c]]);
            for b in 0..d.batch {
                let gxy = [g, x, y].map(|v| cs.map(|c| d.plane_of(v, b, c)));
                add_gradient_sums(gxy, mr, act, &mut acc);
            }
            acc[..real].iter().map(|a| (a[0], a[1])).collect()
        })
        .collect();
    let sums: Vec<(f64, f64)> = tasks.into_iter().flatten().collect();
    let dx = want.x.then(|| {
        let mut dx = vec![T::zero(); x.len()];
        let p = d.plane.max(1);
        dx.par_chunks_mut(p)
            .zip(g.par_chunks(p).zip(x.par_chunks(p)).zip(y.par_chunks(p)))
            .enumerate()
            .for_each(|(i, (o, ((g, x), y)))| {
                let c = i % d.channels;
                let (sh, shx) = sums[c];
                let k = gamma[c].to_f64() * rstd[c];
                plane_dx(o, [g, x, y], [mean[c], rstd[c], sh, shx, k, n], act);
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

/// `h`, the gradient before the activation, in f64.
#[inline(always)]
fn pre_activation<T: Float, A: Fused<T>>(g: T, y: T, act: A) -> f64 {
    (g * act.derivative(y)).to_f64()
}

multiversion! {
    #[simd(avx512, avx2)]
    /// Adds `sum h` and `sum h xhat` of equally long planes (`gxy[0..3][k]`: g, x, y of channel
    /// `k`, `mr[k]` its mean and rstd) to `acc[k]`, each in element order.
    fn add_gradient_sums<T: Float, A: Fused<T>>(gxy: [[&[T]; CHAINED]; 3], mr: [[f64; 2]; CHAINED], act: A, acc: &mut [[f64; 2]; CHAINED]) {
        let len = gxy[0][0].len();
        let [g, x, y] = gxy.map(|planes| planes.map(|p| &p[..len]));
        for i in 0..len {
            for k in 0..CHAINED {
                let [m, r] = mr[k];
                let h = pre_activation(g[k][i], y[k][i], act);
                acc[k][0] += h;
                acc[k][1] += h * (x[k][i].to_f64() - m) * r;
            }
        }
    }
}

multiversion! {
    #[simd(avx512, avx2)]
    /// One plane of `dx = k (h - (sum h + xhat sum h xhat) / n)`, `k = gamma rstd`; `c` = the
    /// channel's (mean, rstd, sum h, sum h xhat, k, n).
    fn plane_dx<T: Float, A: Fused<T>>(o: &mut [T], gxy: [&[T]; 3], c: [f64; 6], act: A) {
        let [g, x, y] = gxy;
        let [m, r, sh, shx, k, n] = c;
        for (((o, &gv), &xv), &yv) in o.iter_mut().zip(g).zip(x).zip(y) {
            let xhat = (xv.to_f64() - m) * r;
            *o = T::from_f64(k * (pre_activation(gv, yv, act) - (sh + xhat * shx) / n));
        }
    }
}
