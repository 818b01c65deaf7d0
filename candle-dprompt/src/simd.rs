//! The x86 vector level this CPU offers, detected once, for the kernels that are compiled
//! once per level and choose at run time (`nn::fast_conv`, `ops::propagation`).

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
