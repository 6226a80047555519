//! Sparse gating of a planning rollout, the mixture-of-experts reading of the gated ensemble
//! (paper B.2): each row steps through only the `k` members of largest gate weight
//! `q_ψ(z|s,a)`, instead of all `|Z|`.
//!
//! The dense planning step is the mean of the gated mixture (Eq. 6 with the weights of Eq. 24),
//! `s' = Σ_z q_ψ(z|s,a) f_θz(s,a)`. With top-k gating a row's step is the mean of the same
//! mixture restricted to its set `S` of the `k` members of largest weight, the weights
//! renormalised over `S`:
//!
//! `s' = Σ_{z∈S} w_z f_θz(s,a)`, `w_z = q_ψ(z|s,a) / Σ_{j∈S} q_ψ(j|s,a)`,
//!
//! the gate's distribution conditioned on `z ∈ S`. This is the sparse gating of Shazeer et
//! al. (2017), a softmax over the kept logits only: `w_z = exp(l_z − l_max) / Σ_{j∈S}
//! exp(l_j − l_max)`, computed so from the gate's logits `l` (or any shift of them, such as
//! its log-probabilities). Renormalising keeps the step a convex combination of members, a
//! state the members could predict; the truncated weights alone would shrink every step
//! toward the origin by the weight left out. With `k = |Z|` the set is every member and the
//! step is the dense mixture; with a one-hot gate and `k = 1` it is the one member the gate
//! picks, which the dense mixture is then too. Ties go to the lower member index (a freshly
//! built gate is uniform, so `k = 1` then routes every row to member 0).
//!
//! Each member then runs on its own rows only, gathered into one block, and its weighted
//! prediction is added back to those rows in member order: `k · n` member rows per step in
//! place of `|Z| · n`.

use midl_core::{Mat, MatMut, MatRef};

use crate::error::invalid;
use crate::Result;

/// The config key of the number of members a planning rollout steps each row through.
pub(crate) const KEY: &str = "finetune.plan_top_k";

/// Checks a planning top-k for an ensemble of `num_members`: absent (the dense mixture) or in
/// `1..=num_members`.
pub(crate) fn validate(top_k: Option<usize>, num_members: usize) -> Result<()> {
    match top_k {
        Some(k) if num_members == 0 => Err(invalid(
            KEY,
            k,
            "the backbone has no dynamics members to gate; leave the key out",
        )),
        Some(k) if !(1..=num_members).contains(&k) => Err(invalid(
            KEY,
            k,
            &format!(
                "planning steps each row through the k members of largest gate weight, so k \
                 must lie in 1..={num_members} (the ensemble's members); leave the key out to \
                 plan with the dense mixture"
            ),
        )),
        _ => Ok(()),
    }
}

/// The routing of one step's rows to the members: for each member the rows whose top `k` it
/// is in, and their renormalised weights. Buffers are sized by the first batch of a size and
/// reused; routing allocates nothing after that.
#[derive(Debug)]
pub(crate) struct TopK {
    /// Rows routed to member `m`, ascending: `rows[starts[m]..starts[m + 1]]`.
    rows: Vec<usize>,
    /// The weight `w_m` of each entry of `rows`.
    weights: Vec<f32>,
    /// `|Z| + 1` offsets into `rows`.
    starts: Vec<usize>,
    /// Each row's members in member order, `k` per row, and their weights (row-major).
    picked: Vec<usize>,
    picked_w: Vec<f32>,
    /// Per member: whether the current row picked it, and its `exp(l − l_max)`.
    mark: Vec<bool>,
    exps: Vec<f32>,
    /// Per member: the next free entry of `rows` while routing.
    fill: Vec<usize>,
    /// One member's gathered input rows: `(n, cols)`, of which the first rows are in use.
    gathered: Mat<f32>,
    /// The most rows a batch has had.
    reserved: usize,
}

impl Default for TopK {
    fn default() -> Self {
        Self {
            rows: Vec::new(),
            weights: Vec::new(),
            starts: Vec::new(),
            picked: Vec::new(),
            picked_w: Vec::new(),
            mark: Vec::new(),
            exps: Vec::new(),
            fill: Vec::new(),
            gathered: Mat::new(),
            reserved: 0,
        }
    }
}

impl TopK {
    /// Whether a batch of `n` rows is larger than any before; the caller then sizes its
    /// member workspaces for `n` rows, so that no later share of the rows grows them.
    pub(crate) fn grows(&mut self, n: usize) -> bool {
        let grows = n > self.reserved;
        self.reserved = self.reserved.max(n);
        grows
    }

    /// Routes each row of `logits: (n, K)` (the gate's logits, or its log-probabilities) to
    /// its `k` members of largest logit, `1 ≤ k ≤ K`, with the weights of the [module
    /// docs](self).
    #[track_caller]
    pub(crate) fn route(&mut self, logits: MatRef<'_, f32>, k: usize) {
        let (n, members) = (logits.nrows(), logits.ncols());
        assert!(
            (1..=members).contains(&k),
            "TopK: k = {k} must lie in 1..={members}"
        );
        self.mark.resize(members, false);
        self.exps.resize(members, 0.0);
        // Room for k = K, so that a larger k later allocates nothing either.
        if self.picked.len() < n * members {
            for v in [&mut self.picked, &mut self.rows] {
                v.resize(n * members, 0);
            }
            for v in [&mut self.picked_w, &mut self.weights] {
                v.resize(n * members, 0.0);
            }
        }
        self.starts.clear();
        self.starts.resize(members + 1, 0);
        for r in 0..n {
            self.mark.fill(false);
            // The k largest by repeated arg-max, the lower index first among equals.
            let mut max = f32::NAN;
            for pick in 0..k {
                let mut best: Option<usize> = None;
                for j in (0..members).filter(|&j| !self.mark[j]) {
                    if best.is_none_or(|b| logits[(r, j)] > logits[(r, b)]) {
                        best = Some(j);
                    }
                }
                let best = best.expect("k ≤ K leaves a member to pick");
                self.mark[best] = true;
                if pick == 0 {
                    max = logits[(r, best)];
                }
            }
            // exp(l − l_max) over the picked members, summed in member order, as the dense
            // step's softmax sums all of them: with k = K the weights are its bits.
            let mut sum = 0.0f32;
            for j in 0..members {
                if self.mark[j] {
                    let e = (logits[(r, j)] - max).exp();
                    self.exps[j] = e;
                    sum += e;
                }
            }
            let mut slot = r * k;
            for j in 0..members {
                if self.mark[j] {
                    self.picked[slot] = j;
                    self.picked_w[slot] = self.exps[j] / sum;
                    self.starts[j + 1] += 1;
                    slot += 1;
                }
            }
        }
        for m in 0..members {
            self.starts[m + 1] += self.starts[m];
        }
        // A counting sort by member; rows stay ascending within each member.
        self.fill.clear();
        self.fill.extend_from_slice(&self.starts[..members]);
        for r in 0..n {
            for slot in r * k..(r + 1) * k {
                let m = self.picked[slot];
                let at = self.fill[m];
                self.fill[m] += 1;
                self.rows[at] = r;
                self.weights[at] = self.picked_w[slot];
            }
        }
    }

    /// The rows routed to member `m`, ascending.
    pub(crate) fn rows(&self, m: usize) -> &[usize] {
        &self.rows[self.starts[m]..self.starts[m + 1]]
    }

    /// Copies member `m`'s rows of `x: (n, cols)` into one block, `(rows(m).len(), cols)`.
    #[track_caller]
    pub(crate) fn gather(&mut self, m: usize, x: MatRef<'_, f32>) -> MatRef<'_, f32> {
        let (n, cols) = (x.nrows(), x.ncols());
        if self.gathered.nrows() < n || self.gathered.ncols() != cols {
            self.gathered
                .resize_with(n.max(self.gathered.nrows()), cols, |_, _| 0.0);
        }
        let rows = &self.rows[self.starts[m]..self.starts[m + 1]];
        for c in 0..cols {
            let dst = self.gathered.col_as_slice_mut(c);
            for (d, &r) in dst.iter_mut().zip(rows) {
                *d = x[(r, c)];
            }
        }
        self.gathered.as_ref().subrows(0, rows.len())
    }

    /// `acc[r] += w_m(r) · y[i]` for the `i`-th row `r` routed to member `m`: `y:
    /// (rows(m).len(), cols)`, `acc: (n, cols)`.
    #[track_caller]
    pub(crate) fn add_weighted(&self, m: usize, y: MatRef<'_, f32>, mut acc: MatMut<'_, f32>) {
        let (lo, hi) = (self.starts[m], self.starts[m + 1]);
        assert_eq!(
            (y.nrows(), y.ncols()),
            (hi - lo, acc.ncols()),
            "TopK: y must be (rows routed to the member, cols)"
        );
        let (rows, weights) = (&self.rows[lo..hi], &self.weights[lo..hi]);
        for c in 0..acc.ncols() {
            for (i, (&r, &w)) in rows.iter().zip(weights).enumerate() {
                acc[(r, c)] += w * y[(i, c)];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn routed(t: &TopK, members: usize) -> Vec<Vec<(usize, f32)>> {
        (0..members)
            .map(|m| {
                let (lo, hi) = (t.starts[m], t.starts[m + 1]);
                t.rows[lo..hi]
                    .iter()
                    .copied()
                    .zip(t.weights[lo..hi].iter().copied())
                    .collect()
            })
            .collect()
    }

    #[test]
    fn each_row_goes_to_its_k_largest_members_with_weights_renormalised_over_them() {
        // Row 0: logits 0, 2, 1, 2 -> top 2 are members 1 and 3 (equal), top 1 member 1 (the
        // lower index of the tie), top 3 adds member 2.
        // Row 1: ln 1, ln 2, ln 3, ln 4 -> top 2 are members 3 and 2, weights 4/7 and 3/7.
        let logits = Mat::from_fn(2, 4, |i, j| {
            if i == 0 {
                [0.0, 2.0, 1.0, 2.0][j]
            } else {
                ((j + 1) as f32).ln()
            }
        });
        let mut t = TopK::default();
        t.route(logits.as_ref(), 2);
        let r = routed(&t, 4);
        assert_eq!(r[0], []);
        assert_eq!(r[1], [(0, 0.5)]);
        assert_eq!(r[2].len(), 1);
        assert_eq!(r[2][0].0, 1);
        assert!((r[2][0].1 - 3.0 / 7.0).abs() < 1e-6);
        assert_eq!(r[3].len(), 2);
        assert_eq!(r[3][0], (0, 0.5));
        assert!((r[3][1].1 - 4.0 / 7.0).abs() < 1e-6 && r[3][1].0 == 1);

        t.route(logits.as_ref(), 1);
        let r = routed(&t, 4);
        assert_eq!(r[1], [(0, 1.0)]);
        assert_eq!(r[3], [(1, 1.0)]);
        assert!(r[0].is_empty() && r[2].is_empty());

        // k = K: every row in every member, weights the softmax of the row.
        t.route(logits.as_ref(), 4);
        for i in 0..2 {
            let total: f32 = (0..4)
                .map(|m| {
                    let (lo, hi) = (t.starts[m], t.starts[m + 1]);
                    t.rows[lo..hi]
                        .iter()
                        .zip(&t.weights[lo..hi])
                        .filter(|(&r, _)| r == i)
                        .map(|(_, &w)| w)
                        .sum::<f32>()
                })
                .sum();
            assert!((total - 1.0).abs() < 1e-6, "row {i}: {total}");
        }
        assert!((0..4).all(|m| t.rows(m) == [0, 1]));
    }

    #[test]
    fn gather_and_add_weighted_move_each_members_rows() {
        let logits = Mat::from_fn(5, 3, |i, j| if j == i % 3 { 10.0 } else { 0.0 });
        let x = Mat::from_fn(5, 2, |i, j| (10 * i + j) as f32);
        let mut t = TopK::default();
        t.route(logits.as_ref(), 1);
        assert_eq!(
            (t.rows(0), t.rows(1), t.rows(2)),
            (&[0, 3][..], &[1, 4][..], &[2][..])
        );
        let mut acc = Mat::<f32>::zeros(5, 2);
        for m in 0..3 {
            let g = t.gather(m, x.as_ref()).to_owned();
            assert_eq!(g.nrows(), t.rows(m).len());
            for (i, &r) in t.rows(m).iter().enumerate() {
                assert_eq!((g[(i, 0)], g[(i, 1)]), (x[(r, 0)], x[(r, 1)]));
            }
            t.add_weighted(m, g.as_ref(), acc.as_mut());
        }
        // One member per row with weight 1: the rows come back as they were.
        assert_eq!(acc, x);
    }

    #[test]
    fn a_top_k_out_of_range_is_an_error_naming_the_key() {
        assert!(validate(None, 4).is_ok() && validate(Some(1), 4).is_ok());
        assert!(validate(Some(4), 4).is_ok() && validate(None, 0).is_ok());
        let msg = validate(Some(1), 0).unwrap_err().to_string();
        assert!(msg.contains("no dynamics members"), "{msg}");
        for bad in [0, 5] {
            let msg = validate(Some(bad), 4).unwrap_err().to_string();
            assert!(
                msg.starts_with(&format!(
                    "invalid config value `finetune.plan_top_k` = {bad}:"
                )),
                "{msg}"
            );
            assert!(msg.contains("1..=4"), "{msg}");
        }
    }
}
