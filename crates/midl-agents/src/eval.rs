//! How well a toy run recovered the winds: true winds matched one-to-one with learned members.
//!
//! A true wind counts as recovered when the member it is matched with lies within
//! [`RECOVERY_TOLERANCE`] of it (Euclidean distance). The matching is the one-to-one assignment of
//! winds to members that recovers the most winds, ties broken by the smallest summed distance;
//! with four winds and a handful of members, trying every assignment is cheap (4! = 24 for four
//! members), so it is exact. A run has `recovered` all winds when every true wind is recovered
//! (paper Section 4.1: "recovers all four quadrant-specific dynamics").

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
    let mut best: Option<(usize, f64, Vec<Option<usize>>)> = None;
    let mut current = vec![None; n];
    let mut used = vec![false; learned.len()];
    search(
        true_winds,
        learned,
        tolerance,
        0,
        &mut current,
        &mut used,
        &mut best,
    );
    let (_, _, member_of_wind) = best.expect("the search visits at least one assignment");
    let distance: Vec<f64> = member_of_wind
        .iter()
        .zip(true_winds)
        .map(|(m, &w)| m.map_or(f64::INFINITY, |k| self::distance(w, learned[k])))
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

/// Depth-first search over one-to-one assignments of winds `i..` to unused members, keeping the
/// best by (count desc, summed distance asc). Assignments that leave a wind unmatched while a
/// member is free are skipped: as many winds are matched as there are members.
fn search(
    winds: &[[f64; 2]],
    learned: &[[f64; 2]],
    tolerance: f64,
    i: usize,
    current: &mut Vec<Option<usize>>,
    used: &mut Vec<bool>,
    best: &mut Option<(usize, f64, Vec<Option<usize>>)>,
) {
    if i == winds.len() {
        let matched = current.iter().filter(|m| m.is_some()).count();
        if matched < winds.len().min(learned.len()) {
            return;
        }
        let dists = current
            .iter()
            .zip(winds)
            .filter_map(|(m, &w)| m.map(|k| distance(w, learned[k])));
        let (count, sum) = dists.fold((0, 0.0), |(c, s), d| {
            (c + usize::from(d <= tolerance), s + d)
        });
        let better = match best {
            None => true,
            Some((bc, bs, _)) => count > *bc || (count == *bc && sum < *bs),
        };
        if better {
            *best = Some((count, sum, current.clone()));
        }
        return;
    }
    for k in 0..learned.len() {
        if !used[k] {
            used[k] = true;
            current[i] = Some(k);
            search(winds, learned, tolerance, i + 1, current, used, best);
            used[k] = false;
        }
    }
    current[i] = None;
    search(winds, learned, tolerance, i + 1, current, used, best);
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

    #[test]
    fn fewer_members_than_winds_leave_winds_unmatched() {
        let m = match_winds(&TRUE, &[TRUE[1], TRUE[3]], RECOVERY_TOLERANCE);
        assert_eq!(m.recovered_count, 2);
        assert_eq!(m.member_of_wind.iter().filter(|m| m.is_none()).count(), 2);
        assert!(m.max_distance.is_infinite());
    }
}
