//! How well a toy run recovered the winds: true winds matched one-to-one with learned members.
//!
//! A true wind counts as recovered when the member it is matched with lies within
//! [`RECOVERY_TOLERANCE`] of it (Euclidean distance). The matching is the one-to-one assignment of
//! winds to members that recovers the most winds, ties broken by the smallest summed distance,
//! found exactly in polynomial time by the Hungarian method (Kuhn 1955, Munkres 1957) on the
//! cost `distance + [distance > tolerance] · big`, with `big` above any sum of distances, so that
//! one more recovered wind always outweighs the distances. A run has `recovered` all winds when
//! every true wind is recovered (paper Section 4.1: "recovers all four quadrant-specific
//! dynamics").

use serde::{Deserialize, Serialize};

/// Distance within which a member recovers a wind: 0.02, a tenth of the wind's per-coordinate
/// magnitude of 0.2 (the paper's Table 1 shows every recovered vector within 0.003 of its wind,
/// and the nearest wind to UMP's unrecovered one 0.15 away).
pub const RECOVERY_TOLERANCE: f64 = 0.02;

/// The result of matching true winds with learned members.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WindMatch {
    /// For each true wind (quadrant I, II, III, IV), the member matched with it, if any (there
    /// is none when there are fewer members than winds).
    pub member_of_wind: Vec<Option<usize>>,
    /// For each true wind, the distance to its matched member (infinite when unmatched).
    pub distance: Vec<f64>,
    /// How many true winds have a member within [`RECOVERY_TOLERANCE`].
    pub recovered_count: usize,
    /// Whether every true wind is recovered.
    pub recovered: bool,
    /// The largest distance over the true winds: the run's wind error.
    pub max_distance: f64,
}

fn distance(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// Matches `true_winds` with `learned` members one-to-one (see the [module docs](self)).
pub fn match_winds(true_winds: &[[f64; 2]], learned: &[[f64; 2]], tolerance: f64) -> WindMatch {
    let n = true_winds.len();
    let d: Vec<Vec<f64>> = true_winds
        .iter()
        .map(|&w| learned.iter().map(|&l| distance(w, l)).collect())
        .collect();
    let finite_max = d
        .iter()
        .flatten()
        .copied()
        .filter(|x| x.is_finite())
        .fold(0.0, f64::max);
    let big = (n.max(1) as f64) * (finite_max + 1.0) + 1.0;
    let cost = |i: usize, k: usize| {
        let x = d[i][k];
        if x.is_finite() {
            x + if x > tolerance { big } else { 0.0 }
        } else {
            2.0 * big * n.max(1) as f64
        }
    };
    let member_of_wind = if n <= learned.len() {
        assign(n, learned.len(), cost)
    } else {
        // More winds than members: assign the members to winds, and leave the rest unmatched.
        let wind_of_member = assign(learned.len(), n, |k, i| cost(i, k));
        let mut out = vec![None; n];
        for (k, w) in wind_of_member.iter().enumerate() {
            if let Some(i) = w {
                out[*i] = Some(k);
            }
        }
        out
    };
    let distance: Vec<f64> = member_of_wind
        .iter()
        .enumerate()
        .map(|(i, m)| m.map_or(f64::INFINITY, |k| d[i][k]))
        .collect();
    let recovered_count = distance.iter().filter(|&&d| d <= tolerance).count();
    let max_distance = distance.iter().copied().fold(0.0, f64::max);
    WindMatch {
        member_of_wind,
        recovered: recovered_count == n,
        recovered_count,
        distance,
        max_distance,
    }
}

/// The minimum-cost assignment of `rows` rows to distinct columns of `0..cols` (`rows <= cols`)
/// under `cost(row, col)`: the Hungarian method with potentials (the shortest augmenting path
/// form), `O(rows² · cols)`. Returns each row's column.
fn assign(rows: usize, cols: usize, cost: impl Fn(usize, usize) -> f64) -> Vec<Option<usize>> {
    assert!(rows <= cols, "assign: more rows than columns");
    // 1-based arrays, index 0 a virtual column; `owner[j]` is the row holding column `j`.
    let (mut u, mut v) = (vec![0.0; rows + 1], vec![0.0; cols + 1]);
    let mut owner = vec![0usize; cols + 1];
    let mut way = vec![0usize; cols + 1];
    for i in 1..=rows {
        owner[0] = i;
        let mut j0 = 0;
        let mut min_to = vec![f64::INFINITY; cols + 1];
        let mut used = vec![false; cols + 1];
        loop {
            used[j0] = true;
            let i0 = owner[j0];
            let (mut delta, mut j1) = (f64::INFINITY, 0);
            for j in 1..=cols {
                if !used[j] {
                    let reduced = cost(i0 - 1, j - 1) - u[i0] - v[j];
                    if reduced < min_to[j] {
                        min_to[j] = reduced;
                        way[j] = j0;
                    }
                    if min_to[j] < delta {
                        delta = min_to[j];
                        j1 = j;
                    }
                }
            }
            for j in 0..=cols {
                if used[j] {
                    u[owner[j]] += delta;
                    v[j] -= delta;
                } else {
                    min_to[j] -= delta;
                }
            }
            j0 = j1;
            if owner[j0] == 0 {
                break;
            }
        }
        loop {
            let j1 = way[j0];
            owner[j0] = owner[j1];
            j0 = j1;
            if j0 == 0 {
                break;
            }
        }
    }
    let mut out = vec![None; rows];
    for j in 1..=cols {
        if owner[j] > 0 {
            out[owner[j] - 1] = Some(j - 1);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const TRUE: [[f64; 2]; 4] = [[0.2, 0.2], [-0.2, 0.2], [-0.2, -0.2], [0.2, -0.2]];

    #[test]
    fn a_permutation_of_the_truth_is_recovered() {
        let learned = [TRUE[2], TRUE[0], TRUE[3], [-0.199, 0.201]];
        let m = match_winds(&TRUE, &learned, RECOVERY_TOLERANCE);
        assert_eq!(m.member_of_wind, vec![Some(1), Some(3), Some(0), Some(2)]);
        assert!(m.recovered);
        assert_eq!(m.recovered_count, 4);
        assert!(m.max_distance < 0.0015);
    }

    #[test]
    fn duplicates_recover_one_wind_only() {
        // The paper's Table 1, UMP column: two members on the same wind, one in between.
        let learned = [
            [0.2003, -0.1983],
            [0.0675, -0.2738],
            [-0.2003, -0.1990],
            [-0.1996, -0.1996],
        ];
        let m = match_winds(&TRUE, &learned, RECOVERY_TOLERANCE);
        assert_eq!(m.recovered_count, 2);
        assert!(!m.recovered);
        // EUCLID's column recovers three.
        let learned = [
            [0.1991, -0.1999],
            [0.1997, 0.1997],
            [-0.2000, 0.1993],
            [-0.1976, 0.2017],
        ];
        assert_eq!(
            match_winds(&TRUE, &learned, RECOVERY_TOLERANCE).recovered_count,
            3
        );
    }

    /// The exhaustive search: every one-to-one assignment, the most recovered then the
    /// smallest summed distance.
    fn brute_force(winds: &[[f64; 2]], learned: &[[f64; 2]], tol: f64) -> (usize, f64) {
        fn go(
            i: usize,
            winds: &[[f64; 2]],
            learned: &[[f64; 2]],
            tol: f64,
            used: &mut Vec<bool>,
            acc: (usize, f64, usize),
            best: &mut Option<(usize, f64)>,
        ) {
            if i == winds.len() {
                if acc.2 == winds.len().min(learned.len()) {
                    let better = best.is_none_or(|(c, s)| acc.0 > c || (acc.0 == c && acc.1 < s));
                    if better {
                        *best = Some((acc.0, acc.1));
                    }
                }
                return;
            }
            for k in 0..learned.len() {
                if !used[k] {
                    used[k] = true;
                    let d = distance(winds[i], learned[k]);
                    let next = (acc.0 + usize::from(d <= tol), acc.1 + d, acc.2 + 1);
                    go(i + 1, winds, learned, tol, used, next, best);
                    used[k] = false;
                }
            }
            go(i + 1, winds, learned, tol, used, acc, best);
        }
        let mut best = None;
        go(
            0,
            winds,
            learned,
            tol,
            &mut vec![false; learned.len()],
            (0, 0.0, 0),
            &mut best,
        );
        best.unwrap()
    }

    #[test]
    fn the_assignment_is_the_exhaustive_searchs_best_on_random_cases() {
        let mut rng = midl_core::rng::Seeds::new(3).fork("winds", 0);
        for case in 0..400 {
            let members = 1 + case % 7;
            let mut point = || {
                // Near a true wind half the time, anywhere else otherwise.
                let w = TRUE[midl_core::rng::below(&mut rng, 4)];
                let near = midl_core::rng::unit_f64(&mut rng) < 0.5;
                let spread = if near { 0.03 } else { 0.4 };
                [
                    w[0] + spread * (midl_core::rng::unit_f64(&mut rng) - 0.5),
                    w[1] + spread * (midl_core::rng::unit_f64(&mut rng) - 0.5),
                ]
            };
            let learned: Vec<[f64; 2]> = (0..members).map(|_| point()).collect();
            let m = match_winds(&TRUE, &learned, RECOVERY_TOLERANCE);
            let (count, sum) = brute_force(&TRUE, &learned, RECOVERY_TOLERANCE);
            let got: f64 = m.distance.iter().filter(|d| d.is_finite()).sum();
            assert_eq!(m.recovered_count, count, "case {case}: {learned:?}");
            assert!((got - sum).abs() < 1e-9, "case {case}: {got} vs {sum}");
            let mut seen: Vec<_> = m.member_of_wind.iter().flatten().collect();
            seen.dedup();
            assert_eq!(seen.len(), 4.min(members), "case {case}: one-to-one");
        }
    }

    #[test]
    fn a_thousand_members_are_matched_at_once() {
        let learned: Vec<[f64; 2]> = (0..1000)
            .map(|k| {
                let a = k as f64 * 0.0063;
                [0.28 * a.cos(), 0.28 * a.sin()]
            })
            .chain(TRUE)
            .collect();
        let m = match_winds(&TRUE, &learned, RECOVERY_TOLERANCE);
        assert_eq!(m.recovered_count, 4);
    }

    #[test]
    fn fewer_members_than_winds_leave_winds_unmatched() {
        let m = match_winds(&TRUE, &[TRUE[1], TRUE[3]], RECOVERY_TOLERANCE);
        assert_eq!(m.recovered_count, 2);
        assert_eq!(m.member_of_wind.iter().filter(|m| m.is_none()).count(), 2);
        assert!(m.max_distance.is_infinite());
    }
}
