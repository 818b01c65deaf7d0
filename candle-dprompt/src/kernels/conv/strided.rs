//! Conv2d(3, stride 2, padding 1) as Winograd F(2, 2) on its four input phases. With `xp` the
//! input zero-padded by one, output `(oy, ox)` is `sum_{ky, kx} w[ky][kx] xp[2 oy + ky][2 ox +
//! kx]`: split by the parity of `ky` and `kx`, it is the sum of four stride-1 correlations of
//! the polyphase planes `xp[2m + a][2n + b]`: the 2x2 kernel `w[{0, 2}][{0, 2}]` (a = b = 0),
//! the 2x1 `w[{0, 2}][1]` (a = 0, b = 1), the 1x2 `w[1][{0, 2}]` and the 1x1 `w[1][1]`. With
//! the 1-D F(2, 2) (`B^T = [1 -1 0; 0 1 0; 0 -1 1]`, `G = [1 0; 1 1; 0 1]`, `A^T = [1 1 0;
//! 0 1 1]`, only 0 and +-1) on each axis a kernel spans two taps of, the 36 multiplies of a
//! 2x2 output tile (9 taps x 4 outputs) become 9 + 6 + 6 + 4 = 25 gemm components, as for
//! the stride-2 transposed conv (`transposed`, its adjoint).
//!
//! A 2x2 output tile reads the padded 5x5 patch at `(4i, 4j)`: padded rows/columns 0, 2, 4 of
//! it are phase 0, 1 and 3 phase 1. The input rows are split by column modulo 4 (as for
//! F(4x4, 3x3), `winograd::load_rows`), so every transform runs on unit-stride slices and no
//! polyphase copy of the input is made.
//!
//! Components (V and U), per tile: 0..9 phase (0,0) `[s][t]` (both axes transformed);
//! 9..15 phase (0,1) `[s][c]` (rows transformed, columns raw); 15..21 phase (1,0) `[r][t]`;
//! 21..25 phase (1,1) `[r][c]`.

use std::mem::MaybeUninit;

use super::planes::Planes;
use super::tile_gemms::{load_rows, v_slice, TileGemms, Tiling};
use super::transposed::{g2, COMPS};
use super::weight_transform::{transform, Components, Lanes, WeightSource};
use super::{Epilogue, OutPtr};
use crate::kernels::simd::multiversion;

/// The transformed weight (25, cout, cin) from the conv's OHWI weight (cout, 3, 3, cin), in
/// f64.
pub(crate) fn transform_weight(w: WeightSource, cout: usize, cin: usize) -> Vec<f32> {
    transform(w, cout, cin, "strided winograd", &StridedPhases)
}

/// The F(2, 2) phase components of a 3x3 / stride 2 conv.
struct StridedPhases;

impl Components<COMPS> for StridedPhases {
    #[inline(always)]
    fn of(&self, taps: &[Lanes; 9]) -> [Lanes; COMPS] {
        let g = |ky: usize, kx: usize| taps[ky * 3 + kx];
        let mut vals = [g(1, 1); COMPS]; // every one is set below
                                         // Rows transformed: taps ky = 0, 2 of column kx.
        let col = |kx: usize| g2(g(0, kx), g(2, kx));
        let (c0, c2) = (col(0), col(2));
        for s in 0..3 {
            let t = g2(c0[s], c2[s]);
            vals[s * 3..s * 3 + 3].copy_from_slice(&t);
        }
        let c1 = col(1);
        let r1 = g2(g(1, 0), g(1, 2));
        for i in 0..2 {
            for s in 0..3 {
                vals[9 + s * 2 + i] = c1[s];
                vals[15 + i * 3 + s] = r1[s];
            }
            for c in 0..2 {
                vals[21 + i * 2 + c] = g(1, 1);
            }
        }
        vals
    }
}

// As in `transposed`, each element loop writes one slice, so that it vectorises.

/// `out = a - b`.
#[inline(always)]
fn sub(a: &[f32], b: &[f32], out: &mut [f32]) {
    for ((o, &x), &y) in out.iter_mut().zip(a).zip(b) {
        *o = x - y;
    }
}

multiversion! {
    #[simd(avx512, avx2)]
    /// The components of one transformed-or-raw row of a tile row: `c` holds the row split by
    /// padded column modulo 4 (`c[k * seg + j]` = padded column `4 j + k`), tile j reading
    /// columns `4j .. 4j + 4`. Writes `t3` = the three column-transformed values (phase b =
    /// 0: columns 0, 2, 4) and `raw` = columns 1, 3 (phase b = 1), `n` tiles each.
    fn cols_row(c: &[f32], seg: usize, t3: [&mut [f32]; 3], raw: [&mut [f32]; 2], n: usize) {
        let (c0, c1, c2, c3) = (&c[..n], &c[seg..seg + n], &c[2 * seg..2 * seg + n], &c[3 * seg..3 * seg + n]);
        let c4 = &c[1..=n];
        let [t0, t1, t2] = t3;
        sub(c0, c2, &mut t0[..n]);
        t1[..n].copy_from_slice(c2);
        sub(c4, c2, &mut t2[..n]);
        let [r0, r1] = raw;
        r0[..n].copy_from_slice(c1);
        r1[..n].copy_from_slice(c3);
    }
}

multiversion! {
    #[simd(avx512, avx2)]
    /// `a - b` over whole split rows.
    fn sub_rows(a: &[f32], b: &[f32], out: &mut [f32]) {
        sub(a, b, out)
    }
}

multiversion! {
    #[simd(avx512, avx2)]
    /// V for channel `ci`, tile rows `range`: writes `v[(xi * cin + ci) * nt + t]`.
    ///
    /// # Safety
    /// `v` must be valid for `25 * cin * nt` floats, and no other thread may write channel `ci`.
    unsafe fn input_transform(x: &Planes, t: &Tiling, ci: usize, range: (usize, usize), v: OutPtr, nt: usize) {
        let (i0, rows) = range;
        let (tw, seg) = (t.tw, t.seg);
        let rl = 4 * seg;
        let base = x.plane(ci);
        // The five padded rows 4 ti .. 4 ti + 4, split; then rows 0 - 2 and 4 - 2.
        let mut split = vec![0f32; 5 * rl];
        let mut d = vec![0f32; 2 * rl];
        for ti in 0..rows {
            load_rows::<4>(base, t, i0 + ti, &mut split);
            let r: [&[f32]; 5] = std::array::from_fn(|k| &split[k * rl..(k + 1) * rl]);
            {
                let (d0, d2) = d.split_at_mut(rl);
                sub_rows(r[0], r[2], d0);
                sub_rows(r[4], r[2], d2);
            }
            let tile0 = ti * tw;
            // SAFETY (caller): the 25 components of channel ci, this block's tiles.
            let slice = |xi: usize| unsafe { v_slice(v, t, xi, ci, nt, tile0) };
            // Phase a = 0 rows s = 0, 1, 2 (transformed); a = 1 rows 1, 3 (raw).
            let src: [&[f32]; 5] = [&d[..rl], r[2], &d[rl..], r[1], r[3]];
            for (k, row) in src.into_iter().enumerate() {
                let (t3, raw) = if k < 3 {
                    ([0, 1, 2].map(|q| k * 3 + q), [0, 1].map(|q| 9 + k * 2 + q))
                } else {
                    let i = k - 3;
                    ([0, 1, 2].map(|q| 15 + i * 3 + q), [0, 1].map(|q| 21 + i * 2 + q))
                };
                cols_row(row, seg, t3.map(slice), raw.map(slice), tw);
            }
        }
    }
}

multiversion! {
    #[simd(avx512, avx2)]
    /// The 2x2 output tiles of one tile row of one channel as planes `y[p * 2 + q][j]`
    /// (output row `2 ti + p`, column `2 j + q`) from the 25 components `m`: each output sums
    /// the phases' `A^T` rows / columns.
    fn output_row(m: [&[f32]; COMPS], y: [&mut [f32]; 4], n: usize) {
        let x = m.map(|s| &s[..n]);
        for (pq, out) in y.into_iter().enumerate() {
            let (p, q) = (pq / 2, pq % 2);
            let a = [x[p * 3 + q], x[p * 3 + q + 1], x[(p + 1) * 3 + q], x[(p + 1) * 3 + q + 1]];
            let b = [x[9 + p * 2 + q], x[9 + (p + 1) * 2 + q]];
            let c = [x[15 + p * 3 + q], x[15 + p * 3 + q + 1]];
            let d = x[21 + p * 2 + q];
            for (j, o) in out[..n].iter_mut().enumerate() {
                *o = ((a[0][j] + a[1][j]) + (a[2][j] + a[3][j]))
                    + ((b[0][j] + b[1][j]) + (c[0][j] + c[1][j]))
                    + d[j];
            }
        }
    }
}

multiversion! {
    #[simd(avx512, avx2)]
    /// `line[2 j + q] = planes[q][j]`.
    fn interleave2(planes: [&[f32]; 2], line: &mut [f32], n: usize) {
        let [q0, q1] = planes.map(|s| &s[..n]);
        for (j, pair) in line[..2 * n].chunks_exact_mut(2).enumerate() {
            pair[0] = q0[j];
            pair[1] = q1[j];
        }
    }
}

multiversion! {
    #[simd(avx512, avx2)]
    /// Output rows of channel `co` for tile rows `range`, with the epilogue.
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
        out_hw: (usize, usize),
        epi: &Epilogue,
        out: OutPtr,
    ) {
        let ((i0, rows), (ho, wo)) = (range, out_hw);
        let tw = t.tw;
        let mut planes = vec![0f32; 4 * tw];
        let mut line = vec![0f32; 2 * tw];
        for ti in 0..rows {
            let tile0 = ti * tw;
            let mm: [&[f32]; COMPS] =
                std::array::from_fn(|xi| &m[(xi * t.cout + co) * nt + tile0..][..tw]);
            {
                let mut chunks = planes.chunks_exact_mut(tw);
                let y: [&mut [f32]; 4] = std::array::from_fn(|_| chunks.next().unwrap_or_default());
                output_row(mm, y, tw);
            }
            for p in 0..2 {
                let oy = 2 * (i0 + ti) + p;
                if oy >= ho {
                    break;
                }
                let q = [&planes[2 * p * tw..(2 * p + 1) * tw], &planes[(2 * p + 1) * tw..(2 * p + 2) * tw]];
                interleave2(q, &mut line, tw);
                // SAFETY (caller): row (co, oy) belongs to this block and channel.
                unsafe { epi.write(co, &line[..wo], out, (co * ho + oy) * wo) };
            }
        }
    }
}

/// Conv2d(3, stride 2, padding 1). x: (cin, h, w); u: [`transform_weight`] (25, cout, cin);
/// out: (cout, (h - 1) / 2 + 1, (w - 1) / 2 + 1), every element written.
pub(crate) fn conv3x3_s2(
    x: &Planes,
    u: &[f32],
    cout: usize,
    epi: Epilogue,
    out: &mut [MaybeUninit<f32>],
) {
    let (cin, h, w) = (x.c, x.h, x.w);
    let (ho, wo) = ((h - 1) / 2 + 1, (w - 1) / 2 + 1);
    assert_eq!(out.len(), cout * ho * wo, "strided winograd: output size");
    let (th, tw) = (ho.div_ceil(2), wo.div_ceil(2));
    // Tile j reads padded columns up to 4 tw, i.e. split index tw: seg = tw + 1 holds them
    // (and every column of the row: 4 tw >= 2 wo >= w).
    let t = Tiling {
        cin,
        cout,
        h,
        w,
        tw,
        seg: tw + 1,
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
        |co, range, m, nt| unsafe {
            output_transform(m, &t, co, range, nt, (ho, wo), &epi, out_ptr)
        },
    );
}
