//! The k x k stencil row kernels shared by the propagation ops.
//!
//! Each kernel computes one output row. Interior columns (where every tap reads inside the
//! row) run in register tiles of `TILE` values accumulated over all taps and stored once; the
//! `r` columns at each edge and the tail take a clipped per-tap path. The default x86-64
//! target has only SSE2, so every kernel dispatches at run time to a copy compiled with
//! AVX-512 or AVX2, with FMA, when the CPU has them (the binary still runs on any x86-64 CPU).
//! Every build does the same multiply-adds per element in the same order: the tile width
//! changes which columns share a register, not the arithmetic.

use super::{Dims, Real};

/// Register tile width: 8 vector registers of accumulators (AVX2: 64 f32 or 32 f64; AVX-512:
/// 128 or 64). AVX-512 halves the loads and multiply-adds issued, which pays where the guide
/// streams fast enough (KITTI widths); at NYU sizes both builds wait on the guide's loads
/// alike (docs/benchmarks.md, "Tuning decisions"). The rest of the interior runs in narrower
/// tiles, and only the edges take the clipped path.
const TILE_F32: usize = 64;
const TILE_F64: usize = 32;
const TILE_F32_512: usize = 128;
const TILE_F64_512: usize = 64;
const SMALL_TILE: usize = 8;

/// Defines `pub(super) fn $name<T>(args)` running `$impl::<T, TILE, FUSED>(args)` with the
/// tile for `T`'s size: under AVX-512F or AVX2, with FMA (one fused multiply-add per element),
/// when the CPU has them, else the portable build.
macro_rules! kernel {
    ($(#[$doc:meta])* fn $name:ident => $impl:ident($($arg:ident: $ty:ty),* $(,)?)) => {
        $(#[$doc])*
        #[allow(clippy::too_many_arguments)]
        pub(super) fn $name<T: Real>($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn wide<T: Real>($($arg: $ty),*) {
                    if std::mem::size_of::<T>() == 4 {
                        $impl::<T, TILE_F32_512, true>($($arg),*)
                    } else {
                        $impl::<T, TILE_F64_512, true>($($arg),*)
                    }
                }
                #[target_feature(enable = "avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn fast<T: Real>($($arg: $ty),*) {
                    if std::mem::size_of::<T>() == 4 {
                        $impl::<T, TILE_F32, true>($($arg),*)
                    } else {
                        $impl::<T, TILE_F64, true>($($arg),*)
                    }
                }
                match super::simd_level() {
                    // SAFETY: the CPU supports AVX-512F, AVX2 and FMA (simd_level checked);
                    // the body is safe Rust.
                    super::SimdLevel::Avx512 => return unsafe { wide::<T>($($arg),*) },
                    // SAFETY: as above, for AVX2 and FMA.
                    super::SimdLevel::Avx2 => return unsafe { fast::<T>($($arg),*) },
                    super::SimdLevel::Baseline => {}
                }
            }
            if std::mem::size_of::<T>() == 4 {
                $impl::<T, TILE_F32, false>($($arg),*)
            } else {
                $impl::<T, TILE_F64, false>($($arg),*)
            }
        }
    };
}

/// The interior of a row, `[r, w - r)`: the columns that read inside the row for every tap.
fn interior(d: Dims) -> (usize, usize) {
    let r = d.k / 2;
    let lo = r.min(d.w);
    (lo, lo.max(d.w.saturating_sub(r)))
}

/// `lo` rounded up to a multiple of a cache line's worth of `T` (at most `end`): when rows
/// start on cache lines (W * size_of::<T>() a multiple of 64, as at W = 304 and 1216), the
/// tiles' guide and output loads then never split a cache line. The columns skipped take the
/// clipped path, which computes the same values in the same order.
fn aligned<T: Real>(lo: usize, end: usize) -> usize {
    lo.next_multiple_of(64 / std::mem::size_of::<T>()).min(end)
}

/// The clipped columns of tap `dx` within `[a, b)`: `(lo, hi, src_lo)`, source = x + dx - r.
fn clipped(d: Dims, dx: usize, a: usize, b: usize) -> Option<(usize, usize, usize)> {
    let (lo, hi, src_lo) = d.columns(dx)?;
    let (lo2, hi2) = (lo.max(a), hi.min(b));
    (lo2 < hi2).then_some((lo2, hi2, src_lo + (lo2 - lo)))
}

/// `out += a * b`; with `FUSED` as one fused multiply-add per element (only inside the
/// kernels compiled with the `fma` feature, where it is one instruction, not a libm call).
#[inline(always)]
fn fma_slice<T: Real, const FUSED: bool>(out: &mut [T], a: &[T], b: &[T]) {
    for ((o, &x), &y) in out.iter_mut().zip(a).zip(b) {
        *o = if FUSED {
            x.mul_add_fused(y, *o)
        } else {
            *o + x * y
        };
    }
}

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
fn gather_row_impl<T: Real, const TILE: usize, const FUSED: bool>(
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
fn gather_tiles<T: Real, const TILE: usize, const FUSED: bool>(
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
pub(super) fn padded_lead<T: Real>(r: usize) -> usize {
    r + 64 / std::mem::size_of::<T>()
}

/// The length of one padded source row: `padded_lead` zeros, the row, `r` zeros.
pub(super) fn padded_pitch<T: Real>(d: Dims) -> usize {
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
fn gather_row_padded_impl<T: Real, const TILE: usize, const FUSED: bool>(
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
fn padded_tile<T: Real, const N: usize, const FUSED: bool>(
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
fn scatter_row_impl<T: Real, const TILE: usize, const FUSED: bool>(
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
fn scatter_edges<T: Real, const R: usize, const FUSED: bool>(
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
fn scatter_tiles<T: Real, const TILE: usize, const FUSED: bool>(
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
fn guide_grad_row_impl<T: Real, const TILE: usize, const FUSED: bool>(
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
fn guide_grad_grouped<T: Real, const TILE: usize, const FUSED: bool>(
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
fn guide_grad_group<T: Real, const G: usize, const V: usize, const FUSED: bool>(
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
