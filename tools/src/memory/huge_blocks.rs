//! The `dprompt` binary's allocator for lean runs (half-precision `--resident`): glibc maps
//! every block from [`HUGE_BLOCK`] up that its heap cannot serve from free space apart (the
//! lean `M_MMAP_THRESHOLD`, see `configure_allocator` in main.rs), so that such blocks do not
//! fragment the heap (kept in the heap, at 352x1216 they left it 0.2 GB above what the forward
//! ever had live); but a mapping freed goes back to the OS, and the next block of that size is
//! faulted in and zeroed again page by page: a lean 352x1216 forward was ~15 % slower than one
//! with the f32 allocator settings for that alone. This allocator keeps such a mapped block when
//! it is freed and hands it to the next request of about its size; blocks the heap served are
//! left to glibc. New mappings ask for transparent huge pages (one fault per 2 MiB where the
//! kernel gives them).
//!
//! The bound that keeps it lean: before a huge request goes to glibc, kept blocks are freed
//! until the mapped bytes (live and kept) fit the largest live total seen so far, so the kept
//! blocks never hold more than the forward once had live at one time; [`release`] (called where
//! a command's live set just shrank) frees every kept block and resets that mark.
//!
//! A block counts as mapped when it lies above the heap's end (`sbrk(0)`): glibc's main heap is
//! the one contiguous brk region, and its other arenas' heaps are too small for a huge block.
//! Where that does not hold, blocks are simply not kept (glibc's behaviour). Everything else,
//! and every block when lean mode is off, goes straight to the system allocator. The
//! bookkeeping ([`Blocks`]) is plain fixed arrays behind a mutex: an allocator may not
//! allocate.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;

/// The size from which a lean run lets glibc map a block apart (64 MiB: three blocks of a
/// 228x304 forward, 70 to 108 MB, and a few dozen of a 352x1216 one reach it).
pub const HUGE_BLOCK: usize = 64 << 20;

/// Largest alignment of the huge path: what `malloc` guarantees on 64-bit glibc, so that every
/// kept block serves every request it is big enough for.
const MALLOC_ALIGN: usize = 16;

/// How many huge blocks the tables follow, live and kept each; a block past that is left to
/// glibc.
const SLOTS: usize = 64;

/// A kept block serves a request up to this fraction smaller than itself (1/8): more would
/// hold memory the request never touches for as long as it lives.
const SLACK_SHIFT: u32 = 3;

static LEAN: AtomicBool = AtomicBool::new(false);
static BLOCKS: Mutex<Blocks> = Mutex::new(Blocks::new());

/// Turns lean mode on (before any huge block exists; blocks allocated before stay glibc's,
/// as the tables know blocks by address).
pub fn enable() {
    LEAN.store(true, Ordering::Relaxed);
}

/// Frees every kept block and resets the live high-water mark to what is live now.
pub fn release() {
    let Ok(mut blocks) = BLOCKS.lock() else {
        return;
    };
    blocks.release(&mut free_block);
}

/// What the huge-block path did so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Stats {
    /// Requests served by a kept block.
    pub reused: u64,
    /// Requests glibc served with a new mapping (now followed by the tables).
    pub mapped: u64,
    /// Kept blocks freed to stay within the bound (or by [`release`]).
    pub freed: u64,
}

/// The counters so far (all zero when lean mode never ran).
pub fn stats() -> Stats {
    BLOCKS.lock().map(|b| b.stats).unwrap_or_default()
}

/// The global allocator of the `dprompt` binary (`#[global_allocator]` in main.rs).
pub struct LeanAllocator;

// SAFETY: every pointer handed out is the system allocator's, for a layout at least as large
// and as aligned as the one asked for (a kept block is reused only for requests no larger
// than the block and aligned at most MALLOC_ALIGN); a block the tables follow is returned to
// the system allocator once, with the layout it was allocated with.
unsafe impl GlobalAlloc for LeanAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        match huge(layout) {
            // SAFETY: the caller's layout contract, passed on.
            false => unsafe { System.alloc(layout) },
            true => take(layout, false),
        }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        match huge(layout) {
            // SAFETY: as in alloc.
            false => unsafe { System.alloc_zeroed(layout) },
            true => take(layout, true),
        }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        if huge(layout) && give_back(ptr) {
            return;
        }
        // SAFETY: not a block of the tables, so the system allocator's, with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let lean = LEAN.load(Ordering::Relaxed);
        if !lean || (layout.size() < HUGE_BLOCK && new_size < HUGE_BLOCK) {
            // SAFETY: the caller's contract; with lean mode off, or below HUGE_BLOCK, the block
            // is the system's.
            return unsafe { System.realloc(ptr, layout, new_size) };
        }
        // SAFETY: the caller guarantees new_size, rounded to the alignment, fits isize.
        let new_layout = unsafe { Layout::from_size_align_unchecked(new_size, layout.align()) };
        // SAFETY: a non-zero size (>= HUGE_BLOCK on one side, the caller's on the other).
        let new = unsafe { self.alloc(new_layout) };
        if !new.is_null() {
            // SAFETY: both blocks hold at least the smaller size and are distinct.
            unsafe {
                std::ptr::copy_nonoverlapping(ptr, new, layout.size().min(new_size));
                self.dealloc(ptr, layout);
            }
        }
        new
    }
}

fn huge(layout: Layout) -> bool {
    layout.size() >= HUGE_BLOCK && layout.align() <= MALLOC_ALIGN && LEAN.load(Ordering::Relaxed)
}

/// A block for a huge layout: a kept one of about its size, else glibc's (after freeing kept
/// blocks down to the bound), followed by the tables if glibc mapped it.
fn take(layout: Layout, zeroed: bool) -> *mut u8 {
    let system = || {
        // SAFETY: a non-zero size and a valid layout (the caller's).
        unsafe {
            match zeroed {
                true => System.alloc_zeroed(layout),
                false => System.alloc(layout),
            }
        }
    };
    let Ok(mut blocks) = BLOCKS.lock() else {
        return system();
    };
    if let Some(block) = blocks.reuse(layout.size()) {
        drop(blocks);
        if zeroed {
            // SAFETY: the block holds at least layout.size() bytes and is now the caller's.
            unsafe { std::ptr::write_bytes(block.ptr as *mut u8, 0, layout.size()) };
        }
        return block.ptr as *mut u8;
    }
    if !blocks.make_room(layout.size(), &mut free_block) {
        return system();
    }
    let ptr = system();
    if !ptr.is_null() && mapped_apart(ptr) {
        advise_huge_pages(ptr, layout.size());
        blocks.add_live(Block {
            ptr: ptr as usize,
            len: layout.size(),
            align: layout.align(),
        });
    }
    ptr
}

/// Keeps a freed block if it is one of the tables'; false: not ours.
fn give_back(ptr: *mut u8) -> bool {
    let Ok(mut blocks) = BLOCKS.lock() else {
        return false;
    };
    blocks.free(ptr as usize, &mut free_block)
}

/// Returns a block the tables no longer keep to glibc.
fn free_block(block: Block) {
    // SAFETY: the block came from System.alloc with this size and alignment, and nothing
    // refers to it any more.
    unsafe {
        System.dealloc(
            block.ptr as *mut u8,
            Layout::from_size_align_unchecked(block.len, block.align),
        )
    }
}

/// Whether glibc mapped this block apart: it lies above the end of the brk heap.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn mapped_apart(ptr: *mut u8) -> bool {
    // SAFETY: sbrk(0) only reads the current break.
    let brk = unsafe { libc::sbrk(0) } as usize;
    ptr as usize >= brk
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn mapped_apart(_ptr: *mut u8) -> bool {
    false
}

/// Asks for transparent huge pages on the whole 2 MiB pages inside a freshly mapped block.
fn advise_huge_pages(ptr: *mut u8, len: usize) {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        const HUGE_PAGE: usize = 2 << 20;
        let start = (ptr as usize).next_multiple_of(HUGE_PAGE);
        let end = (ptr as usize + len) / HUGE_PAGE * HUGE_PAGE;
        if end > start {
            // SAFETY: advice on pages of a mapping this block owns; its contents are not read.
            unsafe { libc::madvise(start as *mut libc::c_void, end - start, libc::MADV_HUGEPAGE) };
        }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    let _ = (ptr, len);
}

/// A block of glibc's: its address, and the size and alignment it was allocated with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Block {
    ptr: usize,
    len: usize,
    align: usize,
}

/// The mapped huge blocks, live and kept, and the bound on their sum. Pure bookkeeping:
/// allocating and freeing are the caller's (the `free` callbacks), so the policy is testable
/// on its own.
pub struct Blocks {
    live: [Block; SLOTS],
    n_live: usize,
    kept: [Block; SLOTS],
    n_kept: usize,
    live_bytes: usize,
    kept_bytes: usize,
    /// The largest live total since the last release: live + kept bytes stay within it.
    live_mark: usize,
    stats: Stats,
}

impl Blocks {
    const EMPTY: Block = Block {
        ptr: 0,
        len: 0,
        align: 1,
    };

    pub const fn new() -> Self {
        Self {
            live: [Self::EMPTY; SLOTS],
            n_live: 0,
            kept: [Self::EMPTY; SLOTS],
            n_kept: 0,
            live_bytes: 0,
            kept_bytes: 0,
            live_mark: 0,
            stats: Stats {
                reused: 0,
                mapped: 0,
                freed: 0,
            },
        }
    }

    /// The smallest kept block of `size..=size + size/8` bytes, now live.
    fn reuse(&mut self, size: usize) -> Option<Block> {
        if self.n_live == SLOTS {
            return None;
        }
        let most = size + (size >> SLACK_SHIFT);
        let (i, _) = self.kept[..self.n_kept]
            .iter()
            .enumerate()
            .filter(|(_, b)| b.len >= size && b.len <= most)
            .min_by_key(|(_, b)| b.len)?;
        let block = self.remove_kept(i);
        self.push_live(block);
        self.stats.reused += 1;
        Some(block)
    }

    /// Frees kept blocks, largest first, until `size` more bytes stay within the live mark
    /// (raised to the live total this request makes). False: no live slot left (the request
    /// is then not followed).
    fn make_room(&mut self, size: usize, free: &mut dyn FnMut(Block)) -> bool {
        if self.n_live == SLOTS {
            return false;
        }
        self.live_mark = self.live_mark.max(self.live_bytes + size);
        while self.n_kept > 0 && self.live_bytes + self.kept_bytes + size > self.live_mark {
            let (i, _) = self.kept[..self.n_kept]
                .iter()
                .enumerate()
                .max_by_key(|(_, b)| b.len)
                .unwrap_or((0, &Self::EMPTY));
            free(self.remove_kept(i));
            self.stats.freed += 1;
        }
        true
    }

    /// Follows a block glibc just mapped (after [`Blocks::make_room`] said yes).
    fn add_live(&mut self, block: Block) {
        self.push_live(block);
        self.stats.mapped += 1;
    }

    /// Moves a live block to the kept ones (the smallest kept one freed if the table is
    /// full). False: `ptr` is no live block of the tables.
    fn free(&mut self, ptr: usize, free: &mut dyn FnMut(Block)) -> bool {
        let Some(i) = self.live[..self.n_live].iter().position(|b| b.ptr == ptr) else {
            return false;
        };
        let block = self.live[i];
        self.n_live -= 1;
        self.live[i] = self.live[self.n_live];
        self.live_bytes -= block.len;
        if self.n_kept == SLOTS {
            let (j, _) = self.kept[..self.n_kept]
                .iter()
                .enumerate()
                .min_by_key(|(_, b)| b.len)
                .unwrap_or((0, &Self::EMPTY));
            free(self.remove_kept(j));
            self.stats.freed += 1;
        }
        self.kept[self.n_kept] = block;
        self.n_kept += 1;
        self.kept_bytes += block.len;
        true
    }

    /// Frees every kept block; the live mark falls to the live total.
    fn release(&mut self, free: &mut dyn FnMut(Block)) {
        while self.n_kept > 0 {
            free(self.remove_kept(self.n_kept - 1));
            self.stats.freed += 1;
        }
        self.live_mark = self.live_bytes;
    }

    fn push_live(&mut self, block: Block) {
        self.live[self.n_live] = block;
        self.n_live += 1;
        self.live_bytes += block.len;
    }

    fn remove_kept(&mut self, i: usize) -> Block {
        let block = self.kept[i];
        self.n_kept -= 1;
        self.kept[i] = self.kept[self.n_kept];
        self.kept_bytes -= block.len;
        block
    }
}

impl Default for Blocks {
    fn default() -> Self {
        Self::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MB: usize = 1 << 20;

    /// A fake glibc: blocks get increasing addresses; freed ones are recorded.
    struct Fake {
        next: usize,
        freed: Vec<Block>,
    }

    impl Fake {
        fn new() -> Self {
            Self {
                next: 1 << 40,
                freed: Vec::new(),
            }
        }

        /// take() without glibc.
        fn take(&mut self, b: &mut Blocks, len: usize) -> Option<usize> {
            if let Some(block) = b.reuse(len) {
                return Some(block.ptr);
            }
            let freed = &mut self.freed;
            if !b.make_room(len, &mut |x| freed.push(x)) {
                return None;
            }
            let ptr = self.next;
            self.next += len;
            b.add_live(Block { ptr, len, align: 4 });
            Some(ptr)
        }

        fn free(&mut self, b: &mut Blocks, ptr: usize) -> bool {
            let freed = &mut self.freed;
            b.free(ptr, &mut |x| freed.push(x))
        }
    }

    #[test]
    fn a_freed_block_serves_the_next_request_of_about_its_size() {
        let (mut b, mut f) = (Blocks::new(), Fake::new());
        let a = f.take(&mut b, 128 * MB).expect("a slot");
        assert!(f.free(&mut b, a));
        // Within 1/8: the same block, nothing new.
        assert_eq!(f.take(&mut b, 120 * MB), Some(a));
        assert_eq!(b.stats.reused, 1);
        assert!(f.free(&mut b, a));
        // Too small for it, and too large: new blocks (the kept one freed to stay within the
        // bound for the larger one).
        let small = f.take(&mut b, 64 * MB).expect("a slot");
        assert_ne!(small, a);
        let large = f.take(&mut b, 130 * MB).expect("a slot");
        assert_ne!(large, a);
        assert_eq!(b.stats.mapped, 3);
        assert_eq!(
            f.freed,
            vec![Block {
                ptr: a,
                len: 128 * MB,
                align: 4
            }]
        );
        // Not a block of the tables.
        assert!(!f.free(&mut b, 12345));
    }

    #[test]
    fn followed_bytes_never_pass_the_largest_live_total() {
        // A pseudo-random mix of requests and frees: after every step, live + kept <= the
        // largest live total since the last release.
        let (mut b, mut f) = (Blocks::new(), Fake::new());
        let mut live: Vec<usize> = Vec::new();
        let mut state = 0x9e3779b97f4a7c15u64;
        let mut mark = 0;
        for step in 0..20_000usize {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            let r = (state >> 11) as usize;
            if step.is_multiple_of(997) {
                let freed = &mut f.freed;
                b.release(&mut |x| freed.push(x));
                assert_eq!(b.kept_bytes, 0);
                mark = b.live_bytes;
            } else if live.is_empty() || (!r.is_multiple_of(3) && live.len() < SLOTS) {
                let len = (64 + r % 300) * MB;
                if let Some(p) = f.take(&mut b, len) {
                    live.push(p);
                }
            } else {
                let p = live.swap_remove(r % live.len());
                assert!(f.free(&mut b, p));
            }
            mark = mark.max(b.live_bytes);
            assert!(b.live_bytes + b.kept_bytes <= mark, "step {step}");
            assert_eq!(b.n_live, live.len());
        }
        assert!(b.stats.reused > 1000, "{:?}", b.stats);
    }

    #[test]
    fn release_frees_every_kept_block() {
        let (mut b, mut f) = (Blocks::new(), Fake::new());
        let p: Vec<usize> = (0..5)
            .filter_map(|i| f.take(&mut b, (64 + i * 32) * MB))
            .collect();
        let keep_live = p[0];
        for &q in &p[1..] {
            assert!(f.free(&mut b, q));
        }
        let freed = &mut f.freed;
        b.release(&mut |x| freed.push(x));
        assert_eq!(f.freed.len(), 4);
        assert_eq!((b.n_kept, b.kept_bytes, b.live_mark), (0, 0, 64 * MB));
        assert!(f.free(&mut b, keep_live));
    }

    #[test]
    fn a_full_live_table_stops_following() {
        let (mut b, mut f) = (Blocks::new(), Fake::new());
        for _ in 0..SLOTS {
            assert!(f.take(&mut b, 64 * MB).is_some());
        }
        assert_eq!(f.take(&mut b, 64 * MB), None);
    }

    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    #[test]
    fn the_allocator_reuses_zeroes_and_reallocates_huge_blocks() {
        // Not the test binary's global allocator: only these calls go through it. glibc maps
        // blocks this large apart under its default settings.
        enable();
        let a = LeanAllocator;
        let layout = Layout::from_size_align(HUGE_BLOCK + 12345, 8).expect("a layout");
        // SAFETY: a valid non-zero layout; every block is written within its size and freed
        // with its layout.
        unsafe {
            let p = a.alloc(layout);
            assert!(!p.is_null());
            assert!(mapped_apart(p));
            std::ptr::write_bytes(p, 7, layout.size());
            a.dealloc(p, layout);
            let q = a.alloc_zeroed(layout);
            assert!(!q.is_null());
            // Another test may have taken the kept block meanwhile; zeroed either way.
            assert!((0..layout.size()).step_by(4093).all(|i| *q.add(i) == 0));
            a.dealloc(q, layout);

            let small = Layout::from_size_align(1000, 8).expect("a layout");
            let s = a.alloc(small);
            std::ptr::write_bytes(s, 3, 1000);
            let grown = a.realloc(s, small, HUGE_BLOCK);
            assert!(!grown.is_null());
            assert!((0..1000).all(|i| *grown.add(i) == 3));
            let big = Layout::from_size_align(HUGE_BLOCK, 8).expect("a layout");
            let shrunk = a.realloc(grown, big, 500);
            assert!((0..500).all(|i| *shrunk.add(i) == 3));
            a.dealloc(shrunk, Layout::from_size_align(500, 8).expect("a layout"));
        }
        let s = stats();
        release();
        assert!(s.mapped >= 1 && s.reused >= 1, "{s:?}");
    }
}
