//! The x86 vector level of this CPU, detected once, the `DPROMPT_SIMD` override that caps
//! it, and [`multiversion!`], which compiles a kernel once per level and picks the build at
//! run time. The crate is built for baseline x86-64 (SSE2), so that the binary runs on any
//! x86-64 CPU; a kernel under `multiversion!` also gets AVX2+FMA (and, where it asks for one,
//! AVX-512) builds of the same Rust.
//!
//! This is the only place that asks the CPU what it has (`is_x86_feature_detected!`) or reads
//! `DPROMPT_SIMD`: every kernel dispatches on [`level`], so that a test can cap the level on
//! one thread ([`forced_level`]) and check every build on one machine.
//!
//! # `DPROMPT_SIMD`
//!
//! `auto` (the default; also an unset or empty variable), `portable` (alias `baseline`: the
//! builds without x86 SIMD, what a non-x86 CPU such as ARM runs), `avx2` or `avx512`, in any
//! case. The level the kernels run at is the lower of the one asked for and the CPU's: `avx512`
//! on an AVX2-only CPU runs `avx2` ([`describe`] says so). Read once, with the CPU detection,
//! the first time a kernel runs (or one of the functions here is called); changing the
//! variable afterwards has no effect.
//!
//! A value that is none of these does not stop the library: the kernels run at the CPU's level,
//! as under `auto`, and [`setting`] returns [`SimdSettingError`] naming the value (the
//! `dprompt` CLI calls it at start-up and refuses to run). [`describe`] mentions it too.
//!
//! The switch covers this crate's kernels only. The `gemm` crate (the fast convs, `linear`,
//! candle's matmuls) picks its micro-kernels with its own `is_x86_feature_detected!("fma")`
//! (and `"avx512f"` with its `x86-v4` feature) and has no setting or API to force its scalar
//! path; candle's own AVX2 code (`candle_core::cpu`'s f32 dot products and sums, behind its
//! sums over a contiguous last dimension and its direct convs, and the quantized kernels)
//! detects on its own too, with no switch either. So `DPROMPT_SIMD=portable` on an x86 CPU
//! runs our portable kernels beside gemm's and candle's SIMD kernels.

use std::ffi::OsString;
use std::sync::OnceLock;

/// The environment variable read once by this module: `auto`, `portable` (or `baseline`),
/// `avx2` or `avx512`.
pub const SIMD_ENV: &str = "DPROMPT_SIMD";

/// The values [`SIMD_ENV`] accepts, as the errors list them.
pub const SIMD_SETTINGS: &str = "auto, portable (or baseline), avx2, avx512";

/// What [`SIMD_ENV`] asks for: the highest level the kernels may use.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SimdSetting {
    /// The CPU's level (the default).
    Auto,
    /// The builds without x86 SIMD (`portable` or `baseline`).
    Portable,
    /// At most AVX2 with FMA (and F16C).
    Avx2,
    /// At most AVX-512 (the CPU's level on every x86 CPU we build for).
    Avx512,
}

impl SimdSetting {
    /// Parses a value of [`SIMD_ENV`]: case and surrounding spaces ignored, empty is `auto`.
    pub fn parse(value: &str) -> Result<SimdSetting, SimdSettingError> {
        match value.trim().to_ascii_lowercase().as_str() {
            "" | "auto" => Ok(SimdSetting::Auto),
            "portable" | "baseline" => Ok(SimdSetting::Portable),
            "avx2" => Ok(SimdSetting::Avx2),
            "avx512" => Ok(SimdSetting::Avx512),
            _ => Err(SimdSettingError::Unknown {
                value: value.to_string(),
            }),
        }
    }

    /// The setting's canonical name (`auto`, `portable`, `avx2`, `avx512`).
    pub const fn name(self) -> &'static str {
        match self {
            SimdSetting::Auto => "auto",
            SimdSetting::Portable => "portable",
            SimdSetting::Avx2 => "avx2",
            SimdSetting::Avx512 => "avx512",
        }
    }

    /// The highest level the setting allows.
    const fn cap(self) -> SimdLevel {
        match self {
            SimdSetting::Auto | SimdSetting::Avx512 => SimdLevel::Avx512,
            SimdSetting::Avx2 => SimdLevel::Avx2,
            SimdSetting::Portable => SimdLevel::Baseline,
        }
    }
}

/// A [`SIMD_ENV`] value that is not a setting (the kernels then run at the CPU's level).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SimdSettingError {
    /// The value is none of [`SIMD_SETTINGS`].
    #[error("{SIMD_ENV}={value:?} is not a SIMD setting; accepted: {SIMD_SETTINGS}")]
    Unknown {
        /// The value as set.
        value: String,
    },
    /// The value is not valid Unicode.
    #[error("{SIMD_ENV}={value:?} is not valid Unicode; accepted: {SIMD_SETTINGS}")]
    NotUnicode {
        /// The value, invalid sequences replaced.
        value: String,
    },
}

/// The widest x86 vector extension the kernels may use (ordered: a level may run wherever
/// a higher one was detected).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub(crate) enum SimdLevel {
    /// Neither of the below: the portable builds.
    Baseline,
    /// AVX2 with FMA and F16C.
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

    /// `"avx512"`, `"avx2"` or `"baseline"`.
    const fn name(self) -> &'static str {
        match self {
            SimdLevel::Avx512 => "avx512",
            SimdLevel::Avx2 => "avx2",
            SimdLevel::Baseline => "baseline",
        }
    }
}

/// The level the kernels run at: `"avx512"` (AVX-512F and VL with AVX2 and FMA), `"avx2"`
/// (AVX2 with FMA) or `"baseline"` (the portable builds; every non-x86-64 target): the CPU's
/// level capped by [`SIMD_ENV`]. `dprompt bench` records it with its figures.
pub fn level_name() -> &'static str {
    dispatch().level.name()
}

/// The CPU's own level, before [`SIMD_ENV`] (names as [`level_name`]).
pub fn cpu_level_name() -> &'static str {
    dispatch().cpu.name()
}

/// The checked [`SIMD_ENV`] setting: what an application calls at start-up to refuse a value
/// the library would otherwise run past (at the CPU's level, as `auto`).
pub fn setting() -> Result<SimdSetting, SimdSettingError> {
    dispatch().setting.clone()
}

/// The level the kernels run at and why, for reports: `"avx2"` under `auto`;
/// `"baseline (DPROMPT_SIMD=portable; the CPU has avx2)"`; `"avx2 (DPROMPT_SIMD=avx512, capped
/// at the CPU's avx2)"`; for a value that is not a setting, the CPU's level and the value.
pub fn describe() -> String {
    dispatch().describe()
}

/// The CPU's level, the setting and the level the kernels run at.
#[derive(Debug, Clone, PartialEq, Eq)]
struct Dispatch {
    cpu: SimdLevel,
    setting: Result<SimdSetting, SimdSettingError>,
    level: SimdLevel,
}

impl Dispatch {
    /// From a raw [`SIMD_ENV`] value (`None`: unset) on a CPU of level `cpu`.
    fn new(raw: Option<OsString>, cpu: SimdLevel) -> Dispatch {
        let setting = match raw {
            None => Ok(SimdSetting::Auto),
            Some(v) => match v.into_string() {
                Ok(v) => SimdSetting::parse(&v),
                Err(v) => Err(SimdSettingError::NotUnicode {
                    value: v.to_string_lossy().into_owned(),
                }),
            },
        };
        let cap = setting.as_ref().map_or(SimdLevel::Avx512, |s| s.cap());
        Dispatch {
            cpu,
            setting,
            level: cpu.min(cap),
        }
    }

    fn describe(&self) -> String {
        let (level, cpu) = (self.level.name(), self.cpu.name());
        match &self.setting {
            Ok(SimdSetting::Auto) => level.to_string(),
            Ok(s) if s.cap() > self.cpu => {
                format!(
                    "{level} ({SIMD_ENV}={}, capped at the CPU's {cpu})",
                    s.name()
                )
            }
            Ok(s) if self.level < self.cpu => {
                format!("{level} ({SIMD_ENV}={}; the CPU has {cpu})", s.name())
            }
            Ok(s) => format!("{level} ({SIMD_ENV}={})", s.name()),
            Err(e) => format!("{level} (the CPU's; {e})"),
        }
    }
}

/// Detected and read once.
fn dispatch() -> &'static Dispatch {
    static DISPATCH: OnceLock<Dispatch> = OnceLock::new();
    DISPATCH.get_or_init(|| Dispatch::new(std::env::var_os(SIMD_ENV), detect()))
}

/// This CPU's [`SimdLevel`], before [`SIMD_ENV`] (detected once): for tests of kernels that
/// need the CPU's features whatever the setting (`kernels::deform_sampling::dot4`).
#[cfg(test)]
pub(crate) fn detected() -> SimdLevel {
    dispatch().cpu
}

/// Asks the CPU (called once, by [`dispatch`]).
fn detect() -> SimdLevel {
    #[cfg(target_arch = "x86_64")]
    {
        // F16C (half-precision conversion, `kernels::widen`) came before AVX2 on every x86
        // CPU; asked for all the same, so that the level guarantees it.
        let fma = std::is_x86_feature_detected!("avx2")
            && std::is_x86_feature_detected!("fma")
            && std::is_x86_feature_detected!("f16c");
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
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        SimdLevel::Baseline
    }
}

/// The [`SimdLevel`] the kernels run at: this CPU's capped by [`SIMD_ENV`] (in tests: also at
/// most the level a test forced on the calling thread). Off x86 only the portable builds
/// exist, so nothing asks.
#[inline]
#[cfg_attr(
    not(any(target_arch = "x86", target_arch = "x86_64")),
    allow(dead_code)
)]
pub(crate) fn level() -> SimdLevel {
    let level = dispatch().level;
    #[cfg(test)]
    {
        level.min(forced_level::get())
    }
    #[cfg(not(test))]
    {
        level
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

    /// The levels this machine can run under [`super::SIMD_ENV`], lowest first (for tests
    /// that compare the builds).
    pub(crate) fn available() -> Vec<SimdLevel> {
        let top = super::dispatch().level;
        [SimdLevel::Baseline, SimdLevel::Avx2, SimdLevel::Avx512]
            .into_iter()
            .filter(|&l| l <= top)
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(raw: Option<&str>, cpu: SimdLevel) -> Dispatch {
        Dispatch::new(raw.map(OsString::from), cpu)
    }

    #[test]
    fn settings_parse_and_cap_the_cpu_level() {
        use SimdLevel::*;
        for (raw, cpu, want) in [
            (None, Avx2, Avx2),
            (Some(""), Avx512, Avx512),
            (Some("auto"), Avx2, Avx2),
            (Some("portable"), Avx512, Baseline),
            (Some(" Baseline "), Avx2, Baseline),
            (Some("PORTABLE"), Baseline, Baseline),
            (Some("avx2"), Avx512, Avx2),
            (Some("avx2"), Baseline, Baseline),
            (Some("avx512"), Avx2, Avx2),
            (Some("avx512"), Avx512, Avx512),
        ] {
            let d = run(raw, cpu);
            assert_eq!(d.level, want, "{raw:?} on {cpu:?}");
            assert!(d.setting.is_ok(), "{raw:?}");
        }
    }

    #[test]
    fn an_unknown_value_runs_the_cpu_level_and_is_reported() {
        let d = run(Some("neon"), SimdLevel::Avx2);
        assert_eq!(d.level, SimdLevel::Avx2);
        let e = d.setting.clone().expect_err("neon is not a setting");
        let text = e.to_string();
        assert!(
            text.contains("\"neon\"") && text.contains("portable") && text.contains("avx512"),
            "{text}"
        );
        assert!(d.describe().contains("neon"), "{}", d.describe());
    }

    #[cfg(unix)]
    #[test]
    fn a_non_unicode_value_is_reported() {
        use std::os::unix::ffi::OsStringExt;
        let d = Dispatch::new(Some(OsString::from_vec(vec![b'a', 0xff])), SimdLevel::Avx2);
        assert!(matches!(
            d.setting,
            Err(SimdSettingError::NotUnicode { .. })
        ));
        assert_eq!(d.level, SimdLevel::Avx2);
    }

    #[test]
    fn describe_says_when_the_level_is_forced_or_capped() {
        use SimdLevel::*;
        assert_eq!(run(None, Avx2).describe(), "avx2");
        assert_eq!(
            run(Some("portable"), Avx2).describe(),
            "baseline (DPROMPT_SIMD=portable; the CPU has avx2)"
        );
        assert_eq!(
            run(Some("avx512"), Avx2).describe(),
            "avx2 (DPROMPT_SIMD=avx512, capped at the CPU's avx2)"
        );
        assert_eq!(
            run(Some("avx2"), Avx2).describe(),
            "avx2 (DPROMPT_SIMD=avx2)"
        );
        assert_eq!(
            run(Some("baseline"), Baseline).describe(),
            "baseline (DPROMPT_SIMD=portable)"
        );
    }

    #[test]
    fn the_process_level_is_at_most_the_cpu_level() {
        assert!(dispatch().level <= dispatch().cpu);
        assert_eq!(level_name(), dispatch().level.name());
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
