//! ConvTranspose2d(3, stride 2, padding 1, output_padding 0 or 1) as Winograd F(2, 2) on its
//! output phases. Output `(2m + a, 2n + b)` is an ordinary correlation of the input with a
//! phase kernel: `w[1][1]` (a = b = 0), the 1x2 `[w[1][2], w[1][0]]` (a = 0, b = 1), the 2x1
//! `[w[2][1]; w[0][1]]` (a = 1, b = 0) and the 2x2 `[w[2][2] w[2][0]; w[0][2] w[0][0]]`
//! (a = b = 1), reading `x[m + dy][n + dx]` (zero beyond the input: the bottom/right
//! output padding). A 2x2 input tile gives a 4x4 output block; with the 1-D F(2, 2)
//! (`B^T = [1 -1 0; 0 1 0; 0 -1 1]`, `G = [1 0; 1 1; 0 1]`, `A^T = [1 1 0; 0 1 1]`, only
//! 0 and 1 coefficients) on each axis a kernel spans, the 36 multiplies of a block (9 taps x 4
//! positions) become 4 + 6 + 6 + 9 = 25 gemm components.
//!
//! Components (V and U), per tile: 0..4 phase (0,0) `[i][c]`; 4..10 phase (0,1) `[i][s]`
//! (columns transformed); 10..16 phase (1,0) `[s][c]` (rows transformed); 16..25 phase (1,1)
//! `[s][t]` (both).

use std::mem::MaybeUninit;

use super::planes::Planes;
use super::tile_gemms::TileGemms;
pub(crate) use super::weight_transform::WeightSource;
use super::weight_transform::{transform, Components, Lanes};
use super::{Epilogue, OutPtr};
use crate::kernels::simd::multiversion;

/// Components per tile (here and in `strided`).
pub(crate) const COMPS: usize = 25;

/// `G k` of F(2, 2): `[k0, k0 + k1, k1]`.
#[inline(always)]
pub(crate) fn g2(k0: Lanes, k1: Lanes) -> [Lanes; 3] {
    [k0, k0 + k1, k1]
}

/// The transformed weight (25, cout, cin) from the transposed conv's weight laid out
/// (cout, 3, 3, cin), in f64.
pub(crate) fn transform_weight(w: WeightSource, cout: usize, cin: usize) -> Vec<f32> {
    transform(w, cout, cin, "transposed winograd", &TransposedPhases)
}

/// The F(2, 2) phase components of a stride-2 transposed conv.
struct TransposedPhases;

impl Components<COMPS> for TransposedPhases {
    #[inline(always)]
    fn of(&self, taps: &[Lanes; 9]) -> [Lanes; COMPS] {
        let g = |ky: usize, kx: usize| taps[ky * 3 + kx];
        let mut vals = [g(1, 1); COMPS]; // every one is set below; 0..4 stay g(1, 1)
        let col = g2(g(1, 2), g(1, 0));
        let row = g2(g(2, 1), g(0, 1));
        for i in 0..2 {
            for s in 0..3 {
                vals[4 + i * 3 + s] = col[s];
                vals[10 + s * 2 + i] = row[s];
            }
        }
        // Rows dy = 0, 1 use ky = 2, 0; columns dx = 0, 1 use kx = 2, 0.
        let gk0 = g2(g(2, 2), g(0, 2)); // column dx = 0, transformed over dy
        let gk1 = g2(g(2, 0), g(0, 0)); // column dx = 1
        for s in 0..3 {
            let t = g2(gk0[s], gk1[s]);
            for (tt, &v) in t.iter().enumerate() {
                vals[16 + s * 3 + tt] = v;
            }
        }
        vals
    }
}

/// Geometry of one call.
#[derive(Clone, Copy)]
struct Tiling {
    cin: usize,
    cout: usize,
    h: usize,
    w: usize,
    ho: usize,
    wo: usize,
    /// Tile columns ceil(w / 2); the even/odd split rows are `tw + 1` long.
    tw: usize,
}

multiversion! {
    #[simd(avx512, avx2)]
    /// Splits input row `src` (or a zero row) into its even (`e[j] = x[2j]`) and odd
    /// (`o[j] = x[2j + 1]`) columns, zero beyond the row.
    fn split(src: Option<&[f32]>, e: &mut [f32], o: &mut [f32]) {
        e.fill(0.0);
        o.fill(0.0);
        let Some(s) = src else { return };
        let pairs = s.chunks_exact(2);
        let tail = pairs.remainder();
        for ((p, e), o) in pairs.zip(e.iter_mut()).zip(o.iter_mut()) {
            *e = p[0];
            *o = p[1];
        }
        if let [last] = tail {
            e[s.len() / 2] = *last;
        }
    }
}

// The element loops below each write one slice: with all 25 (or 16) output slices in one
// loop, LLVM cannot prove them disjoint (slices inside an array carry no `noalias`) and left
// the loop scalar.

/// `out = a - b`.
#[inline(always)]
fn sub(a: &[f32], b: &[f32], out: &mut [f32]) {
    for ((o, &x), &y) in out.iter_mut().zip(a).zip(b) {
        *o = x - y;
    }
}

/// `out = a + b`.
#[inline(always)]
fn add2(a: &[f32], b: &[f32], out: &mut [f32]) {
    for ((o, &x), &y) in out.iter_mut().zip(a).zip(b) {
        *o = x + y;
    }
}

/// `out = ((a + b) + c) + d`.
#[inline(always)]
fn add4(a: &[f32], b: &[f32], c: &[f32], d: &[f32], out: &mut [f32]) {
    for ((((o, &x), &y), &z), &w) in out.iter_mut().zip(a).zip(b).zip(c).zip(d) {
        *o = x + y + z + w;
    }
}

multiversion! {
    #[simd(avx512, avx2)]
    /// The 25 components of one tile row of one channel from its three input rows (split):
    /// `rows[r] = (even, odd)` of input row `2 ti + r`. `scratch`: 9 n floats.
    fn input_row(rows: [(&[f32], &[f32]); 3], v: [&mut [f32]; COMPS], n: usize, scratch: &mut [f32]) {
        let [(e0, o0), (e1, o1), (e2, o2)] = rows;
        let (e0n, e1n, e2n) = (&e0[1..=n], &e1[1..=n], &e2[1..=n]);
        let (e0, o0, e1, o1, e2, o2) = (&e0[..n], &o0[..n], &e1[..n], &o1[..n], &e2[..n], &o2[..n]);
        let v = v.map(|s| &mut s[..n]);
        // Per row r: C = (x0 - x1, x1, x2 - x1), columns transformed (rows 0, 1, 2 = a, b, c).
        let (ca, rest) = scratch[..9 * n].split_at_mut(3 * n);
        let (cb, cc) = rest.split_at_mut(3 * n);
        for (c, (e, o, en)) in [(&mut *ca, (e0, o0, e0n)), (&mut *cb, (e1, o1, e1n)), (&mut *cc, (e2, o2, e2n))] {
            let (c0, rest) = c.split_at_mut(n);
            let (c1, c2) = rest.split_at_mut(n);
            sub(e, o, c0);
            c1.copy_from_slice(o);
            sub(en, o, c2);
        }
        let (ca, cb, cc): (&[f32], &[f32], &[f32]) = (ca, cb, cc);
        // Phase (0,0): rows 0, 1 raw.
        v[0].copy_from_slice(e0);
        v[1].copy_from_slice(o0);
        v[2].copy_from_slice(e1);
        v[3].copy_from_slice(o1);
        // Phase (0,1): rows 0, 1, columns transformed.
        for s in 0..3 {
            v[4 + s].copy_from_slice(&ca[s * n..(s + 1) * n]);
            v[7 + s].copy_from_slice(&cb[s * n..(s + 1) * n]);
        }
        // Phase (1,0): rows transformed, columns raw.
        sub(e0, e1, v[10]);
        sub(o0, o1, v[11]);
        v[12].copy_from_slice(e1);
        v[13].copy_from_slice(o1);
        sub(e2, e1, v[14]);
        sub(o2, o1, v[15]);
        // Phase (1,1): both.
        for t in 0..3 {
            sub(&ca[t * n..(t + 1) * n], &cb[t * n..(t + 1) * n], v[16 + t]);
            v[19 + t].copy_from_slice(&cb[t * n..(t + 1) * n]);
            sub(&cc[t * n..(t + 1) * n], &cb[t * n..(t + 1) * n], v[22 + t]);
        }
    }
}

multiversion! {
    #[simd(avx512, avx2)]
    /// The 4x4 output blocks of one tile row of one channel as 16 planes `p[r * 4 + q][j]`
    /// (output row `4 ti + r`, column `4 j + q`) from the 25 components `m`.
    fn output_row(m: [&[f32]; COMPS], p: [&mut [f32]; 16], n: usize) {
        let x = m.map(|s| &s[..n]);
        let p = p.map(|s| &mut s[..n]);
        for i in 0..2 {
            for c in 0..2 {
                // a = 0, b = 0 / 1; a = 1, b = 0 / 1 (A^T = [1 1 0; 0 1 1]).
                p[(2 * i) * 4 + 2 * c].copy_from_slice(x[i * 2 + c]);
                add2(x[4 + i * 3 + c], x[4 + i * 3 + c + 1], p[(2 * i) * 4 + 2 * c + 1]);
                add2(x[10 + i * 2 + c], x[10 + (i + 1) * 2 + c], p[(2 * i + 1) * 4 + 2 * c]);
                add4(
                    x[16 + i * 3 + c],
                    x[16 + i * 3 + c + 1],
                    x[16 + (i + 1) * 3 + c],
                    x[16 + (i + 1) * 3 + c + 1],
                    p[(2 * i + 1) * 4 + 2 * c + 1],
                );
            }
        }
    }
}

multiversion! {
    #[simd(avx512, avx2)]
    /// `line[4 j + q] = planes[q][j]`.
    fn interleave4(planes: [&[f32]; 4], line: &mut [f32], n: usize) {
        let [q0, q1, q2, q3] = planes.map(|s| &s[..n]);
        for (j, quad) in line[..4 * n].chunks_exact_mut(4).enumerate() {
            quad[0] = q0[j];
            quad[1] = q1[j];
            quad[2] = q2[j];
            quad[3] = q3[j];
        }
    }
}

multiversion! {
    #[simd(avx512, avx2)]
    /// V for channel `ci`, tile rows `range`.
    ///
    /// # Safety
    /// `v` must be valid for `25 * cin * nt` floats, and no other thread may write channel `ci`.
    unsafe fn input_transform(x: &Planes, t: &Tiling, ci: usize, range: (usize, usize), v: OutPtr, nt: usize) {
        let (i0, rows) = range;
        let (tw, h, w) = (t.tw, t.h, t.w);
        let seg = tw + 1;
        let (base, stride) = x.plane(ci);
        let mut split_rows = vec![0f32; 6 * seg];
        let mut scratch = vec![0f32; 9 * tw];
        for ti in 0..rows {
            let r0 = 2 * (i0 + ti);
            for (r, chunk) in split_rows.chunks_exact_mut(2 * seg).enumerate() {
                let (e, o) = chunk.split_at_mut(seg);
                let src = (r0 + r < h).then(|| &base[(r0 + r) * stride..][..w]);
                split(src, e, o);
            }
            let row = |r: usize| {
                let c = &split_rows[r * 2 * seg..(r + 1) * 2 * seg];
                c.split_at(seg)
            };
            let tile0 = ti * tw;
            // SAFETY (caller): the 25 components of channel ci, this block's tiles.
            let out: [&mut [f32]; COMPS] = std::array::from_fn(|xi| unsafe {
                std::slice::from_raw_parts_mut(v.0.add((xi * t.cin + ci) * nt + tile0), tw)
            });
            input_row([row(0), row(1), row(2)], out, tw, &mut scratch);
        }
    }
}

multiversion! {
    #[simd(avx512, avx2)]
    /// Output rows of channel `co` for tile rows `range`, with bias and activation.
    ///
    /// # Safety
    /// `out` must be valid for `cout * ho * wo` floats and no other thread may write these
    /// rows.
    unsafe fn output_transform(
        m: &[f32],
        t: &Tiling,
        co: usize,
        range: (usize, usize),
        nt: usize,
        epi: &Epilogue,
        out: OutPtr,
    ) {
        let (i0, rows) = range;
        let (tw, ho, wo) = (t.tw, t.ho, t.wo);
        let mut planes = vec![0f32; 16 * tw];
        let mut line = vec![0f32; 4 * tw];
        for ti in 0..rows {
            let tile0 = ti * tw;
            let mm: [&[f32]; COMPS] =
                std::array::from_fn(|xi| &m[(xi * t.cout + co) * nt + tile0..][..tw]);
            {
                let mut chunks = planes.chunks_exact_mut(tw);
                let p: [&mut [f32]; 16] = std::array::from_fn(|_| chunks.next().unwrap_or_default());
                output_row(mm, p, tw);
            }
            for r in 0..4 {
                let oy = 4 * (i0 + ti) + r;
                if oy >= ho {
                    break;
                }
                let q: [&[f32]; 4] =
                    std::array::from_fn(|q| &planes[(r * 4 + q) * tw..(r * 4 + q + 1) * tw]);
                interleave4(q, &mut line, tw);
                // SAFETY (caller): row (co, oy) belongs to this block and channel.
                unsafe { epi.write(co, &line[..wo], out, (co * ho + oy) * wo) };
            }
        }
    }
}

/// ConvTranspose2d(3, stride 2, padding 1, output_padding `op` in {0, 1}).
/// x: (cin, h, w); u: [`transform_weight`] (25, cout, cin); out: (cout, 2h - 1 + op,
/// 2w - 1 + op).
pub(crate) fn conv_transpose(
    x: &Planes,
    u: &[f32],
    cout: usize,
    op: usize,
    epi: Epilogue,
    out: &mut [MaybeUninit<f32>],
) {
    let (cin, h, w) = (x.c, x.h, x.w);
    let (ho, wo) = (2 * h - 1 + op, 2 * w - 1 + op);
    assert_eq!(
        out.len(),
        cout * ho * wo,
        "transposed winograd: output size"
    );
    let (th, tw) = (h.div_ceil(2), w.div_ceil(2));
    let t = Tiling {
        cin,
        cout,
        h,
        w,
        ho,
        wo,
        tw,
    };
    let out_ptr = OutPtr(out.as_mut_ptr().cast());
    let tiles = TileGemms {
        comps: COMPS,
        cin,
        cout,
        th,
        tw,
        u,
    };
    // SAFETY: each transform writes only its channel's V rows / output rows of its block.
    tiles.run(
        |ci, range, v, nt| unsafe { input_transform(x, &t, ci, range, v, nt) },
        |co, range, m, nt| unsafe { output_transform(m, &t, co, range, nt, &epi, out_ptr) },
    );
}
