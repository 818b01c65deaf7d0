//! The T-step propagation loop of depth_prompt_main.py:187-197 as one `CustomOp3`.
//!
//! Forward: one pass over the guide per two or three steps (temporal blocking, see
//! [`StepContext::multi_steps`]), each band reading zero-padded copies of its input rows so
//! that every column takes the tiled kernel, with the re-imposition `d <- imposed + keep * d`
//! applied inside the row kernel.
//! Backward: one reverse sweep over the steps, blocked the same way where the forward takes
//! three steps per pass ([`Transposed::steps_down`]): the gradient reaching each step's input,
//! with each row's elementwise updates for the next step done right after it, so no serial
//! pass over the planes remains; the guide gradient `sum_s q_s * tap_t(input_s)` is then
//! written in a single pass at the end, each of its rows accumulated over all steps while it
//! sits in L1. The per-step op instead allocates, writes and sums one guide-sized gradient per
//! step, which on these VMs costs more in page faults than in arithmetic.

use super::{check_inputs, rows, run3, stencil, zeros_par, Dims, Kernel3, PropagationOrder, Real};
use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Storage, Tensor};
use rayon::prelude::*;
use std::mem::MaybeUninit;

/// Runs `steps` propagation steps from `depth0`, each followed (or preceded, per `order`) by
/// the re-imposition `d <- imposed + keep * d`.
///
/// - `guide`: (B, k*k, H, W), already normalised;
/// - `depth0`: (B, 1, H, W), the initial depth, which every step's centre tap reads;
/// - `imposed`: (B, 1, H, W), `mask * confidence * sparse`;
/// - `keep`: (B, 1, H, W), `1 - mask`; treated as a constant (no gradient flows into it).
///
/// Returns (T+1, B, 1, H, W): `[depth0, d_1, ..., d_T]`, unclamped. Gradients flow from any
/// of these maps into `guide`, `depth0` and `imposed`.
pub fn propagate(
    guide: &Tensor,
    depth0: &Tensor,
    imposed: &Tensor,
    keep: &Tensor,
    kernel: usize,
    steps: usize,
    order: PropagationOrder,
) -> Result<Tensor> {
    let (op, pack) =
        FusedPropagation::prepare(guide, depth0, imposed, keep, (kernel, steps, order))?;
    guide.apply_op3(depth0, &pack, op)
}

/// The gradients of [`propagate`]'s inputs `(guide, depth0, imposed)` given `res`, its output,
/// and `grad_res`, the gradient reaching that output: what the op's backward computes inside
/// candle's autodiff, without the gradient store around it (which allocates a zeroed tensor
/// per input and adds each gradient into it). For callers that keep gradients themselves, and
/// to time the op's own backward.
#[allow(clippy::too_many_arguments)]
pub fn propagate_backward(
    guide: &Tensor,
    depth0: &Tensor,
    imposed: &Tensor,
    keep: &Tensor,
    kernel: usize,
    steps: usize,
    order: PropagationOrder,
    res: &Tensor,
    grad_res: &Tensor,
) -> Result<(Tensor, Tensor, Tensor)> {
    let (op, pack) =
        FusedPropagation::prepare(guide, depth0, imposed, keep, (kernel, steps, order))?;
    let (b, _, h, w) = guide.dims4()?;
    let want = [steps + 1, b, 1, h, w];
    for (name, t) in [("res", res), ("grad_res", grad_res)] {
        if t.dims() != want || t.dtype() != guide.dtype() {
            bail!(
                "propagation backward: {name} must be {want:?} {:?}, got {:?} {:?}",
                guide.dtype(),
                t.dims(),
                t.dtype()
            );
        }
    }
    let (gg, gd0, gp) = op.backward_any(guide, depth0, &pack, res, grad_res)?;
    Ok((gg, gd0, gp.narrow(1, 0, 1)?))
}

struct FusedPropagation {
    kernel: usize,
    steps: usize,
    order: PropagationOrder,
}

impl FusedPropagation {
    /// The op for `(kernel, steps, order)` and its third input, the sparse pack `[imposed,
    /// keep]` (B, 2, H, W), after checking the inputs of [`propagate`].
    fn prepare(
        guide: &Tensor,
        depth0: &Tensor,
        imposed: &Tensor,
        keep: &Tensor,
        (kernel, steps, order): (usize, usize, PropagationOrder),
    ) -> Result<(Self, Tensor)> {
        check_inputs(guide, depth0, depth0, kernel)?;
        for (name, t) in [("imposed", imposed), ("keep", keep)] {
            if t.dims() != depth0.dims() || t.dtype() != depth0.dtype() {
                bail!(
                    "propagation: {name} must match depth0 ({:?}, {:?}), got {:?}, {:?}",
                    depth0.dims(),
                    depth0.dtype(),
                    t.dims(),
                    t.dtype()
                );
            }
        }
        let pack = Tensor::cat(&[imposed, &keep.detach()], 1)?;
        let op = Self {
            kernel,
            steps,
            order,
        };
        Ok((op, pack))
    }

    /// [`Self::backward_typed`] for the guide's dtype.
    fn backward_any(
        &self,
        guide: &Tensor,
        depth0: &Tensor,
        pack: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        match guide.dtype() {
            candle_core::DType::F32 => self.backward_typed::<f32>(guide, depth0, pack, res, grad),
            candle_core::DType::F64 => self.backward_typed::<f64>(guide, depth0, pack, res, grad),
            dt => bail!("propagation: unsupported dtype {dt:?}"),
        }
    }
}

/// Temporal blocking of the forward for `T`: (steps per pass over the guide, row bands per
/// sample). A pass of S steps keeps `(S-1) r + 1` guide rows in flight per core; three steps
/// are used where those fit comfortably in a 2 MB L2 (k = 9, f32, W <= ~400: measured 9.4-9.8
/// ms vs 10.3-10.7 for two at 228x304, 2 threads), else two (KITTI widths). Fewer bands mean
/// fewer redundant halo rows: one band per thread for three steps, two per thread for two
/// (as measured best for each).
fn blocking<T: Real>(d: Dims) -> (usize, usize) {
    let threads = rayon::current_num_threads();
    let r = d.k / 2;
    let row_bytes = d.taps() * d.w * std::mem::size_of::<T>();
    if (2 * r + 1) * row_bytes <= 1_280 * 1024 {
        (3, threads)
    } else {
        (2, (2 * threads).clamp(1, d.h.div_ceil(4 * r + 1).max(1)))
    }
}

/// Temporal blocking of the backward: the forward's where it takes three steps per pass; else
/// one step per pass, in four bands per thread for balance. (At KITTI widths a two-step
/// transposed pass is slower than one step: its guide rows in flight no longer fit L2.)
fn backward_blocking<T: Real>(d: Dims) -> (usize, usize) {
    match blocking::<T>(d) {
        (depth, bands) if depth >= 3 => (depth, bands),
        _ => (1, 4 * rayon::current_num_threads()),
    }
}

/// The sparse pack (B, 2, H, W) split into flat (B, H, W) `imposed` and `keep`.
fn split_pack<T: Real>(d: Dims, pack: &[T]) -> (Vec<T>, Vec<T>) {
    let plane = d.plane();
    let mut imposed = Vec::with_capacity(d.b * plane);
    let mut keep = Vec::with_capacity(d.b * plane);
    for b in 0..d.b {
        imposed.extend_from_slice(&pack[2 * b * plane..][..plane]);
        keep.extend_from_slice(&pack[(2 * b + 1) * plane..][..plane]);
    }
    (imposed, keep)
}

/// `row` set to zeros, as initialised values.
fn zeroed<T: Real>(row: &mut [MaybeUninit<T>]) -> &mut [T] {
    row.fill(MaybeUninit::new(T::zero()));
    // SAFETY: every element was just initialised, and `MaybeUninit<T>` has `T`'s layout.
    unsafe { &mut *(row as *mut [MaybeUninit<T>] as *mut [T]) }
}

/// `v` as initialised values.
///
/// # Safety
/// Every element of `v` must have been initialised (here: through [`zeroed`]).
unsafe fn assume_init<T: Real>(v: Vec<MaybeUninit<T>>) -> Vec<T> {
    let mut v = std::mem::ManuallyDrop::new(v);
    let (ptr, len, cap) = (v.as_mut_ptr(), v.len(), v.capacity());
    // SAFETY: all `len` elements are initialised (the caller's contract); the pointer, length
    // and capacity come from a `Vec` of a type with `T`'s layout and alignment, which is not
    // dropped (ManuallyDrop).
    unsafe { Vec::from_raw_parts(ptr.cast::<T>(), len, cap) }
}

/// `out = a + keep * x`, elementwise.
fn reimpose<T: Real>(out: &mut [T], imposed: &[T], keep: &[T], x: &[T]) {
    out.copy_from_slice(imposed);
    rows::fma(out, keep, x);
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

impl<T: Real> StepContext<'_, T> {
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
                    reimpose(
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

impl<T: Real> Transposed<'_, T> {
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
                reimpose(&mut input[..len], &self.imposed[at..at + len], keep, prev);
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

impl FusedPropagation {
    fn forward<T: Real>(&self, d: Dims, guide: &[T], depth0: &[T], pack: &[T]) -> Vec<T> {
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
            after: self.order == PropagationOrder::PropagateThenReimpose,
        };
        let mut out = zeros_par((self.steps + 1) * n);
        out[..n].copy_from_slice(depth0);
        let (depth, bands) = blocking::<T>(d);
        let mut s = 1;
        while s <= self.steps {
            let (done, rest) = out.split_at_mut(s * n);
            let depth = depth.min(self.steps + 1 - s);
            let mut outs: Vec<&mut [T]> = rest[..depth * n].chunks_mut(n).collect();
            ctx.multi_steps(&done[(s - 1) * n..], &mut outs, bands);
            s += depth;
        }
        out
    }

    /// Returns (grad_guide (B,k*k,H,W), grad_depth0 (B,1,H,W), grad_pack (B,2,H,W)).
    ///
    /// With `P(x) = sum_{t != c} g_t * shift_t(x) + g_c * depth0` and `lam_s = dL/d d_s`:
    /// - propagate-then-reimpose, `d_s = imposed + keep * P(d_{s-1})`: `q_s = keep * lam_s`,
    ///   `dL/d imposed += lam_s`, `lam_{s-1} = grad_{s-1} + P^T(q_s)`;
    /// - reimpose-then-propagate, `d_s = P(u_s)`, `u_s = imposed + keep * d_{s-1}`:
    ///   `q_s = lam_s`, `dL/d imposed += P^T(q_s)`, `lam_{s-1} = grad_{s-1} + keep * P^T(q_s)`;
    /// - `dL/d g_t = sum_s q_s * shift_t(input_s)`, `dL/d g_c = (sum_s q_s) * depth0`,
    ///   `dL/d depth0 = lam_0 + (sum_s q_s) * g_c`.
    fn backward<T: Real>(
        &self,
        d: Dims,
        guide: &[T],
        depth0: &[T],
        pack: &[T],
        res: &[T],
        grad: &[T],
    ) -> (Vec<T>, Vec<T>, Vec<T>) {
        let n = d.b * d.plane();
        let (taps, w, steps) = (d.taps(), d.w, self.steps);
        let (imposed, keep) = split_pack(d, pack);
        let ptr = self.order == PropagationOrder::PropagateThenReimpose;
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
                let mut tap_rows: Vec<&mut [T]> =
                    uninit_rows.iter_mut().map(|r| zeroed(r)).collect();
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

    fn dims(&self, guide: &Layout) -> Result<Dims> {
        let (b, taps, h, w) = guide.shape().dims4()?;
        if taps != self.kernel * self.kernel {
            bail!(
                "propagation: guide {:?} does not fit k = {}",
                guide.dims(),
                self.kernel
            );
        }
        Ok(Dims {
            b,
            k: self.kernel,
            h,
            w,
        })
    }

    fn backward_typed<T: Real>(
        &self,
        guide: &Tensor,
        depth0: &Tensor,
        pack: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        // Borrowed in place where contiguous (the guide, the op's own output): the backward
        // then allocates nothing beyond what it returns and its per-step planes.
        let tensors = [guide, depth0, pack, res, grad].map(|t| t.contiguous());
        let [guide_t, depth0_t, pack_t, res_t, grad_t] = tensors;
        let tensors = [guide_t?, depth0_t?, pack_t?, res_t?, grad_t?];
        let guards = tensors.each_ref().map(|t| t.storage_and_layout());
        let mut slices: Vec<&[T]> = Vec::with_capacity(guards.len());
        for (storage, layout) in &guards {
            let Storage::Cpu(cpu) = &**storage else {
                bail!("propagation: the fused loop runs on the CPU only");
            };
            let Some((start, end)) = layout.contiguous_offsets() else {
                bail!("propagation: expected a contiguous layout after contiguous()");
            };
            slices.push(&cpu.as_slice::<T>()?[start..end]);
        }
        let d = self.dims(guards[0].1)?;
        let &[guide_v, depth0_v, pack_v, res_v, grad_v] = &slices[..] else {
            bail!("propagation: expected five inputs to the backward");
        };
        let (gg, gd0, gp) = self.backward(d, guide_v, depth0_v, pack_v, res_v, grad_v);
        drop(slices);
        drop(guards);
        let dev = guide.device();
        Ok((
            Tensor::from_vec(gg, guide.dims(), dev)?,
            Tensor::from_vec(gd0, depth0.dims(), dev)?,
            Tensor::from_vec(gp, pack.dims(), dev)?,
        ))
    }
}

/// [`FusedPropagation::forward`] for [`run3`].
struct ForwardKernel<'a>(&'a FusedPropagation, Dims);

impl Kernel3 for ForwardKernel<'_> {
    fn run<T: Real>(&self, guide: &[T], depth0: &[T], pack: &[T]) -> Result<Vec<T>> {
        Ok(self.0.forward(self.1, guide, depth0, pack))
    }
}

impl CustomOp3 for FusedPropagation {
    fn name(&self) -> &'static str {
        "cspn-propagation-loop"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let d = self.dims(l1)?;
        let shape = Shape::from((self.steps + 1, d.b, 1, d.h, d.w));
        let out = run3(
            &ForwardKernel(self, d),
            "propagation",
            (s1, l1),
            (s2, l2),
            (s3, l3),
        )?;
        Ok((out, shape))
    }

    fn bwd(
        &self,
        guide: &Tensor,
        depth0: &Tensor,
        pack: &Tensor,
        res: &Tensor,
        grad_res: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (g, d0, p) = self.backward_any(guide, depth0, pack, res, grad_res)?;
        Ok((Some(g), Some(d0), Some(p)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::propagation::step_reference;
    use candle_core::{DType, Device, Var};

    use crate::ops::test_tensor as random;

    use crate::ops::propagation::max_diff;

    const ORDERS: [PropagationOrder; 2] = [
        PropagationOrder::PropagateThenReimpose,
        PropagationOrder::ReimposeThenPropagate,
    ];

    /// The outputs and the gradients of guide, depth0 and imposed of a loss on every
    /// intermediate, through the fused op (`fused`) or the tensor-op reference steps.
    fn run(
        size: (usize, usize, usize, usize, usize),
        order: PropagationOrder,
        fused: bool,
    ) -> Vec<Tensor> {
        run_as(size, order, fused, DType::F64)
    }

    /// [`run`] in `dtype`.
    fn run_as(
        (b, k, h, w, steps): (usize, usize, usize, usize, usize),
        order: PropagationOrder,
        fused: bool,
        dtype: DType,
    ) -> Vec<Tensor> {
        let vars = [
            random(&[b, k * k, h, w], 1, -0.3, 0.3),
            random(&[b, 1, h, w], 2, 0.5, 8.0),
            random(&[b, 1, h, w], 3, 0.0, 4.0),
        ]
        .map(|t| Var::from_tensor(&t.to_dtype(dtype).expect("dtype")).expect("var"));
        let [g, d0, imposed] = vars.each_ref().map(|v| v.as_tensor());
        let keep = random(&[b, 1, h, w], 4, 0.0, 1.0)
            .ge(0.3)
            .and_then(|m| m.to_dtype(dtype))
            .expect("keep");
        let out = if fused {
            propagate(g, d0, imposed, &keep, k, steps, order).expect("fused")
        } else {
            let reimpose = |x: &Tensor| imposed.add(&keep.mul(x)?);
            let mut d = d0.clone();
            let mut all = vec![d.clone()];
            for _ in 0..steps {
                d = match order {
                    PropagationOrder::PropagateThenReimpose => {
                        reimpose(&step_reference(g, &d, d0, k).expect("step")).expect("re")
                    }
                    PropagationOrder::ReimposeThenPropagate => {
                        step_reference(g, &reimpose(&d).expect("re"), d0, k).expect("step")
                    }
                };
                all.push(d.clone());
            }
            Tensor::stack(&all, 0).expect("stack")
        };
        let weights = random(out.dims(), 5, -1.0, 1.0)
            .to_dtype(dtype)
            .expect("dtype");
        let grads = out
            .mul(&weights)
            .and_then(|l| l.sum_all())
            .and_then(|l| l.backward())
            .expect("backward");
        let mut res = vec![out];
        res.extend(vars.iter().map(|v| grads.get(v).expect("grad").clone()));
        res
    }

    fn in_pool<R: Send>(threads: usize, f: impl FnOnce() -> R + Send) -> R {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("pool")
            .install(f)
    }

    #[test]
    fn blocked_passes_match_reference_and_do_not_depend_on_the_bands() {
        // k = 9 in f64: W = 16 takes three steps per pass over the guide both ways, W = 240
        // two in the forward and one in the backward (its guide rows no longer fit the L2
        // budget); T = 5 leaves a shorter last block, and the thread counts give 1, 2 or 3
        // bands per sample (2 or 3 in the two-step forward, 4 to 12 in the one-step backward).
        // The last three test the edges of the transposed row and of the guide gradient: a
        // row exactly 2r wide (masked edge tiles), one narrower than 2r and k = 11 (both the
        // generic per-tap edge paths, k = 11 also the per-tap guide gradient).
        for size in [
            (2, 9, 13, 16, 5),
            (2, 9, 35, 240, 5),
            (1, 3, 7, 5, 4),
            (1, 5, 6, 4, 3),
            (1, 7, 9, 5, 3),
            (1, 11, 8, 29, 3),
        ] {
            for order in ORDERS {
                let expected = run(size, order, false);
                let one = in_pool(1, || run(size, order, true));
                for (i, (a, e)) in one.iter().zip(&expected).enumerate() {
                    let diff = max_diff(a, e);
                    assert!(diff < 1e-10, "{size:?} {order:?} item {i}: {diff}");
                }
                for threads in [2, 3] {
                    let many = in_pool(threads, || run(size, order, true));
                    for (i, (a, e)) in many.iter().zip(&one).enumerate() {
                        let diff = max_diff(a, e);
                        assert_eq!(diff, 0.0, "{size:?} {order:?} {threads} threads item {i}");
                    }
                }
            }
        }
    }

    #[test]
    fn the_guide_may_start_anywhere_in_a_cache_line() {
        // The forward's tiles start where the guide's rows meet a cache line: a guide viewed
        // from every offset within one line (f32: 16; each a fresh buffer whose start the allocator
        // aligns somehow, so the offsets cover every start modulo the line) gives the same values bit for bit, equal
        // to the reference steps. W = 300 rows start at varying offsets, W = 304 all at one;
        // W = 20 is narrower than the widest tile.
        for (b, k, h, w, steps) in [(1, 9, 21, 300, 4), (2, 9, 11, 304, 3), (1, 3, 9, 20, 3)] {
            let n = b * k * k * h * w;
            let values = random(&[n], 11, -0.2, 0.2)
                .to_dtype(DType::F32)
                .expect("f32");
            let d0 = random(&[b, 1, h, w], 12, 0.5, 8.0)
                .to_dtype(DType::F32)
                .expect("f32");
            let imposed = random(&[b, 1, h, w], 13, 0.0, 4.0)
                .to_dtype(DType::F32)
                .expect("f32");
            let keep = d0
                .ge(2.0)
                .and_then(|m| m.to_dtype(DType::F32))
                .expect("keep");
            let mut first: Option<Tensor> = None;
            for off in 0..16 {
                // The same values, `off` elements into a fresh buffer.
                let pad = |m: usize| Tensor::zeros(m, DType::F32, &Device::Cpu);
                let g = Tensor::cat(&[pad(off).expect("pad"), values.clone()], 0)
                    .and_then(|f| Tensor::cat(&[f, pad(16 - off)?], 0))
                    .and_then(|f| f.narrow(0, off, n))
                    .and_then(|g| g.reshape((b, k * k, h, w)))
                    .expect("view");
                let order = PropagationOrder::PropagateThenReimpose;
                let out = propagate(&g, &d0, &imposed, &keep, k, steps, order).expect("fused");
                let mut d = d0.clone();
                for _ in 0..steps {
                    let p = step_reference(&g, &d, &d0, k).expect("step");
                    d = imposed.add(&keep.mul(&p).expect("mul")).expect("add");
                }
                let last = out.get(steps).expect("last");
                let diff = max_diff(&last, &d);
                assert!(diff < 1e-5, "{w} offset {off}: {diff} from the reference");
                match &first {
                    None => first = Some(out),
                    Some(f) => assert_eq!(max_diff(&out, f), 0.0, "{w} offset {off}"),
                }
            }
        }
    }

    #[test]
    fn propagate_backward_gives_the_autodiff_gradients() {
        for (size, order) in [((2, 3, 7, 9, 4), ORDERS[0]), ((1, 9, 12, 40, 3), ORDERS[1])] {
            let (b, k, h, w, steps) = size;
            let expected = run(size, order, true);
            // run()'s inputs again (same seeds), and its loss's gradient at the output.
            let g = random(&[b, k * k, h, w], 1, -0.3, 0.3);
            let d0 = random(&[b, 1, h, w], 2, 0.5, 8.0);
            let imposed = random(&[b, 1, h, w], 3, 0.0, 4.0);
            let keep = random(&[b, 1, h, w], 4, 0.0, 1.0)
                .ge(0.3)
                .and_then(|m| m.to_dtype(DType::F64))
                .expect("keep");
            let res = propagate(&g, &d0, &imposed, &keep, k, steps, order).expect("fused");
            let grad = random(res.dims(), 5, -1.0, 1.0);
            let got = propagate_backward(&g, &d0, &imposed, &keep, k, steps, order, &res, &grad)
                .expect("backward");
            for (i, (a, e)) in [got.0, got.1, got.2].iter().zip(&expected[1..]).enumerate() {
                assert_eq!(a.dims(), e.dims(), "{size:?} gradient {i}");
                assert!(max_diff(a, e) < 1e-12, "{size:?} gradient {i}");
            }
        }
        // A result of the wrong shape is refused, naming it.
        let g = random(&[1, 9, 4, 5], 1, -0.3, 0.3);
        let d0 = random(&[1, 1, 4, 5], 2, 0.5, 8.0);
        let bad = random(&[2, 1, 1, 4, 5], 3, 0.0, 1.0);
        let order = ORDERS[0];
        let err = propagate_backward(&g, &d0, &d0, &d0, 3, 3, order, &bad, &bad)
            .expect_err("wrong res shape");
        assert!(err.to_string().contains("res"), "{err}");
    }

    #[test]
    fn every_simd_level_gives_the_same_values() {
        use crate::ops::propagation::{forced_level, simd_level, step, SimdLevel};
        // Widths that take every tile width of both vector builds and their edges (W = 300:
        // 2 x 128 + 32 + 8 + 4 in f32 under AVX-512), k = 3 and 9, f32 and f64, both orders;
        // the single step op too. The AVX2 and AVX-512 builds must agree bit for bit (same
        // multiply-adds in the same order), the portable build (no fused multiply-add) within
        // rounding. Each level runs in a one-thread pool (the cap is per thread).
        let detected = simd_level();
        let levels: Vec<SimdLevel> = [SimdLevel::Baseline, SimdLevel::Avx2, SimdLevel::Avx512]
            .into_iter()
            .filter(|&l| l <= detected)
            .collect();
        for dtype in [DType::F32, DType::F64] {
            for size in [(1, 9, 11, 300, 3), (2, 3, 6, 37, 2), (1, 9, 9, 7, 2)] {
                for order in ORDERS {
                    let at = |level: SimdLevel| {
                        in_pool(1, || {
                            forced_level::with(level, || {
                                assert_eq!(simd_level(), level);
                                let mut all = run_as(size, order, true, dtype);
                                let (b, k, h, w, _) = size;
                                let [g, d, d0] = [(k * k, 6), (1, 7), (1, 8)].map(|(c, seed)| {
                                    let t = random(&[b, c, h, w], seed, 0.1, 1.0);
                                    Var::from_tensor(&t.to_dtype(dtype).expect("dtype"))
                                        .expect("var")
                                });
                                let one = step(g.as_tensor(), d.as_tensor(), d0.as_tensor(), k)
                                    .expect("step");
                                let grads = one.sum_all().and_then(|l| l.backward()).expect("bwd");
                                all.push(one);
                                for v in [&g, &d, &d0] {
                                    all.push(grads.get(v).expect("grad").clone());
                                }
                                all
                            })
                        })
                    };
                    let results: Vec<_> = levels.iter().map(|&l| (l, at(l))).collect();
                    let Some((_, widest)) = results.last() else {
                        continue;
                    };
                    let tol = if dtype == DType::F32 { 1e-4 } else { 1e-11 };
                    for (level, res) in &results {
                        for (i, (a, e)) in res.iter().zip(widest).enumerate() {
                            let diff = max_diff(a, e);
                            let scale = max_diff(e, &e.zeros_like().expect("zeros")).max(1.0);
                            if *level == SimdLevel::Baseline {
                                assert!(
                                    diff <= tol * scale,
                                    "{size:?} {order:?} {dtype:?} {level:?} item {i}: {diff}"
                                );
                            } else {
                                assert_eq!(
                                    diff, 0.0,
                                    "{size:?} {order:?} {dtype:?} {level:?} item {i}"
                                );
                            }
                        }
                    }
                }
            }
        }
    }
}
