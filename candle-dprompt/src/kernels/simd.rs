//! The x86 vector level of this CPU, detected once, and [`multiversion!`], which compiles a
//! kernel once per level and picks the build at run time. The crate is built for baseline
//! x86-64 (SSE2), so that the binary runs on any x86-64 CPU; a kernel under `multiversion!`
//! also gets AVX2+FMA (and, where it asks for one, AVX-512) builds of the same Rust.
//!
//! This is the only place that asks the CPU what it has (`is_x86_feature_detected!`): every
//! kernel dispatches on [`level`], so that a test can cap the level on one thread
//! ([`forced_level`]) and check every build on one machine.

/// The widest x86 vector extension the kernels may use (ordered: a level may run wherever
/// a higher one was detected).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub(crate) enum SimdLevel {
    /// Neither of the below: the portable builds.
    Baseline,
    /// AVX2 with FMA.
    Avx2,
    /// AVX-512F and VL, with AVX2 and FMA.
    Avx512,
}

impl SimdLevel {
    /// Whether the builds of this level have a fused multiply-add instruction (what
    /// [`crate::kernels::float::madd`] uses, see the rounding policy in [`crate::kernels`]).
    pub(crate) const fn has_fma(self) -> bool {
        !matches!(self, SimdLevel::Baseline)
    }
}

/// The name of this CPU's level as the kernels see it ([`detected`]): `"avx512"` (AVX-512F
/// and VL with AVX2 and FMA), `"avx2"` (AVX2 with FMA) or `"baseline"` (the portable builds;
/// every non-x86-64 target). `dprompt bench` records it with its figures.
pub fn detected_name() -> &'static str {
    match detected() {
        SimdLevel::Avx512 => "avx512",
        SimdLevel::Avx2 => "avx2",
        SimdLevel::Baseline => "baseline",
    }
}

/// This CPU's [`SimdLevel`], detected once.
pub(crate) fn detected() -> SimdLevel {
    #[cfg(target_arch = "x86_64")]
    {
        use std::sync::OnceLock;
        static LEVEL: OnceLock<SimdLevel> = OnceLock::new();
        *LEVEL.get_or_init(|| {
            let fma = std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma");
            if fma
                && std::is_x86_feature_detected!("avx512f")
                && std::is_x86_feature_detected!("avx512vl")
            {
                SimdLevel::Avx512
            } else if fma {
                SimdLevel::Avx2
            } else {
                SimdLevel::Baseline
            }
        })
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        SimdLevel::Baseline
    }
}

/// The [`SimdLevel`] the kernels run at: this CPU's (in tests: at most the level a test
/// forced on the calling thread).
#[inline]
pub(crate) fn level() -> SimdLevel {
    let detected = detected();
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
pub(crate) mod forced_level {
    use super::SimdLevel;
    use std::cell::Cell;

    thread_local! {
        static CAP: Cell<SimdLevel> = const { Cell::new(SimdLevel::Avx512) };
    }

    pub(crate) fn get() -> SimdLevel {
        CAP.with(Cell::get)
    }

    /// `f()` with this thread's level capped at `level`; lifted afterwards, even on a panic.
    pub(crate) fn with<R>(level: SimdLevel, f: impl FnOnce() -> R) -> R {
        struct Lift(SimdLevel);
        impl Drop for Lift {
            fn drop(&mut self) {
                CAP.with(|c| c.set(self.0));
            }
        }
        let _lift = Lift(CAP.with(|c| c.replace(level)));
        f()
    }

    /// The levels this machine can run, lowest first (for tests that compare the builds).
    pub(crate) fn available() -> Vec<SimdLevel> {
        let detected = super::detected();
        [SimdLevel::Baseline, SimdLevel::Avx2, SimdLevel::Avx512]
            .into_iter()
            .filter(|&l| l <= detected)
            .collect()
    }
}

/// Compiles a function once per SIMD level and runs the build for [`level`]:
///
/// ```ignore
/// multiversion! {
///     #[simd(avx512, avx2)] // or #[simd(avx2)]: which builds besides the baseline one
///     /// doc
///     pub(super) fn name<T: Float>(a: A, b: B) -> R { body }
/// }
/// ```
///
/// Each build (`#[target_feature]` AVX-512F+VL+AVX2+FMA, AVX2+FMA, none) calls `body` as one
/// `#[inline(always)]` function without target features, so that `body` and the closures in
/// it inline into each build as into a plain function (a closure written directly in a
/// `#[target_feature]` function takes its features, and then no longer inlines into the
/// standard library's generic helpers that call it, such as `array::from_fn`). With
/// `#[simd(avx2)]` the AVX2 build also runs on AVX-512 CPUs. An `unsafe fn` keeps its safety
/// contract at every level. Generic parameters take one bound each (`<T: Float>`).
///
/// `#[simd(avx512, avx2; per_level)]` (or `#[simd(avx2; per_level)]`) instead compiles `body`
/// into each build, where it sees the build's level as the constant `LEVEL: SimdLevel`: for a
/// body that only picks per-level constants (register tile widths,
/// [`crate::kernels::float::madd`]'s `FUSED`) and calls `#[inline(always)]` functions with
/// them, e.g. `kernel_impl::<T, { LEVEL.has_fma() }>(a, b)`.
macro_rules! multiversion {
    (
        #[simd($($levels:ident),+ $(; $mode:ident)?)]
        $(#[$meta:meta])*
        $vis:vis unsafe fn $name:ident $(<$($g:ident: $b:path),+>)?
        ($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)? $body:block
    ) => {
        $crate::kernels::simd::multiversion! {
            @emit [$($levels),+] [$($mode)?] [unsafe] $(#[$meta])* $vis fn $name
            $(<$($g: $b),+>)? ($($arg: $ty),*) $(-> $ret)? $body
        }
    };
    (
        #[simd($($levels:ident),+ $(; $mode:ident)?)]
        $(#[$meta:meta])*
        $vis:vis fn $name:ident $(<$($g:ident: $b:path),+>)?
        ($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)? $body:block
    ) => {
        $crate::kernels::simd::multiversion! {
            @emit [$($levels),+] [$($mode)?] [] $(#[$meta])* $vis fn $name
            $(<$($g: $b),+>)? ($($arg: $ty),*) $(-> $ret)? $body
        }
    };
    // The body of one build: a call of the shared `imp`, or `body` itself under `LEVEL`.
    (@body [] $level:ident [$($unsafe:tt)?] $call:expr; $body:block) => {
        $($unsafe)? { $call }
    };
    (@body [per_level] $level:ident [$($unsafe:tt)?] $call:expr; $body:block) => {{
        #[allow(dead_code)]
        const LEVEL: $crate::kernels::simd::SimdLevel = $crate::kernels::simd::SimdLevel::$level;
        $body
    }};
    // The shared body (none per level).
    (@imp [] [$($unsafe:tt)?] $name:ident $(<$($g:ident: $b:path),+>)? ($($arg:ident: $ty:ty),*)
        $(-> $ret:ty)? $body:block) => {
        #[inline(always)]
        #[allow(clippy::too_many_arguments)]
        $($unsafe)? fn $name $(<$($g: $b),+>)? ($($arg: $ty),*) $(-> $ret)? $body
    };
    (@imp [per_level] [$($unsafe:tt)?] $name:ident $(<$($g:ident: $b:path),+>)?
        ($($arg:ident: $ty:ty),*) $(-> $ret:ty)? $body:block) => {};
    (
        @emit [avx512, avx2] [$($mode:ident)?] [$($unsafe:tt)?]
        $(#[$meta:meta])*
        $vis:vis fn $name:ident $(<$($g:ident: $b:path),+>)?
        ($($arg:ident: $ty:ty),*) $(-> $ret:ty)? $body:block
    ) => {
        $(#[$meta])*
        #[allow(clippy::too_many_arguments)]
        $vis $($unsafe)? fn $name $(<$($g: $b),+>)? ($($arg: $ty),*) $(-> $ret)? {
            $crate::kernels::simd::multiversion! {
                @imp [$($mode)?] [$($unsafe)?] imp $(<$($g: $b),+>)? ($($arg: $ty),*)
                $(-> $ret)? $body
            }
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn avx512 $(<$($g: $b),+>)? ($($arg: $ty),*) $(-> $ret)? {
                    $crate::kernels::simd::multiversion! {
                        @body [$($mode)?] Avx512 [$($unsafe)?] imp $(::<$($g),+>)? ($($arg),*); $body
                    }
                }
                #[target_feature(enable = "avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn avx2 $(<$($g: $b),+>)? ($($arg: $ty),*) $(-> $ret)? {
                    $crate::kernels::simd::multiversion! {
                        @body [$($mode)?] Avx2 [$($unsafe)?] imp $(::<$($g),+>)? ($($arg),*); $body
                    }
                }
                match $crate::kernels::simd::level() {
                    // SAFETY: the CPU has the features the build was compiled for; an unsafe
                    // fn's contract is its caller's, the same at every level.
                    $crate::kernels::simd::SimdLevel::Avx512 => {
                        return unsafe { avx512 $(::<$($g),+>)? ($($arg),*) };
                    }
                    // SAFETY: as above.
                    $crate::kernels::simd::SimdLevel::Avx2 => {
                        return unsafe { avx2 $(::<$($g),+>)? ($($arg),*) };
                    }
                    $crate::kernels::simd::SimdLevel::Baseline => {}
                }
            }
            $crate::kernels::simd::multiversion! {
                @body [$($mode)?] Baseline [$($unsafe)?] imp $(::<$($g),+>)? ($($arg),*); $body
            }
        }
    };
    (
        @emit [avx2] [$($mode:ident)?] [$($unsafe:tt)?]
        $(#[$meta:meta])*
        $vis:vis fn $name:ident $(<$($g:ident: $b:path),+>)?
        ($($arg:ident: $ty:ty),*) $(-> $ret:ty)? $body:block
    ) => {
        $(#[$meta])*
        #[allow(clippy::too_many_arguments)]
        $vis $($unsafe)? fn $name $(<$($g: $b),+>)? ($($arg: $ty),*) $(-> $ret)? {
            $crate::kernels::simd::multiversion! {
                @imp [$($mode)?] [$($unsafe)?] imp $(<$($g: $b),+>)? ($($arg: $ty),*)
                $(-> $ret)? $body
            }
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn avx2 $(<$($g: $b),+>)? ($($arg: $ty),*) $(-> $ret)? {
                    $crate::kernels::simd::multiversion! {
                        @body [$($mode)?] Avx2 [$($unsafe)?] imp $(::<$($g),+>)? ($($arg),*); $body
                    }
                }
                if $crate::kernels::simd::level() >= $crate::kernels::simd::SimdLevel::Avx2 {
                    // SAFETY: the CPU has AVX2 and FMA; an unsafe fn's contract is its
                    // caller's, the same at every level.
                    return unsafe { avx2 $(::<$($g),+>)? ($($arg),*) };
                }
            }
            $crate::kernels::simd::multiversion! {
                @body [$($mode)?] Baseline [$($unsafe)?] imp $(::<$($g),+>)? ($($arg),*); $body
            }
        }
    };
}
pub(crate) use multiversion;
