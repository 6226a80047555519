//! A reused `Sinkhorn` solver allocates nothing: counted by a global allocator, in a test binary
//! of its own so that no other test's allocations are counted.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use midl_core::ot::{Sinkhorn, SinkhornConfig};
use midl_core::rng::{uniform, Seeds};
use midl_core::Mat;

/// The system allocator, counting the allocations made by the current thread.
struct Counting;

thread_local! {
    static ALLOCATIONS: Cell<usize> = const { Cell::new(0) };
}

// SAFETY: every call is forwarded unchanged to the system allocator; the counter is a
// const-initialised thread-local, which itself never allocates.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.with(|n| n.set(n.get() + 1));
        // SAFETY: the caller upholds `GlobalAlloc::alloc`'s contract, which `System` shares.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from `System.alloc` with this layout, as the caller guarantees.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.with(|n| n.set(n.get() + 1));
        // SAFETY: as for `alloc` and `dealloc`.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn allocations() -> usize {
    ALLOCATIONS.with(Cell::get)
}

#[test]
fn repeated_solves_allocate_nothing() {
    let (batch, members) = (64, 4);
    let mut rng = Seeds::new(1).fork("ot-alloc", 0);
    let costs: Vec<Mat<f32>> = (0..5)
        .map(|_| Mat::from_fn(batch, members, |_, _| uniform(&mut rng, 0.0, 2.0)))
        .collect();
    let a = vec![1.0 / batch as f32; batch];
    let b = vec![1.0 / members as f32; members];
    let mut plan = Mat::<f32>::zeros(batch, members);
    let mut solver = Sinkhorn::new(batch, members, SinkhornConfig::default());

    let before = allocations();
    let mut iterations = 0;
    for cost in &costs {
        let stats = solver
            .solve(cost.as_ref(), &a, &b, plan.as_mut())
            .expect("converges");
        iterations += stats.iterations;
    }
    let during = allocations() - before;
    assert!(iterations > 0);
    assert_eq!(during, 0, "{during} allocations in five solves");

    // The counter does count: the one-off function allocates its solver and plan.
    let before = allocations();
    let _ = midl_core::ot::sinkhorn(costs[0].as_ref(), &a, &b, &SinkhornConfig::default());
    assert!(allocations() > before);
}
