//! `midl_core::gemm::matmul` allocates nothing after the first call of its size, on any thread:
//! neither the calling thread nor the workers of a two-thread product.
//!
//! This binary has no test harness (`harness = false` in the crate's manifest), so no thread
//! but this one and the product's workers runs while the global allocator counts: every
//! allocation in the process is counted, the workers' included.

use faer::{Accum, Mat};
use midl_core::alloc_count::{self, Counting};
use midl_core::gemm::{matmul, uses_own_kernel};
use midl_core::{Exec, Isa};

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Number of allocations (on every thread) while `f` runs.
fn allocations_in(f: impl FnOnce()) -> usize {
    alloc_count::on_every_thread(f).1
}

fn main() {
    let (m, k, n) = (200, 300, 150);
    let a = Mat::<f32>::from_fn(m, k, |i, j| ((i * 7 + j * 3) % 11) as f32 - 5.0);
    let b = Mat::<f32>::from_fn(n, k, |i, j| ((i * 5 + j) % 13) as f32 - 6.0);
    let mut c = Mat::<f32>::zeros(m, n);
    assert!(uses_own_kernel::<f32>());
    let mut first_call = true;
    let runs = Isa::ALL
        .into_iter()
        .filter(|isa| isa.is_available())
        .flat_map(|isa| [(1, isa), (2, isa)]);
    for (threads, isa) in runs {
        let par = Exec::new(threads).with_isa(isa).expect("available");
        let what = format!("{isa} on {threads} thread(s)");
        let mut product = |accum| {
            matmul(c.as_mut(), accum, a.as_ref(), b.transpose(), 0.5, par);
        };
        let first = allocations_in(|| product(Accum::Replace));
        if first_call {
            assert!(first > 0, "the first call should size the packing buffers");
            first_call = false;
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
    let isas: Vec<&str> = Isa::ALL
        .into_iter()
        .filter(|isa| isa.is_available())
        .map(Isa::name)
        .collect();
    println!("gemm_alloc: ok ({})", isas.join(", "));
}
