//! A reused `Sinkhorn` solver allocates nothing: counted by a global allocator, in a test binary
//! of its own so that no other test's allocations are counted.

use midl_core::alloc_count::{self, Counting};
use midl_core::ot::{Sinkhorn, SinkhornConfig};
use midl_core::rng::{uniform, Seeds};
use midl_core::Mat;

#[global_allocator]
static GLOBAL: Counting = Counting;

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

    let (iterations, during) = alloc_count::on_this_thread(|| {
        let mut iterations = 0;
        for cost in &costs {
            let stats = solver
                .solve(cost.as_ref(), &a, &b, plan.as_mut())
                .expect("converges");
            iterations += stats.iterations;
        }
        iterations
    });
    assert!(iterations > 0);
    assert_eq!(during, 0, "{during} allocations in five solves");

    // The counter does count: the one-off function allocates its solver and plan.
    let (_, n) = alloc_count::on_this_thread(|| {
        midl_core::ot::sinkhorn(costs[0].as_ref(), &a, &b, &SinkhornConfig::default())
    });
    assert!(n > 0);
}
