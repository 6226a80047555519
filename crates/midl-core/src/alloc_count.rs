//! Counting heap allocations, for the tests and benchmarks that show a hot loop allocates
//! nothing once warmed up (every crate's `*no_alloc*` tests, the benches' steady-state checks).
//!
//! A test binary installs [`Counting`] as its global allocator, then measures a closure:
//!
//! ```ignore
//! #[global_allocator]
//! static ALLOC: midl_core::alloc_count::Counting = midl_core::alloc_count::Counting;
//!
//! let ((), n) = midl_core::alloc_count::on_this_thread(|| step());
//! assert_eq!(n, 0);
//! ```
//!
//! [`on_this_thread`] counts the calling thread's allocations only (the test harness's own
//! threads allocate now and then); [`on_every_thread`] counts every thread's, for work that
//! runs on worker threads too, in a binary whose other tests do not run meanwhile. Both first
//! allocate once themselves and check that it was counted, so a binary that forgot to install
//! the allocator fails instead of counting nothing.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

/// The system allocator, counting allocations, zeroed allocations and reallocations while a
/// measurement of this module is on.
#[derive(Debug, Clone, Copy, Default)]
pub struct Counting;

thread_local! {
    /// Whether this thread's allocations are being counted, and how many it made meanwhile.
    static HERE: Cell<(bool, usize)> = const { Cell::new((false, 0)) };
}

/// Whether every thread's allocations are being counted, and how many they made meanwhile.
static EVERYWHERE: AtomicBool = AtomicBool::new(false);
static EVERYWHERE_COUNT: AtomicUsize = AtomicUsize::new(0);

fn count() {
    // `try_with`: the allocator is also called while a thread's locals are torn down.
    let _ = HERE.try_with(|c| {
        let (on, n) = c.get();
        if on {
            c.set((on, n + 1));
        }
    });
    if EVERYWHERE.load(Ordering::SeqCst) {
        EVERYWHERE_COUNT.fetch_add(1, Ordering::SeqCst);
    }
}

// SAFETY: every call goes unchanged to the system allocator; counting touches a const
// thread-local cell and atomics, none of which allocates.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count();
        // SAFETY: the caller's guarantees on `layout` are passed on as they are.
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        count();
        // SAFETY: as for `alloc`.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count();
        // SAFETY: `ptr` was allocated by `System` through this wrapper with `layout`.
        unsafe { System.realloc(ptr, layout, new_size) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` was allocated by `System` through this wrapper with `layout`.
        unsafe { System.dealloc(ptr, layout) }
    }
}

/// One allocation of our own, so that a measurement proves the counter is live.
fn probe() {
    std::hint::black_box(Box::new(std::hint::black_box(0u64)));
}

/// `f`'s result and the number of allocations the calling thread made while it ran.
///
/// # Panics
///
/// If [`Counting`] is not this binary's global allocator.
pub fn on_this_thread<R>(f: impl FnOnce() -> R) -> (R, usize) {
    let outer = HERE.with(|c| c.replace((true, 0)));
    probe();
    let r = f();
    let (_, n) = HERE.with(|c| c.replace(outer));
    assert!(
        n >= 1,
        "alloc_count: install midl_core::alloc_count::Counting as the #[global_allocator]"
    );
    (r, n - 1)
}

/// `f`'s result and the number of allocations every thread made while it ran. Other tests of
/// the same binary must not run meanwhile (keep such a binary to one test).
///
/// # Panics
///
/// If [`Counting`] is not this binary's global allocator, or a measurement of every thread is
/// already on.
pub fn on_every_thread<R>(f: impl FnOnce() -> R) -> (R, usize) {
    assert!(
        !EVERYWHERE.swap(true, Ordering::SeqCst),
        "alloc_count: on_every_thread does not nest"
    );
    EVERYWHERE_COUNT.store(0, Ordering::SeqCst);
    probe();
    let r = f();
    EVERYWHERE.store(false, Ordering::SeqCst);
    let n = EVERYWHERE_COUNT.load(Ordering::SeqCst);
    assert!(
        n >= 1,
        "alloc_count: install midl_core::alloc_count::Counting as the #[global_allocator]"
    );
    (r, n - 1)
}
