//! The weight gradient of a 3x3 / stride 1 / padding 1 conv by F(2x2, 3x3): the forward
//! `Y_t = A^T [ sum_c U[o, c] . V_t[c] ] A` over 2x2 output tiles t (see `winograd`) makes the
//! gradient of `U[o, c]` the sum over tiles of `(A dY_t A^T) . V_t[c]`, so the weight gradient
//! is `G^T [ sum_t Gy_t[o] . V_t[c] ] G` with `Gy_t = A dY_t A^T`: 16 gemms
//! `dU[xi] (Cout x Cin) += Gy[xi] (Cout x T) . V[xi]^T (T x Cin)` per block of T tiles, 4
//! multiplies per output pixel and channel pair instead of the im2col gemm's 9 (2.25x). A and
//! B hold only 0 and +-1, G 0, +-1/2 and 1, so it is as accurate as the direct sum to a few ulps
//! (the sums run in another order; tests compare it with the im2col kernel).
//!
//! Each component's gemm runs on one thread and adds the blocks in order, so the result does
//! not depend on the thread count.

use gemm::Parallelism;
use rayon::prelude::*;

use super::planes::Planes;
use super::scratch::with_buffer;
use super::tile_gemms::Tiling;
use super::winograd::{input_f2, G2};
use super::{sgemm, OutPtr};
use crate::kernels::simd::multiversion;

/// Tiles per block at least (the gemms' inner dimension).
const MIN_TILES: usize = 512;
/// Floats of V + Gy per block at most, when that still allows MIN_TILES.
const BLOCK_FLOATS: usize = 512 * 1024;

/// The weight gradient of a 3x3 / stride 1 / padding 1 conv over a batch, accumulated into
/// `gw` (cout, 3, 3, cin). x: (b, cin, h, w); g: (b, cout, h, w).
pub(crate) fn weight_grad_f2(
    x: &[f32],
    (b, cin, h, w): (usize, usize, usize, usize),
    g: &[f32],
    cout: usize,
    gw: &mut [f32],
) {
    assert_eq!(x.len(), b * cin * h * w, "winograd weight_grad: input size");
    assert_eq!(
        g.len(),
        b * cout * h * w,
        "winograd weight_grad: gradient size"
    );
    assert_eq!(
        gw.len(),
        cout * 9 * cin,
        "winograd weight_grad: weight size"
    );
    if b * h * w * cin * cout == 0 {
        return;
    }
    let (th, tw) = (h.div_ceil(2), w.div_ceil(2));
    let t = Tiling {
        cin,
        cout,
        h,
        w,
        tw,
        seg: tw + 1,
    };
    let per_tile = 16 * (cin + cout);
    let want = (BLOCK_FLOATS / per_tile).max(MIN_TILES);
    let rows = want.div_ceil(tw).clamp(1, th);
    let parallel = rayon::current_num_threads() > 1;
    let mut du = vec![0f32; 16 * cout * cin];
    let du_ptr = OutPtr(du.as_mut_ptr());
    with_buffer(per_tile * rows * tw, |scratch| {
        for (xs, gs) in x
            .chunks_exact(cin * h * w)
            .zip(g.chunks_exact(cout * h * w))
        {
            let planes = Planes::contiguous(xs, (cin, h, w));
            for i0 in (0..th).step_by(rows) {
                let rn = rows.min(th - i0);
                let nt = rn * tw;
                let (v, gy) = scratch.split_at_mut(16 * cin * nt);
                let gy = &mut gy[..16 * cout * nt];
                let (v_ptr, gy_ptr) = (OutPtr(v.as_mut_ptr()), OutPtr(gy.as_mut_ptr()));
                // SAFETY: each task writes the V rows of its own channel of this block.
                let in_t = |ci: usize| unsafe { input_f2(&planes, &t, ci, (i0, rn), v_ptr, nt) };
                // SAFETY: each task writes the Gy rows of its own output channel.
                let out_t = |co: usize| unsafe { grad_f2(gs, &t, co, (i0, rn), gy_ptr, nt) };
                if parallel {
                    (0..cin).into_par_iter().for_each(in_t);
                    (0..cout).into_par_iter().for_each(out_t);
                } else {
                    (0..cin).for_each(in_t);
                    (0..cout).for_each(out_t);
                }
                let (v, gy): (&[f32], &[f32]) = (v, gy);
                let gemm_task = |xi: usize| {
                    // SAFETY: dU[xi] (cout x cin) is written by this task only; Gy[xi] (cout x
                    // nt, row-major) and V[xi] (cin x nt, read as its transpose) are in bounds.
                    unsafe {
                        sgemm(
                            cout,
                            cin,
                            nt,
                            du_ptr.get().add(xi * cout * cin),
                            cin as isize,
                            1,
                            true,
                            gy.as_ptr().add(xi * cout * nt),
                            nt as isize,
                            1,
                            v.as_ptr().add(xi * cin * nt),
                            1,
                            nt as isize,
                            Parallelism::None,
                        )
                    }
                };
                if parallel {
                    (0..16).into_par_iter().for_each(gemm_task);
                } else {
                    (0..16).for_each(gemm_task);
                }
            }
        }
    });
    back_to_taps(&du, cout, cin, gw);
}

/// `gw[o, ky, kx, c] += sum_{r, s} G[r][ky] G[s][kx] dU[r * 4 + s][o, c]`: the 16 components
/// back to the 9 taps, per output channel on its own thread.
fn back_to_taps(du: &[f32], cout: usize, cin: usize, gw: &mut [f32]) {
    let coef: [[f32; 16]; 9] = std::array::from_fn(|tap| {
        let (ky, kx) = (tap / 3, tap % 3);
        std::array::from_fn(|xi| (G2[xi / 4][ky] * G2[xi % 4][kx]) as f32)
    });
    gw.par_chunks_mut(9 * cin)
        .enumerate()
        .for_each(|(o, gw_o)| {
            for (tap, dst) in gw_o.chunks_exact_mut(cin).enumerate() {
                for (xi, &c) in coef[tap].iter().enumerate() {
                    if c == 0.0 {
                        continue;
                    }
                    let src = &du[(xi * cout + o) * cin..][..cin];
                    for (d, &s) in dst.iter_mut().zip(src) {
                        *d += c * s;
                    }
                }
            }
        });
}

multiversion! {
    #[simd(avx512, avx2)]
    /// `Gy = A dY A^T` of output channel `co`'s 2x2 tiles in tile rows `range`: writes
    /// `gy[(xi * cout + co) * nt + t]`. A's rows are (1, 0), (1, 1), (1, -1), (0, -1); outputs
    /// past the map (a partial last tile) count as zero.
    ///
    /// # Safety
    /// `gy` must be valid for `16 * cout * nt` floats, and no other thread may write channel
    /// `co`.
    unsafe fn grad_f2(g: &[f32], t: &Tiling, co: usize, range: (usize, usize), gy: OutPtr, nt: usize) {
        let (i0, rows) = range;
        let (tw, w, h) = (t.tw, t.w, t.h);
        let plane = &g[co * h * w..(co + 1) * h * w];
        // Even and odd columns of the tile's two output rows, then the vertical transform.
        let mut buf = vec![0f32; 12 * tw];
        for ti in 0..rows {
            let (split, vert) = buf.split_at_mut(4 * tw);
            for k in 0..2 {
                let (e, o) = split[2 * k * tw..2 * (k + 1) * tw].split_at_mut(tw);
                let y = 2 * (i0 + ti) + k;
                if y >= h {
                    e.fill(0.0);
                    o.fill(0.0);
                    continue;
                }
                let row = &plane[y * w..(y + 1) * w];
                let pairs = row.chunks_exact(2);
                if let [last] = pairs.remainder() {
                    e[tw - 1] = *last;
                    o[tw - 1] = 0.0;
                }
                for ((p, e), o) in pairs.zip(e.iter_mut()).zip(o.iter_mut()) {
                    *e = p[0];
                    *o = p[1];
                }
            }
            let (e0, rest) = split.split_at(tw);
            let (o0, rest) = rest.split_at(tw);
            let (e1, o1) = rest.split_at(tw);
            // Vertical: row 0, row 0 + row 1, row 0 - row 1, -row 1 (each as even, odd).
            {
                let (r1, rest) = vert.split_at_mut(2 * tw);
                let (r2, r3) = rest.split_at_mut(2 * tw);
                for j in 0..tw {
                    r1[j] = e0[j] + e1[j];
                    r1[tw + j] = o0[j] + o1[j];
                    r2[j] = e0[j] - e1[j];
                    r2[tw + j] = o0[j] - o1[j];
                    r3[j] = -e1[j];
                    r3[tw + j] = -o1[j];
                }
            }
            let tile0 = ti * tw;
            let vrows: [(&[f32], &[f32]); 4] = [
                (e0, o0),
                vert[..2 * tw].split_at(tw),
                vert[2 * tw..4 * tw].split_at(tw),
                vert[4 * tw..].split_at(tw),
            ];
            for (r, (e, o)) in vrows.into_iter().enumerate() {
                // SAFETY (caller): components (r, 0..4), channel co, this block's tiles.
                let [c0, c1, c2, c3]: [&mut [f32]; 4] = std::array::from_fn(|c| unsafe {
                    std::slice::from_raw_parts_mut(
                        gy.get().add(((r * 4 + c) * t.cout + co) * nt + tile0),
                        tw,
                    )
                });
                for j in 0..tw {
                    c0[j] = e[j];
                    c1[j] = e[j] + o[j];
                    c2[j] = e[j] - o[j];
                    c3[j] = -o[j];
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `n` values uniform in [-1, 1) from the crate's test generator.
    fn pseudo_random(n: usize, seed: u64) -> Vec<f32> {
        crate::ops::test_tensor(&[n], seed, -1.0, 1.0)
            .to_dtype(candle_core::DType::F32)
            .and_then(|t| t.to_vec1::<f32>())
            .expect("test values")
    }

    /// Against the im2col kernel (itself tested against candle's conv backward), on odd and
    /// even sizes (partial tiles), one pixel, one row or column, several blocks, a batch.
    #[test]
    fn matches_the_im2col_weight_gradient() {
        for &(b, cin, cout, h, w) in &[
            (1, 3, 5, 7, 9),
            (2, 4, 6, 8, 6),
            (1, 2, 3, 1, 1),
            (1, 2, 3, 1, 7),
            (1, 3, 2, 6, 1),
            (1, 16, 24, 40, 37),
            (2, 8, 8, 75, 30),
        ] {
            let x = pseudo_random(b * cin * h * w, 1 + h as u64);
            let g = pseudo_random(b * cout * h * w, 2 + w as u64);
            let mut want = vec![0f32; cout * 9 * cin];
            for (xs, gs) in x.chunks(cin * h * w).zip(g.chunks(cout * h * w)) {
                super::super::weight_grad(xs, (cin, h, w), gs, cout, 3, 1, 1, &mut want);
            }
            // Accumulates into what is there.
            let mut got = vec![0.5f32; cout * 9 * cin];
            weight_grad_f2(&x, (b, cin, h, w), &g, cout, &mut got);
            let scale = want.iter().fold(1f32, |m, v| m.max(v.abs()));
            for (i, (&a, &e)) in got.iter().zip(&want).enumerate() {
                assert!(
                    (a - 0.5 - e).abs() <= 1e-5 * scale,
                    "{:?} element {i}: {a} - 0.5 vs {e}",
                    (b, cin, cout, h, w)
                );
            }
        }
    }
}
