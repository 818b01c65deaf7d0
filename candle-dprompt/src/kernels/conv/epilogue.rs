//! The conv epilogue, `act(v + bias[c] + residual)` applied as each output row is written
//! (a multiply and an add, each rounded; the sigmoid through libm's `exp`), and the in-place
//! `relu(d + s)` of a ResNet block's end.

use std::mem::MaybeUninit;

use super::{out_slice, OutPtr};
use crate::kernels::simd::multiversion;
use crate::nn::activation::Activation;

/// What is applied to each output value: `act(v + bias[c] + residual)`.
#[derive(Clone, Copy)]
pub(crate) struct Epilogue<'a> {
    pub bias: Option<&'a [f32]>,
    pub act: Option<Activation>,
    /// A map of the output's shape (this sample's) added before the activation: the
    /// residual of a ResNet block, fused into the conv's output pass.
    pub residual: Option<&'a [f32]>,
}

impl Epilogue<'_> {
    /// The epilogue of output elements `offset..offset + src.len()` (in the sample's output,
    /// row-major) from their values `src` before bias, written to `out` at `offset`.
    ///
    /// # Safety
    /// As [`out_slice`]`(out, offset, src.len())`.
    #[inline]
    pub(crate) unsafe fn write(&self, c: usize, src: &[f32], out: OutPtr, offset: usize) {
        // SAFETY: the caller's contract.
        let dst = unsafe { out_slice(out, offset, src.len()) };
        let res = self.residual.map(|r| &r[offset..offset + src.len()]);
        epilogue_row(self.bias.map_or(0.0, |b| b[c]), self.act, src, res, dst)
    }

    /// The epilogue of channel `c` into an initialised buffer, with `res` (aligned with
    /// `src`) as the residual where [`Self::residual`] is set.
    #[inline]
    pub(crate) fn row_init(&self, c: usize, src: &[f32], res: Option<&[f32]>, dst: &mut [f32]) {
        // SAFETY: same layout; `epilogue_row` only writes initialised values, so `dst` stays
        // initialised.
        let dst = unsafe { &mut *(dst as *mut [f32] as *mut [MaybeUninit<f32>]) };
        epilogue_row(self.bias.map_or(0.0, |b| b[c]), self.act, src, res, dst)
    }
}

#[inline(always)]
fn activation(act: Option<Activation>, v: f32) -> f32 {
    match act {
        None => v,
        Some(Activation::Relu) => v.max(0.0),
        Some(Activation::LeakyRelu(slope)) => {
            if v > 0.0 {
                v
            } else {
                v * slope as f32
            }
        }
        Some(Activation::Sigmoid) => 1.0 / (1.0 + (-v).exp()),
    }
}

/// `dst = act(src + b)`, or `act((src + b) + res)`, for one activation (a constant, so that
/// each instance is a plain vectorisable loop).
#[inline(always)]
fn epilogue_with(
    act: Option<Activation>,
    b: f32,
    src: &[f32],
    res: Option<&[f32]>,
    dst: &mut [MaybeUninit<f32>],
) {
    match res {
        None => dst.iter_mut().zip(src).for_each(|(d, &s)| {
            d.write(activation(act, s + b));
        }),
        Some(r) => dst.iter_mut().zip(src).zip(r).for_each(|((d, &s), &r)| {
            d.write(activation(act, (s + b) + r));
        }),
    }
}

multiversion! {
    #[simd(avx512, avx2)]
    /// `dst = act(src + b [+ res])`, every element of `dst` written.
    fn epilogue_row(
        b: f32,
        act: Option<Activation>,
        src: &[f32],
        res: Option<&[f32]>,
        dst: &mut [MaybeUninit<f32>],
    ) {
        assert!(
            src.len() == dst.len() && res.is_none_or(|r| r.len() == dst.len()),
            "epilogue: row lengths"
        );
        match act {
            None => epilogue_with(None, b, src, res, dst),
            Some(Activation::Relu) => epilogue_with(Some(Activation::Relu), b, src, res, dst),
            Some(Activation::LeakyRelu(s)) => {
                epilogue_with(Some(Activation::LeakyRelu(s)), b, src, res, dst)
            }
            Some(Activation::Sigmoid) => {
                epilogue_with(Some(Activation::Sigmoid), b, src, res, dst)
            }
        }
    }
}

multiversion! {
    #[simd(avx512, avx2)]
    /// `d = max(d + s, 0)`.
    pub(crate) fn add_relu_slices(d: &mut [f32], s: &[f32]) {
        for (d, &s) in d.iter_mut().zip(s) {
            *d = (*d + s).max(0.0);
        }
    }
}
