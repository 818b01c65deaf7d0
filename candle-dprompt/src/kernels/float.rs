//! [`Float`], the element types of the kernels (f32 and f64), with the scalar math they
//! share: the fused multiply-add, [`madd`] (fused only in the SIMD builds), and the f32
//! `exp` / `erf` approximations that inline and vectorise where libm's are a call per value.
//! Which kernel uses which multiply-add is the rounding policy in [`crate::kernels`].
//!
//! - [`Float::exp`], f32: Cephes' `expf` with fused multiply-adds (range reduction by `ln 2`,
//!   degree-6 polynomial; about 1 ulp on the arguments a softmax sees), flushed to 0 below
//!   -87.3. The Swin softmax and GELU use it.
//! - [`Float::exp_nonpositive`], f32: the same Cephes polynomial evaluated with separate
//!   multiplies and adds, for `x <= 0` (the deformable sampling's softmax). The two are kept
//!   apart because their results differ in the last bits.
//! - [`Float::erf`], f32: Abramowitz & Stegun 7.1.26 (absolute error below 1.5e-7 in exact
//!   arithmetic, about 4e-7 evaluated in f32), the formula of PyTorch's vectorised CPU `erf`
//!   that `nn.GELU()` uses.
//!
//! f64 uses the standard library's `exp` and candle's `erf_f64` (the finite-difference tests
//! run in f64).

/// The element types the kernels run on.
pub(crate) trait Float: candle_core::WithDType {
    /// `self * a + b`, rounded once at every SIMD level (one instruction in the AVX2 and
    /// AVX-512 builds, libm's `fma` in the baseline build).
    fn fma(self, a: Self, b: Self) -> Self;
    /// `e^self` (f32: [`exp_f32`]).
    fn exp(self) -> Self;
    /// `e^self` for `self <= 0` (f32: [`exp_nonpositive_f32`]).
    fn exp_nonpositive(self) -> Self;
    /// The error function (f32: [`erf_f32`]).
    fn erf(self) -> Self;
    /// `max(self, other)` (either when one is NaN).
    fn maximum(self, other: Self) -> Self;
    fn floor(self) -> Self;
    fn abs_val(self) -> Self;
    /// 1 or -1 by the sign, 0 for 0 (the derivative of `abs` PyTorch takes) and for NaN.
    fn sign(self) -> Self;
}

/// candle's CPU arithmetic, for the fused backward passes that must give the values of the
/// candle-op formulas they replace bit for bit: std's `sqrt` and `1 / x`, and candle's row sum
/// (`sum_keepdim` over the last dim), whose order (AVX lanes where the CPU has them) is
/// candle's own.
pub(crate) trait CandleScalar: Float + candle_core::cpu::kernels::VecOps {
    fn candle_sqrt(self) -> Self;
    fn candle_recip(self) -> Self;
    /// std's `max` (candle's `relu` is `v.max(0)`).
    fn candle_max(self, other: Self) -> Self;
    /// `xs.sum()` in candle's order.
    fn candle_sum(xs: &[Self]) -> Self {
        let mut out = Self::zero();
        // SAFETY: `xs` holds `xs.len()` elements and `out` is one element.
        unsafe {
            <Self as candle_core::cpu::kernels::VecOps>::vec_reduce_sum(
                xs.as_ptr(),
                &mut out,
                xs.len(),
            )
        };
        out
    }
}

impl CandleScalar for f32 {
    fn candle_sqrt(self) -> Self {
        f32::sqrt(self)
    }
    fn candle_recip(self) -> Self {
        f32::recip(self)
    }
    fn candle_max(self, other: Self) -> Self {
        f32::max(self, other)
    }
}

impl CandleScalar for f64 {
    fn candle_sqrt(self) -> Self {
        f64::sqrt(self)
    }
    fn candle_recip(self) -> Self {
        f64::recip(self)
    }
    fn candle_max(self, other: Self) -> Self {
        f64::max(self, other)
    }
}

/// `acc + a * b`: with `FUSED` rounded once ([`Float::fma`]), else a multiply and an add, each
/// rounded. Kernels pass `FUSED = LEVEL.has_fma()` (see `kernels::simd::multiversion!`): fused
/// where it is one instruction, not a libm call per element.
#[inline(always)]
pub(crate) fn madd<T: Float, const FUSED: bool>(a: T, b: T, acc: T) -> T {
    if FUSED {
        a.fma(b, acc)
    } else {
        acc + a * b
    }
}

const LOG2E: f32 = std::f32::consts::LOG2_E;
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;

/// Cephes `expf`, branch-free: clamp to the normal range, `x = n ln2 + r`, polynomial in `r`,
/// times `2^n` built from the exponent bits. Below -87.3 (results under the smallest normal
/// float) it returns 0; NaN stays NaN.
#[inline(always)]
pub(crate) fn exp_f32(x: f32) -> f32 {
    let xc = x.clamp(-87.3, 88.3);
    let n = (xc * LOG2E).round_ties_even();
    let r = n.mul_add(-LN2_HI, xc);
    let r = n.mul_add(-LN2_LO, r);
    let mut p = 1.987_569_1e-4_f32;
    p = p.mul_add(r, 1.398_199_9e-3);
    p = p.mul_add(r, 8.333_452e-3);
    p = p.mul_add(r, 4.166_579_6e-2);
    p = p.mul_add(r, 1.666_666_5e-1);
    p = p.mul_add(r, 0.5); // Cephes' 5.0000001201e-1 rounds to 0.5 in f32
    let y = p.mul_add(r * r, r) + 1.0;
    // 2^n from the exponent bits: n + 127 + 2^23 holds the integer n + 127 (in 1..=254) in its
    // low mantissa bits (an `as i32` conversion would not vectorise: it saturates).
    let biased = (n + (127.0 + 8_388_608.0))
        .to_bits()
        .wrapping_sub(0x4B00_0000);
    let scale = f32::from_bits(biased << 23);
    if x.is_nan() {
        x
    } else if x < -87.3 {
        0.0
    } else {
        y * scale
    }
}

/// `e^x` in f32 for `x <= 0` within about 2 ulp (Cephes `expf`: `x = n ln 2 + r` with
/// `|r| <= ln 2 / 2`, a degree-5 polynomial for `e^r`, `2^n` built in the exponent bits);
/// inputs below -87 give `e^-87` (about 1.6e-38, nothing next to the softmax maximum's 1).
#[inline(always)]
pub(crate) fn exp_nonpositive_f32(x: f32) -> f32 {
    let x = x.clamp(-87.0, 0.0);
    let n = (x * std::f32::consts::LOG2_E + 0.5).floor();
    // ln 2 split in two (0.693_359_4 is 355/512 exactly) so that n * C1 is exact.
    let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let p = 1.987_569_1e-4_f32;
    let p = p * r + 1.398_199_9e-3;
    let p = p * r + 8.333_452e-3;
    let p = p * r + 4.166_579_6e-2;
    let p = p * r + 1.666_666_5e-1;
    let p = p * r + 0.5;
    let e = p * (r * r) + r + 1.0;
    e * f32::from_bits((((n as i32) + 127) as u32) << 23)
}

/// Abramowitz & Stegun 7.1.26: `erf(x) = sign(x) (1 - t P(t) e^{-x^2})`, `t = 1 / (1 + p|x|)`.
#[inline(always)]
pub(crate) fn erf_f32(x: f32) -> f32 {
    let a = x.abs();
    let t = 1.0 / 0.327_591_1_f32.mul_add(a, 1.0);
    let r = 1.061_405_4_f32
        .mul_add(t, -1.453_152)
        .mul_add(t, 1.421_413_7)
        .mul_add(t, -0.284_496_72)
        .mul_add(t, 0.254_829_6);
    let e = exp_f32(-a * a);
    (-(r * t) * e + 1.0).copysign(x)
}

impl Float for f32 {
    #[inline(always)]
    fn fma(self, a: Self, b: Self) -> Self {
        self.mul_add(a, b)
    }
    #[inline(always)]
    fn exp(self) -> Self {
        exp_f32(self)
    }
    #[inline(always)]
    fn exp_nonpositive(self) -> Self {
        exp_nonpositive_f32(self)
    }
    #[inline(always)]
    fn erf(self) -> Self {
        erf_f32(self)
    }
    #[inline(always)]
    fn maximum(self, other: Self) -> Self {
        f32::max(self, other)
    }
    #[inline(always)]
    fn floor(self) -> Self {
        f32::floor(self)
    }
    #[inline(always)]
    fn abs_val(self) -> Self {
        self.abs()
    }
    #[inline(always)]
    fn sign(self) -> Self {
        if self > 0.0 {
            1.0
        } else if self < 0.0 {
            -1.0
        } else {
            0.0
        }
    }
}

impl Float for f64 {
    #[inline(always)]
    fn fma(self, a: Self, b: Self) -> Self {
        self.mul_add(a, b)
    }
    #[inline(always)]
    fn exp(self) -> Self {
        f64::exp(self)
    }
    #[inline(always)]
    fn exp_nonpositive(self) -> Self {
        f64::exp(self)
    }
    #[inline(always)]
    fn erf(self) -> Self {
        candle_core::cpu::erf::erf_f64(self)
    }
    #[inline(always)]
    fn maximum(self, other: Self) -> Self {
        f64::max(self, other)
    }
    #[inline(always)]
    fn floor(self) -> Self {
        f64::floor(self)
    }
    #[inline(always)]
    fn abs_val(self) -> Self {
        self.abs()
    }
    #[inline(always)]
    fn sign(self) -> Self {
        if self > 0.0 {
            1.0
        } else if self < 0.0 {
            -1.0
        } else {
            0.0
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_f32_is_accurate_on_the_softmax_range() {
        let mut worst = 0f64;
        let mut x = -104.0f32;
        while x < 88.0 {
            let want = (x as f64).exp();
            let got = exp_f32(x) as f64;
            if x > -87.3 {
                worst = worst.max((got - want).abs() / want);
            } else {
                // Flushed: no subnormal results.
                assert_eq!(got, 0.0, "exp({x})");
            }
            x += 0.0137;
        }
        assert!(worst < 3e-7, "max rel err {worst:e}");
        assert!(exp_f32(f32::NAN).is_nan());
        assert_eq!(exp_f32(0.0), 1.0);
    }

    #[test]
    fn exp_f32_is_within_a_few_ulp() {
        let mut worst = 0f64;
        for i in 0..=200_000 {
            let x = -87.0 * i as f64 / 200_000.0;
            let (got, want) = (
                exp_nonpositive_f32(x as f32) as f64,
                (x as f32 as f64).exp(),
            );
            worst = worst.max((got - want).abs() / want);
        }
        assert!(worst < 3e-7, "max relative error {worst:e}");
        assert_eq!(exp_nonpositive_f32(0.0), 1.0);
        assert!(
            exp_nonpositive_f32(-1000.0) < 1e-37 && exp_nonpositive_f32(f32::NEG_INFINITY) >= 0.0
        );
    }

    #[test]
    fn erf_f32_is_within_abramowitz_stegun_bound() {
        let mut worst = 0f64;
        let mut x = -6.0f32;
        while x < 6.0 {
            let want = candle_core::cpu::erf::erf_f64(x as f64);
            worst = worst.max((erf_f32(x) as f64 - want).abs());
            x += 0.001;
        }
        // 1.5e-7 for the formula in exact arithmetic, plus f32 rounding near |erf| = 1.
        assert!(worst < 5e-7, "max abs err {worst:e}");
        assert_eq!(erf_f32(0.0), 0.0);
    }
}
