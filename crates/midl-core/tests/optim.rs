//! Adam against hand-derived updates and PyTorch's numbers, its state round trip, gradient
//! clipping and Polyak updates.

use midl_core::alloc_count::{self, Counting};
use midl_core::optim::{
    clip_grad_norm, clip_grad_norm_of, grad_norm, polyak_update, Adam, AdamConfig,
};
use midl_core::{Error, Float, Mat, ParamStore};

// ------------------------------------------------------------------ allocation counting

// Counts per thread: the other tests run on other threads.
#[global_allocator]
static GLOBAL: Counting = Counting;

// ------------------------------------------------------------------ helpers

/// A `(rows, cols)` matrix from row-major values (as PyTorch prints them).
fn mat(rows: usize, cols: usize, v: &[f64]) -> Mat<f64> {
    assert_eq!(v.len(), rows * cols);
    Mat::from_fn(rows, cols, |i, j| v[i * cols + j])
}

fn set_grad(store: &mut ParamStore<f64>, name: &str, g: &Mat<f64>) {
    let id = store.id(name).unwrap();
    store.grad_mut(id).copy_from(g);
}

fn assert_close(got: &Mat<f64>, want: &Mat<f64>, tol: f64, what: &str) {
    for j in 0..want.ncols() {
        for i in 0..want.nrows() {
            let (g, w) = (got[(i, j)], want[(i, j)]);
            assert!(
                (g - w).abs() <= tol,
                "{what}[{i}, {j}]: {g} vs {w} (off by {:e})",
                (g - w).abs()
            );
        }
    }
}

// ------------------------------------------------------------------ Adam

#[test]
fn adam_matches_a_hand_derived_two_step_update() {
    // With m̂ = m / (1 − β₁ᵗ), v̂ = v / (1 − β₂ᵗ) and θ ← θ − lr·m̂ / (√v̂ + eps):
    //   step 1: m̂ = g₁, v̂ = g₁²,                    so θ₁ = θ₀ − lr·g₁ / (|g₁| + eps);
    //   step 2: m̂ = (β₁g₁ + g₂) / (1 + β₁), v̂ = (β₂g₁² + g₂²) / (1 + β₂).
    let (lr, b1, b2, eps) = (0.05, 0.9, 0.999, 1e-8);
    let p0 = [1.5, -0.5, 0.0, 2.0];
    let g1 = [0.2, -3.0, 0.0, 1e-9];
    let g2 = [-0.1, 1.0, 0.5, 2e-9];
    let mut store = ParamStore::<f64>::new();
    let w = store.add("w", mat(2, 2, &p0));
    let mut adam = Adam::new(
        &store,
        AdamConfig {
            lr,
            beta1: b1,
            beta2: b2,
            eps,
            weight_decay: 0.0,
        },
    );

    set_grad(&mut store, "w", &mat(2, 2, &g1));
    adam.step(&mut store);
    let p1: Vec<f64> = (0..4)
        .map(|k| p0[k] - lr * g1[k] / (g1[k].abs() + eps))
        .collect();
    assert_close(store.value(w), &mat(2, 2, &p1), 1e-12, "step 1");
    // A zero gradient leaves its entry where it was; a tiny one moves it by less than lr.
    assert_eq!(store.value(w)[(1, 0)], 0.0);
    assert!((store.value(w)[(1, 1)] - 2.0).abs() < lr);

    set_grad(&mut store, "w", &mat(2, 2, &g2));
    adam.step(&mut store);
    let p2: Vec<f64> = (0..4)
        .map(|k| {
            let m_hat = (b1 * g1[k] + g2[k]) / (1.0 + b1);
            let v_hat = (b2 * g1[k] * g1[k] + g2[k] * g2[k]) / (1.0 + b2);
            p1[k] - lr * m_hat / (v_hat.sqrt() + eps)
        })
        .collect();
    assert_close(store.value(w), &mat(2, 2, &p2), 1e-12, "step 2");

    // The moments themselves: m₂ = (1 − β₁)(β₁g₁ + g₂), v₂ = (1 − β₂)(β₂g₁² + g₂²).
    let (t, m, v) = adam.state();
    assert_eq!(t, 2);
    let m2: Vec<f64> = (0..4).map(|k| (1.0 - b1) * (b1 * g1[k] + g2[k])).collect();
    let v2: Vec<f64> = (0..4)
        .map(|k| (1.0 - b2) * (b2 * g1[k] * g1[k] + g2[k] * g2[k]))
        .collect();
    assert_close(&m[0], &mat(2, 2, &m2), 1e-15, "exp_avg");
    assert_close(&v[0], &mat(2, 2, &v2), 1e-15, "exp_avg_sq");
}

/// Three steps of `torch.optim.Adam(lr=0.01, betas=(0.8, 0.95), eps=1e-6, weight_decay=wd)`
/// in float64 on a (2, 3) parameter, torch 2.15, printed with `repr` (row-major). The data
/// avoids a decayed gradient that cancels to nearly zero: there the update is `g / (|g| + eps)`
/// with `|g| ≪ eps`, which turns one rounding of `g + wd·θ` (PyTorch fuses it into an FMA)
/// into a visible difference.
///
/// ```text
/// p = torch.tensor([[1.0, -2.0, 0.5], [0.25, 3.0, -0.75]], requires_grad=True)
/// for g in grads: p.grad = g.clone(); opt.step()
/// ```
const TORCH_P0: [f64; 6] = [1.0, -2.0, 0.5, 0.25, 3.0, -0.75];
const TORCH_GRADS: [[f64; 6]; 3] = [
    [0.5, -1.0, 0.1, 2.0, -0.3, 0.0],
    [0.3, 0.2, -0.4, -1.0, 0.7, 1e-3],
    [-0.1, 0.6, 0.9, 0.05, -2.0, 0.4],
];
const TORCH_NO_DECAY: [[f64; 6]; 3] = [
    [
        0.974891891517962,
        -1.9860501840508746,
        0.49150628616649306,
        0.23615791353787105,
        3.010593612729785,
        -0.7646827497740323,
    ],
    [
        0.09199999999999997,
        0.02399999999999998,
        0.12879999999999997,
        0.106,
        -0.32639999999999997,
        0.08016,
    ],
    [
        0.016056250000000015,
        0.06502500000000005,
        0.048551250000000046,
        0.22812500000000022,
        0.22733625000000018,
        0.008000047500000008,
    ],
];
const TORCH_DECAY_0_05: [[f64; 6]; 3] = [
    [
        0.9740071029200837,
        -1.9836532481672993,
        0.49054646019436376,
        0.23599462212823324,
        3.007743360110992,
        -0.7358812741073065,
    ],
    [
        0.11612429069550032,
        -0.02456384286519321,
        0.14087414163579443,
        0.11189802955592255,
        -0.25308567108840274,
        0.06213979717555485,
    ],
    [
        0.019582390019168908,
        0.06762008165388564,
        0.05016263269667883,
        0.22932166027630999,
        0.20646769584225802,
        0.006731593101279235,
    ],
];

#[test]
fn adam_matches_pytorch_with_and_without_weight_decay() {
    for (wd, want) in [(0.0, TORCH_NO_DECAY), (0.05, TORCH_DECAY_0_05)] {
        let mut store = ParamStore::<f64>::new();
        let p = store.add("p", mat(2, 3, &TORCH_P0));
        let cfg = AdamConfig {
            lr: 0.01,
            beta1: 0.8,
            beta2: 0.95,
            eps: 1e-6,
            weight_decay: wd,
        };
        let mut adam = Adam::new(&store, cfg);
        for g in &TORCH_GRADS {
            set_grad(&mut store, "p", &mat(2, 3, g));
            adam.step(&mut store);
        }
        let (t, m, v) = adam.state();
        assert_eq!(t, 3);
        assert_close(
            store.value(p),
            &mat(2, 3, &want[0]),
            1e-14,
            &format!("param (wd {wd})"),
        );
        assert_close(
            &m[0],
            &mat(2, 3, &want[1]),
            1e-15,
            &format!("exp_avg (wd {wd})"),
        );
        assert_close(
            &v[0],
            &mat(2, 3, &want[2]),
            1e-15,
            &format!("exp_avg_sq (wd {wd})"),
        );
    }
}

#[test]
fn adam_in_f32_follows_f64() {
    let mut s32 = ParamStore::<f32>::new();
    let mut s64 = ParamStore::<f64>::new();
    let p32 = s32.add("p", Mat::from_fn(2, 3, |i, j| TORCH_P0[i * 3 + j] as f32));
    let p64 = s64.add("p", mat(2, 3, &TORCH_P0));
    let cfg = AdamConfig {
        lr: 0.01,
        beta1: 0.8,
        beta2: 0.95,
        eps: 1e-6,
        weight_decay: 0.1,
    };
    let (mut a32, mut a64) = (Adam::new(&s32, cfg), Adam::new(&s64, cfg));
    for g in &TORCH_GRADS {
        s32.grad_mut(p32)
            .copy_from(Mat::from_fn(2, 3, |i, j| g[i * 3 + j] as f32));
        s64.grad_mut(p64).copy_from(mat(2, 3, g));
        a32.step(&mut s32);
        a64.step(&mut s64);
    }
    let got = Mat::from_fn(2, 3, |i, j| s32.value(p32)[(i, j)] as f64);
    assert_close(&got, s64.value(p64), 1e-6, "f32 param");
}

#[test]
fn adam_defaults_are_pytorchs_and_configs_read_from_json() {
    let d = AdamConfig::default();
    assert_eq!(
        (d.lr, d.beta1, d.beta2, d.eps, d.weight_decay),
        (1e-3, 0.9, 0.999, 1e-8, 0.0)
    );
    let cfg: AdamConfig = serde_json::from_str(r#"{"lr": 1e-4}"#).unwrap();
    assert_eq!(
        cfg,
        AdamConfig {
            lr: 1e-4,
            ..AdamConfig::default()
        }
    );
    let err = serde_json::from_str::<AdamConfig>(r#"{"betas": [0.9, 0.99]}"#).unwrap_err();
    assert!(err.to_string().contains("betas"), "{err}");
}

#[test]
#[should_panic(expected = "beta1")]
fn adam_rejects_a_bad_beta() {
    let store = ParamStore::<f32>::new();
    Adam::new(
        &store,
        AdamConfig {
            beta1: 1.0,
            ..AdamConfig::default()
        },
    );
}

#[test]
fn adam_for_params_updates_only_its_parameters() {
    let mut store = ParamStore::<f64>::new();
    let a = store.add("a", mat(1, 2, &[1.0, 2.0]));
    let b = store.add("b", mat(1, 2, &[3.0, 4.0]));
    store.grad_mut(a).fill(1.0);
    store.grad_mut(b).fill(1.0);
    let mut adam = Adam::for_params(&store, [b], AdamConfig::default());
    assert_eq!(adam.params(), &[b]);
    adam.step(&mut store);
    assert_eq!(store.value(a), &mat(1, 2, &[1.0, 2.0]));
    assert!(store.value(b)[(0, 0)] < 3.0);
    // The gradients are the caller's to zero.
    assert_eq!(store.grad(b)[(0, 1)], 1.0);
}

#[test]
#[should_panic(expected = "listed twice")]
fn adam_rejects_a_parameter_listed_twice() {
    let mut store = ParamStore::<f64>::new();
    let a = store.add("a", Mat::zeros(1, 1));
    Adam::for_params(&store, [a, a], AdamConfig::default());
}

/// A store of two parameters and an Adam that has taken three steps on it.
fn trained() -> (ParamStore<f64>, Adam<f64>) {
    let mut store = ParamStore::<f64>::new();
    store.add("net.0.weight", mat(2, 3, &TORCH_P0));
    store.add("net.0.bias", mat(1, 2, &[0.1, -0.1]));
    let mut adam = Adam::new(
        &store,
        AdamConfig {
            weight_decay: 0.01,
            ..AdamConfig::default()
        },
    );
    for g in &TORCH_GRADS {
        set_grad(&mut store, "net.0.weight", &mat(2, 3, g));
        set_grad(&mut store, "net.0.bias", &mat(1, 2, &[g[0], g[4]]));
        adam.step(&mut store);
    }
    (store, adam)
}

#[test]
fn adam_state_round_trips_through_a_store_with_pytorch_names() {
    let (mut store, mut adam) = trained();
    let state = adam.export_state(&store);
    let names: Vec<&str> = state.ids().map(|id| state.name(id)).collect();
    assert_eq!(
        names,
        [
            "net.0.weight.exp_avg",
            "net.0.weight.exp_avg_sq",
            "net.0.bias.exp_avg",
            "net.0.bias.exp_avg_sq"
        ]
    );
    let (_, m, v) = adam.state();
    assert_eq!(
        state.value(state.id("net.0.bias.exp_avg_sq").unwrap()),
        &v[1]
    );
    assert_eq!(
        state.value(state.id("net.0.weight.exp_avg").unwrap()),
        &m[0]
    );

    // A fresh optimiser restored from the exported state continues exactly as the original.
    let mut copy = store.clone();
    let mut resumed = Adam::new(&copy, *adam.config());
    resumed.import_state(&copy, &state, adam.step_count());
    assert_eq!(resumed.step_count(), 3);
    for s in [&mut store, &mut copy] {
        set_grad(s, "net.0.weight", &mat(2, 3, &[0.3; 6]));
        set_grad(s, "net.0.bias", &mat(1, 2, &[-0.2, 0.4]));
    }
    adam.step(&mut store);
    resumed.step(&mut copy);
    for id in store.ids() {
        assert_eq!(store.value(id), copy.value(id), "{}", store.name(id));
    }

    // And through the plain accessors.
    let (t, m, v) = adam.state();
    let (m, v) = (m.to_vec(), v.to_vec());
    let mut other = Adam::new(&store, *adam.config());
    other.set_state(t, &m, &v);
    let (t2, m2, v2) = other.state();
    assert_eq!((t2, m2, v2), (t, &m[..], &v[..]));
}

#[test]
#[should_panic(expected = "wrong name")]
fn adam_import_rejects_a_state_of_another_network() {
    let (store, mut adam) = trained();
    let mut state = ParamStore::<f64>::new();
    state.add("other.weight.exp_avg", Mat::zeros(2, 3));
    state.add("other.weight.exp_avg_sq", Mat::zeros(2, 3));
    state.add("other.bias.exp_avg", Mat::zeros(1, 2));
    state.add("other.bias.exp_avg_sq", Mat::zeros(1, 2));
    adam.import_state(&store, &state, 1);
}

#[test]
fn adam_step_allocates_nothing() {
    let mut store = ParamStore::<f32>::new();
    let w = store.add(
        "w",
        Mat::from_fn(300, 200, |i, j| (i as f32 - j as f32) * 1e-3),
    );
    let b = store.add("b", Mat::zeros(1, 300));
    store.grad_mut(w).fill(0.5);
    store.grad_mut(b).fill(-0.25);
    let mut adam = Adam::new(
        &store,
        AdamConfig {
            weight_decay: 1e-4,
            ..AdamConfig::default()
        },
    );
    let ((), n) = alloc_count::on_this_thread(|| {
        for _ in 0..3 {
            adam.step(&mut store);
        }
    });
    assert_eq!(n, 0);
}

// ------------------------------------------------------------------ clipping

#[test]
fn clipping_scales_large_gradients_to_the_max_norm_as_pytorch() {
    // torch.nn.utils.clip_grad_norm_([a, b], 6.5) with grads [[3, 4]] and [[12]]: norm 13,
    // grads become [[1.4999998846153937, 1.9999998461538582]] and [[5.999999538461575]].
    let mut store = ParamStore::<f64>::new();
    let a = store.add("a", Mat::zeros(1, 2));
    let b = store.add("b", Mat::zeros(1, 1));
    store.grad_mut(a).copy_from(mat(1, 2, &[3.0, 4.0]));
    store.grad_mut(b).copy_from(mat(1, 1, &[12.0]));
    let norm = clip_grad_norm(&mut store, 6.5).unwrap();
    assert_eq!(norm, 13.0);
    // Within the factor's safety margin of 2 f64 ulps (4.4e-16 relative).
    assert_close(
        store.grad(a),
        &mat(1, 2, &[1.4999998846153937, 1.9999998461538582]),
        4e-15,
        "a",
    );
    assert_close(store.grad(b), &mat(1, 1, &[5.999999538461575]), 4e-15, "b");
    assert!(grad_norm(&store) <= 6.5);
}

#[test]
fn clipping_gives_a_norm_at_most_max_and_leaves_small_gradients_alone() {
    for &max in &[1e-3, 0.5, 10.0] {
        let mut store = ParamStore::<f32>::new();
        let w = store.add("w", Mat::zeros(40, 30));
        let b = store.add("b", Mat::zeros(1, 40));
        let gw = Mat::from_fn(40, 30, |i, j| ((i * 31 + j * 17) % 13) as f32 - 6.0);
        store.grad_mut(w).copy_from(&gw);
        store.grad_mut(b).fill(2.0);
        let before = grad_norm(&store);
        let norm = clip_grad_norm(&mut store, max).unwrap();
        assert_eq!(norm, before);
        let after = grad_norm(&store);
        assert!(after <= max, "max {max}: norm {after} after clipping");
        assert!(
            after > 0.999 * max,
            "max {max}: clipped too far, to {after}"
        );
        // Direction is kept: every entry is scaled by one factor.
        let k = store.grad(b)[(0, 0)] / 2.0;
        assert!((store.grad(w)[(3, 4)] - k * gw[(3, 4)]).abs() <= 1e-6 * gw[(3, 4)].abs());
    }
    // Below the limit nothing changes, to the bit.
    let mut store = ParamStore::<f32>::new();
    let w = store.add("w", Mat::zeros(3, 3));
    let g = Mat::from_fn(3, 3, |i, j| 0.1 * (i as f32) - 0.07 * (j as f32));
    store.grad_mut(w).copy_from(&g);
    let norm = clip_grad_norm(&mut store, 10.0).unwrap();
    assert!(norm < 10.0);
    assert_eq!(store.grad(w), &g);
}

#[test]
fn clipping_a_subset_touches_only_that_subset() {
    let mut store = ParamStore::<f64>::new();
    let a = store.add("a", Mat::zeros(1, 1));
    let b = store.add("b", Mat::zeros(1, 1));
    store.grad_mut(a).fill(100.0);
    store.grad_mut(b).fill(100.0);
    let norm = clip_grad_norm_of(&mut store, &[a], 1.0).unwrap();
    assert_eq!(norm, 100.0);
    assert!(store.grad(a)[(0, 0)] <= 1.0);
    assert_eq!(store.grad(b)[(0, 0)], 100.0);
}

#[test]
fn a_non_finite_gradient_norm_is_an_error_and_changes_nothing() {
    for bad in [f32::NAN, f32::INFINITY] {
        let mut store = ParamStore::<f32>::new();
        let w = store.add("w", Mat::zeros(2, 2));
        store.grad_mut(w).fill(3.0);
        store.grad_mut(w)[(1, 0)] = bad;
        let before = store.grad(w).clone();
        match clip_grad_norm(&mut store, 1.0) {
            Err(Error::NonFinite { what }) => assert!(what.contains("gradient norm"), "{what}"),
            other => panic!("expected NonFinite, got {other:?}"),
        }
        let same = (0..2)
            .all(|j| (0..2).all(|i| store.grad(w)[(i, j)].to_bits() == before[(i, j)].to_bits()));
        assert!(same, "the gradients were changed");
    }
}

// ------------------------------------------------------------------ Polyak

fn two_stores<T: Float>() -> (ParamStore<T>, ParamStore<T>) {
    let mut target = ParamStore::new();
    let mut online = ParamStore::new();
    target.add(
        "q.0.weight",
        Mat::from_fn(3, 2, |i, j| T::of(0.1 + i as f64 * 0.37 - j as f64 * 1.3)),
    );
    target.add(
        "q.0.bias",
        Mat::from_fn(1, 3, |_, j| T::of(j as f64 * 1e-3)),
    );
    online.add(
        "q.0.weight",
        Mat::from_fn(3, 2, |i, j| T::of(-0.7 + (i * j) as f64 * 0.11)),
    );
    online.add(
        "q.0.bias",
        Mat::from_fn(1, 3, |_, j| T::of(5.0 - j as f64 * 0.3)),
    );
    (target, online)
}

#[test]
fn polyak_with_tau_one_copies_and_tau_zero_keeps() {
    let (mut target, online) = two_stores::<f32>();
    let kept = target.clone();
    polyak_update(&mut target, &online, 0.0);
    for id in target.ids() {
        assert_eq!(target.value(id), kept.value(id));
    }
    polyak_update(&mut target, &online, 1.0);
    for id in target.ids() {
        assert_eq!(target.value(id), online.value(id));
    }
}

#[test]
fn polyak_moves_the_target_by_tau_of_the_gap() {
    for tau in [0.01, 0.3, 0.7] {
        let (mut target, online) = two_stores::<f32>();
        let before = target.clone();
        polyak_update(&mut target, &online, tau);
        for id in target.ids() {
            let (t, o, b) = (target.value(id), online.value(id), before.value(id));
            for j in 0..t.ncols() {
                for i in 0..t.nrows() {
                    let want = (1.0 - tau) * b[(i, j)] as f64 + tau * o[(i, j)] as f64;
                    assert!((t[(i, j)] as f64 - want).abs() < 1e-6, "tau {tau}");
                }
            }
        }
    }
}

#[test]
fn repeated_polyak_updates_converge_to_the_online_values() {
    // (1 − 0.01)^2000 ≈ 2e-9 of the initial gap (at most 6) remains. In f64: an f32 average
    // stalls about a hundred ulps short, where 0.01 of the gap rounds away.
    let (mut target, online) = two_stores::<f64>();
    for _ in 0..2000 {
        polyak_update(&mut target, &online, 0.01);
    }
    for id in target.ids() {
        let (t, o) = (target.value(id), online.value(id));
        assert!(
            (0..t.ncols()).all(|j| (0..t.nrows()).all(|i| (t[(i, j)] - o[(i, j)]).abs() < 2e-8))
        );
    }
}

#[test]
#[should_panic(expected = "differ in layout")]
fn polyak_rejects_stores_of_different_layouts() {
    let (mut target, _) = two_stores::<f32>();
    let mut other = ParamStore::new();
    other.add("q.0.weight", Mat::zeros(3, 2));
    other.add("q.0.bias", Mat::zeros(1, 4));
    polyak_update(&mut target, &other, 0.5);
}

#[test]
#[should_panic(expected = "outside [0, 1]")]
fn polyak_rejects_tau_outside_the_unit_interval() {
    let (mut target, online) = two_stores::<f32>();
    polyak_update(&mut target, &online, 1.5);
}
