//! `midl envs` end to end: the list, a rollout that matches the library's, and bad input
//! refused in one sentence with a non-zero exit and no output file.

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

#[cfg(not(feature = "mujoco"))]
#[test]
fn without_the_feature_envs_says_how_to_get_it() {
    let (ok, _, err) = run(&["envs", "list"]);
    assert!(!ok);
    assert!(
        err.contains("built without the `mujoco` feature") && err.contains("setup-mujoco"),
        "{err}"
    );
}

#[cfg(feature = "mujoco")]
mod with_mujoco {
    use super::*;
    use std::path::{Path, PathBuf};

    use midl_envs::mujoco::{self, InitState};
    use midl_envs::Env;

    /// A fresh, empty folder under the system's temporary folder.
    fn scratch(name: &str) -> PathBuf {
        let dir =
            std::env::temp_dir().join(format!("midl-envs-test-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    /// A path as a command-line argument.
    fn s(p: &Path) -> &str {
        p.to_str().unwrap()
    }

    const ACTIONS: &str = "0.5,-0.25,1,-1,0,0.125\n-0.75,0.5,0.25,1,-0.5,0\n0,0,0,0,0,0\n";

    #[test]
    fn list_shows_every_task_with_its_sizes() {
        let (ok, out, err) = run(&["envs", "list"]);
        assert!(ok, "{err}");
        let lines: Vec<&str> = out.lines().collect();
        assert!(lines[0].starts_with("domain"), "{out}");
        let tasks: usize = mujoco::domains().iter().map(|d| d.tasks.len()).sum();
        assert_eq!(lines.len(), 1 + tasks, "{out}");
        let walk: Vec<&str> = lines
            .iter()
            .find(|l| l.starts_with("walker") && l.contains(" walk "))
            .unwrap()
            .split_whitespace()
            .collect();
        assert_eq!(walk, ["walker", "walk", "24", "6", "1000"]);
        let jaco: Vec<&str> = lines
            .iter()
            .find(|l| l.contains("reach_bottom_right"))
            .unwrap()
            .split_whitespace()
            .collect();
        assert_eq!(jaco, ["jaco", "reach_bottom_right", "55", "9", "250"]);
        // The columns line up: every row's observation size ends where the header's `obs`
        // does.
        let end = lines[0].find("obs").unwrap() + 3;
        for line in &lines[1..] {
            assert!(line[..end].ends_with(char::is_numeric), "{line}");
            assert_eq!(line.as_bytes()[end], b' ', "{line}");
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
                "unknown domain `walkr`",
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
                "unknown task `jog`",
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
