//! The contract every [`Rollout`] must meet, as one reusable check.
//!
//! Call [`check_rollout_contract`] from a test with the model and a few representative states;
//! it panics with a message naming the broken rule. A crate that implements [`Rollout`] (a
//! world model, an ensemble, an environment adapter) runs it on its implementation:
//!
//! ```
//! use midl_core::rng::Seeds;
//! use midl_core::{Mat, MatMut, MatRef};
//! use midl_plan::{contract::check_rollout_contract, Result, Rollout};
//!
//! struct Decay;
//!
//! impl Rollout for Decay {
//!     fn state_dim(&self) -> usize {
//!         2
//!     }
//!     fn action_dim(&self) -> usize {
//!         1
//!     }
//!     fn step(
//!         &mut self,
//!         s: MatRef<'_, f32>,
//!         a: MatRef<'_, f32>,
//!         mut next: MatMut<'_, f32>,
//!         r: &mut [f32],
//!     ) -> Result<()> {
//!         for i in 0..s.nrows() {
//!             next[(i, 0)] = 0.9 * s[(i, 0)] + a[(i, 0)];
//!             next[(i, 1)] = s[(i, 1)];
//!             r[i] = -s[(i, 0)].abs();
//!         }
//!         Ok(())
//!     }
//! }
//!
//! let states = Mat::from_fn(4, 2, |i, j| (i + j) as f32 * 0.25);
//! check_rollout_contract(&mut Decay, states.as_ref(), &mut Seeds::new(0).fork("contract", 0));
//! ```
//!
//! Allocation is not checked here (that needs a counting global allocator in the test binary,
//! as this crate's `tests/no_alloc.rs` has).

use midl_core::rng::uniform;
use midl_core::{Mat, MatRef};
use rand::RngCore;

use crate::Rollout;

/// Relative tolerance between a row stepped in a batch and the same row stepped alone or
/// through a strided view: batched kernels may sum in another order.
pub const ROW_TOLERANCE: f32 = 1e-4;

/// Runs every check of the contract on `model`, from the rows of `states: (n, state_dim)`,
/// `n >= 2`, with actions drawn uniformly in `[-1, 1]` from `rng`.
///
/// The rules, in order:
/// 1. dimensions: `action_dim >= 1` and `states` has `state_dim` columns;
/// 2. `step` is deterministic: the same inputs give bit-identical next states and rewards;
/// 3. next states and rewards are finite;
/// 4. rows are independent: each row stepped alone, and the rows stepped through strided views
///    (column stride larger than the row count, as planners pass the policy rows), agree with
///    the batch within [`ROW_TOLERANCE`];
/// 5. `terminal_value` either returns `false` and leaves the buffer untouched, or returns
///    `true` with finite, deterministic values that agree row by row;
/// 6. `prior_action` either returns `false` and leaves the buffer untouched, or returns `true`
///    with finite actions in `[-1, 1]`, also through a strided view.
///
/// Panics on the first broken rule; a model error is reported as a broken rule too.
#[track_caller]
pub fn check_rollout_contract(
    model: &mut dyn Rollout,
    states: MatRef<'_, f32>,
    rng: &mut dyn RngCore,
) {
    let (n, sd, ad) = (states.nrows(), model.state_dim(), model.action_dim());
    assert!(n >= 2, "rollout contract: give at least 2 states, got {n}");
    assert!(ad >= 1, "rollout contract, rule 1: action_dim is 0");
    assert_eq!(
        states.ncols(),
        sd,
        "rollout contract, rule 1: states have {} columns, state_dim is {sd}",
        states.ncols()
    );
    let actions = Mat::from_fn(n, ad, |_, _| uniform(rng, -1.0f32, 1.0));

    // Rule 2 and 3.
    let (next, rewards) = step(model, states, actions.as_ref(), "rule 2");
    let (again, again_r) = step(model, states, actions.as_ref(), "rule 2");
    assert!(
        next == again && bits(&rewards) == bits(&again_r),
        "rollout contract, rule 2: stepping the same batch twice gave different results"
    );
    for i in 0..n {
        assert!(
            rewards[i].is_finite() && (0..sd).all(|c| next[(i, c)].is_finite()),
            "rollout contract, rule 3: row {i} has a non-finite next state or reward"
        );
    }

    // Rule 4: each row alone, then strided views.
    for i in 0..n {
        let (one, one_r) = step(
            model,
            states.subrows(i, 1),
            actions.as_ref().subrows(i, 1),
            "rule 4",
        );
        close(one_r[0], rewards[i], || {
            format!("rule 4: reward of row {i} alone")
        });
        for c in 0..sd {
            close(one[(0, c)], next[(i, c)], || {
                format!("rule 4: next[{i}, {c}] alone")
            });
        }
    }
    let pad = 3;
    let big_s = Mat::from_fn(2 * n + pad, sd, |i, c| {
        if (pad..pad + n).contains(&i) {
            states[(i - pad, c)]
        } else {
            0.0
        }
    });
    let big_a = Mat::from_fn(2 * n + pad, ad, |i, j| {
        if (pad..pad + n).contains(&i) {
            actions[(i - pad, j)]
        } else {
            0.0
        }
    });
    let mut big_next = Mat::<f32>::zeros(2 * n + pad, sd);
    let mut strided_r = vec![0.0f32; n];
    if let Err(e) = model.step(
        big_s.as_ref().subrows(pad, n),
        big_a.as_ref().subrows(pad, n),
        big_next.as_mut().subrows_mut(pad, n),
        &mut strided_r,
    ) {
        panic!("rollout contract, rule 4: step on strided views failed: {e}");
    }
    for i in 0..n {
        close(strided_r[i], rewards[i], || {
            format!("rule 4: strided reward {i}")
        });
        for c in 0..sd {
            close(big_next[(pad + i, c)], next[(i, c)], || {
                format!("rule 4: strided next[{i}, {c}]")
            });
        }
    }

    // Rule 5.
    const SENTINEL: f32 = 12345.0;
    let mut values = vec![SENTINEL; n];
    let has_value = model
        .terminal_value(states, &mut values)
        .unwrap_or_else(|e| panic!("rollout contract, rule 5: terminal_value failed: {e}"));
    if has_value {
        let mut again = vec![0.0f32; n];
        model.terminal_value(states, &mut again).unwrap();
        assert_eq!(
            bits(&values),
            bits(&again),
            "rollout contract, rule 5: terminal values are not deterministic"
        );
        for (i, &value) in values.iter().enumerate() {
            assert!(
                value.is_finite(),
                "rollout contract, rule 5: terminal value {i} is {value}"
            );
            let mut one = [0.0f32];
            model
                .terminal_value(states.subrows(i, 1), &mut one)
                .unwrap();
            close(one[0], value, || {
                format!("rule 5: terminal value of row {i} alone")
            });
        }
    } else {
        assert!(
            values.iter().all(|&v| v == SENTINEL),
            "rollout contract, rule 5: terminal_value returned false but wrote values"
        );
    }

    // Rule 6.
    let mut prior = Mat::from_fn(2 * n + pad, ad, |_, _| 7.0f32);
    let has_policy = model
        .prior_action(states, prior.as_mut().subrows_mut(pad, n), rng)
        .unwrap_or_else(|e| panic!("rollout contract, rule 6: prior_action failed: {e}"));
    for i in 0..2 * n + pad {
        for j in 0..ad {
            let a = prior[(i, j)];
            let inside = (pad..pad + n).contains(&i);
            if has_policy && inside {
                assert!(
                    a.is_finite() && (-1.0..=1.0).contains(&a),
                    "rollout contract, rule 6: prior action [{}, {j}] = {a} is not in [-1, 1]",
                    i - pad
                );
            } else {
                assert!(
                    a == 7.0,
                    "rollout contract, rule 6: prior_action wrote outside its rows, or returned false but wrote"
                );
            }
        }
    }
}

fn step(
    model: &mut dyn Rollout,
    states: MatRef<'_, f32>,
    actions: MatRef<'_, f32>,
    rule: &str,
) -> (Mat<f32>, Vec<f32>) {
    let mut next = Mat::<f32>::zeros(states.nrows(), model.state_dim());
    let mut rewards = vec![0.0f32; states.nrows()];
    if let Err(e) = model.step(states, actions, next.as_mut(), &mut rewards) {
        panic!("rollout contract, {rule}: step failed: {e}");
    }
    (next, rewards)
}

fn bits(x: &[f32]) -> Vec<u32> {
    x.iter().map(|v| v.to_bits()).collect()
}

#[track_caller]
fn close(x: f32, reference: f32, what: impl FnOnce() -> String) {
    assert!(
        (x - reference).abs() <= ROW_TOLERANCE * (1.0 + reference.abs()),
        "rollout contract, {}: {x} differs from the batch's {reference}",
        what()
    );
}
