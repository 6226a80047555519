//! TOLD with a gated latent ensemble: losses against a hand computation, learning on data it
//! can fit, every matching variant on two hidden modes of the latent dynamics, EM's re-seeding
//! of the latent members, checkpoints and snapshots, and `num_members = 1` as plain TD-MPC.

// The hand computations index rows and members as the equations do.
#![allow(clippy::needless_range_loop)]

use midl_core::checkpoint;
use midl_core::rng::{fill_normal, uniform, Seeds};
use midl_core::{Mat, ParamStore};
use midl_models::{
    Backbone, EmConfig, EnsembleConfig, GateConfig, MatchingConfig, MatchingSettings, OptimConfig,
    SequenceBatch, SharedConfig, SharedLoss, Told, ToldConfig,
};
use midl_plan::Rollout;

// ------------------------------------------------------------------ a hand evaluator in f64

/// `x·Wᵀ + b` of the linear layer `name` of `store`, in f64.
fn lin(store: &ParamStore<f32>, name: &str, x: &[Vec<f64>]) -> Vec<Vec<f64>> {
    let w = store.value(store.id(&format!("{name}.weight")).unwrap());
    let b = store.value(store.id(&format!("{name}.bias")).unwrap());
    x.iter()
        .map(|row| {
            (0..w.nrows())
                .map(|o| {
                    b[(0, o)] as f64
                        + (0..w.ncols())
                            .map(|i| w[(o, i)] as f64 * row[i])
                            .sum::<f64>()
                })
                .collect()
        })
        .collect()
}

fn elu(x: Vec<Vec<f64>>) -> Vec<Vec<f64>> {
    x.into_iter()
        .map(|r| {
            r.into_iter()
                .map(|v| if v > 0.0 { v } else { v.exp_m1() })
                .collect()
        })
        .collect()
}

fn map(x: Vec<Vec<f64>>, f: fn(f64) -> f64) -> Vec<Vec<f64>> {
    x.into_iter()
        .map(|r| r.into_iter().map(f).collect())
        .collect()
}

/// An ELU MLP with linear layers at `prefix.0`, `prefix.2`, ... (`layers` of them).
fn mlp(store: &ParamStore<f32>, prefix: &str, layers: usize, x: &[Vec<f64>]) -> Vec<Vec<f64>> {
    let mut h = x.to_vec();
    for k in 0..layers {
        h = lin(store, &format!("{prefix}.{}", 2 * k), &h);
        if k + 1 < layers {
            h = elu(h);
        }
    }
    h
}

/// TD-MPC's Q head `prefix`: Linear, LayerNorm, Tanh, Linear, ELU, Linear.
fn q(store: &ParamStore<f32>, prefix: &str, x: &[Vec<f64>]) -> Vec<f64> {
    let h = lin(store, &format!("{prefix}.0"), x);
    let g = store.value(store.id(&format!("{prefix}.1.weight")).unwrap());
    let s = store.value(store.id(&format!("{prefix}.1.bias")).unwrap());
    let h: Vec<Vec<f64>> = h
        .into_iter()
        .map(|r| {
            let n = r.len() as f64;
            let mean = r.iter().sum::<f64>() / n;
            let var = r.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
            r.iter()
                .enumerate()
                .map(|(j, v)| {
                    ((v - mean) / (var + 1e-5).sqrt() * g[(0, j)] as f64 + s[(0, j)] as f64).tanh()
                })
                .collect()
        })
        .collect();
    let h = elu(lin(store, &format!("{prefix}.3"), &h));
    lin(store, &format!("{prefix}.5"), &h)
        .into_iter()
        .map(|r| r[0])
        .collect()
}

fn cat(a: &[Vec<f64>], b: &[Vec<f64>]) -> Vec<Vec<f64>> {
    a.iter()
        .zip(b)
        .map(|(x, y)| x.iter().chain(y).copied().collect())
        .collect()
}

fn rows(m: &Mat<f32>, start: usize, n: usize) -> Vec<Vec<f64>> {
    (start..start + n)
        .map(|i| (0..m.ncols()).map(|j| m[(i, j)] as f64).collect())
        .collect()
}

/// The policy's deterministic action (`min_std = 0`): tanh of the MLP, clamped.
fn pi(store: &ParamStore<f32>, z: &[Vec<f64>]) -> Vec<Vec<f64>> {
    map(mlp(store, "pi", 3, z), |v| {
        v.tanh().clamp(-1.0 + 1e-6, 1.0 - 1e-6)
    })
}

/// Every parameter drawn from N(0, scale²) (the zero-initialised heads get values too).
fn randomize(store: &mut ParamStore<f32>, seed: u64, scale: f32) {
    let mut rng = Seeds::new(seed).fork("perturb", 0);
    let ids: Vec<_> = store.ids().collect();
    for id in ids {
        let v = store.value_mut(id);
        for j in 0..v.ncols() {
            let col = v.col_as_slice_mut(j);
            fill_normal(col, &mut rng);
            col.iter_mut().for_each(|x| *x *= scale);
        }
    }
}

fn random_batch(h: usize, b: usize, obs: usize, act: usize, seed: u64) -> SequenceBatch {
    let mut rng = Seeds::new(seed).fork("batch", 0);
    let mut batch = SequenceBatch::zeros(h, b, obs, act);
    for j in 0..obs {
        batch
            .obs
            .col_as_slice_mut(j)
            .iter_mut()
            .for_each(|x| *x = uniform(&mut rng, -1.0, 1.0));
    }
    for j in 0..act {
        batch
            .actions
            .col_as_slice_mut(j)
            .iter_mut()
            .for_each(|x| *x = uniform(&mut rng, -1.0, 1.0));
    }
    batch
        .rewards
        .iter_mut()
        .for_each(|x| *x = uniform(&mut rng, -1.0, 1.0));
    batch
}

/// A TOLD's configs: TD-MPC's own, the latent ensemble's and its matching.
#[derive(Clone, Debug)]
struct Setup {
    told: ToldConfig,
    ensemble: EnsembleConfig,
    matching: MatchingConfig,
    settings: MatchingSettings,
}

impl Setup {
    fn build(&self, obs_dim: usize, action_dim: usize, seeds: &Seeds) -> Told {
        self.try_build(obs_dim, action_dim, seeds).unwrap()
    }

    fn try_build(
        &self,
        obs_dim: usize,
        action_dim: usize,
        seeds: &Seeds,
    ) -> midl_models::Result<Told> {
        Told::new(
            &self.told,
            &self.ensemble,
            self.matching,
            &self.settings,
            obs_dim,
            action_dim,
            seeds,
        )
    }

    fn with(mut self, matching: MatchingConfig) -> Self {
        self.matching = matching;
        self
    }
}

fn tiny(num_members: usize) -> Setup {
    Setup {
        told: ToldConfig {
            latent_dim: 3,
            enc_dim: 5,
            mlp_dim: 6,
            horizon: 2,
            min_std: 0.0,
            ..ToldConfig::paper()
        },
        ensemble: EnsembleConfig {
            num_members,
            gate: GateConfig {
                hidden: vec![4],
                ..Default::default()
            },
            ..EnsembleConfig::told()
        },
        matching: MatchingConfig::Skill,
        settings: MatchingSettings {
            optim: OptimConfig {
                gate_logit_penalty: 0.01,
                ..OptimConfig::default()
            },
            ..MatchingSettings::default()
        },
    }
}

/// What [`hand_losses`] computes.
struct Hand {
    /// Batch means: consistency, reward, value; the gate's loss; the total.
    losses: [f64; 5],
    /// The PER priorities, one per sequence.
    priorities: Vec<f64>,
    /// The rollout's latents z_0 .. z_H, each `B` rows.
    zs: Vec<Vec<Vec<f64>>>,
}

/// The losses of reference §1.2 computed by hand in f64 from the parameters, for a model of
/// one or more members with `skill` matching (sequences of the exploration skill `z' = K`
/// rolled out by the gate's probabilities), `em` (every sequence by the posterior, the gate by
/// Eq. 29's reverse KL) or `shared` (`mixture`: the posterior and the cross-entropy gate;
/// `independent`: every member with weight 1/K, the gate by Eq. 28).
fn hand_losses(
    online: &ParamStore<f32>,
    target: &ParamStore<f32>,
    setup: &Setup,
    batch: &SequenceBatch,
) -> Hand {
    let cfg = &setup.told;
    let (sigma, penalty_coef) = (
        setup.ensemble.sigma,
        setup.settings.optim.gate_logit_penalty,
    );
    let (h, b, k, l) = (
        cfg.horizon,
        batch.batch_size(),
        setup.ensemble.num_members,
        cfg.latent_dim,
    );
    let matching = setup.matching;
    let mixture = setup.settings.shared.loss == SharedLoss::Mixture;
    let obs = |t: usize| rows(&batch.obs, t * b, b);
    let act = |t: usize| rows(&batch.actions, t * b, b);
    let member = |m: usize, x: &[Vec<f64>]| {
        let name = if k == 1 {
            "dynamics".to_string()
        } else {
            format!("dynamics.{m}")
        };
        mlp(online, &name, 3, x)
    };
    let mut z = mlp(online, "encoder", 2, &obs(0));
    let mut zs = vec![z.clone()];
    let (mut cons, mut rew, mut val) = (vec![0.0; b], vec![0.0; b], vec![0.0; b]);
    let mut priorities = vec![0.0; b];
    let (mut gate, mut penalty) = (0.0, 0.0);
    for t in 0..h {
        let rho = cfg.rho.powi(t as i32);
        let za = cat(&z, &act(t));
        let (q1, q2) = (q(online, "q1", &za), q(online, "q2", &za));
        let r_hat = mlp(online, "reward", 3, &za);
        let z_tgt = mlp(target, "encoder", 2, &obs(t + 1));
        let z_on = mlp(online, "encoder", 2, &obs(t + 1));
        let a_next = pi(online, &z_on);
        let x = cat(&z_on, &a_next);
        let (t1, t2) = (q(target, "q1", &x), q(target, "q2", &x));
        // The gate's probabilities on the real latent transition (h⁻(s_t), a_t), and Eq. 28.
        let mut probs = vec![vec![1.0; k]; b];
        let mut post = vec![vec![1.0; k]; b];
        if k > 1 {
            let zt = mlp(target, "encoder", 2, &obs(t));
            let x = cat(&zt, &act(t));
            let logits = mlp(online, "gate", 2, &x);
            let c = -0.5 / (sigma * sigma);
            for i in 0..b {
                let mx = logits[i].iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let s: f64 = logits[i].iter().map(|l| (l - mx).exp()).sum();
                let mut e = vec![0.0; k];
                for m in 0..k {
                    probs[i][m] = (logits[i][m] - mx).exp() / s;
                    let f = member(m, &x[i..i + 1]).remove(0);
                    e[m] = (0..l).map(|d| (f[d] - z_tgt[i][d]).powi(2)).sum();
                    penalty += penalty_coef * logits[i][m].powi(2) / (h * b) as f64;
                }
                // Eq. 30: p(k) ∝ q_θ(z'|z, a, k) q_ψ(k|z, a), with log q_θ = −e / 2σ² + const.
                let joint: Vec<f64> = (0..k).map(|m| c * e[m] + probs[i][m].ln()).collect();
                let jm = joint.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let js: f64 = joint.iter().map(|j| (j - jm).exp()).sum();
                for m in 0..k {
                    post[i][m] = (joint[m] - jm).exp() / js;
                    gate += match matching {
                        // Eq. 29 as written: KL(q_ψ ‖ p).
                        MatchingConfig::Em => probs[i][m] * (probs[i][m].ln() - post[i][m].ln()),
                        // The cross-entropy toward the posterior.
                        MatchingConfig::Shared if mixture => -post[i][m] * probs[i][m].ln(),
                        // Eq. 28.
                        _ => probs[i][m] * e[m],
                    } / (h * b) as f64;
                }
            }
        }
        let mut next = vec![vec![0.0; l]; b];
        for i in 0..b {
            let weights: Vec<f64> = if matching == MatchingConfig::Em
                || (matching == MatchingConfig::Shared && mixture)
            {
                post[i].clone()
            } else if matching == MatchingConfig::Shared {
                vec![1.0 / k as f64; k]
            } else if batch.skills[i] < k {
                (0..k)
                    .map(|m| f64::from(u8::from(m == batch.skills[i])))
                    .collect()
            } else {
                probs[i].clone()
            };
            let mut c = 0.0;
            for m in 0..k {
                let f = member(m, &za[i..i + 1]).remove(0);
                for d in 0..l {
                    next[i][d] += weights[m] * f[d];
                }
                c += weights[m] * (0..l).map(|d| (f[d] - z_tgt[i][d]).powi(2)).sum::<f64>()
                    / l as f64;
            }
            let r = batch.rewards[t * b + i] as f64;
            let y = r + cfg.discount * t1[i].min(t2[i]);
            cons[i] += rho * c;
            rew[i] += rho * (r_hat[i][0] - r).powi(2);
            val[i] += rho * ((q1[i] - y).powi(2) + (q2[i] - y).powi(2));
            priorities[i] += rho * ((q1[i] - y).abs() + (q2[i] - y).abs());
        }
        z = next;
        zs.push(z.clone());
    }
    let clamp = |v: f64| v.min(1e4);
    let mut total = 0.0;
    for i in 0..b {
        let w = batch.weights.get(i).map_or(1.0, |&w| w as f64);
        total += w
            * (cfg.consistency_coef * clamp(cons[i])
                + cfg.reward_coef * clamp(rew[i])
                + cfg.value_coef * clamp(val[i]));
    }
    total /= (b * h) as f64;
    total += cfg.gate_coef * (gate + penalty);
    let mean = |v: &[f64]| v.iter().sum::<f64>() / b as f64;
    Hand {
        losses: [mean(&cons), mean(&rew), mean(&val), gate, total],
        priorities,
        zs,
    }
}

fn close(a: f64, b: f64, what: &str) {
    assert!(
        (a - b).abs() <= 1e-4 * (1.0 + b.abs()),
        "{what}: update reports {a}, the hand computation gives {b}"
    );
}

#[test]
fn each_loss_matches_a_hand_computation() {
    let independent = MatchingSettings {
        shared: SharedConfig {
            loss: SharedLoss::Independent,
        },
        ..tiny(1).settings
    };
    for (k, matching, settings) in [
        (1, MatchingConfig::Skill, tiny(1).settings),
        (2, MatchingConfig::Skill, tiny(1).settings),
        (3, MatchingConfig::Skill, tiny(1).settings),
        (3, MatchingConfig::Em, tiny(1).settings),
        (3, MatchingConfig::Shared, tiny(1).settings),
        (2, MatchingConfig::Shared, independent.clone()),
    ] {
        let cfg = Setup {
            settings,
            ..tiny(k).with(matching)
        };
        let mut told = cfg.build(4, 2, &Seeds::new(1));
        // Random online and (different) target parameters, so that no head is zero.
        randomize(told.store_mut(), 10 + k as u64, 0.6);
        randomize(told.target_store_mut(), 20 + k as u64, 0.6);
        let mut batch = random_batch(2, 4, 4, 2, 3);
        batch.weights = vec![0.5, 2.0, 1.0, 0.25];
        // With three members, the last sequence is of the exploration skill z' = 3.
        batch.skills = match k {
            1 => vec![0; 4],
            2 => vec![0, 1, 1, 0],
            _ => vec![0, 2, 1, 3],
        };
        let before = told.store().clone();
        let target = told.target_store().clone();
        let hand = hand_losses(&before, &target, &cfg, &batch);
        let [cons, rew, val, gate, total] = hand.losses;
        let losses = told
            .update(&batch, &mut Seeds::new(0).fork("noise", 0))
            .unwrap();
        close(losses.consistency, cons, "consistency");
        close(losses.reward, rew, "reward");
        close(losses.value, val, "value");
        close(losses.gate, gate, "gate");
        close(losses.total, total, "total");
        for (i, (&p, &e)) in told.priorities().iter().zip(&hand.priorities).enumerate() {
            close(p as f64, e, &format!("priority {i}"));
        }
        assert!(losses.grad_norm > 0.0);

        // The policy loss: π before its step, the Qs after the model step, z_t of the rollout
        // under the parameters before the update.
        let after = told.store();
        let mut pi_loss = 0.0;
        for (t, z) in hand.zs.iter().enumerate() {
            let a = pi(&before, z);
            let x = cat(z, &a);
            let (q1, q2) = (q(after, "q1", &x), q(after, "q2", &x));
            let m = (0..z.len()).map(|i| q1[i].min(q2[i])).sum::<f64>() / z.len() as f64;
            pi_loss -= cfg.told.rho.powi(t as i32) * m;
        }
        close(losses.pi, pi_loss, "pi");
    }
}

#[test]
fn the_planning_rollout_matches_the_hand_computation() {
    let cfg = tiny(2);
    let mut told = cfg.build(4, 2, &Seeds::new(2));
    randomize(told.store_mut(), 5, 0.6);
    let z = Mat::from_fn(3, 3, |i, j| 0.3 * i as f32 - 0.2 * j as f32);
    let a = Mat::from_fn(3, 2, |i, j| 0.1 * (i + j) as f32 - 0.2);
    let (mut next, mut r) = (Mat::zeros(3, 3), vec![0.0; 3]);
    told.step(z.as_ref(), a.as_ref(), next.as_mut(), &mut r)
        .unwrap();
    let s = told.store().clone();
    let x = cat(&rows(&z, 0, 3), &rows(&a, 0, 3));
    let logits = mlp(&s, "gate", 2, &x);
    let r_hand = mlp(&s, "reward", 3, &x);
    for i in 0..3 {
        let mx = logits[i].iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let e: Vec<f64> = logits[i].iter().map(|l| (l - mx).exp()).collect();
        let sum: f64 = e.iter().sum();
        let f0 = mlp(&s, "dynamics.0", 3, &x[i..i + 1]).remove(0);
        let f1 = mlp(&s, "dynamics.1", 3, &x[i..i + 1]).remove(0);
        for d in 0..3 {
            let mean = (e[0] * f0[d] + e[1] * f1[d]) / sum;
            close(next[(i, d)] as f64, mean, "gated next latent");
        }
        close(r[i] as f64, r_hand[i][0], "reward");
    }
    let mut v = vec![0.0; 3];
    assert!(told.terminal_value(z.as_ref(), &mut v).unwrap());
    let za = cat(&rows(&z, 0, 3), &pi(&s, &rows(&z, 0, 3)));
    let (q1, q2) = (q(&s, "q1", &za), q(&s, "q2", &za));
    for i in 0..3 {
        close(v[i] as f64, q1[i].min(q2[i]), "terminal value");
    }
    let mut prior = Mat::zeros(3, 2);
    let mut rng = Seeds::new(0).fork("prior", 0);
    assert!(told
        .prior_action(z.as_ref(), prior.as_mut(), &mut rng)
        .unwrap());
    let mean = pi(&s, &rows(&z, 0, 3));
    for i in 0..3 {
        for j in 0..2 {
            let d = prior[(i, j)] as f64 - mean[i][j];
            assert!(
                d.abs() <= 0.3 + 1e-6 && prior[(i, j)].abs() < 1.0,
                "prior action noise {d}"
            );
        }
    }
}

// ------------------------------------------------------------------ sparse gating

/// 16 latent rows and actions that spread over the gate's regions.
fn planning_rows() -> (Mat<f32>, Mat<f32>) {
    let z = Mat::from_fn(16, 3, |i, j| ((i * 3 + j) as f32 * 0.77).sin() * 1.5);
    let a = Mat::from_fn(16, 2, |i, j| ((i * 5 + 2 * j) as f32 * 0.31).cos());
    (z, a)
}

/// One rollout step of `told`: the next latents and rewards.
fn step_of(told: &mut Told, z: &Mat<f32>, a: &Mat<f32>) -> (Mat<f32>, Vec<f32>) {
    let (mut next, mut r) = (Mat::zeros(z.nrows(), z.ncols()), vec![0.0; z.nrows()]);
    told.step(z.as_ref(), a.as_ref(), next.as_mut(), &mut r)
        .unwrap();
    (next, r)
}

/// The executed action and the final mean of two MPPI plan calls from `state` (the second
/// warm-started by the first), with the generator of a fixed seed.
fn plan_of(told: &mut Told, state: &[f32]) -> (Vec<f32>, Vec<f32>) {
    use midl_plan::{Mode, Mppi, MppiConfig, Planner};
    let config = MppiConfig {
        num_samples: 48,
        num_elites: 8,
        iterations: 2,
        horizon: 3,
        mixture_coef: 0.1,
        ..MppiConfig::tdmpc()
    };
    let mut mppi = Mppi::new(config, 3, 2).unwrap();
    let mut rng = Seeds::new(4).fork("plan", 0);
    let mut action = vec![0.0; 2];
    let mut actions = Vec::new();
    for _ in 0..2 {
        mppi.plan(state, told, &mut rng, Mode::Train, &mut action)
            .unwrap();
        actions.extend_from_slice(&action);
    }
    let m = mppi.mean();
    let mean = (0..m.nrows())
        .flat_map(|t| (0..m.ncols()).map(move |j| m[(t, j)]))
        .collect();
    (actions, mean)
}

#[test]
fn planning_through_every_member_by_top_k_is_the_dense_plan_bit_for_bit() {
    // With k = |Z| every row keeps every member: the weights are the dense softmax's
    // exponentials over the same sum in the same order, each member runs on all rows (the
    // same product, whose elements midl-core sums in one order whatever the other
    // dimensions), and the weighted predictions are added in member order as the dense step
    // adds them. So the bits are equal, not only close.
    let mut told = tiny(3).build(4, 2, &Seeds::new(2));
    randomize(told.store_mut(), 5, 0.6);
    let (z, a) = planning_rows();
    let dense = step_of(&mut told, &z, &a);
    let state = [0.3, -0.2, 0.5];
    let dense_plan = plan_of(&mut told, &state);
    told.set_plan_top_k(Some(3)).unwrap();
    assert_eq!(told.plan_top_k(), Some(3));
    assert_eq!(step_of(&mut told, &z, &a), dense);
    assert_eq!(plan_of(&mut told, &state), dense_plan);
    // And back: `None` is the dense step again.
    told.set_plan_top_k(None).unwrap();
    assert_eq!(step_of(&mut told, &z, &a), dense);
}

#[test]
fn with_a_one_hot_gate_planning_through_the_top_member_is_the_dense_plan() {
    let mut told = tiny(3).build(4, 2, &Seeds::new(2));
    randomize(told.store_mut(), 5, 0.6);
    // A gate so sharp that its softmax is one-hot in f32: the top logit leads the next by far
    // more than the 104 below which exp underflows to 0.
    for name in ["gate.2.weight", "gate.2.bias"] {
        let id = told.store().id(name).unwrap();
        let v = told.store_mut().value_mut(id);
        for j in 0..v.ncols() {
            v.col_as_slice_mut(j).iter_mut().for_each(|x| *x *= 1e4);
        }
    }
    let (z, a) = planning_rows();
    let x = cat(&rows(&z, 0, 16), &rows(&a, 0, 16));
    let logits = mlp(told.store(), "gate", 2, &x);
    let mut picked = std::collections::BTreeSet::new();
    for l in &logits {
        let mut sorted = l.clone();
        sorted.sort_by(|p, q| q.partial_cmp(p).unwrap());
        assert!(sorted[0] - sorted[1] > 200.0, "not one-hot: {l:?}");
        picked.insert(l.iter().position(|&v| v == sorted[0]).unwrap());
    }
    assert!(picked.len() > 1, "the rows must go to different members");
    // Dense: 1 · f_top + 0 · the others, which is f_top exactly. Top-1: f_top alone, computed
    // on the member's own rows, with the same bits (midl-core sums each product element and
    // maps each activation element the same way whatever the number of rows).
    let dense = step_of(&mut told, &z, &a);
    told.set_plan_top_k(Some(1)).unwrap();
    assert_eq!(step_of(&mut told, &z, &a), dense);
}

#[test]
fn the_top_k_step_is_the_renormalised_mixture_of_the_k_largest_members() {
    let mut told = tiny(3).build(4, 2, &Seeds::new(7));
    randomize(told.store_mut(), 8, 0.9);
    told.set_plan_top_k(Some(2)).unwrap();
    let (z, a) = planning_rows();
    let (next, r) = step_of(&mut told, &z, &a);
    let s = told.store().clone();
    let x = cat(&rows(&z, 0, 16), &rows(&a, 0, 16));
    let logits = mlp(&s, "gate", 2, &x);
    let r_hand = mlp(&s, "reward", 3, &x);
    let f: Vec<_> = (0..3)
        .map(|k| mlp(&s, &format!("dynamics.{k}"), 3, &x))
        .collect();
    let mut dropped_weight = 0.0f64;
    for i in 0..16 {
        let mut order: Vec<usize> = (0..3).collect();
        order.sort_by(|&p, &q| logits[i][q].partial_cmp(&logits[i][p]).unwrap());
        let kept = &order[..2];
        let e: Vec<f64> = (0..3).map(|k| logits[i][k].exp()).collect();
        let total: f64 = kept.iter().map(|&k| e[k]).sum();
        dropped_weight += e[order[2]] / e.iter().sum::<f64>();
        for d in 0..3 {
            let mean: f64 = kept.iter().map(|&k| e[k] / total * f[k][i][d]).sum();
            close(next[(i, d)] as f64, mean, "top-2 next latent");
        }
        close(r[i] as f64, r_hand[i][0], "reward");
    }
    // The gate is not one-hot here, so the test tells the renormalised top 2 from the dense
    // mixture.
    assert!(dropped_weight / 16.0 > 0.05, "{dropped_weight}");
}

#[test]
fn a_planning_top_k_out_of_range_is_refused_naming_the_key() {
    let mut told = tiny(3).build(4, 2, &Seeds::new(2));
    for bad in [0, 4] {
        let msg = told.set_plan_top_k(Some(bad)).unwrap_err().to_string();
        assert!(
            msg.starts_with(&format!(
                "invalid config value `finetune.plan_top_k` = {bad}:"
            )) && msg.contains("1..=3"),
            "{msg}"
        );
        assert_eq!(told.plan_top_k(), None, "a refused value changes nothing");
    }
    // One member has no gate; k = 1 is its one member.
    let mut single = tiny(1).build(4, 2, &Seeds::new(2));
    Backbone::set_plan_top_k(&mut single, Some(1)).unwrap();
    assert!(Backbone::set_plan_top_k(&mut single, Some(2)).is_err());
}

// ------------------------------------------------------------------ learning

/// A linear system `s' = 0.9 s + 0.3 a` in 2-D with the reward `r = s_0 − s_1²`, a function of
/// the state.
fn linear_system_batch(h: usize, b: usize, seed: u64) -> SequenceBatch {
    let mut rng = Seeds::new(seed).fork("linear", 0);
    let mut batch = SequenceBatch::zeros(h, b, 2, 2);
    for i in 0..b {
        let mut s = [
            uniform(&mut rng, -1.0f32, 1.0),
            uniform(&mut rng, -1.0, 1.0),
        ];
        for t in 0..=h {
            batch.obs[(t * b + i, 0)] = s[0];
            batch.obs[(t * b + i, 1)] = s[1];
            if t < h {
                let a = [
                    uniform(&mut rng, -1.0f32, 1.0),
                    uniform(&mut rng, -1.0, 1.0),
                ];
                batch.actions[(t * b + i, 0)] = a[0];
                batch.actions[(t * b + i, 1)] = a[1];
                batch.rewards[t * b + i] = s[0] - s[1] * s[1];
                s = [0.9 * s[0] + 0.3 * a[0], 0.9 * s[1] + 0.3 * a[1]];
            }
        }
    }
    batch
}

fn small(num_members: usize) -> Setup {
    Setup {
        told: ToldConfig {
            latent_dim: 8,
            enc_dim: 32,
            mlp_dim: 32,
            horizon: 3,
            ..ToldConfig::small()
        },
        ensemble: EnsembleConfig {
            num_members,
            ..EnsembleConfig::default()
        },
        matching: MatchingConfig::Skill,
        settings: MatchingSettings::default(),
    }
}

#[test]
fn every_loss_decreases_on_a_fixed_dataset() {
    for k in [1, 2] {
        let mut told = small(k).build(2, 2, &Seeds::new(4));
        let mut batch = linear_system_batch(3, 64, 5);
        batch.skills = (0..64).map(|i| i % k).collect();
        let mut rng = Seeds::new(4).fork("noise", 0);
        let first = told.update(&batch, &mut rng).unwrap();
        let mut last = first;
        for _ in 0..400 {
            last = told.update(&batch, &mut rng).unwrap();
        }
        assert!(
            last.reward < 0.05 * first.reward,
            "K={k}: reward loss {} -> {}",
            first.reward,
            last.reward
        );
        assert!(
            last.consistency < 0.5 * first.consistency,
            "K={k}: consistency {} -> {}",
            first.consistency,
            last.consistency
        );
        assert!(
            last.total < 0.5 * first.total,
            "K={k}: total {} -> {}",
            first.total,
            last.total
        );
        if k > 1 {
            assert!(
                last.gate < first.gate,
                "gate loss {} -> {}",
                first.gate,
                last.gate
            );
        }
    }
}

#[test]
fn q_learns_the_value_of_a_chain() {
    // A ring of N states visited in order whatever the action, reward 1 on leaving state 0:
    // every policy has Q(s, a) = V(s) = γ^((N − s) mod N) / (1 − γ^N).
    const N: usize = 4;
    let gamma = 0.8f64;
    let base = small(1);
    let cfg = ToldConfig {
        discount: gamma,
        tau: 0.1,
        target_update_every: 1,
        ..base.told.clone()
    };
    let (h, b) = (3, 32);
    let mut told = Setup {
        told: cfg.clone(),
        ..base
    }
    .build(N, 1, &Seeds::new(6));
    let mut batch = SequenceBatch::zeros(h, b, N, 1);
    let mut rng = Seeds::new(6).fork("chain", 0);
    for i in 0..b {
        let start = i % N;
        for t in 0..=h {
            let s = (start + t) % N;
            batch.obs[(t * b + i, s)] = 1.0;
            if t < h {
                batch.actions[(t * b + i, 0)] = uniform(&mut rng, -1.0f32, 1.0);
                batch.rewards[t * b + i] = if s == 0 { 1.0 } else { 0.0 };
            }
        }
    }
    let mut noise = Seeds::new(6).fork("noise", 0);
    for _ in 0..1500 {
        told.update(&batch, &mut noise).unwrap();
    }
    let obs = Mat::from_fn(N, N, |i, j| f32::from(u8::from(i == j)));
    let mut z = Mat::zeros(N, cfg.latent_dim);
    told.encode(obs.as_ref(), z.as_mut());
    let mut a = Mat::zeros(N, 1);
    told.pi(z.as_ref(), 0.0, a.as_mut(), &mut noise);
    let (mut q1, mut q2) = (vec![0.0; N], vec![0.0; N]);
    told.q(z.as_ref(), a.as_ref(), &mut q1, &mut q2);
    for s in 0..N {
        let v = gamma.powi(((N - s) % N) as i32) / (1.0 - gamma.powi(N as i32));
        for (name, q) in [("Q1", q1[s]), ("Q2", q2[s])] {
            assert!(
                (q as f64 - v).abs() < 0.1 * v,
                "{name}(s = {s}) = {q}, true value {v}"
            );
        }
    }
}

/// How far a mode moves the state in one step, and the half-width of the start box.
const MODE_STEP: f32 = 0.05;

/// Sequences of two hidden modes of the dynamics: mode 0 moves right, mode 1 left, `s' = s ±
/// (d, 0) + 0.2 d a` with `d` = [`MODE_STEP`], from a start uniform in `[−d, d]²`, with the
/// reward `r = s_0` (so that the latent keeps the direction in which the modes differ).
/// Sequence i follows mode i % 2 and, when `labelled`, carries it as its skill; otherwise every
/// skill is 0. The states stay within a small box, where a member is close to a constant
/// offset (as the toy's winds): no function of `(s, a)` tells the modes apart at the start,
/// and a member that fits both predicts their mean.
fn two_mode_batch(h: usize, b: usize, labelled: bool, seed: u64) -> SequenceBatch {
    let d = MODE_STEP;
    let mut rng = Seeds::new(seed).fork("modes", 0);
    let mut batch = SequenceBatch::zeros(h, b, 2, 1);
    for i in 0..b {
        let mode = i % 2;
        batch.skills[i] = if labelled { mode } else { 0 };
        let mut s = [uniform(&mut rng, -d, d), uniform(&mut rng, -d, d)];
        for t in 0..=h {
            batch.obs[(t * b + i, 0)] = s[0];
            batch.obs[(t * b + i, 1)] = s[1];
            if t < h {
                let a = uniform(&mut rng, -1.0f32, 1.0);
                batch.actions[(t * b + i, 0)] = a;
                batch.rewards[t * b + i] = s[0];
                let dir = if mode == 0 { d } else { -d };
                s = [s[0] + dir + 0.2 * d * a, s[1]];
            }
        }
    }
    batch
}

/// Each latent member's mean squared error on fresh transitions of each mode (every step of
/// sequences of horizon 3), through the model's encoder: `err[member][mode]`.
fn mode_errors(told: &mut Told) -> Vec<[f64; 2]> {
    let (h, b, l, k) = (3, 64, told.latent_dim(), told.num_members());
    let test = two_mode_batch(h, b, true, 999);
    let n = h * b;
    let (mut z, mut z1) = (Mat::zeros(n, l), Mat::zeros(n, l));
    told.encode(test.obs.as_ref().subrows(0, n), z.as_mut());
    told.encode(test.obs.as_ref().subrows(b, n), z1.as_mut());
    let store = told.store().clone();
    let mut err = vec![[0.0f64; 2]; k];
    for (m, e_m) in err.iter_mut().enumerate() {
        for r in 0..n {
            let x: Vec<f64> = (0..l)
                .map(|d| z[(r, d)] as f64)
                .chain([test.actions[(r, 0)] as f64])
                .collect();
            let f = mlp(&store, &format!("dynamics.{m}"), 3, &[x]).remove(0);
            let e: f64 = (0..l).map(|d| (f[d] - z1[(r, d)] as f64).powi(2)).sum();
            e_m[test.skills[r % b]] += e / (n / 2) as f64;
        }
    }
    err
}

fn mean(xs: &[f64]) -> f64 {
    xs.iter().sum::<f64>() / xs.len() as f64
}

/// `steps` updates of `setup` on two-mode batches drawn from `seed`; the mean latent
/// log-likelihood of the first and the last 20 updates, and the members' errors by mode.
fn train_on_two_modes(
    setup: &Setup,
    labelled: bool,
    steps: usize,
    seed: u64,
) -> (f64, f64, Vec<[f64; 2]>) {
    let mut told = setup.build(2, 1, &Seeds::new(seed));
    let mut noise = Seeds::new(seed).fork("noise", 0);
    let mut lls = Vec::new();
    for step in 0..steps {
        let batch = two_mode_batch(3, 64, labelled, 100 + step as u64 % 8);
        let l = told.update(&batch, &mut noise).unwrap();
        for (v, what) in [
            (l.consistency, "consistency"),
            (l.reward, "reward"),
            (l.value, "value"),
            (l.gate, "gate"),
            (l.total, "total"),
            (l.pi, "pi"),
            (l.log_likelihood, "log-likelihood"),
        ] {
            assert!(v.is_finite(), "{:?}: {what} = {v}", setup.matching);
        }
        lls.push(l.log_likelihood);
    }
    let err = mode_errors(&mut told);
    (mean(&lls[..20]), mean(&lls[lls.len() - 20..]), err)
}

/// Two latent members with `σ = 0.01`, at the scale of the modes' squared errors in latent
/// space (about `1e-2` apart), and OT's `ε` scaled alike (its documented advice).
fn two_mode_setup(matching: MatchingConfig, settings: MatchingSettings) -> Setup {
    let mut setup = small(2).with(matching);
    setup.settings = settings;
    setup.settings.ot.epsilon = 1e-3;
    setup.ensemble.sigma = 0.01;
    setup
}

#[test]
fn every_variant_raises_the_latent_likelihood_and_separates_the_members_by_mode() {
    // Per-skill reads the modes from the skills; EM, OT and the shared mixture find them
    // without labels, from two seeds each. Either way each member must end on one mode: its
    // error there far below its error on the other.
    for (matching, labelled, seeds) in [
        (MatchingConfig::Skill, true, &[7][..]),
        (MatchingConfig::Em, false, &[7, 8][..]),
        (MatchingConfig::Ot, false, &[7, 8][..]),
        (MatchingConfig::Shared, false, &[7, 8][..]),
    ] {
        for &seed in seeds {
            let setup = two_mode_setup(matching, MatchingSettings::default());
            let (first, last, err) = train_on_two_modes(&setup, labelled, 600, seed);
            assert!(
                last > first + 10.0,
                "{matching:?}, seed {seed}: latent log-likelihood {first} -> {last}"
            );
            // The member that fits mode 0 best.
            let p = usize::from(err[1][0] < err[0][0]);
            if labelled {
                assert_eq!(
                    p, 0,
                    "{matching:?}: member z must take skill z's mode, {err:?}"
                );
            }
            assert!(
                err[p][0] < 0.25 * err[p][1] && err[1 - p][1] < 0.25 * err[1 - p][0],
                "{matching:?}, seed {seed}: the members did not separate, \
                 err[member][mode] = {err:?}"
            );
        }
    }
}

#[test]
fn skill_matching_separates_the_members_by_region_and_the_gate_learns_the_regions() {
    // Skill 0 moves right, skill 1 moves up, each in its own half plane: the members must
    // learn different dynamics, and the gate must tell the halves apart.
    let (h, b) = (3, 64);
    let make = |seed: u64| {
        let mut rng = Seeds::new(seed).fork("two", 0);
        let mut batch = SequenceBatch::zeros(h, b, 2, 1);
        for i in 0..b {
            let z = i % 2;
            batch.skills[i] = z;
            let mut s = if z == 0 {
                [
                    uniform(&mut rng, -1.5f32, -0.9),
                    uniform(&mut rng, -0.5, 0.5),
                ]
            } else {
                [uniform(&mut rng, 0.9f32, 1.5), uniform(&mut rng, -0.5, 0.5)]
            };
            for t in 0..=h {
                batch.obs[(t * b + i, 0)] = s[0];
                batch.obs[(t * b + i, 1)] = s[1];
                if t < h {
                    let a = uniform(&mut rng, -1.0f32, 1.0);
                    batch.actions[(t * b + i, 0)] = a;
                    s = if z == 0 {
                        [s[0] + 0.1 + 0.05 * a, s[1]]
                    } else {
                        [s[0], s[1] + 0.1 + 0.05 * a]
                    };
                }
            }
        }
        batch
    };
    let cfg = small(2).with(MatchingConfig::Skill);
    let mut told = cfg.build(2, 1, &Seeds::new(7));
    let mut noise = Seeds::new(7).fork("noise", 0);
    for step in 0..600 {
        told.update(&make(100 + step % 8), &mut noise).unwrap();
    }
    // Fresh transitions of each skill, through each member and the gate.
    let test = make(999);
    let l = cfg.told.latent_dim;
    let mut z = Mat::zeros(b, l);
    let mut z1 = Mat::zeros(b, l);
    told.encode(test.obs.as_ref().subrows(0, b), z.as_mut());
    told.encode(test.obs.as_ref().subrows(b, b), z1.as_mut());
    let a = test.actions.as_ref().subrows(0, b);
    let mut err = [[0.0f64; 2]; 2]; // [skill][member]
    let store = told.store().clone();
    for m in 0..2 {
        for i in 0..b {
            let x: Vec<f64> = (0..l)
                .map(|d| z[(i, d)] as f64)
                .chain([a[(i, 0)] as f64])
                .collect();
            let f = mlp(&store, &format!("dynamics.{m}"), 3, &[x]).remove(0);
            let e: f64 = (0..l).map(|d| (f[d] - z1[(i, d)] as f64).powi(2)).sum();
            err[test.skills[i]][m] += e / (b / 2) as f64;
        }
    }
    for s in 0..2 {
        assert!(
            err[s][s] < 0.2 * err[s][1 - s],
            "skill {s}: own member's error {} vs the other's {}",
            err[s][s],
            err[s][1 - s]
        );
    }
    let mut right = 0;
    for i in 0..b {
        let x: Vec<f64> = (0..l)
            .map(|d| z[(i, d)] as f64)
            .chain([a[(i, 0)] as f64])
            .collect();
        let logits = mlp(&store, "gate", 2, &[x]).remove(0);
        let pick = usize::from(logits[1] > logits[0]);
        right += usize::from(pick == test.skills[i]);
    }
    assert!(
        right as f64 >= 0.95 * b as f64,
        "the gate picks the right member for {right} of {b}"
    );
}

#[test]
fn shared_independent_matching_fits_every_member_to_all_the_data() {
    // The members of `independent` learn from every row alike: neither takes a mode, and the
    // likelihood still rises as each fits the modes' mean.
    let settings = MatchingSettings {
        shared: SharedConfig {
            loss: SharedLoss::Independent,
        },
        ..MatchingSettings::default()
    };
    let setup = two_mode_setup(MatchingConfig::Shared, settings);
    let (first, last, err) = train_on_two_modes(&setup, false, 400, 7);
    assert!(
        last > first + 10.0,
        "latent log-likelihood {first} -> {last}"
    );
    for (m, e) in err.iter().enumerate() {
        assert!(
            e[0] < 2.0 * e[1] && e[1] < 2.0 * e[0],
            "member {m} specialised: errors by mode {e:?}"
        );
    }
}

#[test]
fn every_matching_variant_runs_on_told_with_finite_losses() {
    // Three members, every skill and z' in the batch, each variant and table.
    let table = |f: fn(&mut MatchingSettings)| {
        let mut s = MatchingSettings::default();
        f(&mut s);
        s
    };
    for (matching, settings) in [
        (MatchingConfig::Skill, MatchingSettings::default()),
        (
            MatchingConfig::Skill,
            table(|s| s.skill.gate_on_exploration_rows = false),
        ),
        (MatchingConfig::Em, MatchingSettings::default()),
        (MatchingConfig::Em, table(|s| s.em.reverse_kl = false)),
        (
            MatchingConfig::Em,
            table(|s| {
                s.em.reseed_every = 7;
                s.em.reseed_min_gain = -1e9;
            }),
        ),
        (MatchingConfig::Ot, MatchingSettings::default()),
        (MatchingConfig::Shared, MatchingSettings::default()),
        (
            MatchingConfig::Shared,
            table(|s| s.shared.loss = SharedLoss::Independent),
        ),
    ] {
        let mut setup = small(3).with(matching);
        setup.settings = settings.clone();
        let mut told = setup.build(2, 2, &Seeds::new(5));
        let mut batch = linear_system_batch(3, 48, 5);
        batch.skills = (0..48).map(|i| i % 4).collect();
        let mut noise = Seeds::new(5).fork("noise", 0);
        let mut reseeds = 0;
        for _ in 0..30 {
            let l = told.update(&batch, &mut noise).unwrap();
            assert!(
                [
                    l.consistency,
                    l.reward,
                    l.value,
                    l.gate,
                    l.total,
                    l.pi,
                    l.log_likelihood
                ]
                .iter()
                .all(|v| v.is_finite()),
                "{matching:?} {settings:?}: {l:?}"
            );
            reseeds += l.reseeds;
        }
        assert_eq!(
            reseeds > 0,
            settings.em.reseed_every > 0 && matching == MatchingConfig::Em,
            "{matching:?}: {reseeds} re-seedings"
        );
        // The rollout weights: each row a share of one, and for OT the plan's member marginal.
        let w = told.rollout_weights();
        let (n, k) = (w.nrows(), w.ncols());
        assert_eq!((n, k), (3 * 48, 3));
        let tol = settings.ot.tolerance;
        for r in 0..n {
            let sum: f64 = (0..k).map(|m| w[(r, m)] as f64).sum();
            let slack = if matching == MatchingConfig::Ot {
                tol * n as f64
            } else {
                1e-5
            };
            assert!(
                (sum - 1.0).abs() <= slack,
                "{matching:?}: row {r} sums to {sum}"
            );
        }
        if matching == MatchingConfig::Ot {
            let off: f64 = (0..k)
                .map(|m| {
                    ((0..n).map(|r| w[(r, m)] as f64).sum::<f64>() / n as f64 - 1.0 / k as f64)
                        .abs()
                })
                .sum();
            assert!(off <= tol + 1e-5, "OT's member marginal is off by {off}");
        }
    }
}

// ------------------------------------------------------------------ structure

#[test]
fn parameters_round_trip_through_a_checkpoint() {
    let cfg = tiny(2);
    let mut told = cfg.build(4, 2, &Seeds::new(1));
    told.update(
        &random_batch(2, 4, 4, 2, 1),
        &mut Seeds::new(1).fork("n", 0),
    )
    .unwrap();
    let names: Vec<&str> = told.store().ids().map(|id| told.store().name(id)).collect();
    for name in [
        "encoder.0.weight",
        "encoder.2.bias",
        "q1.0.weight",
        "q1.1.weight",
        "q1.3.weight",
        "q2.5.bias",
        "dynamics.0.0.weight",
        "dynamics.1.4.weight",
        "gate.0.weight",
        "gate.2.bias",
        "reward.4.weight",
        "pi.4.bias",
    ] {
        assert!(names.contains(&name), "no parameter {name} in {names:?}");
    }
    let dir = std::env::temp_dir().join(format!("midl-told-ckpt-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let meta = Default::default();
    checkpoint::save(told.store(), dir.join("online.safetensors"), &meta).unwrap();
    checkpoint::save(told.target_store(), dir.join("target.safetensors"), &meta).unwrap();
    let mut other = cfg.build(4, 2, &Seeds::new(99));
    let z = Mat::from_fn(5, 3, |i, j| (i as f32 - 2.0) * 0.4 + j as f32 * 0.1);
    let a = Mat::from_fn(5, 2, |i, j| 0.2 * i as f32 - 0.3 * j as f32);
    let outputs = |m: &mut Told| {
        let (mut next, mut r, mut v) = (Mat::zeros(5, 3), vec![0.0; 5], vec![0.0; 5]);
        m.step(z.as_ref(), a.as_ref(), next.as_mut(), &mut r)
            .unwrap();
        m.terminal_value(z.as_ref(), &mut v).unwrap();
        (next, r, v)
    };
    assert_ne!(outputs(&mut other), outputs(&mut told));
    checkpoint::load(other.store_mut(), dir.join("online.safetensors")).unwrap();
    checkpoint::load(other.target_store_mut(), dir.join("target.safetensors")).unwrap();
    assert_eq!(outputs(&mut other), outputs(&mut told));
    for id in told.target_store().ids() {
        assert_eq!(
            told.target_store().value(id),
            other.target_store().value(id)
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn one_member_is_plain_tdmpc_without_a_gate() {
    let one = small(1).build(2, 2, &Seeds::new(3));
    let names: Vec<String> = one
        .store()
        .ids()
        .map(|id| one.store().name(id).to_string())
        .collect();
    assert!(names.iter().all(|n| !n.starts_with("gate")), "{names:?}");
    assert!(
        names.contains(&"dynamics.0.weight".to_string()),
        "{names:?}"
    );
    let prefixes = ["encoder.", "dynamics.", "reward.", "q1.", "q2.", "pi."];
    assert!(
        names
            .iter()
            .all(|n| prefixes.iter().any(|p| n.starts_with(p))),
        "{names:?}"
    );

    // A 2-member ensemble whose sequences all carry skill 0, with the gate's loss switched off,
    // trains member 0 exactly as the single model trains its dynamics (same initial streams).
    let mut one = small(1).build(2, 2, &Seeds::new(3));
    let mut cfg2 = small(2);
    cfg2.told.gate_coef = 0.0;
    let mut two = cfg2.build(2, 2, &Seeds::new(3));
    let batch = linear_system_batch(3, 32, 2);
    let (mut r1, mut r2) = (Seeds::new(0).fork("n", 0), Seeds::new(0).fork("n", 0));
    for _ in 0..5 {
        let a = one.update(&batch, &mut r1).unwrap();
        let b = two.update(&batch, &mut r2).unwrap();
        for (x, y, what) in [
            (a.consistency, b.consistency, "consistency"),
            (a.reward, b.reward, "reward"),
            (a.value, b.value, "value"),
            (a.pi, b.pi, "pi"),
        ] {
            assert!(
                (x - y).abs() <= 1e-5 * (1.0 + x.abs()),
                "{what}: {x} vs {y}"
            );
        }
    }
}

#[test]
fn a_snapshot_restores_the_exact_learned_state() {
    // EM with re-seeding, so that the snapshot covers a model whose members were copied.
    let mut setup = small(3).with(MatchingConfig::Em);
    setup.settings.em = EmConfig {
        reseed_every: 3,
        reseed_min_gain: -1e9,
        ..EmConfig::default()
    };
    let mut a = setup.build(2, 2, &Seeds::new(1));
    let batch = linear_system_batch(3, 16, 4);
    let mut rng = Seeds::new(0).fork("noise", 0);
    for _ in 0..5 {
        a.update(&batch, &mut rng).unwrap();
    }
    let mut snap = Backbone::snapshot(&a);
    let mut b = setup.build(2, 2, &Seeds::new(42));
    Backbone::restore(&mut b, &mut snap).unwrap();
    snap.finish().unwrap();
    // Two updates each, the second re-seeding (the count continues from the snapshot's).
    for _ in 0..2 {
        let (mut ra, mut rb) = (rng.clone(), rng.clone());
        let la = a.update(&batch, &mut ra).unwrap();
        let lb = b.update(&batch, &mut rb).unwrap();
        assert_eq!(format!("{la:?}"), format!("{lb:?}"));
        rng = ra;
    }
    for (sa, sb) in [(a.store(), b.store()), (a.target_store(), b.target_store())] {
        for id in sa.ids() {
            assert_eq!(sa.value(id), sb.value(id), "{}", sa.name(id));
        }
    }
}

#[test]
fn em_reseeding_copies_a_latent_member_and_splits_its_gate_unit() {
    // A learning rate so small that the updates' Adam steps leave every value as it was, to
    // the comparison's tolerance: what changes is the re-seeding's doing.
    let mut setup = tiny(3).with(MatchingConfig::Em);
    setup.told.lr = 1e-20;
    setup.settings.em = EmConfig {
        reseed_every: 1,
        reseed_min_gain: -1e9,
        reseed_push: 0.5,
        ..EmConfig::default()
    };
    let mut told = setup.build(4, 2, &Seeds::new(1));
    randomize(told.store_mut(), 3, 0.6);
    let batch = random_batch(2, 8, 4, 2, 3);
    let mut rng = Seeds::new(0).fork("noise", 0);
    // The first update makes no check (no update done yet), the second re-seeds.
    assert_eq!(told.update(&batch, &mut rng).unwrap().reseeds, 0);
    let before = told.store().clone();
    assert_eq!(told.update(&batch, &mut rng).unwrap().reseeds, 1);
    let after = told.store().clone();
    let value = |s: &ParamStore<f32>, name: &str| s.value(s.id(name).unwrap()).clone();
    let same = |x: &Mat<f32>, y: &Mat<f32>| {
        (0..x.ncols()).all(|j| (0..x.nrows()).all(|i| (x[(i, j)] - y[(i, j)]).abs() < 1e-9))
    };
    let layers = ["0.weight", "0.bias", "2.weight", "2.bias", "4.weight"];
    // The merged member b is now a copy of the split member k, but for its output bias; k
    // itself kept its values there.
    let copies: Vec<(usize, usize)> = (0..3)
        .flat_map(|k| (0..3).map(move |b| (k, b)))
        .filter(|&(k, b)| {
            k != b
                && layers.iter().all(|p| {
                    let (kb, ka) = (format!("dynamics.{k}.{p}"), format!("dynamics.{b}.{p}"));
                    same(&value(&after, &ka), &value(&before, &kb))
                        && same(&value(&after, &kb), &value(&before, &kb))
                })
        })
        .collect();
    assert_eq!(
        copies.len(),
        1,
        "expected one copy of one member, found {copies:?}"
    );
    let (k, b) = copies[0];
    let third = 3 - k - b;
    for p in layers.iter().chain(&["4.bias"]) {
        let name = format!("dynamics.{third}.{p}");
        assert!(
            same(&value(&after, &name), &value(&before, &name)),
            "{name} moved"
        );
    }
    // Each copy's output bias moved toward its own cluster: apart, by push times the centres'
    // distance, which is not zero.
    let (bk, bb) = (
        value(&after, &format!("dynamics.{k}.4.bias")),
        value(&after, &format!("dynamics.{b}.4.bias")),
    );
    assert!(!same(&bk, &bb), "the copies' output biases must differ");
    // The gate: unit b is unit k's copy, both biases ln 2 below k's.
    let (gw, gb) = (value(&after, "gate.2.weight"), value(&after, "gate.2.bias"));
    let (gw0, gb0) = (
        value(&before, "gate.2.weight"),
        value(&before, "gate.2.bias"),
    );
    for j in 0..gw.ncols() {
        assert!((gw[(b, j)] - gw0[(k, j)]).abs() < 1e-6 && (gw[(k, j)] - gw0[(k, j)]).abs() < 1e-6);
    }
    let ln2 = std::f32::consts::LN_2;
    assert!((gb[(0, k)] - (gb0[(0, k)] - ln2)).abs() < 1e-6);
    assert!((gb[(0, b)] - gb[(0, k)]).abs() < 1e-6);
    assert!((gb[(0, third)] - gb0[(0, third)]).abs() < 1e-6);
    // The model Adam's moments of both copies were reset before this update's step, which
    // left m = (1 − β1) g and v = (1 − β2) g², so m²/v = 0.01/0.001 = 10 in every entry.
    let (opt, _) = told.optimizers();
    let (_, m, v) = opt.state();
    for (j, &id) in opt.params().iter().enumerate() {
        let name = told.store().name(id);
        let copy = name.starts_with(&format!("dynamics.{k}."))
            || name.starts_with(&format!("dynamics.{b}."));
        if !copy {
            continue;
        }
        for c in 0..m[j].ncols() {
            for r in 0..m[j].nrows() {
                let (mm, vv) = (m[j][(r, c)] as f64, v[j][(r, c)] as f64);
                if vv > 1e-30 {
                    assert!(
                        (mm * mm / vv - 10.0).abs() < 1e-2,
                        "{name}: m²/v = {}",
                        mm * mm / vv
                    );
                }
            }
        }
    }
}

#[test]
fn configs_validate_and_read_from_toml() {
    let p = ToldConfig::paper();
    assert_eq!(
        (p.latent_dim, p.enc_dim, p.mlp_dim, p.horizon),
        (50, 256, 1024, 5)
    );
    assert_eq!(
        (
            p.reward_coef,
            p.consistency_coef,
            p.value_coef,
            p.rho,
            p.tau,
            p.grad_clip
        ),
        (0.5, 2.0, 0.1, 0.5, 0.01, 10.0)
    );
    assert_eq!((p.target_update_every, p.lr), (2, 1e-3));
    let e = EnsembleConfig::told();
    assert_eq!(
        (e.num_members, e.gate.hidden.as_slice(), e.sigma),
        (4, &[256][..], std::f64::consts::FRAC_1_SQRT_2)
    );
    ToldConfig::small().validate().unwrap();
    let cfg: ToldConfig = toml::from_str("latent_dim = 16\n").unwrap();
    assert_eq!((cfg.latent_dim, cfg.mlp_dim), (16, 1024));
    for key in ["latent", "matching", "num_members", "sigma"] {
        let err = toml::from_str::<ToldConfig>(&format!("{key} = 1\n"))
            .unwrap_err()
            .to_string();
        assert!(err.contains(&format!("unknown field `{key}`")), "{err}");
    }
    let told = |f: fn(&mut ToldConfig)| {
        let mut s = tiny(2);
        f(&mut s.told);
        s
    };
    let ens = |f: fn(&mut EnsembleConfig)| {
        let mut s = tiny(2);
        f(&mut s.ensemble);
        s
    };
    let settings = |f: fn(&mut MatchingSettings)| {
        let mut s = tiny(2);
        f(&mut s.settings);
        s
    };
    for (setup, key) in [
        (told(|c| c.horizon = 0), "told.horizon"),
        (told(|c| c.rho = 0.0), "told.rho"),
        (told(|c| c.tau = 1.5), "told.tau"),
        (told(|c| c.lr = -1.0), "told.lr"),
        (ens(|c| c.num_members = 0), "ensemble.num_members"),
        (ens(|c| c.sigma = 0.0), "ensemble.sigma"),
        (ens(|c| c.gate.hidden = vec![0]), "ensemble.gate.hidden"),
        (
            ens(|c| c.member = midl_models::MemberConfig::Wind(Default::default())),
            "ensemble.member",
        ),
        (
            settings(|s| s.optim.member_lr = 1e-2),
            "matching_settings.optim.member_lr",
        ),
        (
            settings(|s| s.optim.gate_lr = 1e-2),
            "matching_settings.optim.gate_lr",
        ),
        (
            settings(|s| s.optim.gate_logit_penalty = -1.0),
            "matching_settings.optim.gate_logit_penalty",
        ),
        (
            settings(|s| s.ot.epsilon = 0.0),
            "matching_settings.ot.epsilon",
        ),
        (
            settings(|s| s.em.reseed_push = 2.0),
            "matching_settings.em.reseed_push",
        ),
    ] {
        let err = setup
            .try_build(2, 2, &Seeds::new(0))
            .unwrap_err()
            .to_string();
        assert!(err.contains(&format!("`{key}`")), "{key}: {err}");
    }
    // Every variant and EM's re-seeding are accepted.
    for matching in [
        MatchingConfig::Skill,
        MatchingConfig::Em,
        MatchingConfig::Ot,
        MatchingConfig::Shared,
    ] {
        let mut s = tiny(2).with(matching);
        s.settings.em.reseed_every = 10;
        s.try_build(2, 2, &Seeds::new(0)).unwrap();
    }
    let mut told = small(4).build(2, 2, &Seeds::new(0));
    let mut batch = SequenceBatch::zeros(3, 4, 2, 2);
    batch.skills[2] = 5;
    let err = told
        .update(&batch, &mut Seeds::new(0).fork("n", 0))
        .unwrap_err()
        .to_string();
    assert!(err.contains("batch row 2 has skill 5"), "{err}");
}

#[test]
fn transition_scores_match_a_hand_computation() {
    // Eq. 25's member log-densities, the gate's log-probabilities and Eq. 13's disagreement on
    // the target encoder's latents, against f64 by hand, for a gated ensemble and for one member.
    for k in [3usize, 1] {
        let mut setup = tiny(k);
        setup.ensemble.sigma = 0.7;
        let (cfg, sigma) = (setup.told.clone(), setup.ensemble.sigma);
        let (obs_dim, act_dim, n) = (4, 2, 5);
        let mut told = setup.build(obs_dim, act_dim, &Seeds::new(3));
        randomize(told.store_mut(), 11, 0.5);
        // The target's encoder differs from the online one, so the test sees which is read.
        randomize(told.target_store_mut(), 12, 0.5);
        let batch = random_batch(1, n, obs_dim, act_dim, 5);
        let obs = batch.obs.as_ref().subrows(0, n).to_owned();
        let next = batch.obs.as_ref().subrows(n, n).to_owned();
        let mut scores = midl_models::TransitionScores::default();
        told.score_transitions(
            obs.as_ref(),
            batch.actions.as_ref(),
            next.as_ref(),
            &mut scores,
        );

        let target = told.target_store();
        let z = mlp(target, "encoder", 2, &rows(&obs, 0, n));
        let zn = mlp(target, "encoder", 2, &rows(&next, 0, n));
        let za = cat(&z, &rows(&batch.actions, 0, n));
        let store = told.store();
        let preds: Vec<_> = (0..k)
            .map(|m| {
                let name = if k == 1 {
                    "dynamics".to_string()
                } else {
                    format!("dynamics.{m}")
                };
                mlp(store, &name, 3, &za)
            })
            .collect();
        let logits = (k > 1).then(|| mlp(store, "gate", 2, &za));
        let l = cfg.latent_dim as f64;
        let var = sigma * sigma;
        for i in 0..n {
            for m in 0..k {
                let sq: f64 = (0..cfg.latent_dim)
                    .map(|d| (preds[m][i][d] - zn[i][d]).powi(2))
                    .sum();
                let want = -0.5 * l * (2.0 * std::f64::consts::PI * var).ln() - sq / (2.0 * var);
                close(
                    scores.member_log_probs[(i, m)] as f64,
                    want,
                    "log-likelihood",
                );
                let lg = logits.as_ref().map_or(0.0, |g| {
                    let lse = g[i].iter().map(|v| v.exp()).sum::<f64>().ln();
                    g[i][m] - lse
                });
                close(scores.gate_log_probs[(i, m)] as f64, lg, "log gate");
            }
            let dis: f64 = (0..cfg.latent_dim)
                .map(|d| {
                    if k == 1 {
                        return 0.0;
                    }
                    let mean = preds.iter().map(|p| p[i][d]).sum::<f64>() / k as f64;
                    preds.iter().map(|p| (p[i][d] - mean).powi(2)).sum::<f64>() / (k - 1) as f64
                })
                .sum();
            close(scores.disagreement[i] as f64, dis, "disagreement");
        }
    }
}
