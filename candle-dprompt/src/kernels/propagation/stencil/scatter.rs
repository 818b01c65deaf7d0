//! The transposed row of a propagation step (the gradient reaching a step's input):
//! [`scatter_row`], with masked edge tiles.

use super::{clipped, fma_slice, interior, kernel, Dims};
use crate::kernels::float::Float;

kernel! {
    /// Transposed row (the gradient reaching a step's input):
    /// `out[xx] = sum_{t != c} q[y, x] * g_t[y, x]` with `y = yy + r - dy`, `x = xx + r - dx`,
    /// over the taps whose source lies inside the image. `q_b`: rows `first..` of an (H, W)
    /// plane (every row within r of yy); `guide_b`: (k*k, H, W).
    fn scatter_row => scatter_row_impl(
        d: Dims,
        out: &mut [T],
        q_b: &[T],
        first: usize,
        guide_b: &[T],
        yy: usize,
    )
}

#[inline(always)]
fn scatter_row_impl<T: Float, const TILE: usize, const FUSED: bool>(
    d: Dims,
    out: &mut [T],
    q_b: &[T],
    first: usize,
    guide_b: &[T],
    yy: usize,
) {
    let (w, r, c) = (d.w, d.k / 2, d.centre());
    // Tap row dy of output row yy reads row y = yy + r - dy, i.e. source_row(yy, k-1-dy).
    let rows = |dy: usize| d.source_row(yy, d.k - 1 - dy);
    let (lo, end) = interior(d);
    // Tiles of every narrower power of two after the widest, so that the interior takes at
    // most one of each (W = 304 in f32: 4 x 64 + 32 + 8).
    let a = (d, q_b, first, guide_b, yy, end);
    let hi = scatter_tiles::<T, TILE, FUSED>(a, out, lo);
    let hi = if TILE > 64 {
        scatter_tiles::<T, 64, FUSED>(a, out, hi)
    } else {
        hi
    };
    let hi = if TILE > 32 {
        scatter_tiles::<T, 32, FUSED>(a, out, hi)
    } else {
        hi
    };
    let hi = scatter_tiles::<T, 16, FUSED>(a, out, hi);
    let hi = scatter_tiles::<T, 8, FUSED>(a, out, hi);
    let hi = scatter_tiles::<T, 4, FUSED>(a, out, hi);
    let hi = scatter_tiles::<T, 2, FUSED>(a, out, hi);
    let hi = scatter_tiles::<T, 1, FUSED>(a, out, hi);
    // The r columns at each edge in one masked tile each, where k has one.
    let e = (d, q_b, first, guide_b, yy);
    let edges_done = hi == end
        && match r {
            1 => scatter_edges::<T, 1, FUSED>(e, out),
            2 => scatter_edges::<T, 2, FUSED>(e, out),
            3 => scatter_edges::<T, 3, FUSED>(e, out),
            4 => scatter_edges::<T, 4, FUSED>(e, out),
            _ => false,
        };
    if edges_done {
        return;
    }
    // Else per tap on the columns whose source lies inside the row (tap dx reads column
    // xx + r - dx, the forward's source for tap k-1-dx): every column still sees its taps in
    // the tiles' order, one fused multiply-add each, from zero.
    for (a, b) in [(0, lo), (hi, w)] {
        if a >= b {
            continue;
        }
        let out = &mut out[a..b];
        out.fill(T::zero());
        for dy in 0..d.k {
            let Some(y) = rows(dy) else {
                continue;
            };
            let q_row = &q_b[(y - first) * w..][..w];
            for dx in (0..d.k).filter(|&dx| dy * d.k + dx != c) {
                let Some((l, h, x)) = clipped(d, d.k - 1 - dx, a, b) else {
                    continue;
                };
                let g = &guide_b[(dy * d.k + dx) * d.plane() + y * w + x..][..h - l];
                fma_slice::<T, FUSED>(&mut out[l - a..h - a], &q_row[x..x + (h - l)], g);
            }
        }
    }
}

/// The read-only arguments of [`scatter_edges`]: `(d, q_b, first, guide_b, yy)`.
type EdgeArgs<'a, T> = (Dims, &'a [T], usize, &'a [T], usize);

/// The `R = r` columns at either edge of [`scatter_row`], each edge as one tile of R lanes.
/// Lane i of the left edge (column i) reads column `i + R - dx`, of the right edge (column
/// `w - R + i`) column `w + i - dx`; a lane whose column lies outside the row takes `0 * 0`
/// instead of its tap (an exact no-op), so every column sees the taps in the tiles' order.
/// The q values come from a zero-padded local copy of the 2R columns at the edge; the guide
/// is read where the lane's flat index lands (inside the guide, see below) and masked.
/// Returns false, computing nothing, where the row is too narrow (w < 2R) for this.
#[inline(always)]
fn scatter_edges<T: Float, const R: usize, const FUSED: bool>(
    (d, q_b, first, guide_b, yy): EdgeArgs<'_, T>,
    out: &mut [T],
) -> bool {
    let (w, k, c, plane) = (d.w, d.k, d.centre(), d.plane());
    if w < 2 * R || d.k != 2 * R + 1 {
        return false;
    }
    for right in [false, true] {
        let mut acc = [T::zero(); R];
        // Column x of the row sits at qloc[x - x_lo] (zeros outside the row).
        let x_lo = if right { w - 2 * R } else { 0 };
        for dy in 0..k {
            let Some(y) = d.source_row(yy, k - 1 - dy) else {
                continue;
            };
            let q_row = &q_b[(y - first) * w..][..w];
            let mut qloc = [[T::zero(); R]; 3];
            let (q0, q1) = if right { (0, 1) } else { (1, 2) };
            qloc[q0].copy_from_slice(&q_row[x_lo..x_lo + R]);
            qloc[q1].copy_from_slice(&q_row[x_lo + R..x_lo + 2 * R]);
            let qloc = qloc.as_flattened();
            for dx in (0..k).filter(|&dx| dy * k + dx != c) {
                // Lane i reads column x_lo + (2R - dx + i) - R_left, with R_left = R on the left.
                let q = &qloc[2 * R - dx..][..R];
                // Flat guide index of lane 0: t * plane + y * w + (column of lane 0), which is
                // at least plane - R >= 0 on the left (dx > R needs t >= 1) and ends before the
                // last tap plane on the right (dx < R needs t < k*k - 1): inside `guide_b`.
                let base = (dy * k + dx) * plane + y * w + if right { w } else { R };
                // A plain loop: `std::array::from_fn` here compiled to an outlined call per
                // tap (with its result through the stack), a third of this kernel's time.
                let src = &guide_b[base - dx..][..R];
                let mut g = [T::zero(); R];
                for (i, (v, &x)) in g.iter_mut().zip(src).enumerate() {
                    let inside = if right { i < dx } else { i + R >= dx };
                    if inside {
                        *v = x;
                    }
                }
                fma_slice::<T, FUSED>(&mut acc, q, &g);
            }
        }
        let at = if right { w - R } else { 0 };
        out[at..at + R].copy_from_slice(&acc);
    }
    true
}

/// The read-only arguments of [`scatter_tiles`]: `(d, q_b, first, guide_b, yy, end)`.
type ScatterArgs<'a, T> = (Dims, &'a [T], usize, &'a [T], usize, usize);

/// Interior tiles of [`scatter_row`] from `x0` while a whole tile fits before `end`.
#[inline(always)]
fn scatter_tiles<T: Float, const TILE: usize, const FUSED: bool>(
    (d, q_b, first, guide_b, yy, end): ScatterArgs<'_, T>,
    out: &mut [T],
    mut x0: usize,
) -> usize {
    let (w, r, c, plane) = (d.w, d.k / 2, d.centre(), d.plane());
    while x0 + TILE <= end {
        let mut acc = [T::zero(); TILE];
        for dy in 0..d.k {
            let Some(y) = d.source_row(yy, d.k - 1 - dy) else {
                continue;
            };
            // Columns x0 - r .. x0 + r + TILE of row y of q and of the guide's tap row dy
            // (sliced once per row, which spares most per-tap bounds checks): tap dx reads
            // them from offset 2r - dx, i.e. column x0 + r - dx.
            let q_win = &q_b[(y - first) * w + x0 - r..][..TILE + 2 * r];
            let g_dy = &guide_b[dy * d.k * plane + y * w + x0 - r..];
            for dx in (0..d.k).filter(|&dx| dy * d.k + dx != c) {
                let o = 2 * r - dx;
                let g = &g_dy[dx * plane + o..][..TILE];
                fma_slice::<T, FUSED>(&mut acc, &q_win[o..o + TILE], g);
            }
        }
        out[x0..x0 + TILE].copy_from_slice(&acc);
        x0 += TILE;
    }
    x0
}
