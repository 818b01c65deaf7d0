//! Every hand-written CPU kernel of the crate: the loops over slices, their SIMD builds and
//! their tiling. The Candle ops that run them (shape checks, `cpu_fwd` / `bwd`, the
//! tensor-op references) are in [`crate::ops`]; the layers in [`crate::nn`].
//!
//! # Rounding policy
//!
//! Every multiply-add in a kernel is written as one of three forms, and the form fixes its
//! rounding at every SIMD level:
//!
//! 1. `a * b + c` written out: a multiply and an add, each rounded, in every build (Rust
//!    never contracts them into a fused multiply-add).
//! 2. [`float::Float::fma`] (`mul_add`): rounded once in every build (one instruction in the
//!    AVX2 and AVX-512 builds, libm's correctly rounded `fma` in the baseline build).
//! 3. [`float::madd`]`::<FUSED>` with `FUSED = LEVEL.has_fma()`: rounded once in the AVX2 and
//!    AVX-512 builds, a multiply and an add in the baseline build (where libm's `fma` would
//!    be a call per element).
//!
//! Sums run in the order the code writes them: where a loop keeps several partial sums
//! (lane-split accumulators, register tiles) their number and order are fixed in the code,
//! never by the vector width of the build. Hence, per family:
//!
//! - `conv` (form 1 only): bit-identical results at every level. The gemm crate, which does
//!   the convs' products (and the Swin `linear`'s, and candle's matmuls), picks its own
//!   kernels at run time; its rounding is its own.
//! - `attention`, `norms::layer_norm`, `elementwise` and the f32 `exp` / `erf` of `float`
//!   (form 2, LayerNorm statistics accumulated in f64): bit-identical at every level.
//! - `propagation::stencil` and `deform_sampling` (form 3; `deform_sampling`'s backward also
//!   sums its dot products in 8- or 4-lane AVX2 accumulators, [`deform_sampling`]'s `dot4`,
//!   against one serial sum in the baseline build): the AVX2 and AVX-512 builds agree bit for
//!   bit, the baseline build differs from them by rounding. The rest of `propagation`
//!   (`rows`, and the loops of `step`, `forward` and `backward` around the stencils) is
//!   form 1.
//! - `bilinear`, `norms::l1`, `linear`'s transpose: form 1, and no SIMD builds.
//! - `norms::batch_norm` and `adam` (form 1; sums in f64, each one chain in element order):
//!   bit-identical at every level.
//!
//! # Layout
//!
//! - [`simd`]: the one CPU detection ([`simd::detected`], cached) and `DPROMPT_SIMD` read, the
//!   level the kernels run at ([`simd::level`], cappable per thread in tests) and [`simd::multiversion!`], which
//!   every SIMD kernel is built with.
//! - [`float`]: [`float::Float`], the element types (f32, f64) and their scalar math.
//! - One folder or file per family: [`conv`], [`propagation`], [`deform_sampling`],
//!   [`attention`], [`norms`], [`elementwise`], [`linear`], [`bilinear`].
//! - [`widen`]: half-precision resident weights to f32, per call.
//! - [`strided_copy`]: a strided (permuted, flipped) view of up to four axes into C order,
//!   reading whole cache lines (weight relayouts, `ops::c_order`).
//! - [`sums`]: the backward passes' bias-gradient sums, in candle's order.
//! - [`adam`]: the optimizer's update of one parameter in one pass (`tuning::adam`).

pub(crate) mod adam;
pub(crate) mod attention;
pub(crate) mod bilinear;
pub(crate) mod conv;
pub(crate) mod deform_sampling;
pub(crate) mod elementwise;
pub(crate) mod float;
pub(crate) mod linear;
pub(crate) mod norms;
pub(crate) mod propagation;
pub mod simd;
pub(crate) mod strided_copy;
pub(crate) mod sums;
pub(crate) mod widen;
