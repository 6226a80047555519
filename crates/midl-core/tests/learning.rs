//! A learning test that can fail: an [`Mlp`] trained with [`Adam`] on the tape fits a smooth
//! 2-D regression target to a stated test error within a fixed number of steps.

use midl_core::nn::{Activation, Mlp, MlpConfig, MlpWorkspace};
use midl_core::optim::{clip_grad_norm, Adam, AdamConfig};
use midl_core::rng::{uniform, Rng, Seeds};
use midl_core::{Mat, ParamStore, Tape};

/// The target, `sin(x₁)·cos(x₂)`; its variance on `[−2, 2]²` is about 0.24, the error of
/// predicting zero.
fn target(x1: f32, x2: f32) -> f32 {
    x1.sin() * x2.cos()
}

/// `n` points uniform on `[−2, 2]²` and their targets.
fn dataset(n: usize, rng: &mut Rng) -> (Mat<f32>, Mat<f32>) {
    let x = Mat::from_fn(n, 2, |_, _| uniform(rng, -2.0f32, 2.0));
    let y = Mat::from_fn(n, 1, |i, _| target(x[(i, 0)], x[(i, 1)]));
    (x, y)
}

fn mse(pred: faer::MatRef<'_, f32>, y: &Mat<f32>) -> f64 {
    let n = y.nrows();
    (0..n)
        .map(|i| ((pred[(i, 0)] - y[(i, 0)]) as f64).powi(2))
        .sum::<f64>()
        / n as f64
}

#[test]
fn mlp_with_adam_fits_sin_times_cos() {
    // Measured: 1.2e-4 with this seed, 0.7e-4 to 2.9e-4 over six other seeds; the bound leaves
    // a margin of about 8 while still being 1/240 of the target's variance.
    const STEPS: usize = 2000;
    const TEST_MSE: f64 = 1e-3;
    let seeds = Seeds::new(2024);
    let (x, y) = dataset(512, &mut seeds.fork("train", 0));
    let (x_test, y_test) = dataset(1024, &mut seeds.fork("test", 0));

    let mut store = ParamStore::<f32>::new();
    let cfg = MlpConfig {
        activation: Activation::Tanh,
        ..MlpConfig::new(&[2, 64, 64, 1])
    };
    let mlp = Mlp::new(&mut store, "f", &cfg, &mut seeds.fork("init", 0));
    let mut adam = Adam::new(
        &store,
        AdamConfig {
            lr: 3e-3,
            ..AdamConfig::default()
        },
    );
    let mut ws = MlpWorkspace::new();
    let initial = mse(
        mlp.forward_inference(&store, x_test.as_ref(), &mut ws),
        &y_test,
    );

    // Full-batch steps: MSE loss on the tape, clipped as TD-MPC clips, one Adam step.
    let mut tape = Tape::new();
    let mut train_loss = f64::NAN;
    for _ in 0..STEPS {
        tape.clear();
        store.zero_grads();
        let xv = tape.constant(x.as_ref());
        let yv = tape.constant(y.as_ref());
        let pred = mlp.forward(&mut tape, &store, xv);
        let err = tape.sub(pred, yv);
        let sq = tape.square(err);
        let loss = tape.mean(sq);
        train_loss = tape.scalar(loss) as f64;
        tape.backward(loss);
        tape.accumulate_grads(&mut store);
        clip_grad_norm(&mut store, 10.0).expect("finite gradients");
        adam.step(&mut store);
    }

    let test = mse(
        mlp.forward_inference(&store, x_test.as_ref(), &mut ws),
        &y_test,
    );
    eprintln!("test MSE {initial:.4} at init, {test:.3e} after {STEPS} steps (last train loss {train_loss:.3e})");
    assert!(
        initial > 0.1,
        "the untrained network should be far off, test MSE {initial}"
    );
    assert!(
        test < TEST_MSE,
        "test MSE {test:.3e} after {STEPS} steps, wanted < {TEST_MSE:e}"
    );
}
