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
