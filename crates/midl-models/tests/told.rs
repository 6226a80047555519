//! TOLD with a gated latent ensemble: losses against a hand computation, learning on data it
//! can fit, skill matching on two known latent dynamics, checkpoints, and `num_members = 1`
//! as plain TD-MPC.

// The hand computations index rows and members as the equations do.
#![allow(clippy::needless_range_loop)]

use midl_core::checkpoint;
use midl_core::rng::{fill_normal, uniform, Seeds};
use midl_core::{Mat, ParamStore};
use midl_models::{MatchingConfig, SequenceBatch, Told, ToldConfig};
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

fn tiny(num_members: usize) -> ToldConfig {
    ToldConfig {
        latent_dim: 3,
        enc_dim: 5,
        mlp_dim: 6,
        num_members,
        gate: midl_models::GateConfig {
            hidden: vec![4],
            ..Default::default()
        },
        horizon: 2,
        min_std: 0.0,
        gate_logit_penalty: 0.01,
        ..ToldConfig::paper()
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
/// rolled out by the gate's probabilities) or `em` (every sequence by the posterior).
fn hand_losses(
    online: &ParamStore<f32>,
    target: &ParamStore<f32>,
    cfg: &ToldConfig,
    batch: &SequenceBatch,
) -> Hand {
    let (h, b, k, l) = (
        cfg.horizon,
        batch.batch_size(),
        cfg.num_members,
        cfg.latent_dim,
    );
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
            let c = -0.5 / (cfg.sigma * cfg.sigma);
            for i in 0..b {
                let mx = logits[i].iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let s: f64 = logits[i].iter().map(|l| (l - mx).exp()).sum();
                let mut e = vec![0.0; k];
                for m in 0..k {
                    probs[i][m] = (logits[i][m] - mx).exp() / s;
                    let f = member(m, &x[i..i + 1]).remove(0);
                    e[m] = (0..l).map(|d| (f[d] - z_tgt[i][d]).powi(2)).sum();
                    penalty += cfg.gate_logit_penalty * logits[i][m].powi(2) / (h * b) as f64;
                }
                // Eq. 30: p(k) ∝ q_θ(z'|z, a, k) q_ψ(k|z, a), with log q_θ = −e / 2σ² + const.
                let joint: Vec<f64> = (0..k).map(|m| c * e[m] + probs[i][m].ln()).collect();
                let jm = joint.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let js: f64 = joint.iter().map(|j| (j - jm).exp()).sum();
                for m in 0..k {
                    post[i][m] = (joint[m] - jm).exp() / js;
                    gate += match cfg.matching {
                        // Eq. 29 as written: KL(q_ψ ‖ p).
                        MatchingConfig::Em => probs[i][m] * (probs[i][m].ln() - post[i][m].ln()),
                        // Eq. 28.
                        _ => probs[i][m] * e[m],
                    } / (h * b) as f64;
                }
            }
        }
        let mut next = vec![vec![0.0; l]; b];
        for i in 0..b {
            let weights: Vec<f64> = if cfg.matching == MatchingConfig::Em {
                post[i].clone()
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
    for (k, matching) in [
        (1, MatchingConfig::Skill),
        (2, MatchingConfig::Skill),
        (3, MatchingConfig::Skill),
        (3, MatchingConfig::Em),
    ] {
        let cfg = ToldConfig {
            matching,
            ..tiny(k)
        };
        let mut told = Told::new(&cfg, 4, 2, &Seeds::new(1)).unwrap();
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
            pi_loss -= cfg.rho.powi(t as i32) * m;
        }
        close(losses.pi, pi_loss, "pi");
    }
}

#[test]
fn the_planning_rollout_matches_the_hand_computation() {
    let cfg = tiny(2);
    let mut told = Told::new(&cfg, 4, 2, &Seeds::new(2)).unwrap();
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

fn small(num_members: usize) -> ToldConfig {
    ToldConfig {
        latent_dim: 8,
        enc_dim: 32,
        mlp_dim: 32,
        num_members,
        horizon: 3,
        ..ToldConfig::small()
    }
}

#[test]
fn every_loss_decreases_on_a_fixed_dataset() {
    for k in [1, 2] {
        let mut told = Told::new(&small(k), 2, 2, &Seeds::new(4)).unwrap();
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
    let cfg = ToldConfig {
        discount: gamma,
        tau: 0.1,
        target_update_every: 1,
        ..small(1)
    };
    let (h, b) = (3, 32);
    let mut told = Told::new(&cfg, N, 1, &Seeds::new(6)).unwrap();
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

#[test]
fn skill_matching_assigns_members_to_two_latent_dynamics() {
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
    let cfg = ToldConfig {
        matching: MatchingConfig::Skill,
        ..small(2)
    };
    let mut told = Told::new(&cfg, 2, 1, &Seeds::new(7)).unwrap();
    let mut noise = Seeds::new(7).fork("noise", 0);
    for step in 0..600 {
        told.update(&make(100 + step % 8), &mut noise).unwrap();
    }
    // Fresh transitions of each skill, through each member and the gate.
    let test = make(999);
    let l = cfg.latent_dim;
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
fn em_matching_trains_without_labels_and_lowers_its_losses() {
    let cfg = ToldConfig {
        matching: MatchingConfig::Em,
        ..small(2)
    };
    let mut told = Told::new(&cfg, 2, 2, &Seeds::new(8)).unwrap();
    let batch = linear_system_batch(3, 64, 9);
    let mut rng = Seeds::new(8).fork("noise", 0);
    let first = told.update(&batch, &mut rng).unwrap();
    let mut last = first;
    for _ in 0..300 {
        last = told.update(&batch, &mut rng).unwrap();
    }
    assert!(
        last.consistency < 0.5 * first.consistency,
        "{first:?} -> {last:?}"
    );
    assert!(last.reward < 0.1 * first.reward, "{first:?} -> {last:?}");
}

// ------------------------------------------------------------------ structure

#[test]
fn parameters_round_trip_through_a_checkpoint() {
    let cfg = tiny(2);
    let mut told = Told::new(&cfg, 4, 2, &Seeds::new(1)).unwrap();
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
    let mut other = Told::new(&cfg, 4, 2, &Seeds::new(99)).unwrap();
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
    let one = Told::new(&small(1), 2, 2, &Seeds::new(3)).unwrap();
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
    let mut one = Told::new(&small(1), 2, 2, &Seeds::new(3)).unwrap();
    let cfg2 = ToldConfig {
        gate_coef: 0.0,
        ..small(2)
    };
    let mut two = Told::new(&cfg2, 2, 2, &Seeds::new(3)).unwrap();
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
fn configs_validate_and_read_from_toml() {
    let p = ToldConfig::paper();
    assert_eq!(
        (p.latent_dim, p.enc_dim, p.mlp_dim, p.num_members, p.horizon),
        (50, 256, 1024, 4, 5)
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
    ToldConfig::small().validate().unwrap();
    let cfg: ToldConfig = toml::from_str("latent_dim = 16\nmatching = \"em\"\n").unwrap();
    assert_eq!(
        (cfg.latent_dim, cfg.matching, cfg.mlp_dim),
        (16, MatchingConfig::Em, 1024)
    );
    let err = toml::from_str::<ToldConfig>("latent = 16\n")
        .unwrap_err()
        .to_string();
    assert!(err.contains("unknown field `latent`"), "{err}");
    for (cfg, key) in [
        (
            ToldConfig {
                horizon: 0,
                ..ToldConfig::small()
            },
            "told.horizon",
        ),
        (
            ToldConfig {
                rho: 0.0,
                ..ToldConfig::small()
            },
            "told.rho",
        ),
        (
            ToldConfig {
                tau: 1.5,
                ..ToldConfig::small()
            },
            "told.tau",
        ),
        (
            ToldConfig {
                matching: MatchingConfig::Ot,
                ..ToldConfig::small()
            },
            "told.matching",
        ),
        (
            ToldConfig {
                lr: -1.0,
                ..ToldConfig::small()
            },
            "told.lr",
        ),
    ] {
        let err = Told::new(&cfg, 2, 2, &Seeds::new(0))
            .unwrap_err()
            .to_string();
        assert!(err.contains(&format!("`{key}`")), "{err}");
    }
    let mut told = Told::new(&ToldConfig::small(), 2, 2, &Seeds::new(0)).unwrap();
    let mut batch = SequenceBatch::zeros(5, 4, 2, 2);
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
        let cfg = ToldConfig {
            sigma: 0.7,
            ..tiny(k)
        };
        let (obs_dim, act_dim, n) = (4, 2, 5);
        let mut told = Told::new(&cfg, obs_dim, act_dim, &Seeds::new(3)).unwrap();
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
        let var = cfg.sigma * cfg.sigma;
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
