//! `midl envs` end to end: the list (as a table and as JSON) is the registry, a rollout matches
//! the library's, and bad input is refused in one sentence with a non-zero exit and no output
//! file.

use std::process::Command;

fn midl() -> Command {
    Command::new(env!("CARGO_BIN_EXE_midl"))
}

/// Runs `midl` with `args`; returns (success, stdout, stderr).
fn run(args: &[&str]) -> (bool, String, String) {
    let out = midl().args(args).output().expect("the midl binary runs");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// A fresh, empty folder under the system's temporary folder, unique to this call.
fn scratch(name: &str) -> std::path::PathBuf {
    use std::sync::atomic::{AtomicUsize, Ordering};
    static NEXT: AtomicUsize = AtomicUsize::new(0);
    let n = NEXT.fetch_add(1, Ordering::Relaxed);
    let dir =
        std::env::temp_dir().join(format!("midl-envs-test-{}-{n}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// The rows of `midl envs list`'s table, split into cells (the header first). Cells are
/// separated by two spaces or more, and the tasks cell holds single spaces only.
fn list_rows() -> Vec<Vec<String>> {
    let (ok, out, err) = run(&["envs", "list"]);
    assert!(ok, "{err}");
    out.lines()
        .take_while(|l| !l.is_empty())
        .map(|l| {
            l.split("  ")
                .map(str::trim)
                .filter(|c| !c.is_empty())
                .map(str::to_owned)
                .collect()
        })
        .collect()
}

#[test]
fn list_prints_the_registry() {
    let (ok, out, _) = run(&["envs", "list"]);
    assert!(ok);
    let lines: Vec<&str> = out.lines().collect();
    let header: Vec<&str> = lines[0].split_whitespace().collect();
    assert_eq!(
        header,
        ["domain", "suite", "repeat", "episode", "obs", "action", "needs", "pretrain", "tasks"]
    );
    let domains = midl_envs::registry::domains();
    for (d, line) in domains.iter().zip(&lines[1..]) {
        let cells: Vec<&str> = line.split_whitespace().collect();
        let tasks = d.tasks.join(", ");
        assert!(line.ends_with(&format!("  {tasks}")), "{line}");
        assert_eq!(cells[0], d.name);
        assert_eq!(cells[1], d.suite.name());
        assert_eq!(cells[2], d.action_repeat.to_string(), "{line}");
        assert_eq!(cells[3], d.episode_length.to_string(), "{line}");
        assert_eq!(cells[6], d.feature.unwrap_or("-"), "{line}");
        assert_eq!(cells[7], "reward_free", "{line}");
        if d.available() {
            let env = d.build(&Default::default()).unwrap();
            assert_eq!(cells[4], env.obs_dim().to_string(), "{line}");
            assert_eq!(cells[5], env.action_dim().to_string(), "{line}");
        } else {
            assert_eq!(&cells[4..6], ["-", "-"], "{line}");
        }
    }
    let cartpole: Vec<&str> = lines
        .iter()
        .find(|l| l.starts_with("cartpole"))
        .unwrap()
        .split_whitespace()
        .take(6)
        .collect();
    assert_eq!(cartpole, ["cartpole", "native", "8", "1000", "5", "1"]);
    // The columns line up: every row's observation size ends where the header's `obs` does.
    let end = lines[0].find("obs").unwrap() + 3;
    for line in &lines[1..=domains.len()] {
        assert!(
            line[..end].ends_with(|c: char| c.is_numeric() || c == '-'),
            "{line}"
        );
        assert_eq!(line.as_bytes()[end], b' ', "{line}");
    }
    let note = out.contains("built without the `mujoco` feature");
    assert_eq!(note, cfg!(not(feature = "mujoco")), "{out}");
    let rows = list_rows();
    assert_eq!(rows.len(), 1 + domains.len());
    for (d, row) in domains.iter().zip(&rows[1..]) {
        assert_eq!(row.len(), 9, "{row:?}");
        assert_eq!(row[8], d.tasks.join(", "));
    }
}

#[test]
fn list_json_holds_every_row() {
    let (ok, out, err) = run(&["envs", "list", "--json"]);
    assert!(ok, "{err}");
    let json: serde_json::Value = serde_json::from_str(&out).unwrap();
    let rows = json["domains"].as_array().unwrap();
    let domains = midl_envs::registry::domains();
    assert_eq!(rows.len(), domains.len());
    for (d, row) in domains.iter().zip(rows) {
        assert_eq!(row["name"], d.name);
        assert_eq!(row["suite"], d.suite.name());
        assert_eq!(row["tasks"], serde_json::json!(d.tasks));
        assert_eq!(row["benchmark_tasks"], serde_json::json!(d.benchmark_tasks));
        assert_eq!(row["reward_free_task"], "reward_free");
        assert_eq!(row["action_repeat"], d.action_repeat);
        assert_eq!(row["episode_length"], d.episode_length);
        assert_eq!(row["feature"], serde_json::json!(d.feature));
        assert_eq!(row["available"], d.available());
        assert_eq!(row["obs_dim"].is_u64(), d.available(), "{row}");
    }
    assert_eq!(rows[2]["obs_dim"], 5);
    assert_eq!(
        rows[2]["benchmark_tasks"],
        serde_json::json!(["balance", "swingup"])
    );
}

#[test]
fn a_native_rollout_matches_the_library() {
    use midl_envs::registry::{self, EnvRequest};
    let dir = scratch("native");
    let actions = dir.join("a.csv");
    std::fs::write(&actions, "0.5\n-1\n1\n0\n").unwrap();
    let out = dir.join("out.csv");
    let (ok, _, err) = run(&[
        "envs",
        "rollout",
        "--env",
        "cartpole",
        "--task",
        "swingup",
        "--seed",
        "3",
        "--actions",
        actions.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let text = std::fs::read_to_string(&out).unwrap();
    let mut env = registry::find("cartpole")
        .unwrap()
        .build(&EnvRequest {
            task: Some("swingup".into()),
            action_repeat: Some(1),
            ..EnvRequest::default()
        })
        .unwrap();
    let parsed = vec![vec![0.5], vec![-1.0], vec![1.0], vec![0.0]];
    let expected = midl_envs::replay::rollout(&mut *env, 3, &parsed).unwrap();
    // Shortest round-trip printing: the CSV holds the exact values.
    assert_eq!(text, expected.to_csv());
    assert_eq!(text.lines().count(), 5);
    assert!(expected.rewards.iter().all(|r| *r > 0.0));

    // The toy's actions are bounded by its own action bound, 0.1.
    let big = dir.join("big.csv");
    std::fs::write(&big, "0.05,0\n0,0.5\n").unwrap();
    let (ok, _, err) = run(&[
        "envs",
        "rollout",
        "--env",
        "point_mass_wind",
        "--task",
        "reach_origin",
        "--seed",
        "0",
        "--actions",
        big.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!ok);
    assert!(
        err.contains("row 2, column 2 of the actions is `0.5`, not a number in [-0.1, 0.1]"),
        "{err}"
    );
    // An unknown task names the domain's tasks; a physics state needs a MuJoCo domain.
    let (ok, _, err) = run(&[
        "envs",
        "rollout",
        "--env",
        "pendulum",
        "--task",
        "swing",
        "--seed",
        "0",
        "--actions",
        actions.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!ok);
    assert!(
        err.contains("`env.task` = \"swing\": must be one of reward_free, swingup"),
        "{err}"
    );
    let (ok, _, err) = run(&[
        "envs",
        "rollout",
        "--env",
        "pendulum",
        "--task",
        "swingup",
        "--init-state",
        actions.to_str().unwrap(),
        "--actions",
        actions.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!ok);
    assert!(err.contains("`pendulum` is not a MuJoCo domain"), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
}

#[cfg(not(feature = "mujoco"))]
#[test]
fn without_the_feature_a_mujoco_domain_says_how_to_get_it() {
    let dir = scratch("nofeature");
    let actions = dir.join("a.csv");
    std::fs::write(&actions, "0,0,0,0,0,0\n").unwrap();
    let out = dir.join("out.csv");
    for extra in [["--seed", "0"], ["--init-state", actions.to_str().unwrap()]] {
        let mut args = vec!["envs", "rollout", "--env", "walker", "--task", "walk"];
        args.extend(extra);
        args.extend([
            "--actions",
            actions.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        let (ok, _, err) = run(&args);
        assert!(!ok);
        assert!(
            err.contains("needs the `mujoco` feature") && err.contains("setup-mujoco"),
            "{err}"
        );
        assert_eq!(err.trim().lines().count(), 1, "{err}");
        assert!(!out.exists());
    }
}

#[cfg(feature = "mujoco")]
mod with_mujoco {
    use super::*;
    use std::path::Path;

    use midl_envs::mujoco::{self, InitState};
    use midl_envs::Env;

    /// A path as a command-line argument.
    fn s(p: &Path) -> &str {
        p.to_str().unwrap()
    }

    const ACTIONS: &str = "0.5,-0.25,1,-1,0,0.125\n-0.75,0.5,0.25,1,-0.5,0\n0,0,0,0,0,0\n";

    #[test]
    fn list_shows_the_mujoco_domains_with_their_sizes() {
        let rows = list_rows();
        let row = |name: &str| rows.iter().find(|r| r[0] == name).unwrap().clone();
        assert_eq!(
            row("walker"),
            [
                "walker",
                "urlb",
                "2",
                "1000",
                "24",
                "6",
                "mujoco",
                "reward_free",
                "stand, walk, run, flip"
            ]
        );
        assert_eq!(&row("jaco")[..6], ["jaco", "urlb", "2", "250", "55", "9"]);
        assert_eq!(&row("quadruped")[2..6], ["4", "1000", "78", "12"]);
        for info in mujoco::domains() {
            let r = row(info.name);
            assert_eq!(r[4], info.obs_dim.to_string());
            assert_eq!(r[5], info.action_dim.to_string());
            assert_eq!(r[8], info.tasks.join(", "));
        }
    }

    /// Parses the rollout CSV into (header, rows of numbers).
    fn read_csv(path: &Path) -> (Vec<String>, Vec<Vec<f64>>) {
        let text = std::fs::read_to_string(path).unwrap();
        let mut lines = text.lines();
        let header = lines
            .next()
            .unwrap()
            .split(',')
            .map(str::to_owned)
            .collect();
        let rows = lines
            .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
            .collect();
        (header, rows)
    }

    #[test]
    fn rollouts_match_the_library_from_a_seed_and_from_a_state() {
        let dir = scratch("good");
        let actions = dir.join("a.csv");
        std::fs::write(&actions, ACTIONS).unwrap();
        let parsed = mujoco::parse_actions_csv(ACTIONS, 6).unwrap();
        let init = InitState::new(
            vec![0.0, 0.1, 0.2, 0.3, -0.4, 0.1, 0.2, -0.3, 0.0],
            vec![0.5, 0.0, -0.5, 0.0, 1.0, 0.0, 0.0, 0.0, -1.0],
        );
        let state = dir.join("s.json");
        std::fs::write(
            &state,
            format!(r#"{{"qpos": {:?}, "qvel": {:?}}}"#, init.qpos, init.qvel),
        )
        .unwrap();
        for (task, from) in [("walk", None), ("flip", Some(&init))] {
            let out = dir.join(format!("{task}.csv"));
            let mut args = vec!["envs", "rollout", "--env", "walker", "--task", task];
            match from {
                Some(_) => args.extend(["--init-state", s(&state)]),
                None => args.extend(["--seed", "11"]),
            }
            args.extend(["--actions", s(&actions), "--out", s(&out)]);
            let (ok, _, err) = run(&args);
            assert!(ok, "{err}");
            let (header, rows) = read_csv(&out);
            assert_eq!(header.len(), 2 + 24);
            assert_eq!(&header[..3], ["step", "reward", "obs_0"]);
            assert_eq!(header[25], "obs_23");
            let mut env = mujoco::make("walker", task).unwrap();
            let expected = mujoco::rollout(&mut env, 11, from, &parsed).unwrap();
            assert_eq!(rows.len(), 3);
            for (t, row) in rows.iter().enumerate() {
                assert_eq!(row[0], (t + 1) as f64);
                // Shortest round-trip printing: the CSV holds the exact values.
                assert_eq!(row[1], expected.rewards[t], "{task} step {t}");
                assert_eq!(
                    &row[2..],
                    &expected.obs[t * 24..(t + 1) * 24],
                    "{task} step {t}"
                );
            }
            assert_eq!(env.obs_dim(), 24);
        }
    }

    #[test]
    fn a_jaco_rollout_starts_from_the_bricks_pose_given_in_the_state() {
        let dir = scratch("jaco");
        // A seeded reset's state, written with the brick's pose apart from the robot's qpos.
        let mut env = mujoco::make("jaco", "reach_top_left").unwrap();
        mujoco::rollout(&mut env, 5, None, &[]).unwrap();
        let qpos = env.physics().qpos().to_vec();
        let qvel = env.physics().qvel().to_vec();
        let state = dir.join("s.json");
        std::fs::write(
            &state,
            format!(
                r#"{{"qpos": {:?}, "qvel": {:?}, "prop": {{"pos": {:?}, "quat": {:?}}}}}"#,
                &qpos[..9],
                qvel,
                &qpos[9..12],
                &qpos[12..16]
            ),
        )
        .unwrap();
        let rows = "0.5,-0.25,1,-1,0,0.125,1,1,1\n-0.75,0.5,0.25,1,-0.5,0,-1,0,1\n";
        let actions = dir.join("a.csv");
        std::fs::write(&actions, rows).unwrap();
        let out = dir.join("out.csv");
        let (ok, _, err) = run(&[
            "envs",
            "rollout",
            "--env",
            "jaco",
            "--task",
            "reach_top_left",
            "--init-state",
            s(&state),
            "--actions",
            s(&actions),
            "--out",
            s(&out),
        ]);
        assert!(ok, "{err}");
        let (header, got) = read_csv(&out);
        assert_eq!(header.len(), 2 + 55);
        // The library's rollout from the whole qpos, the brick's pose included.
        let whole = InitState::new(qpos.clone(), qvel.clone());
        let parsed = mujoco::parse_actions_csv(rows, 9).unwrap();
        let expected = mujoco::rollout(&mut env, 0, Some(&whole), &parsed).unwrap();
        assert_eq!(got.len(), 2);
        for (t, row) in got.iter().enumerate() {
            assert_eq!(row[1], expected.rewards[t], "step {t}");
            assert_eq!(&row[2..], &expected.obs[t * 55..(t + 1) * 55], "step {t}");
        }
        // The brick's position (its bounding-box site, 1.19 cm above its origin) is where
        // the state put it.
        assert!(
            (got[0][2 + 52] - qpos[9]).abs() < 1e-3,
            "{:?}",
            &got[0][54..57]
        );

        // A prop for a domain without one, and a prop quaternion that is not a unit one.
        let walker_state = dir.join("w.json");
        std::fs::write(
            &walker_state,
            r#"{"qpos": [0,0,0,0,0,0,0,0,0], "qvel": [0,0,0,0,0,0,0,0,0], "prop": {"pos": [0,0,0], "quat": [1,0,0,0]}}"#,
        )
        .unwrap();
        let bent = dir.join("q.json");
        std::fs::write(
            &bent,
            format!(
                r#"{{"qpos": {:?}, "qvel": {:?}, "prop": {{"pos": [0, 0, 0], "quat": [2, 0, 0, 0]}}}}"#,
                &qpos[..9],
                qvel
            ),
        )
        .unwrap();
        let walker_actions = dir.join("wa.csv");
        std::fs::write(&walker_actions, ACTIONS).unwrap();
        for (domain, task, state, acts, expected) in [
            (
                "walker",
                "walk",
                &walker_state,
                &walker_actions,
                "walker has no prop",
            ),
            (
                "jaco",
                "reach_top_left",
                &bent,
                &actions,
                "must be a unit quaternion",
            ),
        ] {
            let bad_out = dir.join("bad.csv");
            let (ok, _, err) = run(&[
                "envs",
                "rollout",
                "--env",
                domain,
                "--task",
                task,
                "--init-state",
                s(state),
                "--actions",
                s(acts),
                "--out",
                s(&bad_out),
            ]);
            assert!(!ok && err.contains(expected), "{domain}: {err}");
            assert_eq!(err.trim().lines().count(), 1, "{err}");
            assert!(!bad_out.exists());
        }
    }

    #[test]
    fn bad_input_is_one_sentence_and_writes_nothing() {
        let dir = scratch("bad");
        let good = dir.join("good.csv");
        std::fs::write(&good, ACTIONS).unwrap();
        let file = |name: &str, text: &str| {
            let p = dir.join(name);
            std::fs::write(&p, text).unwrap();
            p
        };
        let short = file("short.csv", "0,0,0\n");
        let big = file("big.csv", "0,0,0,0,0,0\n0,0,1.5,0,0,0\n");
        let text = file("text.csv", "0,0,zero,0,0,0\n");
        let empty = file("empty.csv", "\n");
        let long = file("long.csv", &"0,0,0,0,0,0\n".repeat(1001));
        let bad_state = file("state.json", r#"{"qpos": [0, 0], "qvel": []}"#);
        let typo_state = file("typo.json", r#"{"qpos": [], "qvel": [], "time": 0}"#);
        let missing = dir.join("none.csv");
        let out = dir.join("out.csv");
        let cases: Vec<(Vec<&str>, &str)> = vec![
            (
                vec![
                    "--env",
                    "walkr",
                    "--task",
                    "walk",
                    "--seed",
                    "0",
                    "--actions",
                    s(&good),
                ],
                "`env.domain` = \"walkr\": must be one of",
            ),
            (
                vec![
                    "--env",
                    "walker",
                    "--task",
                    "jog",
                    "--seed",
                    "0",
                    "--actions",
                    s(&good),
                ],
                "`env.task` = \"jog\": must be one of reward_free, stand, walk, run, flip",
            ),
            (
                vec![
                    "--env",
                    "walker",
                    "--task",
                    "walk",
                    "--seed",
                    "0",
                    "--actions",
                    s(&short),
                ],
                "row 1 of the actions has 3 values",
            ),
            (
                vec![
                    "--env",
                    "walker",
                    "--task",
                    "walk",
                    "--seed",
                    "0",
                    "--actions",
                    s(&big),
                ],
                "row 2, column 3 of the actions is `1.5`",
            ),
            (
                vec![
                    "--env",
                    "walker",
                    "--task",
                    "walk",
                    "--seed",
                    "0",
                    "--actions",
                    s(&text),
                ],
                "column 3 of the actions is `zero`",
            ),
            (
                vec![
                    "--env",
                    "walker",
                    "--task",
                    "walk",
                    "--seed",
                    "0",
                    "--actions",
                    s(&empty),
                ],
                "holds no action",
            ),
            (
                vec![
                    "--env",
                    "walker",
                    "--task",
                    "walk",
                    "--seed",
                    "0",
                    "--actions",
                    s(&long),
                ],
                "1001 actions are more than the 1000 steps",
            ),
            (
                vec![
                    "--env",
                    "walker",
                    "--task",
                    "walk",
                    "--seed",
                    "0",
                    "--actions",
                    s(&missing),
                ],
                "reading",
            ),
            (
                vec![
                    "--env",
                    "walker",
                    "--task",
                    "walk",
                    "--init-state",
                    s(&bad_state),
                    "--actions",
                    s(&good),
                ],
                "qpos must have 9 values",
            ),
            (
                vec![
                    "--env",
                    "walker",
                    "--task",
                    "walk",
                    "--init-state",
                    s(&typo_state),
                    "--actions",
                    s(&good),
                ],
                "unknown field `time`",
            ),
        ];
        for (args, expected) in cases {
            let mut all = vec!["envs", "rollout"];
            all.extend(&args);
            all.extend(["--out", s(&out)]);
            let (ok, _, err) = run(&all);
            assert!(!ok, "{args:?} succeeded");
            assert!(err.contains(expected), "{args:?}: {err}");
            assert_eq!(
                err.trim().lines().count(),
                1,
                "{args:?}: not one line: {err}"
            );
            assert!(!out.exists(), "{args:?} wrote {}", out.display());
        }
        // No seed and no state is refused by the parser.
        let (ok, _, err) = run(&[
            "envs",
            "rollout",
            "--env",
            "walker",
            "--task",
            "walk",
            "--actions",
            s(&good),
            "--out",
            s(&out),
        ]);
        assert!(!ok && err.contains("--seed"), "{err}");
        assert!(!out.exists());
    }
}
