//! Layers, networks and initialisers: shapes and names as PyTorch has them, the initialisers'
//! distributions, the tape and no-tape forward passes agreeing, and gradient checks of whole
//! MLPs against central finite differences.

use midl_core::alloc_count::{self, Counting};
use midl_core::nn::{
    orthogonal, xavier_uniform, Activation, Init, LayerNorm, Linear, Mlp, MlpConfig, MlpWorkspace,
};
use midl_core::rng::{fill_normal, Rng, Seeds};
use midl_core::{Float, Mat, MatRef, ParamStore, Tape};
use proptest::prelude::*;

// ------------------------------------------------------------------ allocation counting

// Counts per thread: the other tests run on other threads.
#[global_allocator]
static GLOBAL: Counting = Counting;

// ------------------------------------------------------------------ helpers

fn rng(name: &str) -> Rng {
    Seeds::new(11).fork(name, 0)
}

fn normal_mat<T: Float>(rows: usize, cols: usize, rng: &mut Rng) -> Mat<T> {
    let mut v = vec![T::ZERO; rows * cols];
    fill_normal(&mut v, rng);
    Mat::from_fn(rows, cols, |i, j| v[i + j * rows])
}

fn max_abs_diff<T: Float>(a: MatRef<'_, T>, b: MatRef<'_, T>) -> f64 {
    assert_eq!((a.nrows(), a.ncols()), (b.nrows(), b.ncols()));
    let mut m = 0.0f64;
    for j in 0..a.ncols() {
        for i in 0..a.nrows() {
            m = m.max((a[(i, j)].to_f64() - b[(i, j)].to_f64()).abs());
        }
    }
    m
}

/// `WᵀW` when `W` is tall (or square), `WWᵀ` when wide.
fn gram(w: &Mat<f64>) -> Mat<f64> {
    if w.nrows() >= w.ncols() {
        w.transpose() * w
    } else {
        w * w.transpose()
    }
}

const ACTIVATIONS: [Activation; 7] = [
    Activation::Identity,
    Activation::Relu,
    Activation::Elu,
    Activation::Tanh,
    Activation::Sigmoid,
    Activation::Softplus,
    Activation::Mish,
];

// ------------------------------------------------------------------ initialisers

#[test]
fn orthogonal_init_gives_gain_squared_identity() {
    for &(rows, cols) in &[(8, 5), (5, 8), (6, 6), (1, 4), (4, 1), (64, 64)] {
        for &gain in &[1.0, 0.5, 2.0f64.sqrt()] {
            let w: Mat<f64> = orthogonal(rows, cols, gain, &mut rng("orthogonal"));
            assert_eq!((w.nrows(), w.ncols()), (rows, cols));
            let g = gram(&w);
            let k = rows.min(cols);
            let expected = Mat::from_fn(k, k, |i, j| if i == j { gain * gain } else { 0.0 });
            let err = max_abs_diff(g.as_ref(), expected.as_ref());
            assert!(
                err < 1e-12,
                "{rows}x{cols}, gain {gain}: Gram matrix off by {err:e}"
            );
        }
    }
    // The f32 weight is the f64 one rounded.
    let w: Mat<f32> = orthogonal(32, 16, 1.0, &mut rng("orthogonal"));
    let w = Mat::from_fn(32, 16, |i, j| w[(i, j)] as f64);
    let err = max_abs_diff(gram(&w).as_ref(), Mat::<f64>::identity(16, 16).as_ref());
    assert!(
        err < 1e-6,
        "f32 orthogonal weight: Gram matrix off by {err:e}"
    );
}

#[test]
fn orthogonal_init_is_sign_corrected_so_its_entries_have_mean_zero() {
    // Without the sign correction, Householder QR fixes the sign of each diagonal entry of R,
    // and the matching column of Q leans to one side: the mean of Q[0, 0] is then about ±0.6.
    // A Haar-distributed Q has every entry symmetric about zero; each entry of a 3x3 one has
    // standard deviation 1/√3, so 4000 draws give a standard error of 0.009.
    let mut r = rng("haar");
    let draws = 4000;
    let mut mean = Mat::<f64>::zeros(3, 3);
    for _ in 0..draws {
        let q: Mat<f64> = orthogonal(3, 3, 1.0, &mut r);
        mean += &q;
    }
    for j in 0..3 {
        for i in 0..3 {
            let m = mean[(i, j)] / draws as f64;
            assert!(m.abs() < 0.04, "mean of Q[{i}, {j}] is {m}, not about 0");
        }
    }
}

#[test]
fn xavier_uniform_stays_within_its_bound_and_fills_it() {
    let (rows, cols) = (40, 24);
    let bound = (6.0f64 / (rows + cols) as f64).sqrt();
    let w: Mat<f64> = xavier_uniform(rows, cols, &mut rng("xavier"));
    let mut max = 0.0f64;
    let mut sum = 0.0;
    for j in 0..cols {
        for i in 0..rows {
            let x = w[(i, j)];
            assert!(x.abs() < bound, "entry {x} outside ±{bound}");
            max = max.max(x.abs());
            sum += x;
        }
    }
    let n = (rows * cols) as f64;
    assert!(
        max > 0.98 * bound,
        "largest entry {max} does not reach the bound {bound}"
    );
    // The mean of n uniforms on ±a has standard error a/√(3n).
    assert!((sum / n).abs() < 4.0 * bound / (3.0 * n).sqrt());
    let (wl, bl) = Init::XavierUniform.linear::<f64, _>(rows, cols, &mut rng("xavier"));
    assert_eq!(wl, w, "Init::XavierUniform draws the same weight");
    assert!(
        bl.col_iter().all(|c| c[0] == 0.0),
        "Xavier leaves the bias at zero"
    );
}

#[test]
fn torch_default_and_zeros_init() {
    let (w, b) = Init::TorchDefault.linear::<f32, _>(30, 16, &mut rng("torch"));
    let bound = 0.25; // 1/√16
    assert_eq!(
        (w.nrows(), w.ncols(), b.nrows(), b.ncols()),
        (30, 16, 1, 30)
    );
    let all: Vec<f32> = (0..16)
        .flat_map(|j| (0..30).map(move |i| (i, j)))
        .map(|(i, j)| w[(i, j)])
        .collect();
    assert!(all.iter().all(|x| x.abs() < bound));
    assert!(all.iter().any(|x| x.abs() > 0.9 * bound));
    assert!((0..30).all(|j| b[(0, j)].abs() < bound) && (0..30).any(|j| b[(0, j)] != 0.0));

    let (w, b) = Init::Zeros.linear::<f32, _>(3, 2, &mut rng("zeros"));
    assert_eq!(w, Mat::<f32>::zeros(3, 2));
    assert_eq!(b, Mat::<f32>::zeros(1, 3));

    let (w, b) = Init::Orthogonal { gain: 1.0 }.linear::<f64, _>(5, 3, &mut rng("o"));
    let err = max_abs_diff(gram(&w).as_ref(), Mat::<f64>::identity(3, 3).as_ref());
    assert!(err < 1e-12);
    assert_eq!(b, Mat::<f64>::zeros(1, 5));
}

// ------------------------------------------------------------------ names, shapes, config

fn layout(store: &ParamStore<f32>) -> Vec<(String, (usize, usize))> {
    store
        .ids()
        .map(|id| {
            (
                store.name(id).to_string(),
                (store.value(id).nrows(), store.value(id).ncols()),
            )
        })
        .collect()
}

fn expected(items: &[(&str, (usize, usize))]) -> Vec<(String, (usize, usize))> {
    items.iter().map(|(n, s)| (n.to_string(), *s)).collect()
}

#[test]
fn mlp_names_and_shapes_follow_torch_sequential_numbering() {
    // nn.Sequential(Linear(2, 64), ELU(), Linear(64, 64), ELU(), Linear(64, 1))
    let mut store = ParamStore::<f32>::new();
    let mlp = Mlp::new(
        &mut store,
        "mlp",
        &MlpConfig::new(&[2, 64, 64, 1]),
        &mut rng("m"),
    );
    assert_eq!(
        layout(&store),
        expected(&[
            ("mlp.0.weight", (64, 2)),
            ("mlp.0.bias", (1, 64)),
            ("mlp.2.weight", (64, 64)),
            ("mlp.2.bias", (1, 64)),
            ("mlp.4.weight", (1, 64)),
            ("mlp.4.bias", (1, 1)),
        ])
    );
    assert_eq!(mlp.params(), store.ids().collect::<Vec<_>>());
    assert_eq!((mlp.in_dim(), mlp.out_dim()), (2, 1));

    // nn.Sequential(Linear(56, 32), LayerNorm(32), Tanh(), Linear(32, 16), LayerNorm(16),
    // Tanh(), Linear(16, 1)), with an empty prefix.
    let mut store = ParamStore::<f32>::new();
    let cfg = MlpConfig {
        layer_norm: true,
        activation: Activation::Tanh,
        ..MlpConfig::new(&[56, 32, 16, 1])
    };
    let mlp = Mlp::new(&mut store, "", &cfg, &mut rng("m"));
    assert_eq!(
        layout(&store),
        expected(&[
            ("0.weight", (32, 56)),
            ("0.bias", (1, 32)),
            ("1.weight", (1, 32)),
            ("1.bias", (1, 32)),
            ("3.weight", (16, 32)),
            ("3.bias", (1, 16)),
            ("4.weight", (1, 16)),
            ("4.bias", (1, 16)),
            ("6.weight", (1, 16)),
            ("6.bias", (1, 1)),
        ])
    );
    assert_eq!(mlp.params(), store.ids().collect::<Vec<_>>());
    assert_eq!(mlp.layer_norms().len(), 2);
    let ln = mlp.layer_norms()[0];
    assert!(
        (0..32).all(|j| store.value(ln.gain)[(0, j)] == 1.0 && store.value(ln.bias)[(0, j)] == 0.0)
    );
    assert_eq!(ln.eps, 1e-5);
}

#[test]
fn zero_last_layer_zeroes_only_the_last_linear() {
    let mut store = ParamStore::<f64>::new();
    let cfg = MlpConfig {
        zero_last_layer: true,
        ..MlpConfig::new(&[4, 8, 3])
    };
    let mlp = Mlp::new(&mut store, "q", &cfg, &mut rng("z"));
    let [first, last] = [mlp.linears()[0], mlp.linears()[1]];
    assert_eq!(store.value(last.weight), &Mat::<f64>::zeros(3, 8));
    assert_eq!(store.value(last.bias), &Mat::<f64>::zeros(1, 3));
    assert!(store
        .value(first.weight)
        .col_iter()
        .any(|c| c.iter().any(|&x| x != 0.0)));
}

#[test]
fn same_seed_same_network() {
    let cfg = MlpConfig::new(&[5, 7, 2]);
    let (mut a, mut b) = (ParamStore::<f32>::new(), ParamStore::<f32>::new());
    Mlp::new(&mut a, "m", &cfg, &mut rng("same"));
    Mlp::new(&mut b, "m", &cfg, &mut rng("same"));
    for id in a.ids() {
        assert_eq!(a.value(id), b.value(id));
    }
}

#[test]
#[should_panic(expected = "at least [in, out]")]
fn an_mlp_needs_two_widths() {
    Mlp::new(
        &mut ParamStore::<f32>::new(),
        "m",
        &MlpConfig::new(&[3]),
        &mut rng("p"),
    );
}

#[test]
fn mlp_config_reads_from_json_with_documented_defaults() {
    let cfg: MlpConfig = serde_json::from_str(r#"{"dims": [3, 8, 1]}"#).unwrap();
    assert_eq!(cfg, MlpConfig::new(&[3, 8, 1]));
    assert_eq!(cfg.activation, Activation::Elu);
    assert_eq!(cfg.output_activation, Activation::Identity);
    assert_eq!(cfg.init, Init::Orthogonal { gain: 1.0 });
    assert!(!cfg.layer_norm && !cfg.zero_last_layer);

    let cfg: MlpConfig = serde_json::from_str(
        r#"{"dims": [3, 1], "activation": "mish", "output_activation": "tanh",
            "init": {"orthogonal": {"gain": 2.0}}, "layer_norm": true}"#,
    )
    .unwrap();
    assert_eq!(cfg.activation, Activation::Mish);
    assert_eq!(cfg.output_activation, Activation::Tanh);
    assert_eq!(cfg.init, Init::Orthogonal { gain: 2.0 });
    let cfg: MlpConfig =
        serde_json::from_str(r#"{"dims": [3, 1], "init": "torch_default"}"#).unwrap();
    assert_eq!(cfg.init, Init::TorchDefault);

    let err =
        serde_json::from_str::<MlpConfig>(r#"{"dims": [3, 1], "activaton": "elu"}"#).unwrap_err();
    assert!(err.to_string().contains("activaton"), "{err}");
    assert!(
        serde_json::from_str::<MlpConfig>(r#"{"dims": [3, 1], "activation": "gelu"}"#).is_err()
    );
    assert!(
        serde_json::from_str::<MlpConfig>(r#"{"activation": "elu"}"#).is_err(),
        "dims has no default"
    );
    let names: Vec<String> = ACTIVATIONS
        .iter()
        .map(|a| serde_json::to_string(a).unwrap())
        .collect();
    assert_eq!(
        names,
        [
            "\"identity\"",
            "\"relu\"",
            "\"elu\"",
            "\"tanh\"",
            "\"sigmoid\"",
            "\"softplus\"",
            "\"mish\""
        ]
    );
}

// ------------------------------------------------------------------ forward passes agree

fn tape_forward(mlp: &Mlp, store: &ParamStore<f32>, x: &Mat<f32>) -> Mat<f32> {
    let mut tape = Tape::new();
    let xv = tape.constant(x.as_ref());
    let y = mlp.forward(&mut tape, store, xv);
    tape.value(y).clone()
}

#[test]
fn mlp_forward_inference_equals_the_tape_forward() {
    let mut r = rng("fwd");
    let mut ws = MlpWorkspace::new();
    for act in ACTIVATIONS {
        for layer_norm in [false, true] {
            for out_act in [Activation::Identity, Activation::Tanh] {
                let cfg = MlpConfig {
                    activation: act,
                    layer_norm,
                    output_activation: out_act,
                    init: Init::TorchDefault,
                    ..MlpConfig::new(&[7, 33, 20, 5])
                };
                let mut store = ParamStore::<f32>::new();
                let mlp = Mlp::new(&mut store, "m", &cfg, &mut r);
                // 537 rows span two kernel chunks and a remainder.
                for batch in [1, 3, 537] {
                    let x: Mat<f32> = normal_mat(batch, 7, &mut r);
                    let expected = tape_forward(&mlp, &store, &x);
                    let got = mlp.forward_inference(&store, x.as_ref(), &mut ws);
                    // The same products, kernels and summation orders: equal to the bit.
                    let err = max_abs_diff(got, expected.as_ref());
                    assert!(err == 0.0, "{act:?}, layer norm {layer_norm}, {out_act:?}, batch {batch}: off by {err:e}");
                }
            }
        }
    }
}

#[test]
fn linear_layer_norm_and_activation_inference_equal_the_tape() {
    let mut r = rng("parts");
    let mut store = ParamStore::<f64>::new();
    let lin = Linear::new(&mut store, "l", 6, 9, Init::TorchDefault, &mut r);
    let ln = LayerNorm::new(&mut store, "n", 9);
    // Non-trivial gain and bias for the norm.
    *store.value_mut(ln.gain) = normal_mat(1, 9, &mut r);
    *store.value_mut(ln.bias) = normal_mat(1, 9, &mut r);
    let x: Mat<f64> = normal_mat(600, 6, &mut r);

    let mut tape = Tape::new();
    let xv = tape.constant(x.as_ref());
    let y = lin.forward(&mut tape, &store, xv);
    let z = ln.forward(&mut tape, &store, y);

    let mut y_inf = Mat::new();
    lin.forward_inference(&store, x.as_ref(), &mut y_inf, midl_core::Exec::SEQ);
    assert_eq!(y_inf, *tape.value(y));
    let (mut z_inf, mut stats) = (Mat::new(), Mat::new());
    ln.forward_inference(&store, y_inf.as_ref(), &mut z_inf, &mut stats);
    assert_eq!(z_inf, *tape.value(z));

    for act in ACTIVATIONS {
        let a = act.apply(&mut tape, z);
        let mut inplace = z_inf.clone();
        act.apply_inplace(&mut inplace);
        assert_eq!(inplace, *tape.value(a), "{act:?}");
    }
}

#[test]
fn forward_inference_allocates_nothing_after_the_first_call() {
    let mut r = rng("alloc");
    for layer_norm in [false, true] {
        let mut store = ParamStore::<f32>::new();
        let cfg = MlpConfig {
            layer_norm,
            ..MlpConfig::new(&[56, 256, 256, 50])
        };
        let mlp = Mlp::new(&mut store, "d", &cfg, &mut r);
        let big: Mat<f32> = normal_mat(537, 56, &mut r);
        let small: Mat<f32> = normal_mat(100, 56, &mut r);
        let mut ws = MlpWorkspace::new();
        let (first, n) = alloc_count::on_this_thread(|| {
            mlp.forward_inference(&store, big.as_ref(), &mut ws)
                .to_owned()
        });
        assert!(n > 0, "the counter sees the first call size the workspace");
        let ((ptr, again), n) = alloc_count::on_this_thread(|| {
            let ptr = mlp
                .forward_inference(&store, big.as_ref(), &mut ws)
                .as_ptr();
            let again = mlp
                .forward_inference(&store, small.as_ref(), &mut ws)
                .as_ptr();
            (ptr, again)
        });
        let (last, n_last) =
            alloc_count::on_this_thread(|| mlp.forward_inference(&store, big.as_ref(), &mut ws));
        assert_eq!(
            n + n_last,
            0,
            "layer norm {layer_norm}: forward_inference allocated"
        );
        assert_eq!(ptr, again);
        assert_eq!(
            last,
            first.as_ref(),
            "a reused workspace gives the same result"
        );
    }
}

// ------------------------------------------------------------------ gradient checks

/// `L = Σ (mlp(x) ⊙ r)` for a fixed random `r`, evaluated without a tape.
fn loss(mlp: &Mlp, store: &ParamStore<f64>, x: &Mat<f64>, r: &Mat<f64>) -> f64 {
    let mut ws = MlpWorkspace::new();
    let y = mlp.forward_inference(store, x.as_ref(), &mut ws);
    let mut s = 0.0;
    for j in 0..y.ncols() {
        for i in 0..y.nrows() {
            s += y[(i, j)] * r[(i, j)];
        }
    }
    s
}

/// Compares the tape's gradients of every parameter and of the input with central finite
/// differences; returns the worst error relative to `1 + |gradient|`.
fn gradient_check(cfg: &MlpConfig, batch: usize, seed: u64) -> f64 {
    let mut r = Seeds::new(seed).fork("gradcheck", 0);
    let mut store = ParamStore::<f64>::new();
    let mlp = Mlp::new(&mut store, "m", cfg, &mut r);
    // Layer norms start at gain 1, bias 0: perturb them so that their gradients are generic.
    for n in mlp.layer_norms() {
        *store.value_mut(n.gain) =
            Mat::from_fn(1, n.dim, |_, j| 1.0 + 0.3 * ((j as f64) * 1.7).sin());
        *store.value_mut(n.bias) = Mat::from_fn(1, n.dim, |_, j| 0.2 * ((j as f64) * 0.9).cos());
    }
    let x: Mat<f64> = normal_mat(batch, mlp.in_dim(), &mut r);
    let w: Mat<f64> = normal_mat(batch, mlp.out_dim(), &mut r);

    let mut tape = Tape::new();
    let xv = tape.input(x.as_ref());
    let y = mlp.forward(&mut tape, &store, xv);
    let wv = tape.constant(w.as_ref());
    let p = tape.mul(y, wv);
    let l = tape.sum(p);
    assert!((tape.scalar(l) - loss(&mlp, &store, &x, &w)).abs() < 1e-12);
    tape.backward(l);
    tape.accumulate_grads(&mut store);
    let dx = tape.grad(xv).unwrap().clone();

    let h = 1e-6;
    let mut worst = 0.0f64;
    for id in mlp.params() {
        let (rows, cols) = (store.value(id).nrows(), store.value(id).ncols());
        for j in 0..cols {
            for i in 0..rows {
                let orig = store.value(id)[(i, j)];
                store.value_mut(id)[(i, j)] = orig + h;
                let up = loss(&mlp, &store, &x, &w);
                store.value_mut(id)[(i, j)] = orig - h;
                let down = loss(&mlp, &store, &x, &w);
                store.value_mut(id)[(i, j)] = orig;
                let fd = (up - down) / (2.0 * h);
                let g = store.grad(id)[(i, j)];
                worst = worst.max((fd - g).abs() / (1.0 + g.abs()));
            }
        }
    }
    let mut xp = x.clone();
    for j in 0..x.ncols() {
        for i in 0..x.nrows() {
            xp[(i, j)] = x[(i, j)] + h;
            let up = loss(&mlp, &store, &xp, &w);
            xp[(i, j)] = x[(i, j)] - h;
            let down = loss(&mlp, &store, &xp, &w);
            xp[(i, j)] = x[(i, j)];
            let fd = (up - down) / (2.0 * h);
            worst = worst.max((fd - dx[(i, j)]).abs() / (1.0 + dx[(i, j)].abs()));
        }
    }
    worst
}

#[test]
fn mlp_gradients_match_finite_differences_with_and_without_layer_norm() {
    for layer_norm in [false, true] {
        for act in [Activation::Tanh, Activation::Elu, Activation::Mish] {
            let cfg = MlpConfig {
                activation: act,
                layer_norm,
                output_activation: Activation::Sigmoid,
                init: Init::TorchDefault,
                ..MlpConfig::new(&[4, 6, 5, 3])
            };
            let err = gradient_check(&cfg, 5, 1);
            assert!(
                err < 1e-7,
                "{act:?}, layer norm {layer_norm}: gradient off by {err:e}"
            );
        }
    }
}

fn smooth_activation() -> impl Strategy<Value = Activation> {
    prop_oneof![
        Just(Activation::Identity),
        Just(Activation::Elu),
        Just(Activation::Tanh),
        Just(Activation::Sigmoid),
        Just(Activation::Softplus),
        Just(Activation::Mish),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, ..ProptestConfig::default() })]

    #[test]
    fn random_mlps_pass_the_gradient_check(
        dims in proptest::collection::vec(1usize..6, 2..5),
        batch in 1usize..5,
        act in smooth_activation(),
        out_act in smooth_activation(),
        layer_norm in any::<bool>(),
        orthogonal_init in any::<bool>(),
        seed in 0u64..1000,
    ) {
        let init = if orthogonal_init { Init::Orthogonal { gain: 1.3 } } else { Init::TorchDefault };
        let cfg = MlpConfig { dims, activation: act, output_activation: out_act, layer_norm, init, zero_last_layer: false };
        let err = gradient_check(&cfg, batch, seed);
        prop_assert!(err < 1e-6, "{:?}: gradient off by {:e}", cfg, err);
    }
}
