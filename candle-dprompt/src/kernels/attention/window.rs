//! The window attention kernel (`ops::attention`): per window and head,
//! `softmax(q * scale @ k^T + bias + mask) @ v`, reading q, k, v from the qkv Linear's output
//! layout `(BW, N, 3, heads, hd)` and writing `(BW, N, heads * hd)`.
//!
//! One rayon task per window; each head's `q * scale`, `k^T` and `v` are staged in small
//! zero-padded buffers (row tiles side by side, so that a tile reads its 8 rows' values from
//! one place) and both products run as 8 x 8 register tiles. Baseline and AVX2+FMA builds
//! (`kernels::simd`); an AVX-512 build of the same Rust was tried and is not used: LLVM
//! turned its 16-wide register tiles into gathers and scatters, 3x slower than the AVX2 build.

use super::softmax::softmax_in_place;
use crate::kernels::float::Float;
use crate::kernels::simd::multiversion;
use rayon::prelude::*;

#[derive(Debug, Clone, Copy)]
pub(crate) struct Dims {
    /// Windows (times batch).
    pub(crate) bw: usize,
    /// Tokens per window.
    pub(crate) n: usize,
    pub(crate) heads: usize,
    pub(crate) hd: usize,
    /// Distinct masks.
    pub(crate) nw: usize,
}

impl Dims {
    pub(crate) fn c(&self) -> usize {
        self.heads * self.hd
    }
}

/// Register tile of the two products: `ROWS` query rows by `COLS` columns (one AVX2 vector
/// of f32), accumulated in registers across the reduction.
const ROWS: usize = 8;
const COLS: usize = 8;

/// Runs of the copies below.
const RUN: usize = 8;

/// Per-task scratch of [`window_body`], sized for one head; rows and columns padded to the
/// tile sizes (with zeros, so padded rows and columns contribute nothing).
struct Scratch<T> {
    /// `q * scale` in row tiles: `[tile][channel][row in tile]`, `(rows_p / ROWS, hd, ROWS)`,
    /// so that a tile reads the `ROWS` values of one channel from one place.
    qt: Vec<T>,
    /// `k^T`, `(hd, n_p)`.
    kt: Vec<T>,
    /// `v`, `(n, hd_p)`.
    v: Vec<T>,
    /// logits, `(rows_p, n_p)`.
    s: Vec<T>,
    /// probabilities in row tiles, `(rows_p / ROWS, n, ROWS)`.
    pt: Vec<T>,
    /// `p v`, `(rows_p, hd_p)`.
    o: Vec<T>,
}

#[derive(Debug, Clone, Copy)]
struct Padded {
    rows: usize,
    n: usize,
    hd: usize,
}

impl Padded {
    fn of(d: Dims) -> Self {
        Self {
            rows: d.n.next_multiple_of(ROWS),
            n: d.n.next_multiple_of(COLS),
            hd: d.hd.next_multiple_of(COLS),
        }
    }
}

impl<T: Float> Scratch<T> {
    fn new(d: Dims) -> Self {
        let p = Padded::of(d);
        Self {
            qt: vec![T::zero(); p.rows * d.hd],
            kt: vec![T::zero(); d.hd * p.n],
            v: vec![T::zero(); d.n * p.hd],
            s: vec![T::zero(); p.rows * p.n],
            pt: vec![T::zero(); p.rows * d.n],
            o: vec![T::zero(); p.rows * p.hd],
        }
    }
}

/// `c[ROWS x COLS tile at (i0, j0)] = a @ b[:k, j0..]` with `a` one row tile laid out
/// `(k, ROWS)` (the tile's rows side by side), `b` row-major with stride `ldb`, `c` with
/// stride `ldc`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn tile<T: Float>(
    c: &mut [T],
    ldc: usize,
    a: &[T],
    b: &[T],
    ldb: usize,
    k: usize,
    i0: usize,
    j0: usize,
) {
    let mut acc = [[T::zero(); COLS]; ROWS];
    for (kk, a_k) in a[..k * ROWS].chunks_exact(ROWS).enumerate() {
        let b_row = &b[kk * ldb + j0..][..COLS];
        for (acc_r, &x) in acc.iter_mut().zip(a_k) {
            for (acc, &y) in acc_r.iter_mut().zip(b_row) {
                *acc = x.fma(y, *acc);
            }
        }
    }
    for (r, acc_r) in acc.iter().enumerate() {
        c[(i0 + r) * ldc + j0..][..COLS].copy_from_slice(acc_r);
    }
}

/// `dst = src` in runs of [`RUN`] (inlined moves; a plain `copy_from_slice` of a run-time
/// length calls `memcpy` per head row).
#[inline(always)]
fn copy<T: Copy>(dst: &mut [T], src: &[T]) {
    let mut d = dst.chunks_exact_mut(RUN);
    let mut s = src.chunks_exact(RUN);
    for (d, s) in (&mut d).zip(&mut s) {
        for (d, &s) in d.iter_mut().zip(s) {
            *d = s;
        }
    }
    for (d, &s) in d.into_remainder().iter_mut().zip(s.remainder()) {
        *d = s;
    }
}

/// Stages one head: `q * scale` into row tiles, `k^T`, `v`. Strided scalar stores, kept out
/// of the vectorised build (`inline(never)`), where LLVM may turn them into slow scatters.
#[inline(never)]
fn stage_head<T: Float>(
    sc: &mut Scratch<T>,
    qkv: &[T],
    d: Dims,
    p: Padded,
    (qo, ko, vo): (usize, usize, usize),
    scale: T,
) {
    let (hd, c) = (d.hd, d.c());
    for j in 0..d.n {
        let row = &qkv[j * 3 * c..][..3 * c];
        let qt = &mut sc.qt[(j / ROWS) * hd * ROWS + j % ROWS..];
        for (cc, &x) in row[qo..qo + hd].iter().enumerate() {
            qt[cc * ROWS] = x * scale;
        }
        for (cc, &x) in row[ko..ko + hd].iter().enumerate() {
            sc.kt[cc * p.n + j] = x;
        }
        copy(&mut sc.v[j * p.hd..][..hd], &row[vo..vo + hd]);
    }
}

/// Copies the probabilities of the `n` real rows of `s` into row tiles (`pt`); strided
/// stores, kept out of the vectorised build as [`stage_head`].
#[inline(never)]
fn stage_probabilities<T: Float>(sc: &mut Scratch<T>, d: Dims, p: Padded) {
    let n = d.n;
    for i in 0..n {
        let s = &sc.s[i * p.n..][..n];
        let pt = &mut sc.pt[(i / ROWS) * n * ROWS + i % ROWS..];
        for (kk, &v) in s.iter().enumerate() {
            pt[kk * ROWS] = v;
        }
    }
}

/// One window: `qkv` `(N, 3C)` -> `out` `(N, C)`, all heads.
#[inline(always)]
fn window_body<T: Float>(
    out: &mut [T],
    qkv: &[T],
    bias: &[T],
    mask: &[T],
    sc: &mut Scratch<T>,
    d: Dims,
    scale: T,
) {
    let (n, hd, c) = (d.n, d.hd, d.c());
    let p = Padded::of(d);
    for h in 0..d.heads {
        let (qo, ko, vo) = (h * hd, c + h * hd, 2 * c + h * hd);
        stage_head(sc, qkv, d, p, (qo, ko, vo), scale);
        // Logits: (rows_p, n_p) = q (rows_p, hd) @ k^T (hd, n_p).
        for (t, q_tile) in sc.qt.chunks_exact(hd * ROWS).enumerate() {
            for j0 in (0..p.n).step_by(COLS) {
                tile(&mut sc.s, p.n, q_tile, &sc.kt, p.n, hd, t * ROWS, j0);
            }
        }
        // + bias + mask, softmax over the n real keys; padded keys get probability 0.
        let bias_h = &bias[h * n * n..][..n * n];
        for i in 0..n {
            let s = &mut sc.s[i * p.n..][..p.n];
            let (b_row, m_row) = (&bias_h[i * n..][..n], &mask[i * n..][..n]);
            for ((sv, &b), &m) in s[..n].iter_mut().zip(b_row).zip(m_row) {
                *sv = *sv + b + m;
            }
            softmax_in_place(&mut s[..n]);
        }
        stage_probabilities(sc, d, p);
        // Output: (rows_p, hd_p) = p (rows_p, n) @ v (n, hd_p).
        for (t, p_tile) in sc.pt.chunks_exact(n * ROWS).enumerate() {
            for j0 in (0..p.hd).step_by(COLS) {
                tile(&mut sc.o, p.hd, p_tile, &sc.v, p.hd, n, t * ROWS, j0);
            }
        }
        for i in 0..n {
            copy(&mut out[i * c + qo..][..hd], &sc.o[i * p.hd..][..hd]);
        }
    }
}

multiversion! {
    #[simd(avx2)]
    /// [`window_body`], built for AVX2+FMA where the CPU has them.
    fn window_kernel<T: Float>(
        out: &mut [T],
        qkv: &[T],
        bias: &[T],
        mask: &[T],
        sc: &mut Scratch<T>,
        d: Dims,
        scale: T,
    ) {
        window_body(out, qkv, bias, mask, sc, d, scale)
    }
}

/// Window attention of every window: `qkv` (BW, N, 3C), `bias` (heads, N, N), `mask`
/// (nW, N, N) -> (BW, N, C).
pub(crate) fn forward<T: Float>(qkv: &[T], bias: &[T], mask: &[T], d: Dims, scale: f64) -> Vec<T> {
    let (n, c) = (d.n, d.c());
    let mut out = vec![T::zero(); d.bw * n * c];
    let scale = T::from_f64(scale);
    out.par_chunks_mut(n * c).enumerate().for_each_init(
        || Scratch::new(d),
        |sc, (w, out)| {
            let qkv = &qkv[w * n * 3 * c..][..n * 3 * c];
            let mask = &mask[(w % d.nw) * n * n..][..n * n];
            window_kernel(out, qkv, bias, mask, sc, d, scale);
        },
    );
    out
}
