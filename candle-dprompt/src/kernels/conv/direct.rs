//! The direct convs: every one a few gemm calls (the `gemm` crate) on cache-sized blocks of
//! output rows, the blocks spread over rayon's threads, with the epilogue applied as each
//! block is written.
//!
//! - [`conv`]: "shift-gemm". With the input zero-padded to `Hp x Wp`, output pixel
//!   `q = oy * Wp + ox` of a width-`Wp` ("wide") output reads tap `(ky, kx)` at flat index
//!   `q + ky * Wp + kx`, so each tap is one gemm of `W[:, :, ky, kx]` (Cout x Cin) with a
//!   strided view of the padded input (no im2col copy); columns `ox >= Wo` are discarded.
//!   A stride-s conv does the same on the s*s polyphase planes of the padded input.
//! - [`conv_transpose_s2k3`]: ConvTranspose2d(3, stride 2, padding 1, output_padding 0/1) as its
//!   four output phases (even/odd row x even/odd column), each an ordinary conv with 1, 2, 2 or
//!   4 taps on the input padded by one row/column at the bottom/right: the same 9 taps per
//!   input pixel as the direct definition, none of them on inserted zeros.

use std::mem::MaybeUninit;

use gemm::Parallelism;
use rayon::prelude::*;

use super::planes::Planes;
use super::scratch::with_buffer;
use super::{conv_out, sgemm, Epilogue, OutPtr};
use crate::kernels::simd::multiversion;

/// Pixels per gemm call at least, when the image has them: the weight operand is repacked
/// by every call, so short calls spend their time packing.
const MIN_PIXELS: usize = 1024;
/// Floats of gemm output kept per block at most (4 MiB).
const MAX_BLOCK_FLOATS: usize = 1024 * 1024;

/// Runs `f(block)` for `blocks` blocks: in parallel with single-threaded gemms when there are
/// enough blocks to keep every thread busy, else one after the other with threaded gemms.
fn for_blocks(blocks: usize, f: impl Fn(usize, Parallelism) + Sync) {
    let threads = rayon::current_num_threads();
    if threads > 1 && blocks >= 2 * threads {
        (0..blocks)
            .into_par_iter()
            .for_each(|b| f(b, Parallelism::None));
    } else {
        let par = if threads > 1 {
            Parallelism::Rayon(threads)
        } else {
            Parallelism::None
        };
        (0..blocks).for_each(|b| f(b, par));
    }
}

/// Fills `out` with the input as `s * s` polyphase planes of the zero-padded input, for a
/// conv with stride `s` and kernel `k`: component `(a, b)` holds `xpad[s*i + a][s*j + b]` for
/// `i < hq`, `j < wq`, laid out `[(a*s + b) * c + ci][i][j]`, then zeros to the end of `out`.
/// Components no tap reads (`a >= k` or `b >= k`: a 1x1 stride-2 conv reads only (0, 0)) are
/// left as they are. With `s = 1` it is the padded input.
fn polyphase(
    x: &Planes,
    (k, s, p): (usize, usize, usize),
    (hq, wq): (usize, usize),
    out: &mut [f32],
) {
    let (c, h, w) = (x.c, x.h, x.w);
    let plane = hq * wq;
    let (planes, tail) = out.split_at_mut(s * s * c * plane);
    tail.fill(0.0);
    planes
        .par_chunks_mut(plane)
        .enumerate()
        .for_each(|(idx, dst)| {
            let (comp, ci) = (idx / c, idx % c);
            let (a, b) = (comp / s, comp % s);
            if a >= k || b >= k {
                return;
            }
            polyphase_plane(x.plane(ci), (h, w), (s, p), (a, b), wq, dst);
        });
}

multiversion! {
    #[simd(avx512, avx2)]
    /// One plane of [`polyphase`] (hq x wq) from the source plane (h x w, rows `stride` apart),
    /// every element written.
    fn polyphase_plane(
        src_plane: (&[f32], usize),
        hw: (usize, usize),
        sp: (usize, usize),
        ab: (usize, usize),
        wq: usize,
        dst: &mut [f32],
    ) {
        let ((src, stride), (h, w), (s, p), (a, b)) = (src_plane, hw, sp, ab);
        // Columns j read input column s*j + b - p: valid for j in j0..j1.
        let j0 = p.saturating_sub(b).div_ceil(s).min(wq);
        let j1 = if w + p > b { (w + p - b).div_ceil(s).min(wq) } else { 0 }.max(j0);
        for (i, row) in dst.chunks_exact_mut(wq).enumerate() {
            let Some(r) = (s * i + a).checked_sub(p).filter(|&r| r < h) else {
                row.fill(0.0);
                continue;
            };
            let src = &src[r * stride..r * stride + w];
            row[..j0].fill(0.0);
            row[j1..].fill(0.0);
            if j1 > j0 {
                let c0 = s * j0 + b - p;
                if s == 1 {
                    row[j0..j1].copy_from_slice(&src[c0..c0 + (j1 - j0)]);
                } else {
                    for (d, &v) in row[j0..j1].iter_mut().zip(src[c0..].iter().step_by(s)) {
                        *d = v;
                    }
                }
            }
        }
    }
}

/// One accumulation of a shift-gemm: `dst += weight[w_off..] (cout x cin, row stride
/// w_rs) . src[src_off + q]` over wide pixels q.
#[derive(Clone, Copy)]
struct Tap {
    w_off: usize,
    src_off: usize,
}

/// Where the wide output of a [`ShiftGemm`] goes: wide pixel (r, j), j < cols, is written to
/// `out[co * plane + (r * row_step + row_off) * width + j * col_step + col_off]`.
#[derive(Clone, Copy)]
struct Placement {
    plane: usize,
    width: usize,
    row_step: usize,
    row_off: usize,
    col_step: usize,
    col_off: usize,
}

/// `out[co, r, j] = act(bias[co] + sum_taps W_tap[co, :] . src[:, tap offset + r * wq + j])`
/// for `r < rows`, `j < cols` (`cols <= wq`), computed on the wide grid `rows x wq` in row
/// blocks and written through a [`Placement`].
struct ShiftGemm<'a> {
    cin: usize,
    cout: usize,
    weight: &'a [f32],
    w_rs: usize,
    /// Source planes: channel ci of the tap's component at `src_off + ci * plane`.
    src: &'a [f32],
    plane: usize,
    wq: usize,
    rows: usize,
    cols: usize,
    taps: Vec<Tap>,
}

impl ShiftGemm<'_> {
    fn run(&self, epi: Epilogue, place: Placement, out: OutPtr) {
        let (cout, wq) = (self.cout, self.wq);
        let rows = MIN_PIXELS
            .div_ceil(wq)
            .min(MAX_BLOCK_FLOATS / (cout * wq).max(1))
            .clamp(1, self.rows.max(1));
        let blocks = self.rows.div_ceil(rows);
        for_blocks(blocks, |blk, par| {
            let r0 = blk * rows;
            let rn = rows.min(self.rows - r0);
            let n = rn * wq;
            with_buffer(cout * n, |buf| {
                self.block(epi, place, out, (r0, rn), buf, par)
            });
        });
    }

    /// One row block: the taps' gemms into `buf` (cout x rn*wq, fully overwritten), then the
    /// epilogue into `out`.
    fn block(
        &self,
        epi: Epilogue,
        place: Placement,
        out: OutPtr,
        (r0, rn): (usize, usize),
        buf: &mut [f32],
        par: Parallelism,
    ) {
        let (cout, cin, wq) = (self.cout, self.cin, self.wq);
        let n = rn * wq;
        {
            for (i, tap) in self.taps.iter().enumerate() {
                let start = tap.src_off + r0 * wq;
                assert!(
                    start + (cin - 1) * self.plane + n <= self.src.len()
                        && tap.w_off + (cout - 1) * self.w_rs + cin <= self.weight.len(),
                    "shift-gemm: operand out of bounds"
                );
                // SAFETY: the assert bounds both operands; buf is local (cout x n).
                unsafe {
                    sgemm(
                        cout,
                        n,
                        cin,
                        buf.as_mut_ptr(),
                        n as isize,
                        1,
                        i > 0,
                        self.weight.as_ptr().add(tap.w_off),
                        self.w_rs as isize,
                        1,
                        self.src.as_ptr().add(start),
                        self.plane as isize,
                        1,
                        par,
                    );
                }
            }
            let mut line = vec![0f32; self.cols];
            let mut res_line = vec![0f32; if epi.residual.is_some() { self.cols } else { 0 }];
            for co in 0..cout {
                for r in 0..rn {
                    let src = &buf[co * n + r * wq..][..self.cols];
                    let row = (r0 + r) * place.row_step + place.row_off;
                    let base = co * place.plane + row * place.width + place.col_off;
                    if place.col_step == 1 {
                        // SAFETY: the caller's placement gives each (co, row) to one block.
                        unsafe { epi.write(co, src, out, base) };
                    } else {
                        let res = epi.residual.map(|res| {
                            for (j, d) in res_line.iter_mut().enumerate() {
                                *d = res[base + j * place.col_step];
                            }
                            &res_line[..]
                        });
                        epi.row_init(co, src, res, &mut line);
                        for (j, &v) in line.iter().enumerate() {
                            // SAFETY: as above, columns j * col_step + col_off < width.
                            unsafe { *out.get().add(base + j * place.col_step) = v };
                        }
                    }
                }
            }
        }
    }
}

/// Conv2d, any stride `s`, square kernel `k`, padding `p`: a shift-gemm per tap on the
/// polyphase planes of the padded input (tap `(ky, kx)` reads component
/// `(ky % s, kx % s)` shifted by `(ky / s, kx / s)`): no im2col copy.
/// x: (cin, h, w); weight: (cout, k, k, cin); out: (cout, ho, wo).
#[allow(clippy::too_many_arguments)]
pub(crate) fn conv(
    x: &Planes,
    weight: &[f32],
    cout: usize,
    k: usize,
    s: usize,
    p: usize,
    epi: Epilogue,
    out: &mut [MaybeUninit<f32>],
) {
    let (cin, h, w) = (x.c, x.h, x.w);
    let (ho, wo) = (conv_out(h, k, s, p), conv_out(w, k, s, p));
    assert_eq!(out.len(), cout * ho * wo, "conv: output size");
    assert_eq!(weight.len(), cout * k * k * cin, "conv: weight size");
    if (k, s, p) == (3, 1, 1) && cin * cout < NARROW_MAX_CHANNELS {
        return conv3x3_narrow(x, weight, cout, epi, out);
    }
    let reach = (k - 1) / s;
    let (hq, wq) = (ho + reach, wo + reach);
    let plane = hq * wq;
    with_buffer(s * s * cin * plane + reach + 1, |src| {
        polyphase(x, (k, s, p), (hq, wq), src);
        conv_on_planes(src, (cin, cout, k, s), (hq, wq), (ho, wo), weight, epi, out)
    })
}

/// [`conv`] once the polyphase planes are built.
#[allow(clippy::too_many_arguments)]
fn conv_on_planes(
    src: &[f32],
    (cin, cout, k, s): (usize, usize, usize, usize),
    (hq, wq): (usize, usize),
    (ho, wo): (usize, usize),
    weight: &[f32],
    epi: Epilogue,
    out: &mut [MaybeUninit<f32>],
) {
    let plane = hq * wq;
    let taps = (0..k * k)
        .map(|t| {
            let (ky, kx) = (t / k, t % k);
            let comp = (ky % s) * s + kx % s;
            Tap {
                w_off: t * cin,
                src_off: comp * cin * plane + (ky / s) * wq + kx / s,
            }
        })
        .collect();
    let sg = ShiftGemm {
        cin,
        cout,
        weight,
        w_rs: k * k * cin,
        src,
        plane,
        wq,
        rows: ho,
        cols: wo,
        taps,
    };
    let place = Placement {
        plane: ho * wo,
        width: wo,
        row_step: 1,
        row_off: 0,
        col_step: 1,
        col_off: 0,
    };
    sg.run(epi, place, OutPtr(out.as_mut_ptr().cast()));
}

/// Largest `Cin * Cout` (exclusive) that [`conv`] runs with [`conv3x3_narrow`] (3x3 / stride 1 /
/// padding 1): with so few channel pairs, nine gemm calls are mostly packing overhead
/// (`conv1_dep`, 1 -> 64, and `cf_dec0`, 96 -> 1, of the prompt branch).
const NARROW_MAX_CHANNELS: usize = 256;

/// Conv2d 3x3 / stride 1 / padding 1 for narrow convs, without gemm: each output row sums
/// the 9 shifted input rows of every input channel, vectorised along the row; the rows are
/// spread over rayon's threads. x: (cin, h, w); weight: (cout, 3, 3, cin); out: (cout, h, w).
fn conv3x3_narrow(
    x: &Planes,
    weight: &[f32],
    cout: usize,
    epi: Epilogue,
    out: &mut [MaybeUninit<f32>],
) {
    let (cin, h, w) = (x.c, x.h, x.w);
    let out_ptr = OutPtr(out.as_mut_ptr().cast());
    (0..h).into_par_iter().for_each(|oy| {
        // The three input rows of each channel, zero-padded by one column on each side.
        let mut rows = vec![0f32; 3 * (w + 2)];
        let mut acc = vec![0f32; cout * w];
        for ci in 0..cin {
            let (plane, stride) = x.plane(ci);
            for (ky, row) in rows.chunks_exact_mut(w + 2).enumerate() {
                match (oy + ky).checked_sub(1).filter(|&r| r < h) {
                    Some(r) => row[1..=w].copy_from_slice(&plane[r * stride..r * stride + w]),
                    None => row.fill(0.0),
                }
            }
            for (co, a) in acc.chunks_exact_mut(w).enumerate() {
                let taps: [f32; 9] = std::array::from_fn(|t| weight[(co * 9 + t) * cin + ci]);
                accumulate_3x3(&rows, w, &taps, a);
            }
        }
        for (co, a) in acc.chunks_exact(w).enumerate() {
            // SAFETY: output row (co, oy) is written by this task only.
            unsafe { epi.write(co, a, out_ptr, (co * h + oy) * w) };
        }
    });
}

multiversion! {
    #[simd(avx512, avx2)]
    /// `acc[j] += sum_{ky, kx} taps[ky * 3 + kx] * rows[ky][j + kx]` (rows of `w + 2`), the
    /// nine products of a pixel summed in registers (one load and store of `acc` per pixel
    /// instead of nine).
    fn accumulate_3x3(rows: &[f32], w: usize, taps: &[f32; 9], acc: &mut [f32]) {
        let acc = &mut acc[..w];
        let row = |ky: usize| &rows[ky * (w + 2)..(ky + 1) * (w + 2)];
        let (r0, r1, r2) = (row(0), row(1), row(2));
        let [t0, t1, t2, t3, t4, t5, t6, t7, t8] = *taps;
        let (a0, a1, a2) = (&r0[..w], &r0[1..=w], &r0[2..w + 2]);
        let (b0, b1, b2) = (&r1[..w], &r1[1..=w], &r1[2..w + 2]);
        let (c0, c1, c2) = (&r2[..w], &r2[1..=w], &r2[2..w + 2]);
        for j in 0..w {
            let s = (t0 * a0[j] + t1 * a1[j] + t2 * a2[j])
                + (t3 * b0[j] + t4 * b1[j] + t5 * b2[j])
                + (t6 * c0[j] + t7 * c1[j] + t8 * c2[j]);
            acc[j] += s;
        }
    }
}

/// ConvTranspose2d(k 3, stride 2, padding 1, output_padding `op` in {0, 1}) by output phases.
/// x: (cin, h, w); weight: the (cin, cout, 3, 3) weight laid out as (cout, 3, 3, cin);
/// out: (cout, 2h - 1 + op, 2w - 1 + op).
#[allow(clippy::too_many_arguments)]
pub(crate) fn conv_transpose_s2k3(
    x: &Planes,
    weight: &[f32],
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
        "conv_transpose_s2k3: output size"
    );
    assert_eq!(
        weight.len(),
        cin * cout * 9,
        "conv_transpose_s2k3: weight size"
    );
    // out[2m + a] gathers (kernel tap, input offset): a = 0 -> (1, m); a = 1 -> (2, m), (0, m+1).
    const TAPS: [&[(usize, usize)]; 2] = [&[(1, 0)], &[(2, 0), (0, 1)]];
    // The input padded by one row and column at the bottom/right (wide width w + 1).
    let (hq, wq) = (h + 1, w + 1);
    let out_ptr = OutPtr(out.as_mut_ptr().cast());
    with_buffer(cin * hq * wq + 2, |src| {
        polyphase(x, (3, 1, 0), (hq, wq), src);
        let src: &[f32] = src;
        for (a, row_taps) in TAPS.iter().enumerate() {
            for (b, col_taps) in TAPS.iter().enumerate() {
                let mut taps = Vec::new();
                for &(ky, dy) in *row_taps {
                    for &(kx, dx) in *col_taps {
                        taps.push(Tap {
                            w_off: (ky * 3 + kx) * cin,
                            src_off: dy * wq + dx,
                        });
                    }
                }
                // Phase rows m with 2m + a < ho, columns n with 2n + b < wo.
                let sg = ShiftGemm {
                    cin,
                    cout,
                    weight,
                    w_rs: 9 * cin,
                    src,
                    plane: hq * wq,
                    wq,
                    rows: (ho - a).div_ceil(2),
                    cols: (wo - b).div_ceil(2),
                    taps,
                };
                let place = Placement {
                    plane: ho * wo,
                    width: wo,
                    row_step: 2,
                    row_off: a,
                    col_step: 2,
                    col_off: b,
                };
                sg.run(epi, place, out_ptr);
            }
        }
    });
}
