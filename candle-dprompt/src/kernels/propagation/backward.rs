//! The backward of the fused T-step propagation loop: one reverse sweep over the steps,
//! blocked the same way where the forward takes three steps per pass
//! ([`Transposed::steps_down`]): the gradient reaching each step's input, with each row's
//! elementwise updates for the next step done right after it, so no serial pass over the
//! planes remains; the guide gradient `sum_s q_s * tap_t(input_s)` is then written in a single
//! pass at the end, each of its rows accumulated over all steps while it sits in L1. The
//! per-step op instead allocates, writes and sums one guide-sized gradient per step, which on
//! these VMs costs more in page faults than in arithmetic.

use super::forward::blocking;
use super::{rows, split_pack, stencil, zeros_par, Dims};
use crate::kernels::float::Float;
use rayon::prelude::*;
use std::mem::MaybeUninit;

/// Temporal blocking of the backward: the forward's where it takes three steps per pass; else
/// one step per pass, in four bands per thread for balance. (At KITTI widths a two-step
/// transposed pass is slower than one step: its guide rows in flight no longer fit L2.)
fn backward_blocking<T: Float>(d: Dims) -> (usize, usize) {
    match blocking::<T>(d) {
        (depth, bands) if depth >= 3 => (depth, bands),
        _ => (1, 4 * rayon::current_num_threads()),
    }
}

/// `row` set to zeros, as initialised values.
fn zeroed<T: Float>(row: &mut [MaybeUninit<T>]) -> &mut [T] {
    row.fill(MaybeUninit::new(T::zero()));
    // SAFETY: every element was just initialised, and `MaybeUninit<T>` has `T`'s layout.
    unsafe { &mut *(row as *mut [MaybeUninit<T>] as *mut [T]) }
}

/// `v` as initialised values.
///
/// # Safety
/// Every element of `v` must have been initialised (here: through [`zeroed`]).
unsafe fn assume_init<T: Float>(v: Vec<MaybeUninit<T>>) -> Vec<T> {
    let mut v = std::mem::ManuallyDrop::new(v);
    let (ptr, len, cap) = (v.as_mut_ptr(), v.len(), v.capacity());
    // SAFETY: all `len` elements are initialised (the caller's contract); the pointer, length
    // and capacity come from a `Vec` of a type with `T`'s layout and alignment, which is not
    // dropped (ManuallyDrop).
    unsafe { Vec::from_raw_parts(ptr.cast::<T>(), len, cap) }
}

/// What the backward's transposed steps read; `n` = B*H*W.
struct Transposed<'a, T> {
    d: Dims,
    n: usize,
    guide: &'a [T],
    res: &'a [T],
    grad: &'a [T],
    imposed: &'a [T],
    keep: &'a [T],
    /// Propagate-then-reimpose.
    ptr: bool,
}

/// The rows of one band that a task of [`Transposed::steps_down`] owns: per step j of the
/// block, those of the q and input planes it prepares (`None` where there is none), and
/// those of `lam` and of the `imposed` gradient.
struct OwnRows<'a, T> {
    q: Vec<&'a mut [T]>,
    input: Vec<&'a mut [T]>,
    lam: &'a mut [T],
    grad_imposed: &'a mut [T],
}

impl<T: Float> Transposed<'_, T> {
    /// What step s needs before its transposed pass, on the flat rows `at..at + lam.len()`:
    /// q_s from lam_s; for reimpose-then-propagate, input_s (where given); for
    /// propagate-then-reimpose, lam_s added into the `imposed` gradient (where given).
    fn prepare(
        &self,
        at: usize,
        lam: &[T],
        q: &mut [T],
        input: Option<&mut [T]>,
        grad_imposed: Option<&mut [T]>,
        s: usize,
    ) {
        let (len, n) = (lam.len(), self.n);
        let keep = &self.keep[at..at + len];
        if self.ptr {
            rows::mul(&mut q[..len], keep, lam);
            if let Some(gi) = grad_imposed {
                gi.iter_mut().zip(lam).for_each(|(g, &l)| *g += l);
            }
        } else {
            q[..len].copy_from_slice(lam);
            if let Some(input) = input {
                let prev = &self.res[(s - 1) * n + at..][..len];
                rows::reimpose(&mut input[..len], &self.imposed[at..at + len], keep, prev);
            }
        }
    }

    /// The transposed steps s, s-1, .., s-depth+1 (q_s prepared in `qs`) in one pass over the
    /// guide, blocked like [`StepContext::multi_steps`]: each band runs step j (= s - j) on
    /// itself plus a (depth-1-j)*r-row halo, r rows behind step j-1, keeping the q rows of the
    /// halo in buffers of its own. Per row: pt = P^T(q), lam_{s-1} = grad_{s-1} + pt (times
    /// `keep` for reimpose-then-propagate, whose `imposed` gradient takes pt), then q_{s-1}
    /// (and input_{s-1}) prepared from it. Each output row sees the same operations in the
    /// same order as one step at a time.
    #[allow(clippy::too_many_arguments)]
    fn steps_down(
        &self,
        s: usize,
        depth: usize,
        bands: usize,
        qs: &mut [T],
        inputs: &mut [T],
        lam: &mut [T],
        grad_imposed: &mut [T],
    ) {
        let (d, n, w, r) = (self.d, self.n, self.d.w, self.d.k / 2);
        let plane = d.plane();
        if plane == 0 || depth == 0 {
            return;
        }
        let band_h = d.h.div_ceil(bands.clamp(1, d.h));
        let per_sample = d.h.div_ceil(band_h);
        fn by_band<T>(buf: &mut [T], plane: usize, rows: usize) -> std::vec::IntoIter<&mut [T]> {
            buf.chunks_mut(plane)
                .flat_map(|sample| sample.chunks_mut(rows))
                .collect::<Vec<_>>()
                .into_iter()
        }
        let by_band = |buf| by_band(buf, plane, band_h * w);
        // Plane s-2-j of qs (and inputs) is what step j prepares; q_s itself is read only.
        let (written, top) = qs.split_at_mut((s - 1) * n);
        let q_top = &top[..n];
        let mut q_planes: Vec<_> = written
            .chunks_mut(n)
            .rev()
            .take(depth)
            .map(by_band)
            .collect();
        let mut in_planes: Vec<_> = match self.ptr {
            true => Vec::new(),
            false => inputs[..(s - 1) * n]
                .chunks_mut(n)
                .rev()
                .take(depth)
                .map(by_band)
                .collect(),
        };
        let (mut lam_rows, mut gi_rows) = (by_band(lam), by_band(grad_imposed));
        let mut tasks = Vec::with_capacity(d.b * per_sample);
        for b in 0..d.b {
            for band in 0..per_sample {
                let (Some(lam), Some(grad_imposed)) = (lam_rows.next(), gi_rows.next()) else {
                    return;
                };
                let own = OwnRows {
                    q: q_planes.iter_mut().flat_map(|it| it.next()).collect(),
                    input: in_planes.iter_mut().flat_map(|it| it.next()).collect(),
                    lam,
                    grad_imposed,
                };
                tasks.push((b, band, own));
            }
        }
        tasks.into_par_iter().for_each(|(b, band, mut own)| {
            let guide_b = &self.guide[b * d.taps() * plane..][..d.taps() * plane];
            let q_top_b = &q_top[b * plane..][..plane];
            let (y0, y1) = (band * band_h, (band * band_h + band_h).min(d.h));
            let span = |j: usize| {
                let halo = (depth - 1 - j) * r;
                (y0.saturating_sub(halo), (y1 + halo).min(d.h))
            };
            // feeds[j]: q_{s-j-1} on step j's rows, which step j+1 reads, j < depth-1.
            let mut feeds: Vec<(usize, Vec<T>)> = (0..depth - 1)
                .map(|j| {
                    let (lo, hi) = span(j);
                    (lo, vec![T::zero(); (hi - lo) * w])
                })
                .collect();
            let (mut pt, mut lam_new) = (vec![T::zero(); w], vec![T::zero(); w]);
            let (lo0, hi0) = span(0);
            for i in lo0..hi0 + (depth - 1) * r {
                for j in 0..depth {
                    let Some(p) = i.checked_sub(j * r) else {
                        break;
                    };
                    let (lo, hi) = span(j);
                    if p < lo || p >= hi {
                        continue;
                    }
                    let sigma = s - j;
                    let (done, rest) = feeds.split_at_mut(j);
                    let (q_src, first): (&[T], usize) = match done.last() {
                        Some((first, f)) => (f, *first),
                        None => (q_top_b, 0),
                    };
                    stencil::scatter_row(d, &mut pt, q_src, first, guide_b, p);
                    let at = b * plane + p * w;
                    let g = &self.grad[(sigma - 1) * n + at..][..w];
                    let owned = (y0..y1).contains(&p).then_some((p - y0) * w);
                    if self.ptr {
                        for ((l, &g), &p) in lam_new.iter_mut().zip(g).zip(&pt) {
                            *l = g + p;
                        }
                    } else {
                        if let Some(o) = owned {
                            let gi = &mut own.grad_imposed[o..o + w];
                            gi.iter_mut().zip(&pt).for_each(|(g, &p)| *g += p);
                        }
                        lam_new.copy_from_slice(g);
                        rows::fma(&mut lam_new, &self.keep[at..at + w], &pt);
                    }
                    let Some(o) = owned else {
                        // A halo row: only the q rows the next step of this block reads.
                        if let Some((flo, feed)) = rest.first_mut() {
                            let q = &mut feed[(p - *flo) * w..][..w];
                            self.prepare(at, &lam_new, q, None, None, sigma - 1);
                        }
                        continue;
                    };
                    own.lam[o..o + w].copy_from_slice(&lam_new);
                    if sigma == 1 {
                        continue;
                    }
                    let input = own.input.get_mut(j).map(|i| &mut i[o..o + w]);
                    let gi = Some(&mut own.grad_imposed[o..o + w]);
                    let q_own = &mut own.q[j][o..o + w];
                    self.prepare(at, &lam_new, q_own, input, gi, sigma - 1);
                    if let Some((flo, feed)) = rest.first_mut() {
                        feed[(p - *flo) * w..][..w].copy_from_slice(q_own);
                    }
                }
            }
        });
    }
}

/// The gradients of the loop's inputs given `res`, its output, and `grad`, the gradient at
/// it: (grad_guide (B,k*k,H,W), grad_depth0 (B,1,H,W), grad_pack (B,2,H,W)); `ptr`:
/// propagate-then-reimpose.
///
/// With `P(x) = sum_{t != c} g_t * shift_t(x) + g_c * depth0` and `lam_s = dL/d d_s`:
/// - propagate-then-reimpose, `d_s = imposed + keep * P(d_{s-1})`: `q_s = keep * lam_s`,
///   `dL/d imposed += lam_s`, `lam_{s-1} = grad_{s-1} + P^T(q_s)`;
/// - reimpose-then-propagate, `d_s = P(u_s)`, `u_s = imposed + keep * d_{s-1}`:
///   `q_s = lam_s`, `dL/d imposed += P^T(q_s)`, `lam_{s-1} = grad_{s-1} + keep * P^T(q_s)`;
/// - `dL/d g_t = sum_s q_s * shift_t(input_s)`, `dL/d g_c = (sum_s q_s) * depth0`,
///   `dL/d depth0 = lam_0 + (sum_s q_s) * g_c`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn backward<T: Float>(
    d: Dims,
    steps: usize,
    ptr: bool,
    guide: &[T],
    depth0: &[T],
    pack: &[T],
    res: &[T],
    grad: &[T],
) -> (Vec<T>, Vec<T>, Vec<T>) {
    let n = d.b * d.plane();
    let (taps, w) = (d.taps(), d.w);
    let (imposed, keep) = split_pack(d, pack);
    // q_s and the input of step s, for s = 1..=T, kept for the final guide pass. The inputs
    // of propagate-then-reimpose are the outputs d_{s-1} themselves: read from `res`.
    let mut qs = zeros_par(steps * n);
    let mut inputs = zeros_par(if ptr { 0 } else { steps * n });
    let mut grad_imposed = vec![T::zero(); n];
    let mut lam = grad[steps * n..(steps + 1) * n].to_vec();
    let tr = Transposed {
        d,
        n,
        guide,
        res,
        grad,
        imposed: &imposed,
        keep: &keep,
        ptr,
    };
    if steps > 0 {
        let q = &mut qs[(steps - 1) * n..];
        let input = (!ptr).then(|| &mut inputs[(steps - 1) * n..]);
        tr.prepare(0, &lam, q, input, Some(&mut grad_imposed), steps);
    }
    // Steps s, s-1, .. in blocks of `depth` per pass over the guide, as the forward.
    let (depth, bands) = backward_blocking::<T>(d);
    let mut s = steps;
    while s > 0 {
        let depth = depth.min(s);
        tr.steps_down(
            s,
            depth,
            bands,
            &mut qs,
            &mut inputs,
            &mut lam,
            &mut grad_imposed,
        );
        s -= depth;
    }
    if steps == 0 {
        lam.copy_from_slice(&grad[..n]);
    }
    let mut q_sum = vec![T::zero(); n];
    q_sum.par_chunks_mut(w).enumerate().for_each(|(row, sum)| {
        for q in qs.chunks_exact(n.max(1)) {
            let q = &q[row * w..][..w];
            sum.iter_mut().zip(q).for_each(|(a, &v)| *a += v);
        }
    });

    // The guide gradient, one output row (b, y) per task: its k*k tap rows (about 100 KB at
    // W = 304) stay in L2 while all T steps are accumulated into them.
    // Left uninitialised here and zeroed row by row inside the tasks, just before the
    // kernel writes each row (in L1), instead of in a separate pass over its 22 MB. (Not
    // zeroing at all, the kernel writing uninitialised rows, is slower: the zeroing's
    // line fills stream, the kernel's scattered stores do not.)
    let mut grad_guide: Vec<MaybeUninit<T>> = Vec::with_capacity(d.b * taps * d.plane());
    // SAFETY: `MaybeUninit` values need no initialisation, and the capacity is the length.
    unsafe { grad_guide.set_len(d.b * taps * d.plane()) };
    let mut by_row: Vec<Vec<&mut [MaybeUninit<T>]>> =
        (0..d.b * d.h).map(|_| Vec::with_capacity(taps)).collect();
    for (bt, plane) in grad_guide.chunks_exact_mut(d.plane()).enumerate() {
        let b = bt / taps;
        for (y, row) in plane.chunks_exact_mut(w).enumerate() {
            by_row[b * d.h + y].push(row);
        }
    }
    by_row
        .par_iter_mut()
        .enumerate()
        .for_each(|(row, uninit_rows)| {
            let (b, y) = (row / d.h, row % d.h);
            let at = row * w;
            let mut tap_rows: Vec<&mut [T]> = uninit_rows.iter_mut().map(|r| zeroed(r)).collect();
            let q_b = &qs[b * d.plane()..];
            let in_b = match ptr {
                true => &res[b * d.plane()..],
                false => &inputs[b * d.plane()..],
            };
            stencil::guide_grad_row(d, &mut tap_rows, q_b, in_b, n, steps, y);
            rows::mul(
                tap_rows[d.centre()],
                &q_sum[at..at + w],
                &depth0[at..at + w],
            );
        });
    drop(by_row);
    // SAFETY: every element was initialised: each row of every tap plane went to exactly
    // one task, which zeroed it (`zeroed`) before the kernels wrote it.
    let grad_guide = unsafe { assume_init(grad_guide) };
    let mut grad_depth0 = lam;
    for b in 0..d.b {
        let g_c = &guide[(b * taps + d.centre()) * d.plane()..][..d.plane()];
        let at = b * d.plane();
        rows::fma(
            &mut grad_depth0[at..at + d.plane()],
            &q_sum[at..at + d.plane()],
            g_c,
        );
    }
    let mut grad_pack = vec![T::zero(); 2 * n];
    for b in 0..d.b {
        grad_pack[2 * b * d.plane()..][..d.plane()]
            .copy_from_slice(&grad_imposed[b * d.plane()..][..d.plane()]);
    }
    (grad_guide, grad_depth0, grad_pack)
}
