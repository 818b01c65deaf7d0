//! Reusable per-thread buffers for the kernels' large temporaries (padded/polyphase inputs,
//! gemm output blocks, Winograd tiles), so that repeated forwards do not map, fault in and
//! zero fresh pages every time (on this kind of machine the kernel's page clearing took about
//! a fifth of the prompt branch's CPU time at 240x1216 before). Contents are unspecified:
//! every user writes the elements it reads.

use std::cell::RefCell;

/// Buffers kept per thread at most.
const KEEP: usize = 4;
/// Largest buffer kept (in floats, 32 MB): a larger one is freed after use. At 228x304 every
/// buffer fits; at 352x1216 the full-resolution convs' padded inputs (110 MB each) would
/// otherwise stay reserved per thread between forwards, half a gigabyte that the rest of the
/// model cannot use (a process that keeps freed memory in its heap, as `dprompt` does, reuses
/// the freed pages without faulting them in again).
const KEEP_MAX_FLOATS: usize = 1 << 23;

thread_local! {
    static POOL: RefCell<Vec<Vec<f32>>> = const { RefCell::new(Vec::new()) };
}

/// Runs `f` on a buffer of `n` floats taken from this thread's pool (nested calls get
/// distinct buffers), then returns it to the pool.
pub(crate) fn with_buffer<R>(n: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    let mut buf = POOL
        .with(|p| {
            let mut p = p.borrow_mut();
            // The largest one, so that a big request does not grow a small buffer.
            let best = (0..p.len()).max_by_key(|&i| p[i].len())?;
            Some(p.swap_remove(best))
        })
        .unwrap_or_default();
    if buf.len() < n {
        buf.resize(n, 0.0);
    }
    // Tests poison the buffer, so that reading an element nobody wrote shows up as NaN.
    #[cfg(test)]
    buf[..n].fill(f32::NAN);
    let out = f(&mut buf[..n]);
    if buf.len() > KEEP_MAX_FLOATS {
        return out;
    }
    POOL.with(|p| {
        let mut p = p.borrow_mut();
        p.push(buf);
        if p.len() > KEEP {
            let smallest = (0..p.len()).min_by_key(|&i| p[i].len());
            if let Some(i) = smallest {
                p.swap_remove(i);
            }
        }
    });
    out
}
