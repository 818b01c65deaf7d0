//! The bilinear resize kernels (`ops::bilinear`): the forward, one output row per task from
//! the two source rows of its tap, and the backward as two separable passes (a scatter along
//! W, then a gather along H). Plain multiplies and adds, no SIMD builds.

use crate::kernels::float::Float;
use rayon::prelude::*;

/// One output index: the two source indices and their weights.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Tap {
    pub(crate) i0: usize,
    pub(crate) i1: usize,
    pub(crate) w0: f64,
    pub(crate) w1: f64,
}

/// A resize of `planes` planes from `input` to `output` (both `(h, w)`), by the taps of each
/// output row (`rows`) and column (`cols`).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Resize<'a> {
    pub(crate) planes: usize,
    pub(crate) input: (usize, usize),
    pub(crate) output: (usize, usize),
    pub(crate) rows: &'a [Tap],
    pub(crate) cols: &'a [Tap],
}

impl Resize<'_> {
    /// Forward: one output row per task, from the two source rows of its tap.
    pub(crate) fn forward<T: Float>(&self, x: &[T]) -> Vec<T> {
        let ((h_in, w_in), (h, w)) = (self.input, self.output);
        let cols: Vec<(usize, usize, T, T)> = self
            .cols
            .iter()
            .map(|t| (t.i0, t.i1, T::from_f64(t.w0), T::from_f64(t.w1)))
            .collect();
        let mut out = vec![T::zero(); self.planes * h * w];
        out.par_chunks_mut(w)
            .with_min_len((4096 / w).max(1))
            .enumerate()
            .for_each(|(r, out_row)| {
                let (p, y) = (r / h, r % h);
                let t = self.rows[y];
                let (l0, l1) = (T::from_f64(t.w0), T::from_f64(t.w1));
                let plane = &x[p * h_in * w_in..][..h_in * w_in];
                let (r0, r1) = (&plane[t.i0 * w_in..][..w_in], &plane[t.i1 * w_in..][..w_in]);
                for (o, &(j0, j1, a0, a1)) in out_row.iter_mut().zip(&cols) {
                    *o = l0 * (a0 * r0[j0] + a1 * r0[j1]) + l1 * (a0 * r1[j0] + a1 * r1[j1]);
                }
            });
        out
    }

    /// Backward, separable: scatter every gradient row along W (rows in parallel), then gather
    /// the input rows from the rows of output that read them (input rows in parallel).
    pub(crate) fn backward<T: Float>(&self, g: &[T]) -> Vec<T> {
        let ((h_in, w_in), (h, w)) = (self.input, self.output);
        let mut tmp = vec![T::zero(); self.planes * h * w_in];
        tmp.par_chunks_mut(w_in)
            .with_min_len((4096 / w_in).max(1))
            .enumerate()
            .for_each(|(r, tmp_row)| {
                let g_row = &g[r * w..][..w];
                for (&gv, t) in g_row.iter().zip(self.cols) {
                    tmp_row[t.i0] += T::from_f64(t.w0) * gv;
                    tmp_row[t.i1] += T::from_f64(t.w1) * gv;
                }
            });
        // For each input row, the output rows reading it and their weights.
        let mut readers: Vec<Vec<(usize, T)>> = vec![Vec::new(); h_in];
        for (y, t) in self.rows.iter().enumerate() {
            readers[t.i0].push((y, T::from_f64(t.w0)));
            readers[t.i1].push((y, T::from_f64(t.w1)));
        }
        let mut out = vec![T::zero(); self.planes * h_in * w_in];
        out.par_chunks_mut(w_in)
            .with_min_len((4096 / w_in).max(1))
            .enumerate()
            .for_each(|(r, out_row)| {
                let (p, yy) = (r / h_in, r % h_in);
                for &(y, l) in &readers[yy] {
                    let src = &tmp[(p * h + y) * w_in..][..w_in];
                    for (o, &s) in out_row.iter_mut().zip(src) {
                        *o += l * s;
                    }
                }
            });
        out
    }
}
