//! The particle-based entropy estimate that APT, APS and CIC reward (URLB `utils.PBE`, cic
//! `compute_apt_reward`), written once: each point's distances to its `k` nearest neighbours
//! within the batch.

use faer::Accum;
use midl_core::gemm::matmul;
use midl_core::{Exec, Float, Mat, MatRef};
use serde::{Deserialize, Serialize};

use super::check_positive;
use crate::error::invalid;
use crate::Result;

/// What the neighbour distances are divided by before the clip.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum KnnNormalisation {
    /// Nothing (URLB's `icm_apt.yaml`: `knn_rms: false`).
    None,
    /// The running mean of the distances, URLB's `PBE` with `knn_rms` (`rms(x)[0]`, the mean
    /// `M`). The default.
    #[default]
    Mean,
    /// The running variance of the distances: cic's `compute_apt_reward` divides by `rms(x)[1]`,
    /// the variance `S` (named `moving_std` there).
    Variance,
}

/// Settings of a [`ParticleEntropy`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ParticleEntropyConfig {
    /// `k`, the neighbours of each point (its own distance 0 among them, as in URLB, whose
    /// source and target are the same batch); at least 1, and at most the batch (a smaller
    /// batch uses all its points). Default 12 (URLB `knn_k` of APS and APT).
    pub knn_k: usize,
    /// Average the `k` distances (default `true`, URLB `knn_avg`) or keep the `k`-th alone.
    pub knn_avg: bool,
    /// The normalisation. Default [`KnnNormalisation::Mean`] (URLB `knn_rms: true`).
    pub normalisation: KnnNormalisation,
    /// `c` of `max(d − c, 0)` after the normalisation; non-negative. Default `1e-4` (URLB
    /// `knn_clip` of APS).
    pub knn_clip: f64,
}

impl Default for ParticleEntropyConfig {
    fn default() -> Self {
        Self {
            knn_k: 12,
            knn_avg: true,
            normalisation: KnnNormalisation::Mean,
            knn_clip: 1e-4,
        }
    }
}

impl ParticleEntropyConfig {
    /// Checks every value; keys under `key`.
    pub fn validate(&self, key: &str) -> Result<()> {
        check_positive(&format!("{key}.knn_k"), self.knn_k)?;
        if !(self.knn_clip.is_finite() && self.knn_clip >= 0.0) {
            return Err(invalid(
                &format!("{key}.knn_clip"),
                self.knn_clip,
                "must be non-negative and finite",
            ));
        }
        Ok(())
    }
}

/// URLB's `utils.RMS`: a running mean `M` and variance `S` over every value seen, merged batch
/// by batch (Chan et al.'s parallel update with the batch's unbiased variance, as
/// `torch.var`), starting from `M = 0`, `S = 1` and a count of `1e-4`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RunningMeanVar {
    /// `M`.
    pub mean: f64,
    /// `S`.
    pub var: f64,
    /// The values seen, plus the initial `1e-4`.
    pub count: f64,
}

impl Default for RunningMeanVar {
    fn default() -> Self {
        Self {
            mean: 0.0,
            var: 1.0,
            count: 1e-4,
        }
    }
}

impl RunningMeanVar {
    /// Merges the batch `xs` (at least one value).
    pub fn update(&mut self, xs: impl Iterator<Item = f64> + Clone) {
        let (mut n, mut sum) = (0usize, 0.0);
        for x in xs.clone() {
            n += 1;
            sum += x;
        }
        if n == 0 {
            return;
        }
        let bs = n as f64;
        let mean = sum / bs;
        let var = if n > 1 {
            xs.map(|x| (x - mean) * (x - mean)).sum::<f64>() / (bs - 1.0)
        } else {
            f64::NAN
        };
        let delta = mean - self.mean;
        let total = self.count + bs;
        let new_mean = self.mean + delta * bs / total;
        let new_var =
            (self.var * self.count + var * bs + delta * delta * self.count * bs / total) / total;
        self.mean = new_mean;
        self.var = new_var;
        self.count = total;
    }
}

/// The particle-based entropy reward of a batch of representations `x_i`: with `d_ij =
/// ‖x_i − x_j‖₂` over the batch (`j = i` included) and `N_k(i)` its `k` smallest,
///
/// `r_i = log(1 + mean_{j ∈ N_k(i)} max(d_ij / ν − c, 0))` (or the `k`-th alone without
/// averaging),
///
/// `ν` the running mean (or variance) of the kept distances, updated with this batch's before
/// dividing, or 1 ([`KnnNormalisation`]). See [`ParticleEntropyConfig`] for `k`, `c`.
///
/// The distances come from the Gram matrix of the centred batch (one product; centring keeps
/// `‖x‖² + ‖y‖² − 2x·y` free of the cancellation far from the origin), with `d_ii = 0` exactly
/// and negative rounding clamped to 0.
#[derive(Clone, Debug)]
pub struct ParticleEntropy {
    cfg: ParticleEntropyConfig,
    stats: RunningMeanVar,
    centred: Mat<f32>,
    gram: Mat<f32>,
    norms: Vec<f32>,
    column: Vec<f32>,
    knn: Vec<f64>,
    exec: Exec,
}

impl ParticleEntropy {
    /// The estimate with `cfg`'s settings (checked by the reward that owns it).
    pub fn new(cfg: &ParticleEntropyConfig) -> Self {
        Self {
            cfg: cfg.clone(),
            stats: RunningMeanVar::default(),
            centred: Mat::new(),
            gram: Mat::new(),
            norms: Vec::new(),
            column: Vec::new(),
            knn: Vec::new(),
            exec: Exec::SEQ,
        }
    }

    /// How the Gram matrix's product runs from now on (one thread unless set; the values do
    /// not depend on it).
    pub fn set_exec(&mut self, exec: Exec) {
        self.exec = exec;
    }

    /// The running statistics.
    pub fn stats(&self) -> RunningMeanVar {
        self.stats
    }

    /// Sets the running statistics (checkpoint loading).
    pub fn set_stats(&mut self, stats: RunningMeanVar) {
        self.stats = stats;
    }

    /// The reward of each row of `x: (n, d)` into `out` (n); with `learn`, the running
    /// statistics take this batch in (what a training batch does), else a copy of them does.
    #[track_caller]
    pub fn reward<T: Float>(&mut self, x: MatRef<'_, T>, learn: bool, out: &mut [T]) {
        let (n, d) = (x.nrows(), x.ncols());
        assert_eq!(out.len(), n, "ParticleEntropy: out needs one entry per row");
        if n == 0 {
            return;
        }
        let k = self.cfg.knn_k.min(n);
        // Centre, then the Gram matrix of the rows.
        self.centred.resize_with(n, d, |_, _| 0.0);
        for j in 0..d {
            let mean = (0..n).map(|i| x[(i, j)].to_f64()).sum::<f64>() / n as f64;
            let col = self.centred.col_as_slice_mut(j);
            for (i, c) in col.iter_mut().enumerate() {
                *c = (x[(i, j)].to_f64() - mean) as f32;
            }
        }
        self.gram.resize_with(n, n, |_, _| 0.0);
        matmul(
            self.gram.as_mut(),
            Accum::Replace,
            self.centred.as_ref(),
            self.centred.as_ref().transpose(),
            1.0,
            self.exec,
        );
        self.norms.resize(n, 0.0);
        for (i, v) in self.norms.iter_mut().enumerate() {
            *v = self.gram[(i, i)];
        }
        // The k smallest distances of each point: column i of the symmetric matrix.
        self.knn.resize(n * k, 0.0);
        self.column.resize(n, 0.0);
        for i in 0..n {
            let g = self.gram.col_as_slice(i);
            let ni = self.norms[i];
            for (jj, (c, (&gij, &nj))) in self
                .column
                .iter_mut()
                .zip(g.iter().zip(&self.norms))
                .enumerate()
            {
                *c = if jj == i {
                    0.0
                } else {
                    (ni + nj - 2.0 * gij).max(0.0).sqrt()
                };
            }
            if k < n {
                self.column
                    .select_nth_unstable_by(k - 1, |a, b| a.total_cmp(b));
            }
            let kept = &mut self.column[..k];
            kept.sort_unstable_by(|a, b| a.total_cmp(b));
            for (dst, &v) in self.knn[i * k..(i + 1) * k].iter_mut().zip(kept.iter()) {
                *dst = f64::from(v);
            }
        }
        let avg = self.cfg.knn_avg;
        // The statistics see all n·k distances with averaging, the k-th of each otherwise.
        let divisor = match self.cfg.normalisation {
            KnnNormalisation::None => 1.0,
            norm => {
                let mut stats = self.stats;
                if avg {
                    stats.update(self.knn.iter().copied());
                } else {
                    let knn = &self.knn;
                    stats.update((0..n).map(|i| knn[i * k + k - 1]));
                }
                if learn {
                    self.stats = stats;
                }
                match norm {
                    KnnNormalisation::Mean => stats.mean,
                    _ => stats.var,
                }
            }
        };
        let clip = self.cfg.knn_clip;
        for (i, o) in out.iter_mut().enumerate() {
            let row = &self.knn[i * k..(i + 1) * k];
            let r = if avg {
                row.iter()
                    .map(|&d| (d / divisor - clip).max(0.0))
                    .sum::<f64>()
                    / k as f64
            } else {
                (row[k - 1] / divisor - clip).max(0.0)
            };
            *o = T::of(r.ln_1p());
        }
    }
}

#[cfg(test)]
mod tests {
    use midl_core::rng::{fill_normal, Seeds};

    use super::*;

    /// The reward by brute force: explicit differences, a full sort of each row, URLB's order
    /// of operations.
    fn brute_force(
        x: &Mat<f64>,
        cfg: &ParticleEntropyConfig,
        stats: &mut RunningMeanVar,
    ) -> Vec<f64> {
        let (n, d) = (x.nrows(), x.ncols());
        let k = cfg.knn_k.min(n);
        let rows: Vec<Vec<f64>> = (0..n)
            .map(|i| {
                let mut row: Vec<f64> = (0..n)
                    .map(|j| {
                        (0..d)
                            .map(|c| (x[(i, c)] - x[(j, c)]).powi(2))
                            .sum::<f64>()
                            .sqrt()
                    })
                    .collect();
                row.sort_by(|a, b| a.total_cmp(b));
                row.truncate(k);
                row
            })
            .collect();
        let flat: Vec<f64> = if cfg.knn_avg {
            rows.iter().flatten().copied().collect()
        } else {
            rows.iter().map(|r| r[k - 1]).collect()
        };
        // RMS by its definition over the values seen so far: the running mean of all values
        // and the recursion of URLB's `RMS.__call__`.
        let bs = flat.len() as f64;
        let mean = flat.iter().sum::<f64>() / bs;
        let var = flat.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (bs - 1.0);
        let delta = mean - stats.mean;
        let tot = stats.count + bs;
        stats.var =
            (stats.var * stats.count + var * bs + delta * delta * stats.count * bs / tot) / tot;
        stats.mean += delta * bs / tot;
        stats.count = tot;
        let div = match cfg.normalisation {
            KnnNormalisation::None => 1.0,
            KnnNormalisation::Mean => stats.mean,
            KnnNormalisation::Variance => stats.var,
        };
        rows.iter()
            .map(|r| {
                let v = if cfg.knn_avg {
                    r.iter()
                        .map(|d| (d / div - cfg.knn_clip).max(0.0))
                        .sum::<f64>()
                        / k as f64
                } else {
                    (r[k - 1] / div - cfg.knn_clip).max(0.0)
                };
                (1.0 + v).ln()
            })
            .collect()
    }

    #[test]
    fn the_estimate_matches_a_brute_force_reference() {
        let mut rng = Seeds::new(3).fork("points", 0);
        for (n, d, cfg) in [
            (64, 10, ParticleEntropyConfig::default()),
            (
                50,
                3,
                ParticleEntropyConfig {
                    knn_k: 5,
                    knn_avg: false,
                    normalisation: KnnNormalisation::None,
                    knn_clip: 0.0,
                },
            ),
            (
                40,
                64,
                ParticleEntropyConfig {
                    knn_k: 16,
                    normalisation: KnnNormalisation::Variance,
                    knn_clip: 5e-4,
                    ..Default::default()
                },
            ),
            (
                6,
                2,
                ParticleEntropyConfig {
                    knn_k: 12,
                    ..Default::default()
                },
            ),
        ] {
            let mut pbe = ParticleEntropy::new(&cfg);
            let mut stats = RunningMeanVar::default();
            for round in 0..3 {
                let mut v = vec![0.0f64; n * d];
                fill_normal(&mut v, &mut rng);
                // Far from the origin, where the Gram matrix of raw points would cancel.
                let x = Mat::from_fn(n, d, |i, j| 30.0 + v[i * d + j] * (1.0 + j as f64 * 0.1));
                let xf = Mat::from_fn(n, d, |i, j| x[(i, j)] as f32);
                let want = brute_force(&x, &cfg, &mut stats);
                let mut got = vec![0.0f32; n];
                pbe.reward(xf.as_ref(), true, &mut got);
                for (i, (&g, &w)) in got.iter().zip(&want).enumerate() {
                    assert!(
                        (f64::from(g) - w).abs() < 2e-4 * w.abs().max(1.0),
                        "n {n} d {d} round {round} row {i}: {g} vs {w}"
                    );
                }
                if cfg.normalisation != KnnNormalisation::None {
                    assert!(
                        (pbe.stats().mean - stats.mean).abs() < 1e-4 * stats.mean.abs().max(1.0)
                    );
                }
                // A report leaves the statistics alone.
                let before = pbe.stats();
                pbe.reward(xf.as_ref(), false, &mut got);
                assert_eq!(pbe.stats(), before);
            }
        }
    }

    #[test]
    fn spread_points_earn_more_than_clustered_ones() {
        let cfg = ParticleEntropyConfig {
            normalisation: KnnNormalisation::None,
            knn_k: 3,
            ..Default::default()
        };
        let mut pbe = ParticleEntropy::new(&cfg);
        let x = Mat::from_fn(8, 1, |i, _| {
            if i < 4 {
                i as f32 * 0.01
            } else {
                i as f32 * 10.0
            }
        });
        let mut r = vec![0.0f32; 8];
        pbe.reward(x.as_ref(), true, &mut r);
        assert!(r[..4].iter().all(|a| r[4..].iter().all(|b| a < b)), "{r:?}");
    }
}
