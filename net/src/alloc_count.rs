//! A counting global allocator, for the tests that prove a loop's tick does
//! not allocate (`*/tests/no_alloc.rs`). It forwards to the system
//! allocator and counts the allocations made on the threads that asked to
//! be counted, so the test harness's and other threads' allocations do not
//! disturb the count. A test binary installs it with
//!
//! ```ignore
//! #[global_allocator]
//! static GLOBAL: teleop_net::alloc_count::CountingAllocator =
//!     teleop_net::alloc_count::CountingAllocator;
//! ```
//!
//! and measures with [`allocations_in`].

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

/// The system allocator, counting allocations on opted-in threads.
pub struct CountingAllocator;

thread_local! {
    /// Whether allocations of this thread are counted.
    static COUNT_HERE: Cell<bool> = const { Cell::new(false) };
    /// This thread's counted allocations: per thread, so a test that
    /// allocates on purpose on another thread of the same test binary
    /// (they run in parallel) never shows in this one's count.
    static ALLOCS: Cell<u64> = const { Cell::new(0) };
}

fn note() {
    // try_with: the allocator also runs while thread-locals are torn down.
    if COUNT_HERE.try_with(|c| c.get()).unwrap_or(false) {
        let _ = ALLOCS.try_with(|n| n.set(n.get() + 1));
    }
}

// SAFETY: forwards every call to the system allocator unchanged; it only
// counts.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        note();
        unsafe { System.alloc(l) }
    }
    unsafe fn alloc_zeroed(&self, l: Layout) -> *mut u8 {
        note();
        unsafe { System.alloc_zeroed(l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        note();
        unsafe { System.realloc(p, l, n) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
}

/// Allocations (alloc, alloc_zeroed, realloc) made by `f` on this thread;
/// meaningful only where [`CountingAllocator`] is the global allocator.
pub fn allocations_in(f: impl FnOnce()) -> u64 {
    let before = ALLOCS.with(|n| n.get());
    COUNT_HERE.with(|c| c.set(true));
    f();
    COUNT_HERE.with(|c| c.set(false));
    ALLOCS.with(|n| n.get()) - before
}
