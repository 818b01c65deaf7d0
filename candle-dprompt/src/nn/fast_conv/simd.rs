//! Compiling a hot loop once per x86 SIMD level and choosing at run time: the crate is built
//! for baseline x86-64 (SSE2), where LLVM vectorises 4 floats at a time; with AVX2 (8) or
//! AVX-512 (16) enabled on the function, the same plain Rust loops vectorise wider. No
//! floating-point contraction is enabled, so every level gives bit-identical results.

/// `multiversion! { /// doc
///     pub(super) fn name(a: A, b: B) -> R { body } }` defines `name`, which runs `body`
/// compiled for AVX-512, AVX2 or the baseline, whichever this CPU has.
macro_rules! multiversion {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)? $body:block) => {
        $(#[$meta])*
        #[allow(clippy::too_many_arguments)]
        $vis fn $name($($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            #[allow(clippy::too_many_arguments)]
            fn imp($($arg: $ty),*) $(-> $ret)? $body
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
            #[allow(clippy::too_many_arguments)]
            unsafe fn v4($($arg: $ty),*) $(-> $ret)? { imp($($arg),*) }
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2,fma")]
            #[allow(clippy::too_many_arguments)]
            unsafe fn v3($($arg: $ty),*) $(-> $ret)? { imp($($arg),*) }
            #[cfg(target_arch = "x86_64")]
            {
                match $crate::simd::detected() {
                    // SAFETY: the CPU has the features the function was compiled for.
                    $crate::simd::SimdLevel::Avx512 => return unsafe { v4($($arg),*) },
                    $crate::simd::SimdLevel::Avx2 => return unsafe { v3($($arg),*) },
                    $crate::simd::SimdLevel::Baseline => {}
                }
            }
            imp($($arg),*)
        }
    };
}
pub(super) use multiversion;

/// [`multiversion!`] for an `unsafe fn` (same safety contract at every level).
macro_rules! multiversion_unsafe {
    ($(#[$meta:meta])* $vis:vis unsafe fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)? $body:block) => {
        $(#[$meta])*
        #[allow(clippy::too_many_arguments)]
        $vis unsafe fn $name($($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            #[allow(clippy::too_many_arguments)]
            unsafe fn imp($($arg: $ty),*) $(-> $ret)? $body
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
            #[allow(clippy::too_many_arguments)]
            unsafe fn v4($($arg: $ty),*) $(-> $ret)? { unsafe { imp($($arg),*) } }
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2,fma")]
            #[allow(clippy::too_many_arguments)]
            unsafe fn v3($($arg: $ty),*) $(-> $ret)? { unsafe { imp($($arg),*) } }
            #[cfg(target_arch = "x86_64")]
            {
                match $crate::simd::detected() {
                    // SAFETY: the CPU has the features; the caller upholds the contract.
                    $crate::simd::SimdLevel::Avx512 => return unsafe { v4($($arg),*) },
                    $crate::simd::SimdLevel::Avx2 => return unsafe { v3($($arg),*) },
                    $crate::simd::SimdLevel::Baseline => {}
                }
            }
            // SAFETY: the caller upholds the contract.
            unsafe { imp($($arg),*) }
        }
    };
}
pub(super) use multiversion_unsafe;
