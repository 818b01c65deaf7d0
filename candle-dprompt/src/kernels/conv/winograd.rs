//! Winograd convolution for the 3x3 / stride 1 / padding 1 convs (Lavin & Gray, 2016): each
//! `m x m` output tile is `A^T [ (G g G^T) . (B^T d B) ] A` over its `a x a` input tile
//! (`a = m + 2`), so the `9 m^2` multiplies per tile and channel pair of the direct conv
//! become `a^2`, done as `a^2` gemms `M[xi] (Cout x T) = U[xi] (Cout x Cin) . V[xi] (Cin x T)`
//! over a block of T tiles. Two variants:
//!
//! - F(2x2, 3x3), [`Variant::F2`]: 16 instead of 36 multiplies (2.25x). B and A hold only 0
//!   and +-1, G only 0, +-1/2 and 1: as accurate as the direct sum to a few ulps.
//!   `B^T = [1 0 -1 0; 0 1 1 0; 0 -1 1 0; 0 1 0 -1]`, `G = [1 0 0; .5 .5 .5; .5 -.5 .5; 0 0 1]`,
//!   `A^T = [1 1 1 0; 0 1 -1 -1]`.
//! - F(4x4, 3x3), [`Variant::F4`]: 36 instead of 144 (4x), interpolation points 0, +-1, +-2
//!   (the standard matrices, below in [`input_f4`], [`output_f4`], [`G4`]). Its transforms
//!   scale values by up to ~100, so it loses about one decimal digit against the direct sum
//!   (measured in the tests).
//!
//! `U = G g G^T` is computed once per weight, in f64. The input transform reads the input rows
//! of a tile row zero-padded (one row/column at the top/left, up to a whole tile at the
//! bottom/right) and split by column modulo `m`, so both transforms run on unit-stride slices;
//! no padded copy of the input is made.

use std::mem::MaybeUninit;

use super::planes::Planes;
use super::tile_gemms::{load_rows, v_slice, TileGemms, Tiling};
use super::weight_transform::{transform, Components, Lanes, WeightSource};
use super::{Epilogue, OutPtr};
use crate::kernels::simd::multiversion;

/// Which Winograd algorithm.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Variant {
    /// F(2x2, 3x3).
    F2,
    /// F(4x4, 3x3).
    F4,
}

impl Variant {
    /// Output tile size m.
    pub fn output_tile(self) -> usize {
        self.m()
    }

    /// Output tile size m.
    fn m(self) -> usize {
        match self {
            Variant::F2 => 2,
            Variant::F4 => 4,
        }
    }
    /// Input tile size a = m + 2.
    fn alpha(self) -> usize {
        self.m() + 2
    }
}

/// G of F(2x2, 3x3) (4 x 3).
pub(super) const G2: [[f64; 3]; 4] = [
    [1.0, 0.0, 0.0],
    [0.5, 0.5, 0.5],
    [0.5, -0.5, 0.5],
    [0.0, 0.0, 1.0],
];

/// G of F(4x4, 3x3) (6 x 3).
const G4: [[f64; 3]; 6] = [
    [0.25, 0.0, 0.0],
    [-1.0 / 6.0, -1.0 / 6.0, -1.0 / 6.0],
    [-1.0 / 6.0, 1.0 / 6.0, -1.0 / 6.0],
    [1.0 / 24.0, 1.0 / 12.0, 1.0 / 6.0],
    [1.0 / 24.0, -1.0 / 12.0, 1.0 / 6.0],
    [0.0, 0.0, 1.0],
];

/// `U = G g G^T` for every (cout, cin) pair of an OHWI weight (cout, 3, 3, cin):
/// (a^2, cout, cin), row-major per component, computed in f64.
pub(crate) fn transform_weight(
    variant: Variant,
    w: WeightSource,
    cout: usize,
    cin: usize,
) -> Vec<f32> {
    match variant {
        Variant::F2 => transform(w, cout, cin, "winograd", &GgGt::<false>),
        Variant::F4 => transform(w, cout, cin, "winograd", &GgGt::<true>),
    }
}

/// `G g G^T` of [`Lanes`] pairs (`A x A`, row-major), G of F(2x2, 3x3) or F(4x4, 3x3) by
/// [`Variant`]: a type per G, so that its entries are constants where it inlines (read from a
/// runtime table, the compiler gathered them). Each sum is left to right, as
/// `Iterator::sum` adds (from -0.0, which changes no value).
struct GgGt<const F4: bool>;

impl Components<16> for GgGt<false> {
    #[inline(always)]
    fn of(&self, g: &[Lanes; 9]) -> [Lanes; 16] {
        g_g_gt::<4, 16>(&G2, g)
    }
}

impl Components<36> for GgGt<true> {
    #[inline(always)]
    fn of(&self, g: &[Lanes; 9]) -> [Lanes; 36] {
        g_g_gt::<6, 36>(&G4, g)
    }
}

#[inline(always)]
fn g_g_gt<const A: usize, const AA: usize>(g_rows: &[[f64; 3]; A], g: &[Lanes; 9]) -> [Lanes; AA] {
    let mut u = [g[0]; AA];
    for r in 0..A {
        let gr = g_rows[r];
        // t[kx] = (G g)[r][kx]
        let t0 = g[0] * gr[0] + g[3] * gr[1] + g[6] * gr[2];
        let t1 = g[1] * gr[0] + g[4] * gr[1] + g[7] * gr[2];
        let t2 = g[2] * gr[0] + g[5] * gr[1] + g[8] * gr[2];
        for c in 0..A {
            let gc = g_rows[c];
            u[r * A + c] = t0 * gc[0] + t1 * gc[1] + t2 * gc[2];
        }
    }
    u
}

multiversion! {
    #[simd(avx512, avx2)]
    /// F(2x2, 3x3) V for channel `ci`, tile rows `range`: writes `v[xi * cin * nt + ci * nt + t]`.
    ///
    /// # Safety
    /// `v` must be valid for `16 * cin * nt` floats, and no other thread may write channel `ci`.
    pub(super) unsafe fn input_f2(x: &Planes, t: &Tiling, ci: usize, range: (usize, usize), v: OutPtr, nt: usize) {
        let (i0, rows) = range;
        let (tw, seg) = (t.tw, t.seg);
        let rl = 2 * seg;
        let base = x.plane(ci);
        let mut split = vec![0f32; 4 * rl];
        let mut d = vec![0f32; 4 * rl];
        for ti in 0..rows {
            load_rows::<2>(base, t, i0 + ti, &mut split);
            let (p0, rest) = split.split_at(rl);
            let (p1, rest) = rest.split_at(rl);
            let (p2, p3) = rest.split_at(rl);
            // Vertical (B^T on rows): d0 = p0 - p2, d1 = p1 + p2, d2 = p2 - p1, d3 = p1 - p3.
            let (d0, rest) = d.split_at_mut(rl);
            let (d1, rest) = rest.split_at_mut(rl);
            let (d2, d3) = rest.split_at_mut(rl);
            for (((((d0, d1), d2), d3), (&a, &b)), (&c, &e)) in d0
                .iter_mut()
                .zip(d1.iter_mut())
                .zip(d2.iter_mut())
                .zip(d3.iter_mut())
                .zip(p0.iter().zip(p1))
                .zip(p2.iter().zip(p3))
            {
                *d0 = a - c;
                *d1 = b + c;
                *d2 = c - b;
                *d3 = b - e;
            }
            let tile0 = ti * tw;
            for (r, dr) in [&*d0, &*d1, &*d2, &*d3].into_iter().enumerate() {
                let (e, o) = dr.split_at(seg);
                // SAFETY (caller): components (r, 0..4), channel ci, this block's tiles.
                let out: [&mut [f32]; 4] =
                    std::array::from_fn(|c| unsafe { v_slice(v, t, r * 4 + c, ci, nt, tile0) });
                bt2_cols(e, o, out, tw);
            }
        }
    }
}

/// `B^T d` of F(4x4, 3x3) for one 6-vector.
#[inline(always)]
fn bt4(d: [f32; 6]) -> [f32; 6] {
    [
        4.0 * d[0] - 5.0 * d[2] + d[4],
        -4.0 * (d[1] + d[2]) + d[3] + d[4],
        4.0 * (d[1] - d[2]) - d[3] + d[4],
        -2.0 * (d[1] - d[3]) - d[2] + d[4],
        2.0 * (d[1] - d[3]) - d[2] + d[4],
        4.0 * d[1] - 5.0 * d[3] + d[5],
    ]
}

/// `A^T m` of F(4x4, 3x3) for one 6-vector.
#[inline(always)]
fn at4(m: [f32; 6]) -> [f32; 4] {
    let (s12, d12) = (m[1] + m[2], m[1] - m[2]);
    let (s34, d34) = (m[3] + m[4], m[3] - m[4]);
    [
        m[0] + s12 + s34,
        d12 + 2.0 * d34,
        s12 + 4.0 * s34,
        d12 + 8.0 * d34 + m[5],
    ]
}

multiversion! {
    #[simd(avx512, avx2)]
    /// `out[s][j] = (B^T [c[0][j], .., c[5][j]])[s]` for `j < n`: F(4x4, 3x3)'s input
    /// transform along one axis, on six rows at once. (A real function, so that the output
    /// slices are known not to alias the inputs and the loop vectorises.)
    fn bt4_rows(c: [&[f32]; 6], out: [&mut [f32]; 6], n: usize) {
        let [c0, c1, c2, c3, c4, c5] = c;
        let (c0, c1, c2, c3, c4, c5) = (&c0[..n], &c1[..n], &c2[..n], &c3[..n], &c4[..n], &c5[..n]);
        let [o0, o1, o2, o3, o4, o5] = out;
        let (o0, o1, o2) = (&mut o0[..n], &mut o1[..n], &mut o2[..n]);
        let (o3, o4, o5) = (&mut o3[..n], &mut o4[..n], &mut o5[..n]);
        for j in 0..n {
            let y = bt4([c0[j], c1[j], c2[j], c3[j], c4[j], c5[j]]);
            o0[j] = y[0];
            o1[j] = y[1];
            o2[j] = y[2];
            o3[j] = y[3];
            o4[j] = y[4];
            o5[j] = y[5];
        }
    }
}

multiversion! {
    #[simd(avx512, avx2)]
    /// `out[a][j] = (A^T [c[0][j], .., c[5][j]])[a]` for `j < n`: F(4x4, 3x3)'s output
    /// transform along one axis.
    fn at4_rows(c: [&[f32]; 6], out: [&mut [f32]; 4], n: usize) {
        let [c0, c1, c2, c3, c4, c5] = c;
        let (c0, c1, c2, c3, c4, c5) = (&c0[..n], &c1[..n], &c2[..n], &c3[..n], &c4[..n], &c5[..n]);
        let [o0, o1, o2, o3] = out;
        let (o0, o1, o2, o3) = (&mut o0[..n], &mut o1[..n], &mut o2[..n], &mut o3[..n]);
        for j in 0..n {
            let y = at4([c0[j], c1[j], c2[j], c3[j], c4[j], c5[j]]);
            o0[j] = y[0];
            o1[j] = y[1];
            o2[j] = y[2];
            o3[j] = y[3];
        }
    }
}

multiversion! {
    #[simd(avx512, avx2)]
    /// F(2x2, 3x3)'s horizontal input transform of one row: tile j reads columns 2j..2j+3 =
    /// e[j], o[j], e[j+1], o[j+1] of the even/odd split row.
    fn bt2_cols(e: &[f32], o: &[f32], out: [&mut [f32]; 4], n: usize) {
        let (e0, e1, o0, o1) = (&e[..n], &e[1..=n], &o[..n], &o[1..=n]);
        let [v0, v1, v2, v3] = out;
        let (v0, v1, v2, v3) = (&mut v0[..n], &mut v1[..n], &mut v2[..n], &mut v3[..n]);
        for j in 0..n {
            v0[j] = e0[j] - e1[j];
            v1[j] = o0[j] + e1[j];
            v2[j] = e1[j] - o0[j];
            v3[j] = o0[j] - o1[j];
        }
    }
}

multiversion! {
    #[simd(avx512, avx2)]
    /// F(4x4, 3x3) V for channel `ci`, tile rows `range` (see [`input_f2`]).
    ///
    /// # Safety
    /// `v` must be valid for `36 * cin * nt` floats, and no other thread may write channel `ci`.
    unsafe fn input_f4(x: &Planes, t: &Tiling, ci: usize, range: (usize, usize), v: OutPtr, nt: usize) {
        let (i0, rows) = range;
        let (tw, seg) = (t.tw, t.seg);
        let rl = 4 * seg;
        let base = x.plane(ci);
        let mut split = vec![0f32; 6 * rl];
        let mut d = vec![0f32; 6 * rl];
        for ti in 0..rows {
            load_rows::<4>(base, t, i0 + ti, &mut split);
            // Vertical (B^T on the 6 rows), elementwise over the split rows.
            {
                let p: [&[f32]; 6] = std::array::from_fn(|k| &split[k * rl..(k + 1) * rl]);
                let (d0, rest) = d.split_at_mut(rl);
                let (d1, rest) = rest.split_at_mut(rl);
                let (d2, rest) = rest.split_at_mut(rl);
                let (d3, rest) = rest.split_at_mut(rl);
                let (d4, d5) = rest.split_at_mut(rl);
                bt4_rows(p, [d0, d1, d2, d3, d4, d5], rl);
            }
            let tile0 = ti * tw;
            for r in 0..6 {
                let dr = &d[r * rl..(r + 1) * rl];
                // Tile j's padded columns 4j..4j+5: comps 0..3 at j, then comps 0, 1 at j + 1.
                let c: [&[f32]; 6] = [
                    &dr[..tw],
                    &dr[seg..seg + tw],
                    &dr[2 * seg..2 * seg + tw],
                    &dr[3 * seg..3 * seg + tw],
                    &dr[1..=tw],
                    &dr[seg + 1..=seg + tw],
                ];
                // SAFETY (caller): components (r, 0..6), channel ci, this block's tiles.
                let out: [&mut [f32]; 6] =
                    std::array::from_fn(|s| unsafe { v_slice(v, t, r * 6 + s, ci, nt, tile0) });
                bt4_rows(c, out, tw);
            }
        }
    }
}

multiversion! {
    #[simd(avx512, avx2)]
    /// F(2x2, 3x3) output rows of channel `co` for tile rows `range` from `m[xi * cout * nt +
    /// co * nt + t]`, with bias and activation.
    ///
    /// # Safety
    /// `out` must be valid for `cout * h * w` floats and no other thread may write these rows.
    unsafe fn output_f2(
        m: &[f32],
        t: &Tiling,
        co: usize,
        range: (usize, usize),
        nt: usize,
        epi: &Epilogue,
        out: OutPtr,
    ) {
        let (i0, rows) = range;
        let (tw, w, h) = (t.tw, t.w, t.h);
        // s[a][c] (8 rows of tw), y[a][b] (4 rows of tw), an interleaved output line (2 tw).
        let mut buf = vec![0f32; 14 * tw];
        for ti in 0..rows {
            let tile0 = ti * tw;
            let mm: [&[f32]; 16] =
                std::array::from_fn(|xi| &m[(xi * t.cout + co) * nt + tile0..][..tw]);
            let (s, rest) = buf.split_at_mut(8 * tw);
            let (y, line) = rest.split_at_mut(4 * tw);
            // Rows (A^T on rows): s0[c] = m0c + m1c + m2c, s1[c] = m1c - m2c - m3c.
            {
                let (s0, s1) = s.split_at_mut(4 * tw);
                for c in 0..4 {
                    at_pair(
                        mm[c],
                        mm[4 + c],
                        mm[8 + c],
                        mm[12 + c],
                        &mut s0[c * tw..(c + 1) * tw],
                        &mut s1[c * tw..(c + 1) * tw],
                    );
                }
            }
            // Columns: y[a][0] = s_a0 + s_a1 + s_a2, y[a][1] = s_a1 - s_a2 - s_a3.
            for a in 0..2 {
                let sa = &s[a * 4 * tw..(a + 1) * 4 * tw];
                let (ya0, ya1) = y[a * 2 * tw..(a + 1) * 2 * tw].split_at_mut(tw);
                at_pair(&sa[..tw], &sa[tw..2 * tw], &sa[2 * tw..3 * tw], &sa[3 * tw..], ya0, ya1);
            }
            for a in 0..2 {
                let oy = 2 * (i0 + ti) + a;
                if oy >= h {
                    continue;
                }
                let (ya0, ya1) = y[a * 2 * tw..(a + 1) * 2 * tw].split_at(tw);
                for ((pair, &l), &r) in line.chunks_exact_mut(2).zip(ya0).zip(ya1) {
                    pair[0] = l;
                    pair[1] = r;
                }
                // SAFETY (caller): row (co, oy) belongs to this block and channel.
                unsafe { epi.write(co, &line[..w], out, (co * h + oy) * w) };
            }
        }
    }
}

/// `s0 = a + b + c`, `s1 = b - c - d`: the F(2x2, 3x3) `A^T` on four rows.
#[inline(always)]
fn at_pair(a: &[f32], b: &[f32], c: &[f32], d: &[f32], s0: &mut [f32], s1: &mut [f32]) {
    for (((((s0, s1), &a), &b), &c), &d) in
        s0.iter_mut().zip(s1.iter_mut()).zip(a).zip(b).zip(c).zip(d)
    {
        *s0 = a + b + c;
        *s1 = b - c - d;
    }
}

multiversion! {
    #[simd(avx512, avx2)]
    /// F(4x4, 3x3) output rows of channel `co` (see [`output_f2`]).
    ///
    /// # Safety
    /// `out` must be valid for `cout * h * w` floats and no other thread may write these rows.
    unsafe fn output_f4(
        m: &[f32],
        t: &Tiling,
        co: usize,
        range: (usize, usize),
        nt: usize,
        epi: &Epilogue,
        out: OutPtr,
    ) {
        let (i0, rows) = range;
        let (tw, w, h) = (t.tw, t.w, t.h);
        // s[a][c]: 4 x 6 rows of tw; then 4 output lines of 4 tw.
        let mut s = vec![0f32; 24 * tw];
        let mut lines = vec![0f32; 8 * tw];
        for ti in 0..rows {
            let tile0 = ti * tw;
            let mm: [&[f32]; 36] =
                std::array::from_fn(|xi| &m[(xi * t.cout + co) * nt + tile0..][..tw]);
            // Rows (A^T on the 6 component rows), per column c.
            for c in 0..6 {
                let (s0, rest) = s[c * 4 * tw..(c + 1) * 4 * tw].split_at_mut(tw);
                let (s1, rest) = rest.split_at_mut(tw);
                let (s2, s3) = rest.split_at_mut(tw);
                let col: [&[f32]; 6] = std::array::from_fn(|r| mm[r * 6 + c]);
                at4_rows(col, [s0, s1, s2, s3], tw);
            }
            // Columns: output row a, columns 4j + b (four planes, then interleaved).
            for a in 0..4 {
                let cs: [&[f32]; 6] = std::array::from_fn(|c| &s[(c * 4 + a) * tw..(c * 4 + a + 1) * tw]);
                let (q, line) = lines.split_at_mut(4 * tw);
                let (q0, rest) = q.split_at_mut(tw);
                let (q1, rest) = rest.split_at_mut(tw);
                let (q2, q3) = rest.split_at_mut(tw);
                at4_rows(cs, [&mut *q0, &mut *q1, &mut *q2, &mut *q3], tw);
                let line = &mut line[..4 * tw];
                for ((((quad, &y0), &y1), &y2), &y3) in line
                    .chunks_exact_mut(4)
                    .zip(q0.iter())
                    .zip(q1.iter())
                    .zip(q2.iter())
                    .zip(q3.iter())
                {
                    quad[0] = y0;
                    quad[1] = y1;
                    quad[2] = y2;
                    quad[3] = y3;
                }
                let oy = 4 * (i0 + ti) + a;
                if oy >= h {
                    continue;
                }
                // SAFETY (caller): row (co, oy) belongs to this block and channel.
                unsafe { epi.write(co, &line[..w], out, (co * h + oy) * w) };
            }
        }
    }
}

/// Conv2d 3x3, stride 1, padding 1 by Winograd `variant`.
/// x: (cin, h, w); u: [`transform_weight`] (a^2, cout, cin); out: (cout, h, w).
pub(crate) fn conv3x3(
    variant: Variant,
    x: &Planes,
    u: &[f32],
    cout: usize,
    epi: Epilogue,
    out: &mut [MaybeUninit<f32>],
) {
    let (mt, a) = (variant.m(), variant.alpha());
    let (cin, h, w) = (x.c, x.h, x.w);
    assert_eq!(out.len(), cout * h * w, "winograd: output size");
    let (th, tw) = (h.div_ceil(mt), w.div_ceil(mt));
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
        comps: a * a,
        cin,
        cout,
        th,
        tw,
        u,
    };
    // SAFETY: the transforms write V rows of their channel / output rows of their channel
    // and block only (the contract `run` relies on).
    tiles.run(
        |ci, range, v, nt| unsafe {
            match variant {
                Variant::F2 => input_f2(x, &t, ci, range, v, nt),
                Variant::F4 => input_f4(x, &t, ci, range, v, nt),
            }
        },
        |co, range, m, nt| unsafe {
            match variant {
                Variant::F2 => output_f2(m, &t, co, range, nt, &epi, out_ptr),
                Variant::F4 => output_f4(m, &t, co, range, nt, &epi, out_ptr),
            }
        },
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The F(4x4, 3x3) matrices reproduce the direct 1-D correlation exactly (in f64 up to
    /// rounding): y[i] = sum_k g[k] d[i + k] for i < 4.
    #[test]
    fn f4_matrices_give_the_correlation() {
        let d: [f64; 6] = [0.3, -1.2, 2.5, 0.7, -0.4, 1.9];
        let g: [f64; 3] = [0.8, -0.35, 1.4];
        let bt = bt4(d.map(|v| v as f32)).map(f64::from);
        let gg: [f64; 6] = std::array::from_fn(|r| (0..3).map(|k| G4[r][k] * g[k]).sum());
        let prod: [f32; 6] = std::array::from_fn(|r| (bt[r] * gg[r]) as f32);
        let y = at4(prod);
        for (i, &yi) in y.iter().enumerate() {
            let want: f64 = (0..3).map(|k| g[k] * d[i + k]).sum();
            assert!(
                (f64::from(yi) - want).abs() < 1e-5,
                "y[{i}] = {yi}, want {want}"
            );
        }
    }
}
