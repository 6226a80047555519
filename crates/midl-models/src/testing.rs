//! Synthetic data from known, distinct dynamics for the tests: the toy's four wind regimes.

use midl_core::rng::{below, uniform, Rng, Seeds};
use midl_core::Float;

use crate::{Batch, Ensemble, EnsembleConfig, MemberConfig, WindMemberConfig};

/// The toy's winds `0.2·(sign x, sign y)` of quadrants I `(+,+)`, II `(−,+)`, III `(−,−)`,
/// IV `(+,−)`.
pub(crate) const WINDS: [[f64; 2]; 4] = [[0.2, 0.2], [-0.2, 0.2], [-0.2, -0.2], [0.2, -0.2]];

/// Fills `batch` with transitions `s' = s + a + w(s)`: `s` uniform in a quadrant of
/// `[-1, 1]²`, `a` uniform in `[-0.5, 0.5]²`. With `labelled`, row i comes from quadrant
/// `i % 4` and carries it as its skill, as in a run whose skills have specialised; otherwise
/// the quadrant is drawn uniformly and every row carries skill 0.
pub(crate) fn fill_quadrant_batch<T: Float>(batch: &mut Batch<T>, labelled: bool, rng: &mut Rng) {
    let n = batch.len();
    for i in 0..n {
        let q = if labelled { i % 4 } else { below(rng, 4) };
        let sign = [WINDS[q][0].signum(), WINDS[q][1].signum()];
        for j in 0..2 {
            let s = sign[j] * uniform(rng, 0.0, 1.0);
            let a = uniform(rng, -0.5, 0.5);
            batch.s[(i, j)] = T::of(s);
            batch.a[(i, j)] = T::of(a);
            batch.s_next[(i, j)] = T::of(s + a + WINDS[q][j]);
        }
        batch.z[i] = if labelled { q } else { 0 };
    }
}

/// A four-member wind ensemble in 2-D, drawn from `seed`.
pub(crate) fn wind_ensemble<T: Float>(seed: u64, sigma: f64) -> Ensemble<T> {
    let cfg = EnsembleConfig {
        sigma,
        member: MemberConfig::Wind(WindMemberConfig::default()),
        ..EnsembleConfig::default()
    };
    Ensemble::new(&cfg, 2, 2, &Seeds::new(seed).child("models")).unwrap()
}

/// The largest distance from a learned wind to the true wind it is matched with, under the best
/// one-to-one matching (brute force over the 24 permutations), and that matching.
pub(crate) fn wind_error(learned: &[[f64; 2]]) -> (f64, [usize; 4]) {
    let mut best = (f64::INFINITY, [0; 4]);
    for p in permutations() {
        let err = (0..4)
            .map(|k| {
                ((learned[k][0] - WINDS[p[k]][0]).powi(2)
                    + (learned[k][1] - WINDS[p[k]][1]).powi(2))
                .sqrt()
            })
            .fold(0.0, f64::max);
        if err < best.0 {
            best = (err, p);
        }
    }
    best
}

fn permutations() -> Vec<[usize; 4]> {
    let mut out = Vec::new();
    for a in 0..4 {
        for b in 0..4 {
            for c in 0..4 {
                for d in 0..4 {
                    let p = [a, b, c, d];
                    if (0..4).all(|i| (0..i).all(|j| p[i] != p[j])) {
                        out.push(p);
                    }
                }
            }
        }
    }
    out
}

/// Sets the wind members of `ensemble` to `winds` (the direction `v` to the wind itself).
pub(crate) fn set_winds<T: Float>(ensemble: &mut Ensemble<T>, winds: &[[f64; 2]]) {
    let ids: Vec<_> = ensemble.members().iter().map(|m| m.params()[0]).collect();
    for (id, w) in ids.into_iter().zip(winds) {
        let v = ensemble.store_mut().value_mut(id);
        v[(0, 0)] = T::of(w[0]);
        v[(0, 1)] = T::of(w[1]);
    }
}

/// A trainer of `ensemble` by the variant `matching`, with Adam as `optim` says.
pub(crate) fn trainer<T: Float>(
    matching: impl crate::Matching<T> + 'static,
    optim: &crate::OptimConfig,
    ensemble: &Ensemble<T>,
) -> crate::EnsembleTrainer<T> {
    crate::EnsembleTrainer::with_matching(Box::new(matching), optim, ensemble)
}

/// Runs `steps` updates of `matching` on fresh quadrant batches of `n` rows drawn from
/// `seeds.fork("data", 0)`; returns the final wind error and matching ([`wind_error`]).
pub(crate) fn train_on_quadrants<T: Float>(
    matching: &mut crate::EnsembleTrainer<T>,
    ensemble: &mut Ensemble<T>,
    labelled: bool,
    n: usize,
    steps: usize,
    seed: u64,
) -> (f64, [usize; 4]) {
    let mut batch = Batch::zeros(n, 2, 2);
    let mut rng = Seeds::new(seed).fork("data", 0);
    for _ in 0..steps {
        fill_quadrant_batch(&mut batch, labelled, &mut rng);
        matching.update(ensemble, &batch).unwrap();
    }
    wind_error(&ensemble.learned_winds().unwrap())
}
