//! The CPU kernels of the CSPN propagation ops (`propagation::ops`): the k x k stencil rows
//! (`stencil`), the elementwise row primitives (`rows`), the single step and its gradients
//! (`step`), and the fused T-step loop (`forward`, `backward`).
//!
//! For every pixel p and every offset o of the k x k window centred on p (channel
//! `t = dy*k + dx` is the offset `(dy - k/2, dx - k/2)`): `out[p] = sum_t guide[t, p] *
//! d[p + o_t]`, zero outside the image, the centre tap reading `depth0[p]` instead of `d[p]`.

mod backward;
mod forward;
pub(crate) mod rows;
mod stencil;
pub(crate) mod step;

pub(crate) use backward::backward;
pub(crate) use forward::forward;

use crate::kernels::float::Float;

/// `len` zeros, written by the rayon threads in parallel: a large buffer's fresh pages are then
/// faulted in (and, when the allocator reuses memory, cleared) on every core at once instead
/// of serially in the calling thread before the kernels start.
fn zeros_par<T: Float>(len: usize) -> Vec<T> {
    use rayon::prelude::*;
    let mut v = Vec::with_capacity(len);
    v.par_extend(rayon::iter::repeat_n(T::zero(), len));
    v
}

/// Problem size shared by the kernels.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Dims {
    pub(crate) b: usize,
    pub(crate) k: usize,
    pub(crate) h: usize,
    pub(crate) w: usize,
}

impl Dims {
    pub(crate) fn taps(&self) -> usize {
        self.k * self.k
    }
    pub(crate) fn centre(&self) -> usize {
        self.taps() / 2
    }
    pub(crate) fn plane(&self) -> usize {
        self.h * self.w
    }
    /// The output columns `lo..hi` whose tap `dx` reads inside the row, and the first source
    /// column `src_lo` they read (source column = x + dx - k/2); `None` when no column does.
    pub(crate) fn columns(&self, dx: usize) -> Option<(usize, usize, usize)> {
        let r = self.k / 2;
        let (lo, src_lo) = if dx >= r { (0, dx - r) } else { (r - dx, 0) };
        let hi = if dx > r {
            self.w.checked_sub(dx - r)?
        } else {
            self.w
        };
        (lo < hi).then_some((lo, hi, src_lo))
    }
    /// The source row `y + dy - r`, if inside the image.
    pub(crate) fn source_row(&self, y: usize, dy: usize) -> Option<usize> {
        let yy = (y + dy).checked_sub(self.k / 2)?;
        (yy < self.h).then_some(yy)
    }
}

/// The sparse pack (B, 2, H, W) split into flat (B, H, W) `imposed` and `keep`.
fn split_pack<T: Float>(d: Dims, pack: &[T]) -> (Vec<T>, Vec<T>) {
    let plane = d.plane();
    let mut imposed = Vec::with_capacity(d.b * plane);
    let mut keep = Vec::with_capacity(d.b * plane);
    for b in 0..d.b {
        imposed.extend_from_slice(&pack[2 * b * plane..][..plane]);
        keep.extend_from_slice(&pack[(2 * b + 1) * plane..][..plane]);
    }
    (imposed, keep)
}
