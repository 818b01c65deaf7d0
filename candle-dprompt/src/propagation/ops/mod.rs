//! The CSPN propagation steps of the reference (model/ours/depth_prompt_main.py), as Candle
//! custom ops with forward and backward passes:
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
//! k*k*H*W unfolded tensor the reference builds every step. The kernels are in
//! `kernels::propagation`; here are the ops, their checks and the tensor-op reference.

mod fused;
mod step;

pub use fused::{propagate, propagate_backward};
pub use step::{step, step_reference};

use crate::kernels::float::Float;
use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, DType, Layout, Result, Tensor};
use std::borrow::Cow;

/// A kernel generic over the element type, run on three CPU storages by [`run3`].
pub(super) trait Kernel3 {
    fn run<T: Float>(&self, a: &[T], b: &[T], c: &[T]) -> Result<Vec<T>>;
}

/// Runs `kernel` on three f32 or three f64 storages (made contiguous for their layouts).
pub(super) fn run3<K: Kernel3>(
    kernel: &K,
    name: &str,
    (s1, l1): (&CpuStorage, &Layout),
    (s2, l2): (&CpuStorage, &Layout),
    (s3, l3): (&CpuStorage, &Layout),
) -> Result<CpuStorage> {
    fn go<T: Float, K: Kernel3>(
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
pub(super) fn contiguous<'a, T: Float>(data: &'a [T], layout: &Layout) -> Result<Cow<'a, [T]>> {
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
