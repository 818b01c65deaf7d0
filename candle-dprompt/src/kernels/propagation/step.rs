//! The row kernels of one propagation step (`propagation::step`) and of its backward:
//! one output row per rayon task, the k*k shifted rows of `d` walked in place.

use super::{rows, stencil, Dims};
use crate::kernels::float::Float;
use rayon::prelude::*;

/// Forward: out[b, y, :] = sum_t guide[b, t, y, :] * tap_t(b, y, :).
pub(crate) fn forward<T: Float>(d: Dims, guide: &[T], depth: &[T], depth0: &[T]) -> Vec<T> {
    let mut out = vec![T::zero(); d.b * d.plane()];
    out.par_chunks_mut(d.w)
        .enumerate()
        .for_each(|(row, out_row)| {
            let (b, y) = (row / d.h, row % d.h);
            let guide_b = &guide[b * d.taps() * d.plane()..];
            let depth_b = &depth[b * d.plane()..(b + 1) * d.plane()];
            let row_of = |t: usize| &guide_b[t * d.plane() + y * d.w..][..d.w];
            let d0 = &depth0[b * d.plane() + y * d.w..][..d.w];
            rows::mul(out_row, row_of(d.centre()), d0);
            stencil::gather_row(d, out_row, &guide_b[y * d.w..], d.plane(), depth_b, 0, y);
        });
    out
}

/// d out / d guide: grad_guide[b, t, y, :] = grad[b, y, :] * tap_t(b, y, :).
pub(crate) fn guide_grad<T: Float>(d: Dims, grad: &[T], depth: &[T], depth0: &[T]) -> Vec<T> {
    let mut out = vec![T::zero(); d.b * d.taps() * d.plane()];
    out.par_chunks_mut(d.w)
        .enumerate()
        .for_each(|(row, out_row)| {
            let y = row % d.h;
            let t = (row / d.h) % d.taps();
            let b = row / (d.h * d.taps());
            let g_row = &grad[b * d.plane() + y * d.w..][..d.w];
            if t == d.centre() {
                let d0 = &depth0[b * d.plane() + y * d.w..][..d.w];
                rows::mul(out_row, g_row, d0);
                return;
            }
            let (dy, dx) = (t / d.k, t % d.k);
            let Some(yy) = d.source_row(y, dy) else {
                return; // the whole row reads padding: zero gradient
            };
            let src_row = &depth[b * d.plane() + yy * d.w..][..d.w];
            let Some((lo, hi, src_lo)) = d.columns(dx) else {
                return; // every column reads padding
            };
            let src = &src_row[src_lo..src_lo + (hi - lo)];
            rows::mul(&mut out_row[lo..hi], &g_row[lo..hi], src);
        });
    out
}

/// d out / d depth (the transpose of the shifts, centre excluded):
/// grad_depth[b, q] = sum_{t != centre} grad[b, q - o_t] * guide[b, t, q - o_t].
pub(crate) fn depth_grad<T: Float>(d: Dims, grad: &[T], guide: &[T]) -> Vec<T> {
    let mut out = vec![T::zero(); d.b * d.plane()];
    let r = d.k / 2;
    out.par_chunks_mut(d.w)
        .enumerate()
        .for_each(|(row, out_row)| {
            let (b, yy) = (row / d.h, row % d.h);
            let guide_b = &guide[b * d.taps() * d.plane()..];
            for dy in 0..d.k {
                // The output row y that read row yy through tap row dy: yy = y + dy - r.
                let Some(y) = (yy + r).checked_sub(dy).filter(|&y| y < d.h) else {
                    continue;
                };
                let g_row = &grad[b * d.plane() + y * d.w..][..d.w];
                for dx in 0..d.k {
                    let t = dy * d.k + dx;
                    if t == d.centre() {
                        continue;
                    }
                    // Output columns lo..hi read source columns s_lo..s_hi of this row.
                    let Some((lo, hi, s_lo)) = d.columns(dx) else {
                        continue;
                    };
                    let s_hi = s_lo + (hi - lo);
                    let a_row = &guide_b[t * d.plane() + y * d.w..][..d.w];
                    rows::fma(&mut out_row[s_lo..s_hi], &g_row[lo..hi], &a_row[lo..hi]);
                }
            }
        });
    out
}
