//! The conv weight gradient: im2col blocks of the input times the output gradient, one gemm
//! per block.

use gemm::Parallelism;

use super::{conv_out, sgemm};
use crate::kernels::simd::multiversion;

/// Floats of an im2col block (weight gradient).
const COL_FLOATS: usize = 256 * 1024;

multiversion! {
    #[simd(avx512, avx2)]
/// Fills `col` ((k*k*c) x (rn*wo), row-major, rows ordered (ky, kx, ci)) with the im2col of
/// output rows `r0..r0+rn`.
fn im2col_rows(
    x: &[f32],
    chw: (usize, usize, usize),
    k: usize,
    s: usize,
    p: usize,
    wo: usize,
    rows: (usize, usize),
    col: &mut [f32],
) {
    let ((c, h, w), (r0, rn)) = (chw, rows);
    let n = rn * wo;
    for ky in 0..k {
        for kx in 0..k {
            for ci in 0..c {
                let xc = &x[ci * h * w..(ci + 1) * h * w];
                let row = &mut col[((ky * k + kx) * c + ci) * n..][..n];
                for oy in 0..rn {
                    let dst = &mut row[oy * wo..(oy + 1) * wo];
                    let iy = ((r0 + oy) * s + ky) as isize - p as isize;
                    if iy < 0 || iy >= h as isize {
                        dst.fill(0.0);
                        continue;
                    }
                    let src = &xc[iy as usize * w..(iy as usize + 1) * w];
                    for (ox, d) in dst.iter_mut().enumerate() {
                        let ix = (ox * s + kx) as isize - p as isize;
                        *d = if ix >= 0 && ix < w as isize {
                            src[ix as usize]
                        } else {
                            0.0
                        };
                    }
                }
            }
        }
    }
}
}

/// The weight gradient of a conv (stride `s`, padding `p`, kernel `k`) for one sample,
/// accumulated into `gw` (cout, k, k, cin): `gw[o, ky, kx, c] += sum_q g[o, q] *
/// im2col(x)[ky, kx, c, q]`. x: (cin, h, w); g: (cout, ho, wo).
#[allow(clippy::too_many_arguments)]
pub(crate) fn weight_grad(
    x: &[f32],
    (cin, h, w): (usize, usize, usize),
    g: &[f32],
    cout: usize,
    k: usize,
    s: usize,
    p: usize,
    gw: &mut [f32],
) {
    let (ho, wo) = (conv_out(h, k, s, p), conv_out(w, k, s, p));
    assert_eq!(g.len(), cout * ho * wo, "weight_grad: gradient size");
    assert_eq!(gw.len(), cout * cin * k * k, "weight_grad: weight size");
    let kk = cin * k * k;
    let rows = (COL_FLOATS / (kk * wo).max(1)).clamp(1, ho.max(1));
    let threads = rayon::current_num_threads();
    let par = if threads > 1 {
        Parallelism::Rayon(threads)
    } else {
        Parallelism::None
    };
    let mut col = vec![0f32; kk * rows * wo];
    for r0 in (0..ho).step_by(rows) {
        let rn = rows.min(ho - r0);
        let n = rn * wo;
        im2col_rows(x, (cin, h, w), k, s, p, wo, (r0, rn), &mut col[..kk * n]);
        // SAFETY: gw is (cout x kk) row-major; lhs (o, q) = g[o*ho*wo + r0*wo + q]; rhs
        // (q, j) = col[j*n + q] (the transpose of the im2col block).
        unsafe {
            sgemm(
                cout,
                kk,
                n,
                gw.as_mut_ptr(),
                kk as isize,
                1,
                true,
                g.as_ptr().add(r0 * wo),
                (ho * wo) as isize,
                1,
                col.as_ptr(),
                1,
                n as isize,
                par,
            );
        }
    }
}
