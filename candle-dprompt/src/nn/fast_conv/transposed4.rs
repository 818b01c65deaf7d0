//! ConvTranspose2d(3, stride 2, padding 1, output_padding 0 or 1) as Winograd on its output
//! phases with 4x4 input tiles (8x8 output blocks): the larger-tile sibling of
//! [`super::transposed`]. Along each axis, output `2m` is the 1-tap correlation `w[1] x[m]`
//! and output `2m + 1` the 2-tap `w[2] x[m] + w[0] x[m + 1]`; a 4-input tile (`x0..x3`, plus
//! `x4`, the next tile's first) gives its four even outputs from the raw `x0..x3` and its four
//! odd outputs by F(4, 2) (points 0, 1, -1, 2, infinity):
//!
//! `B^T = [2 -1 -2 1 0; 0 2 1 -1 0; 0 -2 3 -1 0; 0 -1 0 1 0; 0 2 -1 -2 1]`,
//! `G = [1/2 0; 1/2 1/2; 1/6 -1/6; 1/6 1/3; 0 1]` on `(w[2], w[0])`,
//! `A^T = [1 1 1 1 0; 0 1 -1 2 0; 0 1 1 4 0; 0 1 -1 8 1]`.
//!
//! So an axis has 9 components per tile (4 raw + 5 transformed), a 4x4 tile 81 gemm
//! components for 144 multiplies of the direct phases (16 input pixels x 9 taps): 5.06 per
//! input pixel against F(2, 2)'s 6.25, and as much less transformed data per pixel. Component
//! `p * 9 + q` pairs row component `p` with column component `q`.

use rayon::prelude::*;

use super::kernels::{Epilogue, OutPtr};
use super::planes::Planes;
use super::simd::{multiversion, multiversion_unsafe};
use super::winograd::TileGemms;

/// Input pixels per tile along an axis.
const T: usize = 4;
/// Components per axis.
const AXIS: usize = 9;
/// Components per tile.
pub(super) const COMPS: usize = AXIS * AXIS;
/// Fewest tiles per gemm block: the pixels of F(2, 2)'s 512 tiles of 2x2.
const MIN_TILES: usize = 128;

/// The per-axis weight transform: component `c` = `sum_k TW[c][k] w[k]` over the axis' taps
/// `w[0..3]` (raw `w[1]` for the even phase; `G (w[2], w[0])` for the odd one).
const TW: [[f64; 3]; AXIS] = [
    [0.0, 1.0, 0.0],
    [0.0, 1.0, 0.0],
    [0.0, 1.0, 0.0],
    [0.0, 1.0, 0.0],
    [0.0, 0.0, 0.5],
    [0.5, 0.0, 0.5],
    [-1.0 / 6.0, 0.0, 1.0 / 6.0],
    [1.0 / 3.0, 0.0, 1.0 / 6.0],
    [1.0, 0.0, 0.0],
];

/// The transformed weight (81, cout, cin) from the transposed conv's weight laid out
/// (cout, 3, 3, cin), in f64.
pub(super) fn transform_weight(w: &[f32], cout: usize, cin: usize) -> Vec<f32> {
    assert_eq!(w.len(), cout * 9 * cin, "transposed winograd 4: weight size");
    let mut u = vec![0f32; COMPS * cout * cin];
    let plane = cout * cin;
    let ptr = OutPtr(u.as_mut_ptr());
    (0..cout).into_par_iter().for_each(|co| {
        for ci in 0..cin {
            let g = |ky: usize, kx: usize| f64::from(w[((co * 3 + ky) * 3 + kx) * cin + ci]);
            for (p, tp) in TW.iter().enumerate() {
                // r[kx] = sum_ky TW[p][ky] g[ky][kx]
                let r: [f64; 3] =
                    std::array::from_fn(|kx| (0..3).map(|ky| tp[ky] * g(ky, kx)).sum());
                for (q, tq) in TW.iter().enumerate() {
                    let v: f64 = (0..3).map(|kx| tq[kx] * r[kx]).sum();
                    // SAFETY: element (p * 9 + q, co, ci) of u; each co is written by one task.
                    unsafe { *ptr.get().add((p * AXIS + q) * plane + co * cin + ci) = v as f32 };
                }
            }
        }
    });
    u
}

multiversion! {
    /// The 9 components of one axis for `n` tiles at once: `x[k][j]` is the tile's input `k`
    /// (`x[4]` the next tile's first).
    fn bt9(x: [&[f32]; 5], out: [&mut [f32]; AXIS], n: usize) {
        let [x0, x1, x2, x3, x4] = x.map(|s| &s[..n]);
        let [o0, o1, o2, o3, o4, o5, o6, o7, o8] = out.map(|s| &mut s[..n]);
        o0.copy_from_slice(x0);
        o1.copy_from_slice(x1);
        o2.copy_from_slice(x2);
        o3.copy_from_slice(x3);
        for j in 0..n {
            let (a, b, c, d, e) = (x0[j], x1[j], x2[j], x3[j], x4[j]);
            o4[j] = 2.0 * (a - c) - b + d;
            o5[j] = 2.0 * b + c - d;
            o6[j] = 3.0 * c - 2.0 * b - d;
            o7[j] = d - b;
            o8[j] = 2.0 * (b - d) - c + e;
        }
    }
}

multiversion! {
    /// The 8 outputs of one axis from its 9 components, for `n` tiles: `out[2i]` the even
    /// phase, `out[2i + 1]` `A^T` of the odd one.
    fn at9(m: [&[f32]; AXIS], out: [&mut [f32]; 8], n: usize) {
        let [m0, m1, m2, m3, m4, m5, m6, m7, m8] = m.map(|s| &s[..n]);
        let [y0, y1, y2, y3, y4, y5, y6, y7] = out.map(|s| &mut s[..n]);
        y0.copy_from_slice(m0);
        y2.copy_from_slice(m1);
        y4.copy_from_slice(m2);
        y6.copy_from_slice(m3);
        for j in 0..n {
            let (a, b, c, d, e) = (m4[j], m5[j], m6[j], m7[j], m8[j]);
            let (s, t) = (b + c, b - c);
            y1[j] = a + s + d;
            y3[j] = t + 2.0 * d;
            y5[j] = s + 4.0 * d;
            y7[j] = t + 8.0 * d + e;
        }
    }
}

multiversion! {
    /// Splits input row `src` (or a zero row) by column modulo 4: `segs[k * seg + j] =
    /// x[4 j + k]`, zero beyond the row.
    fn split4(src: Option<&[f32]>, segs: &mut [f32], seg: usize) {
        segs.fill(0.0);
        let Some(s) = src else { return };
        let quads = s.chunks_exact(4);
        let tail = quads.remainder();
        let (c0, rest) = segs.split_at_mut(seg);
        let (c1, rest) = rest.split_at_mut(seg);
        let (c2, c3) = rest.split_at_mut(seg);
        for ((((q, a), b), c), d) in quads
            .zip(c0.iter_mut())
            .zip(c1.iter_mut())
            .zip(c2.iter_mut())
            .zip(c3.iter_mut())
        {
            *a = q[0];
            *b = q[1];
            *c = q[2];
            *d = q[3];
        }
        let k = s.len() / 4;
        for (r, &v) in tail.iter().enumerate() {
            segs[r * seg + k] = v;
        }
    }
}

multiversion! {
    /// `line[8 j + q] = planes[q][j]`.
    fn interleave8(planes: [&[f32]; 8], line: &mut [f32], n: usize) {
        let p = planes.map(|s| &s[..n]);
        for (j, oct) in line[..8 * n].chunks_exact_mut(8).enumerate() {
            for (q, o) in oct.iter_mut().enumerate() {
                *o = p[q][j];
            }
        }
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
    /// Tile columns ceil(w / 4); the split rows are `tw + 1` long.
    tw: usize,
}

multiversion_unsafe! {
    /// V for channel `ci`, tile rows `range`.
    ///
    /// # Safety
    /// `v` must be valid for `81 * cin * nt` floats, and no other thread may write channel `ci`.
    unsafe fn input_transform(x: &Planes, t: &Tiling, ci: usize, range: (usize, usize), v: OutPtr, nt: usize) {
        let (i0, rows) = range;
        let (tw, h, w) = (t.tw, t.h, t.w);
        let seg = tw + 1;
        let (base, stride) = x.plane(ci);
        let mut segs = vec![0f32; T * seg];
        // cols[r * 9 + q]: column component q of tile row input row r (5 rows).
        let mut cols = vec![0f32; (T + 1) * AXIS * tw];
        for ti in 0..rows {
            let r0 = T * (i0 + ti);
            for r in 0..=T {
                let src = (r0 + r < h).then(|| &base[(r0 + r) * stride..][..w]);
                split4(src, &mut segs, seg);
                let xs: [&[f32]; 5] = [
                    &segs[..tw],
                    &segs[seg..seg + tw],
                    &segs[2 * seg..2 * seg + tw],
                    &segs[3 * seg..3 * seg + tw],
                    &segs[1..=tw],
                ];
                let mut chunks = cols[r * AXIS * tw..(r + 1) * AXIS * tw].chunks_exact_mut(tw);
                let out: [&mut [f32]; AXIS] =
                    std::array::from_fn(|_| chunks.next().unwrap_or_default());
                bt9(xs, out, tw);
            }
            let tile0 = ti * tw;
            for q in 0..AXIS {
                let xs: [&[f32]; 5] =
                    std::array::from_fn(|r| &cols[(r * AXIS + q) * tw..(r * AXIS + q + 1) * tw]);
                // SAFETY (caller): components (p, q), channel ci, this block's tiles.
                let out: [&mut [f32]; AXIS] = std::array::from_fn(|p| unsafe {
                    std::slice::from_raw_parts_mut(
                        v.0.add(((p * AXIS + q) * t.cin + ci) * nt + tile0),
                        tw,
                    )
                });
                bt9(xs, out, tw);
            }
        }
    }
}

multiversion_unsafe! {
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
        // s[q * 8 + a]: output row a of column component q.
        let mut s = vec![0f32; 8 * AXIS * tw];
        let mut planes = vec![0f32; 8 * tw];
        let mut line = vec![0f32; 8 * tw];
        for ti in 0..rows {
            let tile0 = ti * tw;
            for q in 0..AXIS {
                let mm: [&[f32]; AXIS] =
                    std::array::from_fn(|p| &m[((p * AXIS + q) * t.cout + co) * nt + tile0..][..tw]);
                let mut chunks = s[q * 8 * tw..(q + 1) * 8 * tw].chunks_exact_mut(tw);
                let ys: [&mut [f32]; 8] =
                    std::array::from_fn(|_| chunks.next().unwrap_or_default());
                at9(mm, ys, tw);
            }
            for a in 0..8 {
                let oy = 8 * (i0 + ti) + a;
                if oy >= ho {
                    break;
                }
                let cs: [&[f32]; AXIS] =
                    std::array::from_fn(|q| &s[(q * 8 + a) * tw..(q * 8 + a + 1) * tw]);
                {
                    let mut chunks = planes.chunks_exact_mut(tw);
                    let p: [&mut [f32]; 8] =
                        std::array::from_fn(|_| chunks.next().unwrap_or_default());
                    at9(cs, p, tw);
                }
                let p: [&[f32]; 8] = std::array::from_fn(|b| &planes[b * tw..(b + 1) * tw]);
                interleave8(p, &mut line, tw);
                // SAFETY (caller): row (co, oy) belongs to this block and channel.
                let dst = unsafe { std::slice::from_raw_parts_mut(out.0.add((co * ho + oy) * wo), wo) };
                epi.row(co, &line[..wo], dst);
            }
        }
    }
}

/// ConvTranspose2d(3, stride 2, padding 1, output_padding `op` in {0, 1}).
/// x: (cin, h, w); u: [`transform_weight`] (81, cout, cin); out: (cout, 2h - 1 + op,
/// 2w - 1 + op).
pub(super) fn conv_transpose(
    x: &Planes,
    u: &[f32],
    cout: usize,
    op: usize,
    epi: Epilogue,
    out: &mut [f32],
) {
    let (cin, h, w) = (x.c, x.h, x.w);
    let (ho, wo) = (2 * h - 1 + op, 2 * w - 1 + op);
    assert_eq!(
        out.len(),
        cout * ho * wo,
        "transposed winograd 4: output size"
    );
    let (th, tw) = (h.div_ceil(T), w.div_ceil(T));
    let t = Tiling {
        cin,
        cout,
        h,
        w,
        ho,
        wo,
        tw,
    };
    let out_ptr = OutPtr(out.as_mut_ptr());
    let tiles = TileGemms {
        comps: COMPS,
        cin,
        cout,
        th,
        tw,
        u,
        min_tiles: std::env::var("DPROMPT_T4_MIN").ok().and_then(|v| v.parse().ok()).unwrap_or(MIN_TILES),
    };
    // SAFETY: each transform writes only its channel's V rows / output rows of its block.
    tiles.run(
        |ci, range, v, nt| unsafe { input_transform(x, &t, ci, range, v, nt) },
        |co, range, m, nt| unsafe { output_transform(m, &t, co, range, nt, &epi, out_ptr) },
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One axis: even outputs `w1 x[m]`, odd `w2 x[m] + w0 x[m + 1]`, through the
    /// transforms (weights in f64 as `transform_weight` makes them).
    #[test]
    fn axis_transforms_give_the_phases() {
        let x: [f32; 5] = [0.3, -1.2, 2.5, 0.7, -0.4];
        let w: [f64; 3] = [0.8, -0.35, 1.4];
        let xs: [Vec<f32>; 5] = x.map(|v| vec![v]);
        let mut comps = vec![vec![0f32]; AXIS];
        {
            let mut it = comps.iter_mut();
            let out: [&mut [f32]; AXIS] =
                std::array::from_fn(|_| it.next().map(|v| &mut v[..]).unwrap_or_default());
            bt9(std::array::from_fn(|k| &xs[k][..]), out, 1);
        }
        let prod: Vec<Vec<f32>> = (0..AXIS)
            .map(|c| {
                let u: f64 = (0..3).map(|k| TW[c][k] * w[k]).sum();
                vec![(u * f64::from(comps[c][0])) as f32]
            })
            .collect();
        let mut ys = vec![vec![0f32]; 8];
        {
            let mut it = ys.iter_mut();
            let out: [&mut [f32]; 8] =
                std::array::from_fn(|_| it.next().map(|v| &mut v[..]).unwrap_or_default());
            at9(std::array::from_fn(|c| &prod[c][..]), out, 1);
        }
        for m in 0..4 {
            let even = w[1] * f64::from(x[m]);
            let odd = w[2] * f64::from(x[m]) + w[0] * f64::from(x[m + 1]);
            for (got, want) in [(ys[2 * m][0], even), (ys[2 * m + 1][0], odd)] {
                assert!((f64::from(got) - want).abs() < 1e-5, "{got} vs {want}");
            }
        }
    }
}
