//! `midl_core::gemm::matmul` allocates nothing after the first call of its size, on any thread:
//! neither the calling thread nor the workers of a two-thread product.
//!
//! This binary has no test harness (`harness = false` in the crate's manifest), so no thread
//! but this one and the product's workers runs while the global allocator counts: every
//! allocation in the process is counted, the workers' included.

use std::alloc::{GlobalAlloc, Layout, System};
use std::num::NonZeroUsize;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use faer::{Accum, Mat, Par};
use midl_core::gemm::{matmul, uses_own_kernel};

/// The system allocator, counting every thread's allocations while [`COUNTING`] is set.
struct Counting;

static COUNTING: AtomicBool = AtomicBool::new(false);
static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

fn count() {
    if COUNTING.load(Ordering::SeqCst) {
        ALLOCATIONS.fetch_add(1, Ordering::SeqCst);
    }
}

// SAFETY: every call is forwarded unchanged to the system allocator; counting touches only
// atomics, which do not allocate.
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

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Number of allocations (on every thread) while `f` runs.
fn allocations_in(f: impl FnOnce()) -> usize {
    ALLOCATIONS.store(0, Ordering::SeqCst);
    COUNTING.store(true, Ordering::SeqCst);
    f();
    COUNTING.store(false, Ordering::SeqCst);
    ALLOCATIONS.load(Ordering::SeqCst)
}

fn main() {
    let (m, k, n) = (200, 300, 150);
    let a = Mat::<f32>::from_fn(m, k, |i, j| ((i * 7 + j * 3) % 11) as f32 - 5.0);
    let b = Mat::<f32>::from_fn(n, k, |i, j| ((i * 5 + j) % 13) as f32 - 6.0);
    let mut c = Mat::<f32>::zeros(m, n);
    let two = Par::Rayon(NonZeroUsize::new(2).expect("2 > 0"));
    let own = uses_own_kernel::<f32>(m, k, n);
    for (par, what) in [(Par::Seq, "one thread"), (two, "two threads")] {
        let mut product = |accum| {
            matmul(c.as_mut(), accum, a.as_ref(), b.transpose(), 0.5, par);
        };
        let first = allocations_in(|| product(Accum::Replace));
        if own && what == "one thread" {
            assert!(first > 0, "the first call should size the packing buffers");
        }
        for (call, accum) in [Accum::Replace, Accum::Add, Accum::Replace]
            .into_iter()
            .enumerate()
        {
            let count = allocations_in(|| product(accum));
            assert_eq!(
                count,
                0,
                "{what}: call {} allocated {count} times",
                call + 2
            );
        }
        // A smaller product reuses the buffers.
        let count = allocations_in(|| {
            matmul(
                c.as_mut().subrows_mut(0, 100),
                Accum::Add,
                a.as_ref().subrows(0, 100),
                b.transpose(),
                1.0,
                par,
            );
        });
        assert_eq!(
            count, 0,
            "{what}: a smaller product allocated {count} times"
        );
    }
    println!(
        "gemm_alloc: ok ({})",
        if own { "own kernel" } else { "faer's kernel" }
    );
}
