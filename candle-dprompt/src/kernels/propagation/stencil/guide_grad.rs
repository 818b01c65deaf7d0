//! The guide-gradient row over all steps: [`guide_grad_row`], the k taps of a tap row
//! grouped where k is 3, 5, 7 or 9.

use super::{aligned, clipped, fma_slice, interior, kernel, Dims, SMALL_TILE};
use crate::kernels::float::Float;

kernel! {
    /// Guide-gradient row over all steps: for every tap `t != c`,
    /// `tap_rows[t][x] = sum_s q_s[y, x] * input_s[y + dy - r, x + dx - r]` (zero outside), with
    /// `qs`, `inputs`: (T, H, W) planes of one sample (`stride` apart). The centre row is left
    /// untouched.
    fn guide_grad_row => guide_grad_row_impl(
        d: Dims,
        tap_rows: &mut [&mut [T]],
        qs: &[T],
        inputs: &[T],
        stride: usize,
        steps: usize,
        y: usize,
    )
}

#[inline(always)]
fn guide_grad_row_impl<T: Float, const TILE: usize, const FUSED: bool>(
    d: Dims,
    tap_rows: &mut [&mut [T]],
    qs: &[T],
    inputs: &[T],
    stride: usize,
    steps: usize,
    y: usize,
) {
    let (w, r, c) = (d.w, d.k / 2, d.centre());
    let (lo, end) = interior(d);
    let lo = aligned::<T>(lo, end);
    for dy in 0..d.k {
        let yy = d.source_row(y, dy);
        // The interior of all k taps of this tap row at once, where k has a grouped kernel.
        let grouped = yy.map(|yy| {
            let a = (
                d,
                &mut *tap_rows,
                qs,
                inputs,
                stride,
                steps,
                y,
                dy,
                yy,
                lo,
                end,
            );
            guide_grad_grouped::<T, TILE, FUSED>(a)
        });
        if grouped == Some(true) {
            continue;
        }
        for dx in (0..d.k).filter(|&dx| dy * d.k + dx != c) {
            let out = &mut *tap_rows[dy * d.k + dx];
            let Some(yy) = yy else {
                out.fill(T::zero()); // the whole tap row reads padding
                continue;
            };
            let qs_row = |s: usize, x0: usize, len: usize| &qs[s * stride + y * w + x0..][..len];
            let src = |s: usize, x0: usize, len: usize| {
                &inputs[s * stride + yy * w + x0 + dx - r..][..len]
            };
            let mut hi = lo;
            while hi + TILE <= end {
                let mut acc = [T::zero(); TILE];
                for s in 0..steps {
                    fma_slice::<T, FUSED>(&mut acc, qs_row(s, hi, TILE), src(s, hi, TILE));
                }
                out[hi..hi + TILE].copy_from_slice(&acc);
                hi += TILE;
            }
            while hi + SMALL_TILE <= end {
                let mut acc = [T::zero(); SMALL_TILE];
                for s in 0..steps {
                    fma_slice::<T, FUSED>(
                        &mut acc,
                        qs_row(s, hi, SMALL_TILE),
                        src(s, hi, SMALL_TILE),
                    );
                }
                out[hi..hi + SMALL_TILE].copy_from_slice(&acc);
                hi += SMALL_TILE;
            }
            for (a, b) in [(0, lo), (hi, w)] {
                if a >= b {
                    continue;
                }
                out[a..b].fill(T::zero());
                if let Some((l, h, src_lo)) = clipped(d, dx, a, b) {
                    for s in 0..steps {
                        let q = &qs[s * stride + y * w..][l..h];
                        let src = &inputs[s * stride + yy * w + src_lo..][..h - l];
                        fma_slice::<T, FUSED>(&mut out[l..h], q, src);
                    }
                }
            }
        }
    }
}

/// The arguments of [`guide_grad_group`]: `(d, tap_rows, qs, inputs, stride, steps, y, dy, yy,
/// lo, end)`.
type GroupArgs<'a, 'b, T> = (
    Dims,
    &'a mut [&'b mut [T]],
    &'a [T],
    &'a [T],
    usize,
    usize,
    usize,
    usize,
    usize,
    usize,
    usize,
);

/// [`guide_grad_group`] for k = 3, 5, 7, 9 (the group is the whole tap row), with one vector
/// register of columns per tap (`TILE / 8` values: the tile is 8 registers): true when done,
/// false (nothing done) for other k.
#[inline(always)]
fn guide_grad_grouped<T: Float, const TILE: usize, const FUSED: bool>(
    a: GroupArgs<'_, '_, T>,
) -> bool {
    macro_rules! by_k {
        ($v:literal) => {
            match a.0.k {
                3 => guide_grad_group::<T, 3, $v, FUSED>(a),
                5 => guide_grad_group::<T, 5, $v, FUSED>(a),
                7 => guide_grad_group::<T, 7, $v, FUSED>(a),
                9 => guide_grad_group::<T, 9, $v, FUSED>(a),
                _ => return false,
            }
        };
    }
    match TILE / 8 {
        16 => by_k!(16),
        8 => by_k!(8),
        4 => by_k!(4),
        _ => return false,
    }
    true
}

/// The `G = k` tap rows `dy * k + dx` of the guide gradient (source row `yy`), the centre
/// excepted, in blocks of `V` columns: every tap shares the loads of `q_s`, and tap dx reads
/// the source shifted by dx, so that each step costs about one load per multiply-add instead
/// of two. The interior `[lo, end)` reads the rows in place; the edge blocks read a local copy
/// of the source with zeros outside the row (a tap reading outside adds `q * 0`, which leaves
/// its zero sum zero). Per element, the same fused multiply-adds in the same step order as
/// the one-tap loop: identical results.
#[inline(always)]
fn guide_grad_group<T: Float, const G: usize, const V: usize, const FUSED: bool>(
    (d, tap_rows, qs, inputs, stride, steps, y, dy, yy, lo, end): GroupArgs<'_, '_, T>,
) {
    let (w, r, c) = (d.w, d.k / 2, d.centre());
    let mut x0 = lo;
    while x0 + V <= end {
        let mut acc = [[T::zero(); V]; G];
        for s in 0..steps {
            let q = &qs[s * stride + y * w + x0..][..V];
            let src = &inputs[s * stride + yy * w + x0 - r..][..V + G - 1];
            for (dx, a) in acc.iter_mut().enumerate() {
                fma_slice::<T, FUSED>(a, q, &src[dx..dx + V]);
            }
        }
        for (dx, a) in acc.iter().enumerate() {
            let t = dy * d.k + dx;
            if t != c {
                tap_rows[t][x0..x0 + V].copy_from_slice(a);
            }
        }
        x0 += V;
    }
    let hi = x0;
    // The edges: the n <= V columns from x0 read source columns x0 - r .. x0 + n + r, which
    // fit the 3V-long local copy (G <= 2V + 1 for every (G, V) dispatched above).
    let edge = |x0: usize, n: usize, tap_rows: &mut [&mut [T]]| {
        let mut acc = [[T::zero(); V]; G];
        for s in 0..steps {
            let mut q = [T::zero(); V];
            q[..n].copy_from_slice(&qs[s * stride + y * w + x0..][..n]);
            let row = &inputs[s * stride + yy * w..][..w];
            let mut src = [[T::zero(); V]; 3];
            let src = src.as_flattened_mut();
            for (j, v) in src.iter_mut().enumerate().take(n + G - 1) {
                if let Some(&x) = (x0 + j).checked_sub(r).and_then(|x| row.get(x)) {
                    *v = x;
                }
            }
            for (dx, a) in acc.iter_mut().enumerate() {
                fma_slice::<T, FUSED>(a, &q, &src[dx..dx + V]);
            }
        }
        for (dx, a) in acc.iter().enumerate() {
            let t = dy * d.k + dx;
            if t != c {
                tap_rows[t][x0..x0 + n].copy_from_slice(&a[..n]);
            }
        }
    };
    for (a, b) in [(0, lo.min(hi)), (hi, w)] {
        let mut x0 = a;
        while x0 < b {
            let n = V.min(b - x0);
            edge(x0, n, &mut *tap_rows);
            x0 += n;
        }
    }
}
