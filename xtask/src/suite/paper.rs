//! The paper's published numbers, copied from its tables, and URLB's expert scores.

/// A published table: the mean (± standard error where printed) final return per task and
/// method.
#[derive(Debug, PartialEq)]
pub(crate) struct Published {
    /// Where the numbers are from, as the summary cites them (a sentence).
    pub source: &'static str,
    /// Its methods, in the order of every row's cells (names as midl's `method`).
    pub methods: &'static [&'static str],
    pub rows: &'static [PublishedRow],
    /// What a reader of the numbers should know besides (a sentence, or empty).
    pub note: &'static str,
}

/// One task's row of a [`Published`] table.
#[derive(Debug, PartialEq)]
pub(crate) struct PublishedRow {
    pub domain: &'static str,
    /// The task's name in midl's registry.
    pub task: &'static str,
    /// (mean, standard error where printed), in [`Published::methods`]' order.
    pub cells: &'static [(f64, Option<f64>)],
}

impl Published {
    /// The published (mean, standard error) of `method` on `domain`'s `task`.
    pub(crate) fn cell(
        &self,
        domain: &str,
        task: &str,
        method: &str,
    ) -> Option<(f64, Option<f64>)> {
        let m = self.methods.iter().position(|x| *x == method)?;
        self.rows
            .iter()
            .find(|r| r.domain == domain && r.task == task)
            .map(|r| r.cells[m])
    }
}

/// An expert's return on a task (the normaliser of URLB's scores).
#[derive(Debug, PartialEq)]
pub(crate) struct Expert {
    pub domain: &'static str,
    pub task: &'static str,
    pub score: f64,
}

const fn e(mean: f64, se: f64) -> (f64, Option<f64>) {
    (mean, Some(se))
}

const fn m(mean: f64) -> (f64, Option<f64>) {
    (mean, None)
}

/// MIDL's Table 3: 2M pretraining and 100k finetuning steps on URLB, 5 seeds.
pub(crate) static TABLE_3: Published = Published {
    source: "the paper's Table 3 (2M pretraining and 100k finetuning steps on URLB, 5 seeds; \
             DIAYN, APS and Disagreement as published by Laskin et al. (2021), CIC, UMP and \
             EUCLID by Yuan et al. (2023); the Oracle is TD-MPC trained on the task reward for \
             2M steps, printed without a standard error except on quadruped stand)",
    note: "The totals are sums of the per-task numbers: over all tasks MIDL 8124 and EUCLID \
           8053, where the paper's text gives 8072 and 8058.",
    methods: &[
        "diayn",
        "aps",
        "disagreement",
        "cic",
        "ump",
        "euclid",
        "midl",
        "oracle",
    ],
    rows: &[
        PublishedRow {
            domain: "walker",
            task: "flip",
            cells: &[
                e(381.0, 17.0),
                e(461.0, 24.0),
                e(491.0, 21.0),
                e(631.0, 34.0),
                e(971.0, 1.0),
                e(969.0, 2.0),
                e(973.0, 4.0),
                m(975.0),
            ],
        },
        PublishedRow {
            domain: "walker",
            task: "run",
            cells: &[
                e(242.0, 11.0),
                e(257.0, 27.0),
                e(444.0, 21.0),
                e(486.0, 25.0),
                e(765.0, 10.0),
                e(770.0, 9.0),
                e(788.0, 16.0),
                m(806.0),
            ],
        },
        PublishedRow {
            domain: "walker",
            task: "stand",
            cells: &[
                e(860.0, 26.0),
                e(835.0, 54.0),
                e(907.0, 15.0),
                e(959.0, 2.0),
                e(985.0, 1.0),
                e(985.0, 1.0),
                e(986.0, 2.0),
                m(991.0),
            ],
        },
        PublishedRow {
            domain: "walker",
            task: "walk",
            cells: &[
                e(661.0, 26.0),
                e(711.0, 68.0),
                e(782.0, 33.0),
                e(885.0, 28.0),
                e(967.0, 4.0),
                e(972.0, 1.0),
                e(975.0, 3.0),
                m(984.0),
            ],
        },
        PublishedRow {
            domain: "quadruped",
            task: "jump",
            cells: &[
                e(578.0, 46.0),
                e(538.0, 42.0),
                e(668.0, 24.0),
                e(595.0, 42.0),
                e(840.0, 13.0),
                e(858.0, 14.0),
                e(864.0, 10.0),
                m(881.0),
            ],
        },
        PublishedRow {
            domain: "quadruped",
            task: "run",
            cells: &[
                e(415.0, 28.0),
                e(465.0, 37.0),
                e(461.0, 12.0),
                e(505.0, 47.0),
                e(651.0, 35.0),
                e(735.0, 16.0),
                e(762.0, 70.0),
                m(793.0),
            ],
        },
        PublishedRow {
            domain: "quadruped",
            task: "stand",
            cells: &[
                e(706.0, 48.0),
                e(714.0, 50.0),
                e(840.0, 33.0),
                e(761.0, 54.0),
                e(953.0, 6.0),
                e(953.0, 6.0),
                e(958.0, 5.0),
                e(953.0, 20.0),
            ],
        },
        PublishedRow {
            domain: "quadruped",
            task: "walk",
            cells: &[
                e(406.0, 64.0),
                e(602.0, 86.0),
                e(721.0, 56.0),
                e(723.0, 43.0),
                e(872.0, 42.0),
                e(925.0, 6.0),
                e(939.0, 18.0),
                m(975.0),
            ],
        },
        PublishedRow {
            domain: "jaco",
            task: "reach_bottom_left",
            cells: &[
                e(17.0, 5.0),
                e(96.0, 13.0),
                e(134.0, 8.0),
                e(138.0, 9.0),
                e(214.0, 5.0),
                e(220.0, 3.0),
                e(213.0, 13.0),
                m(225.0),
            ],
        },
        PublishedRow {
            domain: "jaco",
            task: "reach_bottom_right",
            cells: &[
                e(31.0, 4.0),
                e(93.0, 9.0),
                e(122.0, 4.0),
                e(145.0, 7.0),
                e(205.0, 9.0),
                e(212.0, 2.0),
                e(217.0, 8.0),
                m(223.0),
            ],
        },
        PublishedRow {
            domain: "jaco",
            task: "reach_top_left",
            cells: &[
                e(11.0, 3.0),
                e(65.0, 10.0),
                e(117.0, 14.0),
                e(153.0, 7.0),
                e(197.0, 23.0),
                e(225.0, 5.0),
                e(225.0, 7.0),
                m(229.0),
            ],
        },
        PublishedRow {
            domain: "jaco",
            task: "reach_top_right",
            cells: &[
                e(19.0, 4.0),
                e(81.0, 11.0),
                e(140.0, 47.0),
                e(163.0, 4.0),
                e(219.0, 7.0),
                e(229.0, 6.0),
                e(224.0, 3.0),
                m(231.0),
            ],
        },
    ],
};

/// MIDL's Table 4: humanoid, 2M pretraining and 150k finetuning steps (H.1), 5 seeds.
pub(crate) static TABLE_4: Published = Published {
    source: "the paper's Table 4 (humanoid: 2M pretraining and 150k finetuning steps, H.1; \
             5 seeds)",
    note: "",
    methods: &["disagreement", "ump", "euclid", "midl"],
    rows: &[
        PublishedRow {
            domain: "humanoid",
            task: "stand",
            cells: &[e(4.0, 2.0), e(298.0, 18.0), e(339.0, 22.0), e(338.0, 3.0)],
        },
        PublishedRow {
            domain: "humanoid",
            task: "run",
            cells: &[e(1.0, 1.0), e(82.0, 7.0), e(90.0, 6.0), e(101.0, 11.0)],
        },
        PublishedRow {
            domain: "humanoid",
            task: "walk",
            cells: &[e(2.0, 1.0), e(261.0, 22.0), e(337.0, 29.0), e(355.0, 47.0)],
        },
    ],
};

/// URLB's expert scores (rll-research/url_benchmark#1): a task's normalised score is the
/// return over the expert's.
pub(crate) const URLB_EXPERTS: &[Expert] = &[
    Expert {
        domain: "walker",
        task: "stand",
        score: 984.0,
    },
    Expert {
        domain: "walker",
        task: "walk",
        score: 971.0,
    },
    Expert {
        domain: "walker",
        task: "run",
        score: 796.0,
    },
    Expert {
        domain: "walker",
        task: "flip",
        score: 799.0,
    },
    Expert {
        domain: "quadruped",
        task: "walk",
        score: 866.0,
    },
    Expert {
        domain: "quadruped",
        task: "run",
        score: 888.0,
    },
    Expert {
        domain: "quadruped",
        task: "stand",
        score: 920.0,
    },
    Expert {
        domain: "quadruped",
        task: "jump",
        score: 888.0,
    },
    Expert {
        domain: "jaco",
        task: "reach_top_left",
        score: 191.0,
    },
    Expert {
        domain: "jaco",
        task: "reach_top_right",
        score: 223.0,
    },
    Expert {
        domain: "jaco",
        task: "reach_bottom_left",
        score: 193.0,
    },
    Expert {
        domain: "jaco",
        task: "reach_bottom_right",
        score: 203.0,
    },
];

#[cfg(test)]
mod tests {
    use super::*;

    /// The copied numbers add up to the table's domain totals, and every task has an expert.
    #[test]
    fn table_3_sums_to_its_domain_totals() {
        let total = |method: &str, domain: &str| -> f64 {
            TABLE_3
                .rows
                .iter()
                .filter(|r| r.domain == domain)
                .map(|r| TABLE_3.cell(r.domain, r.task, method).unwrap().0)
                .sum()
        };
        assert_eq!(total("midl", "walker"), 3722.0);
        assert_eq!(total("midl", "quadruped"), 3523.0);
        assert_eq!(total("midl", "jaco"), 879.0);
        assert_eq!(
            total("euclid", "walker") + total("euclid", "quadruped") + total("euclid", "jaco"),
            8053.0
        );
        assert_eq!(total("diayn", "jaco"), 78.0);
        assert_eq!(total("oracle", "quadruped"), 3602.0);
        assert_eq!(TABLE_3.rows.len(), 12);
        assert_eq!(
            TABLE_4.cell("humanoid", "walk", "midl"),
            Some((355.0, Some(47.0)))
        );
        for r in TABLE_3.rows {
            assert!(
                URLB_EXPERTS
                    .iter()
                    .any(|x| x.domain == r.domain && x.task == r.task),
                "{} {}",
                r.domain,
                r.task
            );
        }
    }
}
