//! CPU kernels of the deformable sampling op (`ops::deform_sampling`): the forward and one
//! fused backward pass.
//!
//! The forward turns the `levels * points` samples of one (query, head) into a short list of
//! taps `(row offset, weight)`, one per in-bounds bilinear corner, then gathers the rows over
//! `head_dim` in register tiles (64 f32 / 32 f64 values: 8 AVX2 registers of accumulators).
//! The backward visits the same corners once per sample: four dot products with the output
//! gradient (location and weight gradients) and four scaled row updates (value gradient).
//! The per-query bodies have a baseline and an AVX2+FMA build (`kernels::simd`); the AVX2
//! build takes fused multiply-adds (`kernels::float::madd`), `vroundps` floors instead of libm
//! calls, and the intrinsics dot products of [`dot4`].

mod dot4;

use crate::kernels::float::{madd, Float};
use crate::kernels::simd::multiversion;
use rayon::prelude::*;

/// Problem size of one call.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Dims {
    pub(crate) bs: usize,
    pub(crate) keys: usize,
    pub(crate) heads: usize,
    pub(crate) head_dim: usize,
    pub(crate) queries: usize,
    pub(crate) levels: usize,
    pub(crate) points: usize,
}

/// One level of the value: (H, W) and its first key.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Level {
    pub(crate) h: usize,
    pub(crate) w: usize,
    pub(crate) start: usize,
}

/// A sample's cell: the top-left corner `(x0, y0)` and the fractions `(fx, fy)` within it.
struct Cell<T> {
    x0: isize,
    y0: isize,
    fx: T,
    fy: T,
}

/// grid_sample(align_corners=False) pixel coordinates of a normalised location,
/// `x = loc_x * W - 0.5`; `None` when no corner can be inside the level (NaN included).
/// At `x = -1` exactly the cell is kept: its right corner has weight 0 but a gradient.
#[inline(always)]
fn locate<T: Float>(lx: T, ly: T, lvl: Level) -> Option<Cell<T>> {
    let half = T::from_f64(0.5);
    let (w, h) = (T::from_f64(lvl.w as f64), T::from_f64(lvl.h as f64));
    let x = lx * w - half;
    let y = ly * h - half;
    let minus_one = T::from_f64(-1.0);
    if !(x >= minus_one && x < w && y >= minus_one && y < h) {
        return None;
    }
    let (xf, yf) = (x.floor(), y.floor());
    Some(Cell {
        x0: xf.to_f64() as isize,
        y0: yf.to_f64() as isize,
        fx: x - xf,
        fy: y - yf,
    })
}

impl<T: Float> Cell<T> {
    /// The four corners `(x0, y0), (x0+1, y0), (x0, y0+1), (x0+1, y0+1)`: the key index within
    /// the level when inside it, and the bilinear weight.
    #[inline(always)]
    fn corners(&self, lvl: Level) -> [(Option<usize>, T); 4] {
        let one = T::one();
        let key = |dx: isize, dy: isize| {
            let (x, y) = (self.x0 + dx, self.y0 + dy);
            (x >= 0 && y >= 0 && (x as usize) < lvl.w && (y as usize) < lvl.h)
                .then(|| y as usize * lvl.w + x as usize)
        };
        let (gx, gy) = (one - self.fx, one - self.fy);
        [
            (key(0, 0), gx * gy),
            (key(1, 0), self.fx * gy),
            (key(0, 1), gx * self.fy),
            (key(1, 1), self.fx * self.fy),
        ]
    }
}

/// What the third input holds per (query, head): the attention weights themselves, or logits
/// that the kernels turn into weights with a softmax over the `levels * points` samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Weights {
    Probabilities,
    Logits,
}

/// The weights of one (query, head): `input` itself, or its softmax written into `scratch`
/// (`exp(x - max) / sum`, as PyTorch computes it).
#[inline(always)]
fn weights_of<'a, T: Float>(kind: Weights, input: &'a [T], scratch: &'a mut Vec<T>) -> &'a [T] {
    if kind == Weights::Probabilities {
        return input;
    }
    let max = input.iter().fold(
        T::from_f64(f64::NEG_INFINITY),
        |m, &x| if x > m { x } else { m },
    );
    scratch.resize(input.len(), T::zero());
    for (e, &x) in scratch.iter_mut().zip(input) {
        *e = (x - max).exp_nonpositive();
    }
    let sum = scratch.iter().fold(T::zero(), |s, &x| s + x);
    for x in scratch.iter_mut() {
        *x /= sum;
    }
    scratch
}

/// Appends the taps of the samples of one (query, head): `(key * key_stride + head_offset,
/// attention * corner weight)` for every in-bounds corner.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn collect_taps<T: Float>(
    taps: &mut Vec<(usize, T)>,
    levels: &[Level],
    points: usize,
    loc: &[T],
    attn: &[T],
    key_stride: usize,
    head_offset: usize,
) {
    taps.clear();
    for (l, &lvl) in levels.iter().enumerate() {
        for p in 0..points {
            let i = l * points + p;
            let Some(cell) = locate(loc[2 * i], loc[2 * i + 1], lvl) else {
                continue;
            };
            let a = attn[i];
            for (key, w) in cell.corners(lvl) {
                if let Some(k) = key {
                    taps.push(((lvl.start + k) * key_stride + head_offset, a * w));
                }
            }
        }
    }
}

/// Forward: `out[b, q, h*D..(h+1)*D] = sum_taps w * value[b, key, h, :]`, one query (all
/// heads) per task. (Heads as the outer loop over chunks of queries, which shrinks the value
/// rows in use by the number of heads, is no faster.)
pub(crate) fn forward<T: Float>(
    d: Dims,
    levels: &[Level],
    kind: Weights,
    value: &[T],
    loc: &[T],
    attn: &[T],
) -> Vec<T> {
    let row = d.heads * d.head_dim;
    let mut out = vec![T::zero(); d.bs * d.queries * row];
    if out.is_empty() {
        return out;
    }
    out.par_chunks_mut(row).enumerate().for_each_init(
        || (Vec::new(), Vec::new()),
        |(taps, probs), (bq, out_q)| {
            let inputs = (value, loc, attn);
            forward_query(d, levels, kind, inputs, bq, out_q, taps, probs)
        },
    );
    out
}

multiversion! {
    #[simd(avx2; per_level)]
    /// [`forward_query_impl`] for one query, fused multiply-adds in the AVX2 build.
    fn forward_query<T: Float>(
        d: Dims,
        levels: &[Level],
        kind: Weights,
        inputs: (&[T], &[T], &[T]),
        bq: usize,
        out_q: &mut [T],
        taps: &mut Vec<(usize, T)>,
        probs: &mut Vec<T>,
    ) {
        forward_query_impl::<T, { LEVEL.has_fma() }>(
            d, levels, kind, inputs, bq, out_q, taps, probs,
        )
    }
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn forward_query_impl<T: Float, const FUSED: bool>(
    d: Dims,
    levels: &[Level],
    kind: Weights,
    (value, loc, attn): (&[T], &[T], &[T]),
    bq: usize,
    out_q: &mut [T],
    taps: &mut Vec<(usize, T)>,
    probs: &mut Vec<T>,
) {
    let row = d.heads * d.head_dim;
    let samples = d.levels * d.points;
    let b = bq / d.queries;
    let value_b = &value[b * d.keys * row..][..d.keys * row];
    for (h, out_h) in out_q.chunks_exact_mut(d.head_dim).enumerate() {
        let s = (bq * d.heads + h) * samples;
        let loc_h = &loc[2 * s..][..2 * samples];
        let attn_h = weights_of(kind, &attn[s..][..samples], probs);
        collect_taps(taps, levels, d.points, loc_h, attn_h, row, h * d.head_dim);
        gather::<T, FUSED>(out_h, value_b, taps);
    }
}

/// The three gradients of one backward pass.
pub(crate) struct Grads<T> {
    /// (bs, keys, heads, head_dim), like `value`.
    pub(crate) value: Vec<T>,
    /// (bs, queries, heads, levels, points, 2), like the locations.
    pub(crate) loc: Vec<T>,
    /// (bs, queries, heads, levels, points), like the attention weights.
    pub(crate) attn: Vec<T>,
}

/// At most this many bytes of private value-gradient buffers, whatever the thread count.
const PARTIAL_BYTES: usize = 1 << 30;

/// Backward, fused: every (query, head) computes the four corner dots `<g, v_c>` of each
/// sample (the location and weight gradients, written in place) and scatters `a * w_c * g`
/// into the value gradient. Queries are split into contiguous ranges, about two per thread,
/// each scattering into its own value-sized buffer; the buffers are summed at the end.
pub(crate) fn backward<T: Float>(
    d: Dims,
    levels: &[Level],
    kind: Weights,
    grad: &[T],
    value: &[T],
    loc: &[T],
    attn: &[T],
) -> Grads<T> {
    let samples = d.heads * d.levels * d.points; // per query
    let nbq = d.bs * d.queries;
    let value_len = d.bs * d.keys * d.heads * d.head_dim;
    let mut out = Grads {
        value: Vec::new(),
        loc: vec![T::zero(); nbq * samples * 2],
        attn: vec![T::zero(); nbq * samples],
    };
    if nbq == 0 || samples == 0 || value_len == 0 {
        out.value = vec![T::zero(); value_len];
        return out;
    }
    let budget = (PARTIAL_BYTES / (value_len * std::mem::size_of::<T>())).max(1);
    let parts = (2 * rayon::current_num_threads()).min(budget).min(nbq);
    let chunk = nbq.div_ceil(parts);
    let mut partial: Vec<Vec<T>> = (0..nbq.div_ceil(chunk))
        .into_par_iter()
        .map(|_| vec![T::zero(); value_len])
        .collect();
    out.loc
        .par_chunks_mut(chunk * samples * 2)
        .zip(out.attn.par_chunks_mut(chunk * samples))
        .zip(partial.par_iter_mut())
        .enumerate()
        .for_each(|(c, ((gl, ga), gv))| {
            let mut probs = Vec::new();
            for (i, bq) in (c * chunk..nbq.min((c + 1) * chunk)).enumerate() {
                let gl = &mut gl[i * samples * 2..][..samples * 2];
                let ga = &mut ga[i * samples..][..samples];
                let inputs = (grad, value, loc, attn);
                backward_query(d, levels, kind, inputs, bq, gl, ga, gv, &mut probs);
            }
        });
    let Some((first, rest)) = partial.split_first_mut() else {
        out.value = vec![T::zero(); value_len];
        return out;
    };
    const SUM_CHUNK: usize = 1 << 14;
    first
        .par_chunks_mut(SUM_CHUNK)
        .enumerate()
        .for_each(|(i, dst)| {
            for r in rest.iter() {
                for (x, &y) in dst.iter_mut().zip(&r[i * SUM_CHUNK..]) {
                    *x += y;
                }
            }
        });
    out.value = std::mem::take(first);
    out
}

/// (grad, value, locations, weights) in C order.
type Inputs<'a, T> = (&'a [T], &'a [T], &'a [T], &'a [T]);

multiversion! {
    #[simd(avx2; per_level)]
    /// [`backward_query_impl`] for one query, fused multiply-adds in the AVX2 build.
    fn backward_query<T: Float>(
        d: Dims,
        levels: &[Level],
        kind: Weights,
        inputs: Inputs<T>,
        bq: usize,
        gl: &mut [T],
        ga: &mut [T],
        gv: &mut [T],
        probs: &mut Vec<T>,
    ) {
        backward_query_impl::<T, { LEVEL.has_fma() }>(
            d, levels, kind, inputs, bq, gl, ga, gv, probs,
        )
    }
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn backward_query_impl<T: Float, const FUSED: bool>(
    d: Dims,
    levels: &[Level],
    kind: Weights,
    (grad, value, loc, attn): Inputs<T>,
    bq: usize,
    gl: &mut [T],
    ga: &mut [T],
    gv: &mut [T],
    probs: &mut Vec<T>,
) {
    let row = d.heads * d.head_dim;
    let samples = d.levels * d.points; // per (query, head)
    let one = T::one();
    let b = bq / d.queries;
    let value_b = &value[b * d.keys * row..][..d.keys * row];
    let gv_b = &mut gv[b * d.keys * row..][..d.keys * row];
    // Corners outside the level read this zero row: one branch-free 4-way dot.
    let zero_row = [T::zero(); 64];
    let spare;
    let zeros: &[T] = if d.head_dim <= zero_row.len() {
        &zero_row[..d.head_dim]
    } else {
        spare = vec![T::zero(); d.head_dim];
        &spare
    };
    for h in 0..d.heads {
        let g = &grad[bq * row + h * d.head_dim..][..d.head_dim];
        let s0 = (bq * d.heads + h) * samples;
        let attn_h = weights_of(kind, &attn[s0..][..samples], probs);
        for (l, &lvl) in levels.iter().enumerate() {
            for p in 0..d.points {
                let i = l * d.points + p;
                let (lx, ly) = (loc[2 * (s0 + i)], loc[2 * (s0 + i) + 1]);
                let Some(cell) = locate(lx, ly, lvl) else {
                    continue; // every corner reads padding: zero gradients
                };
                let a = attn_h[i];
                let corners = cell.corners(lvl);
                let mut rows = [zeros; 4];
                let mut taps = [(0usize, T::zero()); 4];
                let mut n = 0;
                for (r, &(key, w)) in rows.iter_mut().zip(&corners) {
                    if let Some(k) = key {
                        let off = (lvl.start + k) * row + h * d.head_dim;
                        *r = &value_b[off..][..d.head_dim];
                        taps[n] = (off, a * w);
                        n += 1;
                    }
                }
                scatter::<T, FUSED>(gv_b, g, &taps[..n]);
                let dots = dot4::<T, FUSED>(g, rows);
                let (fx, fy) = (cell.fx, cell.fy);
                let dx = (one - fy) * (dots[1] - dots[0]) + fy * (dots[3] - dots[2]);
                let dy = (one - fx) * (dots[2] - dots[0]) + fx * (dots[3] - dots[1]);
                let j = h * samples + i;
                gl[2 * j] = a * dx * T::from_f64(lvl.w as f64);
                gl[2 * j + 1] = a * dy * T::from_f64(lvl.h as f64);
                ga[j] = (0..4).fold(T::zero(), |s, c| s + corners[c].1 * dots[c]);
            }
        }
        if kind == Weights::Logits {
            // Through the softmax: d logit_i = a_i (d a_i - sum_k a_k d a_k).
            let ga_h = &mut ga[h * samples..][..samples];
            let dot = ga_h
                .iter()
                .zip(attn_h)
                .fold(T::zero(), |s, (&g, &a)| s + g * a);
            for (g, &a) in ga_h.iter_mut().zip(attn_h) {
                *g = a * (*g - dot);
            }
        }
    }
}

/// Register tile widths: 8 AVX2 registers of f32 accumulators, 8 of f64; then tiles of 8.
const TILE_F32: usize = 64;
const TILE_F64: usize = 32;
const SMALL_TILE: usize = 8;

/// `out[d] = sum_taps w * src[off + d]`.
#[inline(always)]
fn gather<T: Float, const FUSED: bool>(out: &mut [T], src: &[T], taps: &[(usize, T)]) {
    let d0 = if std::mem::size_of::<T>() == 4 {
        gather_tiles::<T, TILE_F32, FUSED>(out, src, taps, 0)
    } else {
        gather_tiles::<T, TILE_F64, FUSED>(out, src, taps, 0)
    };
    let d0 = gather_tiles::<T, SMALL_TILE, FUSED>(out, src, taps, d0);
    gather_tiles::<T, 1, FUSED>(out, src, taps, d0);
}

#[inline(always)]
fn gather_tiles<T: Float, const TILE: usize, const FUSED: bool>(
    out: &mut [T],
    src: &[T],
    taps: &[(usize, T)],
    mut d0: usize,
) -> usize {
    while d0 + TILE <= out.len() {
        let mut acc = [T::zero(); TILE];
        for &(off, w) in taps {
            let v = &src[off + d0..][..TILE];
            for (a, &x) in acc.iter_mut().zip(v) {
                *a = madd::<T, FUSED>(w, x, *a);
            }
        }
        out[d0..d0 + TILE].copy_from_slice(&acc);
        d0 += TILE;
    }
    d0
}

/// `dst[off + d] += w * g[d]` for every tap.
#[inline(always)]
fn scatter<T: Float, const FUSED: bool>(dst: &mut [T], g: &[T], taps: &[(usize, T)]) {
    let d0 = if std::mem::size_of::<T>() == 4 {
        scatter_tiles::<T, TILE_F32, FUSED>(dst, g, taps, 0)
    } else {
        scatter_tiles::<T, TILE_F64, FUSED>(dst, g, taps, 0)
    };
    let d0 = scatter_tiles::<T, SMALL_TILE, FUSED>(dst, g, taps, d0);
    scatter_tiles::<T, 1, FUSED>(dst, g, taps, d0);
}

#[inline(always)]
fn scatter_tiles<T: Float, const TILE: usize, const FUSED: bool>(
    dst: &mut [T],
    g: &[T],
    taps: &[(usize, T)],
    mut d0: usize,
) -> usize {
    while d0 + TILE <= g.len() {
        let mut gt = [T::zero(); TILE];
        gt.copy_from_slice(&g[d0..d0 + TILE]);
        for &(off, w) in taps {
            let o = &mut dst[off + d0..][..TILE];
            for (x, &gv) in o.iter_mut().zip(&gt) {
                *x = madd::<T, FUSED>(w, gv, *x);
            }
        }
        d0 += TILE;
    }
    d0
}

/// `[<g, rows[c]>; 4]`: four dot products sharing the loads of `g`. With `FUSED` (only
/// inside the AVX2+FMA build) an intrinsics kernel: autovectorisation of this loop proved
/// fragile once inlined into the fused backward (scalar code with spilled accumulators).
#[inline(always)]
fn dot4<T: Float, const FUSED: bool>(g: &[T], rows: [&[T]; 4]) -> [T; 4] {
    let n = g.len();
    let rows = rows.map(|r| &r[..n]);
    #[cfg(target_arch = "x86_64")]
    if FUSED {
        use std::any::TypeId;
        // SAFETY: FUSED is only instantiated by the builds with FMA (`LEVEL.has_fma()`), which
        // run where the CPU has AVX2 and FMA; the casts are between `T` and the very type `TypeId` says it is;
        // every row holds `n` values (sliced above).
        unsafe {
            if TypeId::of::<T>() == TypeId::of::<f32>() {
                let cast = |x: &[T]| &*(x as *const [T] as *const [f32]);
                let d = dot4::dot4_f32(cast(g), rows.map(cast));
                return d.map(|x| T::from_f64(x as f64));
            }
            if TypeId::of::<T>() == TypeId::of::<f64>() {
                let cast = |x: &[T]| &*(x as *const [T] as *const [f64]);
                let d = dot4::dot4_f64(cast(g), rows.map(cast));
                return d.map(T::from_f64);
            }
        }
    }
    rows.map(|r| {
        g.iter()
            .zip(r)
            .fold(T::zero(), |s, (&a, &b)| madd::<T, FUSED>(a, b, s))
    })
}
