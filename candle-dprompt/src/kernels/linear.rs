//! `y = x @ w^T + bias` on the CPU (`ops::linear`), gemm called directly:
//! - the bias is written into the output before gemm accumulates the product onto it (or
//!   added in the transpose below), which saves candle's broadcast-add pass and its trip
//!   through candle's elementwise thread pool;
//! - for few tokens (up to 320 rows: Swin stages 2 and 3 at NYU size, against weights of up to
//!   1536 x 6144) it computes `y^T = W @ x^T` into a scratch buffer and transposes that,
//!   because gemm runs that orientation about twice as fast there (it streams the big weight
//!   as the left operand instead of repacking it as the right one); for many tokens it runs
//!   `x @ W^T`.
//!
//! For few tokens the output features are split into one band per thread, each a
//! single-threaded gemm call (gemm's own threading left the cores a quarter idle there).

use std::borrow::Cow;

use rayon::prelude::*;

use crate::kernels::widen::{to_f32, Half};

/// Up to this many rows the product runs as `W @ x^T` (see the module doc).
pub(crate) const TRANSPOSED_MAX_ROWS: usize = 320;

/// `dst (m x n) = bias + x (m x k) @ w^T`, `w` `(n x k)`, all row-major.
pub(crate) fn linear<T: candle_core::WithDType>(
    x: &[T],
    w: &[T],
    bias: &[T],
    m: usize,
    k: usize,
) -> Vec<T> {
    let n = bias.len();
    if m == 0 || n == 0 || k == 0 {
        // An empty product: every row is the bias.
        return (0..m).flat_map(|_| bias.iter().copied()).collect();
    }
    if m > TRANSPOSED_MAX_ROWS {
        return linear_rows(x, bias, m, k, usize::MAX, |rows| {
            Cow::Borrowed(&w[rows.start * k..rows.end * k])
        });
    }
    linear_transposed(x, bias, m, k, usize::MAX, |rows| {
        Cow::Borrowed(&w[rows.start * k..rows.end * k])
    })
}

/// `y = bias + x @ w^T` for many tokens: the bias prefilled in parallel, then gemm's own
/// threading (per band of rows, each thread would repack the whole weight), over the output
/// features `sub_cols` at a time, `rows_of(r)` giving rows `r` of `w` (borrowed, or widened
/// for the call).
fn linear_rows<'w, T: candle_core::WithDType>(
    x: &[T],
    bias: &[T],
    m: usize,
    k: usize,
    sub_cols: usize,
    rows_of: impl Fn(std::ops::Range<usize>) -> Cow<'w, [T]>,
) -> Vec<T> {
    let n = bias.len();
    let (ni, ki) = (n as isize, k as isize);
    let threads = candle_core::utils::get_num_threads().max(1);
    let mut dst = vec![T::zero(); m * n];
    dst.par_chunks_mut(n * 64).for_each(|rows| {
        for row in rows.chunks_exact_mut(n) {
            row.copy_from_slice(bias);
        }
    });
    let parallelism = if threads > 1 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    let step = sub_cols.min(n).max(1);
    for c0 in (0..n).step_by(step) {
        let c1 = (c0 + step).min(n);
        let w = rows_of(c0..c1);
        // SAFETY: dst is m x n (row stride n), its columns c0..c1 start at offset c0; x is
        // m x k (row stride k); w holds rows c0..c1 of the weight, (c1 - c0) x k, read as
        // w^T (k x (c1 - c0): row stride 1, column stride k); every access stays inside them.
        unsafe {
            gemm::gemm(
                m,
                c1 - c0,
                k,
                dst.as_mut_ptr().add(c0),
                1,
                ni,
                true,
                x.as_ptr(),
                1,
                ki,
                w.as_ptr(),
                ki,
                1,
                T::one(),
                T::one(),
                false,
                false,
                false,
                parallelism,
            )
        };
    }
    dst
}

/// [`linear`] with a half-precision weight (f16 or bf16),
/// widened a block of rows at a time right before the gemm that reads them, so that the f32
/// rows are read back from cache and no f32 copy of the whole matrix is made: for few tokens
/// (the orientation that streams the weight) each thread widens its band 512 rows at a time,
/// for many tokens 1024 output features at a time.
pub(crate) fn linear_half<H: Half>(
    x: &[f32],
    w: &[H],
    bias: &[f32],
    m: usize,
    k: usize,
) -> Vec<f32> {
    let widen = to_f32::<H>;
    if m == 0 || k == 0 || bias.is_empty() {
        return linear(x, &widen(w), bias, m, k);
    }
    if m > TRANSPOSED_MAX_ROWS {
        return linear_rows(x, bias, m, k, HALF_COLS, |rows| {
            Cow::Owned(widen(&w[rows.start * k..rows.end * k]))
        });
    }
    linear_transposed(x, bias, m, k, HALF_ROWS, |rows| {
        Cow::Owned(widen(&w[rows.start * k..rows.end * k]))
    })
}

/// Rows of the weight widened at a time by [`linear_half`], for few tokens (per thread) and
/// for many (gemm threaded over the tokens). Each block is a gemm call that packs the tokens
/// again, so a block must be large beside them (at 64 rows the packing of the tokens took
/// more time than the product), and small enough to stay in the shared cache (512 x 3072
/// f32 is 6 MB).
const HALF_ROWS: usize = 512;
const HALF_COLS: usize = 1024;

/// `y = bias + x @ w^T` for few tokens, as `y^T = w @ x^T`; `rows_of(r)` gives rows `r` of `w`
/// (borrowed, or widened for the call), taken `sub_rows` at a time within a thread's band.
fn linear_transposed<'w, T: candle_core::WithDType>(
    x: &[T],
    bias: &[T],
    m: usize,
    k: usize,
    sub_rows: usize,
    rows_of: impl Fn(std::ops::Range<usize>) -> Cow<'w, [T]> + Sync,
) -> Vec<T> {
    // The callers handle the empty products.
    let n = bias.len();
    let (mi, ki) = (m as isize, k as isize);
    let threads = candle_core::utils::get_num_threads().max(1);
    // y^T (n x m) = w (n x k) @ x^T (k x m); the bias is added in the transpose. The output
    // features are split into one band per thread, each a single-threaded gemm: with so few
    // tokens gemm's own threading leaves the cores partly idle.
    let band = n.div_ceil(threads).next_multiple_of(16);
    let mut yt: Vec<T> = Vec::with_capacity(n * m);
    yt.spare_capacity_mut()[..n * m]
        .par_chunks_mut(band * m)
        .enumerate()
        .for_each(|(bi, yt)| {
            let first = bi * band;
            let rows = yt.len() / m;
            let step = sub_rows.min(rows).max(1);
            for r0 in (0..rows).step_by(step) {
                let r1 = (r0 + step).min(rows);
                let w = rows_of(first + r0..first + r1);
                let yt = &mut yt[r0 * m..r1 * m];
                // SAFETY: yt is (r1 - r0) x m (row stride m), w is (r1 - r0) x k (row stride
                // k), x is m x k read as x^T (k x m: row stride 1, column stride k); every
                // access stays inside them. With `read_dst = false` gemm never reads dst and
                // writes each of its elements, so the uninitialised memory is never read.
                unsafe {
                    gemm::gemm(
                        r1 - r0,
                        m,
                        k,
                        yt.as_mut_ptr().cast::<T>(),
                        1,
                        mi,
                        false,
                        w.as_ptr(),
                        1,
                        ki,
                        x.as_ptr(),
                        ki,
                        1,
                        T::zero(),
                        T::one(),
                        false,
                        false,
                        false,
                        gemm::Parallelism::None,
                    )
                }
            }
        });
    // SAFETY: every one of the n x m elements was written by the gemm calls above.
    unsafe { yt.set_len(n * m) };
    transpose_add_rows(&yt, n, m, bias)
}

/// `dst[c][r] = src[r][c] + add[r]`: the `(cols, rows)` transpose of a row-major
/// `(rows, cols)` matrix plus a per-source-row constant. Rayon over bands of 16 output rows;
/// each band goes through 16 x 16 tiles staged on the stack, so that both the reads and the
/// writes are runs of 16 (a direct strided scatter was 4-8x slower).
fn transpose_add_rows<T: candle_core::WithDType>(
    src: &[T],
    rows: usize,
    cols: usize,
    add: &[T],
) -> Vec<T> {
    const B: usize = 16;
    let mut dst = vec![T::zero(); rows * cols];
    dst.par_chunks_mut(B * rows)
        .enumerate()
        .for_each(|(band, out)| {
            let c0 = band * B;
            let nc = out.len() / rows;
            let mut tile = [[T::zero(); B]; B];
            for (rb, block) in src.chunks(B * cols).enumerate() {
                let nr = block.len() / cols;
                for (t, row) in tile.iter_mut().zip(block.chunks_exact(cols)) {
                    if nc == B {
                        // A constant length: inlined moves instead of a memcpy call.
                        for (d, &v) in t.iter_mut().zip(&row[c0..c0 + B]) {
                            *d = v;
                        }
                    } else {
                        t[..nc].copy_from_slice(&row[c0..c0 + nc]);
                    }
                }
                let add = &add[rb * B..][..nr];
                for dc in 0..nc {
                    let o = &mut out[dc * rows + rb * B..][..nr];
                    for ((v, t), &a) in o.iter_mut().zip(&tile).zip(add) {
                        *v = t[dc] + a;
                    }
                }
            }
        });
    dst
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blocked_transpose() {
        for (r, c) in [(1, 1), (3, 40), (33, 17), (16, 32)] {
            let src: Vec<f32> = (0..r * c).map(|i| i as f32).collect();
            let add: Vec<f32> = (0..r).map(|i| 1000.0 * i as f32).collect();
            let t = transpose_add_rows(&src, r, c, &add);
            for i in 0..r {
                for j in 0..c {
                    assert_eq!(t[j * r + i], src[i * c + j] + add[i]);
                }
            }
        }
    }
}
