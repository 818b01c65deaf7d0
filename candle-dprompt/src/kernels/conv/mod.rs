//! The f32 CPU convolution kernels behind `nn::fast_conv` (whose module doc has the overview
//! and the accuracy of each path). Each kernel works on one sample: `x` is a (C, H, W)
//! [`planes::Planes`] view, the output (Cout, Ho, Wo), written once, element by element,
//! through an [`Epilogue`] (bias, activation, residual).
//!
//! - `direct`: "shift-gemm" convs of any stride, the narrow direct 3x3, and the stride-2
//!   transposed conv by output phases;
//! - `winograd`: F(2x2, 3x3) and F(4x4, 3x3) for 3x3 / stride 1 / padding 1; `strided`: F(2, 2)
//!   on the input phases of the 3x3 / stride 2 convs; `transposed`: F(2, 2) on the output
//!   phases of the stride-2 transposed convs; `tile_gemms`: the tiled transform-gemm-transform
//!   skeleton the three share;
//! - `weight_grad`: the weight gradient (im2col blocks times the output gradient);
//!   `winograd_weight_grad`: the 3x3 / stride 1 one by F(2x2, 3x3);
//! - `layout`: the weight relayout to (Cout, k, k, Cin);
//! - `epilogue`, `planes` (a cropped channel concatenation read in place), `scratch`
//!   (per-thread buffers).
//!
//! The gemms are the `gemm` crate's (candle's, with its AVX-512 kernels); the loops around
//! them are built per SIMD level (`kernels::simd::multiversion!`) with plain multiplies and
//! adds only, so every level gives bit-identical results.

mod direct;
mod epilogue;
pub(crate) mod layout;
pub(crate) mod planes;
mod scratch;
pub(crate) mod strided;
mod tile_gemms;
pub(crate) mod transposed;
mod weight_grad;
pub(crate) mod weight_transform;
pub(crate) mod winograd;
mod winograd_weight_grad;

pub(crate) use direct::{conv, conv_transpose_s2k3};
pub(crate) use epilogue::{add_relu_slices, Epilogue};
pub(crate) use weight_grad::weight_grad;
pub(crate) use winograd_weight_grad::weight_grad_f2;

use std::mem::MaybeUninit;

use gemm::Parallelism;

/// `dst (m x n) [+]= lhs (m x k) . rhs (k x n)`, strides in elements (row stride, column
/// stride).
///
/// # Safety
/// Every pointer must be valid for the elements its strides and sizes reach; `dst` must not
/// alias `lhs` or `rhs` and must not be written concurrently elsewhere.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn sgemm(
    m: usize,
    n: usize,
    k: usize,
    dst: *mut f32,
    dst_rs: isize,
    dst_cs: isize,
    accumulate: bool,
    lhs: *const f32,
    lhs_rs: isize,
    lhs_cs: isize,
    rhs: *const f32,
    rhs_rs: isize,
    rhs_cs: isize,
    par: Parallelism,
) {
    gemm::gemm(
        m, n, k, dst, dst_cs, dst_rs, accumulate, lhs, lhs_cs, lhs_rs, rhs, rhs_cs, rhs_rs, 1.0,
        1.0, false, false, false, par,
    )
}

/// A raw output pointer shared by blocks that write disjoint elements.
#[derive(Clone, Copy)]
pub(crate) struct OutPtr(pub(crate) *mut f32);

impl OutPtr {
    /// The pointer. (Closures call this rather than reading `.0`, so that they capture the
    /// whole `Send + Sync` wrapper and not the bare pointer field.)
    #[inline(always)]
    pub(crate) fn get(self) -> *mut f32 {
        self.0
    }
}
// SAFETY: every user writes a disjoint set of elements of one live allocation.
unsafe impl Send for OutPtr {}
unsafe impl Sync for OutPtr {}

/// `len` output floats from `out + offset` as a slice to write.
///
/// # Safety
/// The range must lie in the output allocation `out` points into, and no other thread may
/// access it while the slice lives.
#[inline(always)]
pub(crate) unsafe fn out_slice<'a>(
    out: OutPtr,
    offset: usize,
    len: usize,
) -> &'a mut [MaybeUninit<f32>] {
    // SAFETY: see the function's contract; MaybeUninit<f32> has f32's layout.
    unsafe { std::slice::from_raw_parts_mut(out.get().add(offset).cast(), len) }
}

/// Output size of a conv along one axis.
pub(crate) fn conv_out(n: usize, k: usize, s: usize, p: usize) -> usize {
    (n + 2 * p - k) / s + 1
}

/// A conv output of `n` floats, written by `fill` without zeroing it first: for the large
/// maps of the prompt branch the zeroing is a serial pass over the whole output.
///
/// # Safety
/// `fill` must write every element of the slice it is given.
pub(crate) unsafe fn new_output(n: usize, fill: impl FnOnce(&mut [MaybeUninit<f32>])) -> Vec<f32> {
    let mut out = Box::<[f32]>::new_uninit_slice(n);
    // Tests poison the output, so that an element a kernel does not write shows up.
    #[cfg(test)]
    out.fill(MaybeUninit::new(f32::from_bits(UNWRITTEN)));
    fill(&mut out);
    // SAFETY: `fill` wrote every element (the caller's contract).
    let out = unsafe { out.assume_init() }.into_vec();
    #[cfg(test)]
    assert!(
        out.iter().all(|v| v.to_bits() != UNWRITTEN),
        "fast conv: an output element was not written"
    );
    out
}

/// The NaN that poisons outputs in tests (a payload no arithmetic produces from finite data).
#[cfg(test)]
const UNWRITTEN: u32 = 0x7fc0_dead;
