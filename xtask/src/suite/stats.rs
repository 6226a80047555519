//! The summary's statistics: mean and standard error over seeds, and the interquartile mean
//! with a stratified-bootstrap confidence interval (Agarwal et al. 2021, "Deep Reinforcement
//! Learning at the Edge of the Statistical Precipice", as their `rliable` computes it).

/// Mean and standard error (sample standard deviation over √n; 0 for one value).
pub(crate) fn mean_se(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    if v.len() < 2 {
        return (mean, 0.0);
    }
    let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, (var / n).sqrt())
}

/// The interquartile mean: the mean of the values left after dropping `⌊n/4⌋` from each end of
/// the sorted values (scipy's `trim_mean(x, 0.25)`, which rliable's IQM is). `NaN` for none.
pub(crate) fn iqm(values: &[f64]) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let cut = v.len() / 4;
    let middle = &v[cut..v.len() - cut];
    middle.iter().sum::<f64>() / middle.len() as f64
}

/// SplitMix64: a small deterministic generator, so that a summary is the same every time it
/// is written from the same runs.
#[derive(Debug)]
pub(crate) struct SplitMix64(u64);

impl SplitMix64 {
    pub(crate) fn new(seed: u64) -> Self {
        SplitMix64(seed)
    }

    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// A uniform index below `n` (`n` ≥ 1; the modulo bias is below 2⁻⁵⁰ for the small `n`
    /// here).
    pub(crate) fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }
}

/// The IQM of the runs of every task pooled, and its 95% percentile interval over
/// `resamples` stratified bootstrap resamples: each resample draws, for every task, as many
/// runs as that task has, with replacement from that task's runs (rliable's
/// `StratifiedBootstrap` over the runs × tasks score matrix, tasks with different numbers of
/// runs included). `None` when no task has a run.
pub(crate) fn iqm_interval(
    per_task: &[Vec<f64>],
    resamples: usize,
    rng: &mut SplitMix64,
) -> Option<(f64, f64, f64)> {
    let pooled: Vec<f64> = per_task.iter().flatten().copied().collect();
    if pooled.is_empty() {
        return None;
    }
    let point = iqm(&pooled);
    let mut draws = Vec::with_capacity(resamples);
    let mut sample = Vec::with_capacity(pooled.len());
    for _ in 0..resamples {
        sample.clear();
        for runs in per_task.iter().filter(|r| !r.is_empty()) {
            for _ in 0..runs.len() {
                sample.push(runs[rng.below(runs.len())]);
            }
        }
        draws.push(iqm(&sample));
    }
    draws.sort_by(f64::total_cmp);
    Some((point, percentile(&draws, 2.5), percentile(&draws, 97.5)))
}

/// The `q`-th percentile of sorted `v` with linear interpolation between closest ranks
/// (numpy's default).
pub(crate) fn percentile(v: &[f64], q: f64) -> f64 {
    let pos = q / 100.0 * (v.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    v[lo] + (v[hi] - v[lo]) * (pos - lo as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_and_standard_error() {
        let (m, se) = mean_se(&[1.0, 2.0, 3.0]);
        assert!((m - 2.0).abs() < 1e-12);
        assert!((se - (1.0f64 / 3.0).sqrt()).abs() < 1e-12);
        assert_eq!(mean_se(&[5.0]), (5.0, 0.0));
    }

    #[test]
    fn the_iqm_is_scipys_trim_mean_at_a_quarter() {
        // scipy.stats.trim_mean([...], 0.25): n = 8 drops 2 from each end.
        assert_eq!(iqm(&[8.0, 1.0, 7.0, 2.0, 6.0, 3.0, 5.0, 100.0]), 5.25);
        // n = 5 drops 1 from each end; n = 3 drops none.
        assert_eq!(iqm(&[1.0, 2.0, 3.0, 4.0, 50.0]), 3.0);
        assert_eq!(iqm(&[1.0, 2.0, 6.0]), 3.0);
        assert!(iqm(&[]).is_nan());
    }

    #[test]
    fn percentiles_interpolate_as_numpy() {
        let v = [1.0, 2.0, 3.0, 4.0];
        assert_eq!(percentile(&v, 0.0), 1.0);
        assert_eq!(percentile(&v, 100.0), 4.0);
        assert_eq!(percentile(&v, 50.0), 2.5);
        assert!((percentile(&v, 2.5) - 1.075).abs() < 1e-12);
    }

    #[test]
    fn the_bootstrap_interval_holds_the_point_and_shrinks_to_it_without_spread() {
        let mut rng = SplitMix64::new(0);
        let tasks = vec![vec![1.0, 1.2, 0.8, 1.1, 0.9], vec![2.0, 2.5, 1.5, 2.2, 1.8]];
        let (point, lo, hi) = iqm_interval(&tasks, 2000, &mut rng).unwrap();
        assert!(lo < point && point < hi, "{lo} {point} {hi}");
        assert!(lo > 0.8 && hi < 2.5, "{lo} {hi}");
        // The same seed gives the same interval.
        let again = iqm_interval(&tasks, 2000, &mut SplitMix64::new(0)).unwrap();
        assert_eq!(again, (point, lo, hi));
        // One run per task: every resample is the sample itself.
        let one = iqm_interval(&[vec![3.0], vec![5.0]], 100, &mut rng).unwrap();
        assert_eq!(one, (4.0, 4.0, 4.0));
        assert_eq!(iqm_interval(&[vec![], vec![]], 10, &mut rng), None);
        // A task without runs is left out of the resamples, not drawn from.
        let (p, l, h) = iqm_interval(&[vec![], vec![2.0, 2.0]], 10, &mut rng).unwrap();
        assert_eq!((p, l, h), (2.0, 2.0, 2.0));
    }

    #[test]
    fn indices_below_n_cover_every_value() {
        let mut rng = SplitMix64::new(7);
        let mut seen = [0usize; 5];
        for _ in 0..1000 {
            seen[rng.below(5)] += 1;
        }
        assert!(seen.iter().all(|&k| k > 150), "{seen:?}");
    }
}
