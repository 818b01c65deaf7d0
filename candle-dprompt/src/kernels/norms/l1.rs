//! The passes of the L1 channel normalisation (`propagation::l1_normalise`): per-pixel sums over the
//! channel planes in chunks of pixels (the 81 channel slices of a chunk stay in L2), then a
//! per-element pass; plain multiplies and adds, no SIMD builds.

use crate::kernels::float::Float;
use rayon::prelude::*;

/// Pixels per task of the per-pixel passes: the 81 channel slices of a chunk stay in L2.
const CHUNK: usize = 2048;

/// `(b, c, p)`: samples, channels, pixels per channel plane.
pub(crate) type Dims = (usize, usize, usize);

/// For every pixel of every sample, `f(channel slices of the chunk, out chunk)`: `out` is
/// (B, P), one value per pixel, written chunk by chunk in parallel.
fn per_pixel<T: Float>(
    (b, c, p): Dims,
    inputs: &[&[T]],
    f: impl Fn(&[&[T]], usize, &mut [T]) + Sync,
) -> Vec<T> {
    let mut out = vec![T::zero(); b * p];
    out.par_chunks_mut(p.max(1))
        .enumerate()
        .for_each(|(bi, sample)| {
            sample
                .par_chunks_mut(CHUNK)
                .enumerate()
                .for_each(|(ci, chunk)| {
                    let p0 = ci * CHUNK;
                    let len = chunk.len();
                    // The chunk's slice of every channel plane of every input, channel-major.
                    let slices: Vec<&[T]> = inputs
                        .iter()
                        .flat_map(|x| (0..c).map(move |ch| &x[(bi * c + ch) * p + p0..][..len]))
                        .collect();
                    f(&slices, c, chunk);
                });
        });
    out
}

/// `sum_c |x_c|` per pixel.
fn l1_sums<T: Float>(d: Dims, x: &[T]) -> Vec<T> {
    per_pixel(d, &[x], |planes, _, s| {
        for plane in planes {
            for (acc, &v) in s.iter_mut().zip(*plane) {
                *acc += v.abs_val();
            }
        }
    })
}

/// `out[b, c, p] = f(b * P + p, x[b, c, p], ...)` over every element, plane by plane in
/// parallel.
fn per_element<T: Float>(
    (_, c, p): Dims,
    len: usize,
    f: impl Fn(usize, usize, &mut [T]) + Sync,
) -> Vec<T> {
    let mut out = vec![T::zero(); len];
    out.par_chunks_mut(p.max(1))
        .enumerate()
        .for_each(|(plane, o)| f(plane / c.max(1), plane, o));
    out
}

pub(crate) fn forward<T: Float>(d: Dims, x: &[T]) -> Vec<T> {
    let s = l1_sums(d, x);
    let p = d.2;
    per_element(d, x.len(), |b, plane, out| {
        let (x, s) = (&x[plane * p..][..p], &s[b * p..][..p]);
        for ((o, &v), &s) in out.iter_mut().zip(x).zip(s) {
            *o = v / s;
        }
    })
}

pub(crate) fn backward<T: Float>(d: Dims, x: &[T], y: &[T], g: &[T]) -> Vec<T> {
    let s = l1_sums(d, x);
    // t = sum_d g_d y_d per pixel.
    let t = per_pixel(d, &[g, y], |planes, c, t| {
        let (gs, ys) = planes.split_at(c);
        for (gp, yp) in gs.iter().zip(ys) {
            for ((acc, &gv), &yv) in t.iter_mut().zip(*gp).zip(*yp) {
                *acc += gv * yv;
            }
        }
    });
    let p = d.2;
    per_element(d, x.len(), |b, plane, out| {
        let (x, g) = (&x[plane * p..][..p], &g[plane * p..][..p]);
        let (s, t) = (&s[b * p..][..p], &t[b * p..][..p]);
        for ((((o, &xv), &gv), &sv), &tv) in out.iter_mut().zip(x).zip(g).zip(s).zip(t) {
            *o = (gv - xv.sign() * tv) / sv;
        }
    })
}
