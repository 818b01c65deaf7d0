//! The forward rows of a propagation step: [`gather_row`] (clipped edges) and
//! [`gather_row_padded`] (a zero-padded source, every column tiled).

use super::{aligned, clipped, fma_slice, interior, kernel, Dims, SMALL_TILE};
use crate::kernels::float::Float;

kernel! {
    /// Forward row: `out[x] += sum_{t != c} g_t[y, x] * input[y + dy - r, x + dx - r]`, zero
    /// outside the image (`out` holds the centre term on entry). `g`: the guide row of tap 0 at
    /// row y, the row of tap t starting `t * tap_stride` later; `input`: rows `first..` of the
    /// (H, W) input plane of one sample (every row the taps of row y read).
    fn gather_row => gather_row_impl(
        d: Dims,
        out: &mut [T],
        g: &[T],
        tap_stride: usize,
        input: &[T],
        first: usize,
        y: usize,
    )
}

#[inline(always)]
fn gather_row_impl<T: Float, const TILE: usize, const FUSED: bool>(
    d: Dims,
    out: &mut [T],
    g: &[T],
    tap_stride: usize,
    input: &[T],
    first: usize,
    y: usize,
) {
    let (w, c) = (d.w, d.centre());
    let g_row = |t: usize| &g[t * tap_stride..][..w];
    let (lo, end) = interior(d);
    let lo = aligned::<T>(lo, end);
    let hi = gather_tiles::<T, TILE, FUSED>(d, out, g, tap_stride, input, first, y, lo, end);
    let hi = gather_tiles::<T, SMALL_TILE, FUSED>(d, out, g, tap_stride, input, first, y, hi, end);
    for (a, b) in [(0, lo), (hi, w)] {
        if a >= b {
            continue;
        }
        for dy in 0..d.k {
            let Some(yy) = d.source_row(y, dy) else {
                continue;
            };
            let src_row = &input[(yy - first) * w..][..w];
            for dx in (0..d.k).filter(|&dx| dy * d.k + dx != c) {
                if let Some((l, h, s)) = clipped(d, dx, a, b) {
                    fma_slice::<T, FUSED>(
                        &mut out[l..h],
                        &g_row(dy * d.k + dx)[l..h],
                        &src_row[s..s + (h - l)],
                    );
                }
            }
        }
    }
}

/// Interior tiles of [`gather_row`] from `x0` while a whole tile fits before `end`; returns
/// where it stopped.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn gather_tiles<T: Float, const TILE: usize, const FUSED: bool>(
    d: Dims,
    out: &mut [T],
    g: &[T],
    tap_stride: usize,
    input: &[T],
    first: usize,
    y: usize,
    mut x0: usize,
    end: usize,
) -> usize {
    let (w, r, c) = (d.w, d.k / 2, d.centre());
    while x0 + TILE <= end {
        let mut acc = [T::zero(); TILE];
        acc.copy_from_slice(&out[x0..x0 + TILE]);
        for dy in 0..d.k {
            let Some(yy) = d.source_row(y, dy) else {
                continue;
            };
            let src_row = &input[(yy - first) * w..][..w];
            for dx in (0..d.k).filter(|&dx| dy * d.k + dx != c) {
                let g = &g[(dy * d.k + dx) * tap_stride..][x0..x0 + TILE];
                let s = &src_row[x0 + dx - r..][..TILE];
                fma_slice::<T, FUSED>(&mut acc, g, s);
            }
        }
        out[x0..x0 + TILE].copy_from_slice(&acc);
        x0 += TILE;
    }
    x0
}

/// Zeros before each row of a padded source (see [`gather_row_padded`]): `r` for the taps
/// plus one cache line of `T`, room for the first tile to start up to a line early.
pub(crate) fn padded_lead<T: Float>(r: usize) -> usize {
    r + 64 / std::mem::size_of::<T>()
}

/// The length of one padded source row: `padded_lead` zeros, the row, `r` zeros.
pub(crate) fn padded_pitch<T: Float>(d: Dims) -> usize {
    let r = d.k / 2;
    padded_lead::<T>(r) + d.w + r
}

kernel! {
    /// [`gather_row`] from a zero-padded source: `src` holds rows `first..` of the input plane,
    /// each [`padded_pitch`] values long, the row starting at [`padded_lead`] with zeros either
    /// side. Every column then takes the tiled path: a tap that reads outside the row reads a
    /// zero and adds exactly zero, so the values are those of [`gather_row`] (in the same
    /// order), without its clipped per-tap edge path. The guide row of tap 0 at row y starts at
    /// `g[g0]`, tap t's `t * tap_stride` later.
    fn gather_row_padded => gather_row_padded_impl(
        d: Dims,
        out: &mut [T],
        g: &[T],
        g0: usize,
        tap_stride: usize,
        src: &[T],
        first: usize,
        y: usize,
    )
}

#[inline(always)]
#[allow(clippy::too_many_arguments, clippy::int_plus_one)]
fn gather_row_padded_impl<T: Float, const TILE: usize, const FUSED: bool>(
    d: Dims,
    out: &mut [T],
    g: &[T],
    g0: usize,
    tap_stride: usize,
    src: &[T],
    first: usize,
    y: usize,
) {
    // The tiles start `lead` columns before the row (computing values for them that are
    // dropped) so that their guide loads fall on cache lines: a guide that does not start on
    // one (the allocator's large blocks start 16 bytes past a page) otherwise splits every
    // load in two, which costs about a quarter of the loop's time. The guide
    // before the row is the previous row's; where there is none, or no whole tile fits, the
    // tiles start at the row.
    let lanes = 64 / std::mem::size_of::<T>();
    let past_line = (g[g0..].as_ptr() as usize / std::mem::size_of::<T>()) % lanes;
    let lead = if past_line <= g0 && TILE >= lanes && TILE <= d.w + past_line {
        past_line
    } else {
        0
    };
    let a = (d, g, g0 - lead, tap_stride, src, first, y, lead);
    let end = d.w + lead;
    let mut x = 0;
    // The widest tiles, then tiles of every narrower power of two, so that a row of any width
    // takes at most one of each (W = 304 in f32 with a lead of 4: 2 x 128 + 32 + 16 + 4).
    // (One tile of the rest ending at the row's end, overlapping the last, measured slower.)
    macro_rules! tiles {
        ($($n:expr),*) => {
            $(
                if $n <= TILE {
                    while x + $n <= end {
                        padded_tile::<T, { $n }, FUSED>(a, out, x, x.max(lead));
                        x += $n;
                    }
                }
            )*
        };
    }
    tiles!(TILE, 64, 32, 16, 8, 4, 2, 1);
}

/// The read-only arguments of [`padded_tile`]: `(d, g, g0, tap_stride, src, first, y, lead)`
/// as in [`gather_row_padded`], with `g0` moved `lead` columns back to where the tiles start.
type PaddedArgs<'a, T> = (Dims, &'a [T], usize, usize, &'a [T], usize, usize, usize);

/// One tile of [`gather_row_padded`]: tile columns `x0..x0 + N` (= row columns `x0 - lead..`),
/// of which those from `from` on (`from >= lead`) are stored.
#[inline(always)]
fn padded_tile<T: Float, const N: usize, const FUSED: bool>(
    (d, g, g0, tap_stride, src, first, y, lead): PaddedArgs<'_, T>,
    out: &mut [T],
    x0: usize,
    from: usize,
) {
    let (r, c) = (d.k / 2, d.centre());
    let pitch = padded_pitch::<T>(d);
    // Padded column of tile column 0, tap dx = 0.
    let src0 = padded_lead::<T>(r) - r - lead;
    let skip = from - x0;
    let mut acc = [T::zero(); N];
    acc[skip..].copy_from_slice(&out[from - lead..x0 + N - lead]);
    for dy in 0..d.k {
        let Some(yy) = d.source_row(y, dy) else {
            continue;
        };
        let src_row = &src[(yy - first) * pitch + src0 + x0..][..N + 2 * r];
        let g_dy = &g[g0 + dy * d.k * tap_stride + x0..];
        for dx in 0..d.k {
            if dy * d.k + dx == c {
                continue;
            }
            let g = &g_dy[dx * tap_stride..][..N];
            fma_slice::<T, FUSED>(&mut acc, g, &src_row[dx..dx + N]);
        }
    }
    out[from - lead..x0 + N - lead].copy_from_slice(&acc[skip..]);
}
