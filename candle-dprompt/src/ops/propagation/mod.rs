//! The CSPN propagation of the reference (model/ours/depth_prompt_main.py), as Candle custom
//! ops with forward and backward passes:
//! - [`step`]: one step (`CSPNAccelerate`), with [`step_reference`] built from tensor ops
//!   beside it;
//! - [`propagate`]: the whole T-step loop with sparse re-imposition fused into one op,
//!   which keeps the guide in a cache-friendly layout across steps and accumulates its
//!   gradient in place (the per-step form pays one fresh guide-sized gradient per step).
//!
//! For every pixel p and every offset o of the k x k window centred on p (channel
//! `t = dy*k + dx` is the offset `(dy - k/2, dx - k/2)`, `F.unfold`'s order):
//! `out[p] = sum_t guide[t, p] * d[p + o_t]`, with zero padding outside the image, except that
//! the centre tap reads `depth0[p]` instead of `d[p]`. No kernel ever materialises the
//! k*k*H*W unfolded tensor the reference builds every step.

mod fused;
mod order;
mod rows;
mod stencil;
mod step;

pub use fused::{propagate, propagate_backward};
pub use order::PropagationOrder;
pub use step::{step, step_reference};

use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, DType, Layout, Result, Tensor, WithDType};
use std::borrow::Cow;

/// The element types the kernels run on (f32 and f64), with a fused multiply-add that
/// compiles to one instruction inside the kernels built with the `fma` target feature.
pub(super) trait Real: WithDType {
    /// `self * a + b`, rounded once.
    fn mul_add_fused(self, a: Self, b: Self) -> Self;
}

impl Real for f32 {
    #[inline(always)]
    fn mul_add_fused(self, a: Self, b: Self) -> Self {
        self.mul_add(a, b)
    }
}

impl Real for f64 {
    #[inline(always)]
    fn mul_add_fused(self, a: Self, b: Self) -> Self {
        self.mul_add(a, b)
    }
}

/// `len` zeros, written by the rayon threads in parallel: a large buffer's fresh pages are then
/// faulted in (and, when the allocator reuses memory, cleared) on every core at once instead
/// of serially in the calling thread before the kernels start.
pub(super) fn zeros_par<T: Real>(len: usize) -> Vec<T> {
    use rayon::prelude::*;
    let mut v = Vec::with_capacity(len);
    v.par_extend(rayon::iter::repeat_n(T::zero(), len));
    v
}

pub(super) use crate::simd::SimdLevel;

/// The [`SimdLevel`] the kernels run at: this CPU's (in tests: at most the level a test
/// forced on the calling thread).
pub(super) fn simd_level() -> SimdLevel {
    let detected = crate::simd::detected();
    #[cfg(test)]
    {
        detected.min(forced_level::get())
    }
    #[cfg(not(test))]
    {
        detected
    }
}

/// Test support: run a closure with the kernels capped at a lower [`SimdLevel`] on the calling
/// thread, so that one machine tests every build. Per thread, so that tests running beside it
/// are not affected: run it inside a one-thread rayon pool, where every kernel task of the
/// closure runs on that same thread.
#[cfg(test)]
pub(super) mod forced_level {
    use super::SimdLevel;
    use std::cell::Cell;

    thread_local! {
        static CAP: Cell<SimdLevel> = const { Cell::new(SimdLevel::Avx512) };
    }

    pub(in crate::ops::propagation) fn get() -> SimdLevel {
        CAP.with(Cell::get)
    }

    /// `f()` with this thread's level capped at `level`; lifted afterwards, even on a panic.
    pub(in crate::ops::propagation) fn with<R>(level: SimdLevel, f: impl FnOnce() -> R) -> R {
        struct Lift(SimdLevel);
        impl Drop for Lift {
            fn drop(&mut self) {
                CAP.with(|c| c.set(self.0));
            }
        }
        let _lift = Lift(CAP.with(|c| c.replace(level)));
        f()
    }
}

#[cfg(test)]
pub(super) use super::max_diff;

/// Problem size shared by the kernels.
#[derive(Debug, Clone, Copy)]
pub(super) struct Dims {
    pub(super) b: usize,
    pub(super) k: usize,
    pub(super) h: usize,
    pub(super) w: usize,
}

impl Dims {
    pub(super) fn taps(&self) -> usize {
        self.k * self.k
    }
    pub(super) fn centre(&self) -> usize {
        self.taps() / 2
    }
    pub(super) fn plane(&self) -> usize {
        self.h * self.w
    }
    /// The output columns `lo..hi` whose tap `dx` reads inside the row, and the first source
    /// column `src_lo` they read (source column = x + dx - k/2); `None` when no column does.
    pub(super) fn columns(&self, dx: usize) -> Option<(usize, usize, usize)> {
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
    pub(super) fn source_row(&self, y: usize, dy: usize) -> Option<usize> {
        let yy = (y + dy).checked_sub(self.k / 2)?;
        (yy < self.h).then_some(yy)
    }
}

/// A kernel generic over the element type, run on three CPU storages by [`run3`].
pub(super) trait Kernel3 {
    fn run<T: Real>(&self, a: &[T], b: &[T], c: &[T]) -> Result<Vec<T>>;
}

/// Runs `kernel` on three f32 or three f64 storages (made contiguous for their layouts).
pub(super) fn run3<K: Kernel3>(
    kernel: &K,
    name: &str,
    (s1, l1): (&CpuStorage, &Layout),
    (s2, l2): (&CpuStorage, &Layout),
    (s3, l3): (&CpuStorage, &Layout),
) -> Result<CpuStorage> {
    fn go<T: Real, K: Kernel3>(
        k: &K,
        a: (&[T], &Layout),
        b: (&[T], &Layout),
        c: (&[T], &Layout),
    ) -> Result<Vec<T>> {
        k.run(
            &contiguous(a.0, a.1)?,
            &contiguous(b.0, b.1)?,
            &contiguous(c.0, c.1)?,
        )
    }
    Ok(match (s1, s2, s3) {
        (CpuStorage::F32(a), CpuStorage::F32(b), CpuStorage::F32(c)) => {
            CpuStorage::F32(go(kernel, (a, l1), (b, l2), (c, l3))?)
        }
        (CpuStorage::F64(a), CpuStorage::F64(b), CpuStorage::F64(c)) => {
            CpuStorage::F64(go(kernel, (a, l1), (b, l2), (c, l3))?)
        }
        _ => bail!(
            "{name}: unsupported dtypes ({:?}, {:?}, {:?}); expected all f32 or all f64",
            s1.dtype(),
            s2.dtype(),
            s3.dtype()
        ),
    })
}

/// The storage's values in C order for `layout`: borrowed when contiguous, gathered otherwise.
pub(super) fn contiguous<'a, T: Real>(data: &'a [T], layout: &Layout) -> Result<Cow<'a, [T]>> {
    if let Some((start, end)) = layout.contiguous_offsets() {
        return Ok(Cow::Borrowed(&data[start..end]));
    }
    let dims = layout.dims();
    let stride = layout.stride();
    if dims.len() != 4 {
        bail!("propagation: expected a 4-D layout, got {dims:?}");
    }
    let mut out = Vec::with_capacity(layout.shape().elem_count());
    for i0 in 0..dims[0] {
        for i1 in 0..dims[1] {
            for i2 in 0..dims[2] {
                let base = layout.start_offset() + i0 * stride[0] + i1 * stride[1] + i2 * stride[2];
                out.extend((0..dims[3]).map(|i3| data[base + i3 * stride[3]]));
            }
        }
    }
    Ok(Cow::Owned(out))
}

/// Validates shapes, dtypes and the kernel size; the error names the offending input.
pub(super) fn check_inputs(
    guide: &Tensor,
    depth: &Tensor,
    depth0: &Tensor,
    kernel: usize,
) -> Result<()> {
    if kernel == 0 || kernel.is_multiple_of(2) {
        bail!("propagation: kernel size must be odd and >= 1, got {kernel}");
    }
    let (b, c, h, w) = match depth.dims() {
        &[b, c, h, w] => (b, c, h, w),
        d => bail!("propagation: depth must be (B, 1, H, W), got {d:?}"),
    };
    if c != 1 {
        bail!(
            "propagation: depth must have 1 channel, got shape {:?}",
            depth.dims()
        );
    }
    if depth0.dims() != depth.dims() {
        bail!(
            "propagation: depth0 shape {:?} differs from depth shape {:?}",
            depth0.dims(),
            depth.dims()
        );
    }
    let want = [b, kernel * kernel, h, w];
    if guide.dims() != want {
        bail!(
            "propagation: guide must be (B, k*k, H, W) = {want:?} for k = {kernel}, got {:?}",
            guide.dims()
        );
    }
    let dt = depth.dtype();
    if !matches!(dt, DType::F32 | DType::F64) {
        bail!("propagation: only f32 and f64 are supported, got {dt:?}");
    }
    if guide.dtype() != dt || depth0.dtype() != dt {
        bail!(
            "propagation: dtypes differ: guide {:?}, depth {dt:?}, depth0 {:?}",
            guide.dtype(),
            depth0.dtype()
        );
    }
    if !guide.device().same_device(depth.device()) || !depth0.device().same_device(depth.device()) {
        bail!("propagation: guide, depth and depth0 must be on the same device");
    }
    Ok(())
}
