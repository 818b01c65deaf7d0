//! Handing freed heap memory back to the OS at the points where a command knows its live set
//! just shrank (the model built, a stage of a measured forward done). The `dprompt` binary
//! keeps freed memory for speed (see `configure_allocator` in main.rs), so without this the
//! transients of building a model (an f32 tensor narrowed to f16, a BatchNorm fold) stay in
//! its resident memory for good.

pub mod huge_blocks;

/// Returns the free memory of glibc's heap to the OS (`malloc_trim(0)`: the top of the heap
/// and every free page inside it; elsewhere a no-op) and unmaps the huge blocks a lean run
/// keeps ([`huge_blocks::release`]).
pub fn release_free_memory() {
    huge_blocks::release();
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only returns free pages of the allocator's own heap.
    unsafe {
        libc::malloc_trim(0);
    }
}

/// Network input pixels from which a lean forward (half-precision resident weights) hands back
/// what the foundation freed before the prompt branch starts ([`lean_stage_hook`]): the full
/// KITTI frame, 352x1216 (428,032), is above it; 240x1216 (291,840), where it changed no peak,
/// and the NYU input, 228x304, where the forwards after the first then peaked 0.1 GB higher
/// (1.21 instead of 1.10 GB: the prompt branch's blocks landed in the trimmed heap so that the
/// next foundation could not reuse it whole), are below.
pub const LEAN_TRIM_MIN_PIXELS: usize = 400_000;

/// The stage hook (`DepthCompleter::with_stage_hook`, `DepthPrompting::forward_observed`) of
/// a forward with `resident` weights at `pixels` of network input: `None` for f32 weights and
/// below [`LEAN_TRIM_MIN_PIXELS`]; for half-precision ones (a lean run) above it, after
/// the foundation, whose working set is the largest of the forward, what it freed goes back to
/// the OS, so that the prompt branch's large maps, which do not fit the free pieces it leaves in
/// the heap, are not mapped on top of them (at 352x1216 the peak went 2.55 -> 2.41-2.46 GB; the
/// pages the prompt branch then faults in again, about 0.1 M per forward, cost well under 1 %).
pub fn lean_stage_hook(
    resident: candle_dprompt::weights::resident::Resident,
    pixels: usize,
) -> Option<impl Fn(&'static str) + Send + Sync + 'static> {
    (resident.is_half() && pixels >= LEAN_TRIM_MIN_PIXELS).then_some(|stage: &'static str| {
        if stage == candle_dprompt::model::ForwardTimes::STAGES[0] {
            release_free_memory();
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_dprompt::weights::resident::Resident;

    #[test]
    fn a_lean_forward_trims_after_the_foundation_on_large_inputs_only() {
        assert!(lean_stage_hook(Resident::F16, 228 * 304).is_none());
        assert!(lean_stage_hook(Resident::F16, 240 * 1216).is_none());
        assert!(lean_stage_hook(Resident::F32, 352 * 1216).is_none());
        let hook = lean_stage_hook(Resident::Bf16, 352 * 1216).expect("the full KITTI frame trims");
        for stage in candle_dprompt::model::ForwardTimes::STAGES {
            hook(stage);
        }
    }
}
