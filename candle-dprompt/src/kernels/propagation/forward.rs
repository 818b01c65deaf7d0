//! The forward of the fused T-step propagation loop (`propagation::propagate`): one pass
//! over the guide per two or three steps (temporal blocking, see
//! [`StepContext::multi_steps`]), each band reading zero-padded copies of its input rows so
//! that every column takes the tiled kernel, with the re-imposition `d <- imposed + keep * d`
//! applied inside the row kernel.

use super::{rows, split_pack, stencil, zeros_par, Dims};
use crate::kernels::float::Float;
use rayon::prelude::*;

/// Temporal blocking of the forward for `T`: (steps per pass over the guide, row bands per
/// sample). A pass of S steps keeps `(S-1) r + 1` guide rows in flight per core; three steps
/// are used where those fit comfortably in a 2 MB L2 (k = 9, f32, W <= ~400), else two (KITTI
/// widths). Fewer bands mean fewer redundant halo rows: one band per thread for three steps,
/// two per thread for two (the faster choice for each).
pub(super) fn blocking<T: Float>(d: Dims) -> (usize, usize) {
    let threads = rayon::current_num_threads();
    let r = d.k / 2;
    let row_bytes = d.taps() * d.w * std::mem::size_of::<T>();
    if (2 * r + 1) * row_bytes <= 1_280 * 1024 {
        (3, threads)
    } else {
        (2, (2 * threads).clamp(1, d.h.div_ceil(4 * r + 1).max(1)))
    }
}

/// What every forward step reads.
struct StepContext<'a, T> {
    d: Dims,
    guide: &'a [T],
    /// `g_c * depth0`, (B, H, W).
    anchor: &'a [T],
    imposed: &'a [T],
    keep: &'a [T],
    /// Propagate-then-reimpose: the step's output is re-imposed.
    after: bool,
}

impl<T: Float> StepContext<'_, T> {
    /// Row `y` of sample `b` of one step into `dst`, reading `src`: rows `first..` of the
    /// step's input, zero-padded (see [`stencil::gather_row_padded`]).
    fn row(&self, b: usize, y: usize, src: &[T], first: usize, dst: &mut [T]) {
        let (d, w) = (self.d, self.d.w);
        let at = b * d.plane() + y * w;
        dst.copy_from_slice(&self.anchor[at..at + w]);
        let g0 = b * d.taps() * d.plane() + y * w;
        stencil::gather_row_padded(d, dst, self.guide, g0, d.plane(), src, first, y);
        if self.after {
            rows::reimpose_in_place(dst, &self.imposed[at..at + w], &self.keep[at..at + w]);
        }
    }

    /// `outs.len()` (= S >= 1) steps from `prev` (the last output, (B, H, W)), `prev` ->
    /// `outs[0]` -> .. -> `outs[S-1]`, in one pass over the guide: each band of rows computes
    /// step j on itself plus an (S-j)*r-row halo (redundantly with its neighbours), step j+1
    /// running r rows behind step j, so that the later steps find their guide rows still in
    /// L2. Each band reads its own zero-padded copy of the rows of `prev` it needs (re-imposed
    /// there for reimpose-then-propagate) and keeps each intermediate step in a padded buffer
    /// of its own; every row is computed by the same kernel, so the result does not depend on
    /// S or the bands.
    fn multi_steps(&self, prev: &[T], outs: &mut [&mut [T]], bands: usize) {
        let (d, w, r) = (self.d, self.d.w, self.d.k / 2);
        let (pitch, lead) = (stencil::padded_pitch::<T>(d), stencil::padded_lead::<T>(r));
        let steps = outs.len();
        if d.plane() == 0 || steps == 0 {
            return;
        }
        let band_h = d.h.div_ceil(bands.clamp(1, d.h));
        // tasks[b * bands + band][j]: the rows of band `band` of sample b in output j.
        let mut tasks: Vec<(usize, usize, Vec<&mut [T]>)> = Vec::new();
        // Bands never cross a sample: each plane is split per sample first.
        let mut per_out: Vec<_> = outs
            .iter_mut()
            .map(|o| {
                o.chunks_mut(d.plane())
                    .flat_map(|sample| sample.chunks_mut(band_h * w))
                    .collect::<Vec<_>>()
                    .into_iter()
            })
            .collect();
        let per_sample = d.h.div_ceil(band_h);
        for b in 0..d.b {
            for band in 0..per_sample {
                let rows = per_out.iter_mut().flat_map(|it| it.next()).collect();
                tasks.push((b, band, rows));
            }
        }
        tasks.into_par_iter().for_each(|(b, band, mut own)| {
            let (y0, y1) = (band * band_h, (band * band_h + band_h).min(d.h));
            // Rows of step j (0-based): y0 - (S-1-j) r .. y1 + (S-1-j) r, clipped.
            let span = |j: usize| {
                let halo = (steps - 1 - j) * r;
                (y0.saturating_sub(halo), (y1 + halo).min(d.h))
            };
            // The rows of the step's input that step 0 reads, padded.
            let (lo0, hi0) = span(0);
            let (first, last) = (lo0.saturating_sub(r), (hi0 + r).min(d.h));
            let mut base = vec![T::zero(); (last - first) * pitch];
            for (yy, row) in (first..last).zip(base.chunks_exact_mut(pitch)) {
                let at = b * d.plane() + yy * w;
                let row = &mut row[lead..lead + w];
                if self.after {
                    row.copy_from_slice(&prev[at..at + w]);
                } else {
                    rows::reimpose(
                        row,
                        &self.imposed[at..at + w],
                        &self.keep[at..at + w],
                        &prev[at..at + w],
                    );
                }
            }
            // feeds[j]: step j's rows, padded (re-imposed where the next step reads them so),
            // j < S-1.
            let mut feeds: Vec<(usize, Vec<T>)> = (0..steps - 1)
                .map(|j| {
                    let (lo, hi) = span(j);
                    (lo, vec![T::zero(); (hi - lo) * pitch])
                })
                .collect();
            for i in lo0..hi0 + (steps - 1) * r {
                for j in 0..steps {
                    let Some(p) = i.checked_sub(j * r) else {
                        break;
                    };
                    let (lo, hi) = span(j);
                    if p < lo || p >= hi {
                        continue;
                    }
                    let (done, rest) = feeds.split_at_mut(j);
                    let (src, src_first): (&[T], usize) = match done.last() {
                        Some((f_first, f)) => (f, *f_first),
                        None => (&base, first),
                    };
                    if j + 1 == steps {
                        self.row(b, p, src, src_first, &mut own[j][(p - y0) * w..][..w]);
                        continue;
                    }
                    let (flo, feed) = &mut rest[0];
                    let row = &mut feed[(p - *flo) * pitch + lead..][..w];
                    self.row(b, p, src, src_first, row);
                    if (y0..y1).contains(&p) {
                        own[j][(p - y0) * w..][..w].copy_from_slice(row);
                    }
                    if !self.after {
                        let at = b * d.plane() + p * w;
                        rows::reimpose_in_place(
                            row,
                            &self.imposed[at..at + w],
                            &self.keep[at..at + w],
                        );
                    }
                }
            }
        });
    }
}

/// `[depth0, d_1, ..., d_T]` (T+1, B, H, W) from the guide (B, k*k, H, W), `depth0` (B, H, W)
/// and the sparse pack `[imposed, keep]` (B, 2, H, W); `after`: propagate-then-reimpose (the
/// step's output is re-imposed), else reimpose-then-propagate.
pub(crate) fn forward<T: Float>(
    d: Dims,
    steps: usize,
    after: bool,
    guide: &[T],
    depth0: &[T],
    pack: &[T],
) -> Vec<T> {
    let n = d.b * d.plane();
    let (imposed, keep) = split_pack(d, pack);
    // The centre tap reads depth0 at every step: g_c * depth0 is the same each time.
    let mut anchor = vec![T::zero(); n];
    for b in 0..d.b {
        let g_c = &guide[(b * d.taps() + d.centre()) * d.plane()..][..d.plane()];
        let at = b * d.plane();
        rows::mul(
            &mut anchor[at..at + d.plane()],
            g_c,
            &depth0[at..at + d.plane()],
        );
    }
    let ctx = StepContext {
        d,
        guide,
        anchor: &anchor,
        imposed: &imposed,
        keep: &keep,
        after,
    };
    let mut out = zeros_par((steps + 1) * n);
    out[..n].copy_from_slice(depth0);
    let (depth, bands) = blocking::<T>(d);
    let mut s = 1;
    while s <= steps {
        let (done, rest) = out.split_at_mut(s * n);
        let depth = depth.min(steps + 1 - s);
        let mut outs: Vec<&mut [T]> = rest[..depth * n].chunks_mut(n).collect();
        ctx.multi_steps(&done[(s - 1) * n..], &mut outs, bands);
        s += depth;
    }
    out
}
