//! The registry and the method table, walked whole: on every domain this build has, every
//! method pretrains on every backbone it runs on (at least one update of the backbone and of the
//! skill policies, or of the agent without a model), finetunes where the backbone can plan or
//! the agent learns alone, and is refused on the others with an error naming the pair.

mod common;

use common::{chain, finished, load, read, scratch};
use midl_agents::methods::METHODS;
use midl_agents::{finetune, pretrain, BackboneKind, RunControl};
use midl_envs::registry;

/// A few dozen steps at tiny sizes: enough for updates, on any domain.
fn tiny(domain: &str, method: &str, backbone: BackboneKind) -> Vec<String> {
    let mut sets: Vec<String> = [
        format!("env.domain={domain}"),
        format!("method={method}"),
        format!("backbone={}", backbone.name()),
        "env.episode_length=40".into(),
        "env.action_repeat=2".into(),
        "told.latent_dim=8".into(),
        "told.enc_dim=16".into(),
        "told.mlp_dim=16".into(),
        "told.horizon=2".into(),
        "ensemble.gate.hidden=[8]".into(),
        "agent.hidden_dim=16".into(),
        "pretrain.steps=120".into(),
        "pretrain.seed_steps=40".into(),
        "pretrain.batch_size=4".into(),
        "pretrain.agent_batch_size=8".into(),
        "pretrain.replay_capacity=500".into(),
        "finetune.agent_batch_size=8".into(),
        "finetune.steps=80".into(),
        "finetune.seed_steps=40".into(),
        "finetune.batch_size=4".into(),
        "finetune.replay_capacity=500".into(),
        "finetune.eval_episodes=1".into(),
        "planner.num_samples=16".into(),
        "planner.num_elites=4".into(),
        "planner.iterations=1".into(),
        "planner.horizon=2".into(),
    ]
    .into();
    if backbone == BackboneKind::State {
        // TOLD's members are its own MLPs (told.mlp_dim); the state ensemble's are set here.
        sets.push("ensemble.member={ kind = \"mlp\", hidden = [16] }".into());
    }
    sets
}

/// Whether the last metrics row of `dir` has a backbone loss (an update happened), or without
/// a world model an agent's critic loss.
fn updated(dir: &std::path::Path, backbone: BackboneKind) -> bool {
    let text = String::from_utf8(read(dir, "metrics.csv")).unwrap();
    let header: Vec<&str> = text.lines().next().unwrap().split(',').collect();
    let last: Vec<&str> = text.lines().last().unwrap().split(',').collect();
    let name = match backbone {
        BackboneKind::None => "critic_loss",
        _ => "member_loss",
    };
    let col = header.iter().position(|&c| c == name).unwrap();
    !last[col].is_empty()
}

#[test]
fn every_method_and_backbone_runs_or_is_refused_on_every_domain() {
    let root = scratch("table");
    let mut ran = 0;
    for domain in registry::domains() {
        if !domain.available() {
            eprintln!(
                "{}: not in this build (feature `{}`), not exercised",
                domain.name,
                domain.feature.unwrap_or("?")
            );
            continue;
        }
        for method in METHODS {
            for backbone in [BackboneKind::State, BackboneKind::Told, BackboneKind::None] {
                let sets = tiny(domain.name, method.name, backbone);
                let refs: Vec<&str> = sets.iter().map(String::as_str).collect();
                let tag = format!("{} {} {}", domain.name, method.name, backbone.name());
                let runs_on = method.backbones.contains(&backbone);
                let config = match midl_agents::RunConfig::load("", &sets) {
                    Ok(c) => c,
                    Err(e) => {
                        assert!(!runs_on, "{tag}: {e}");
                        let text = e.to_string();
                        assert!(
                            text.contains(method.name) && text.contains(backbone.name()),
                            "{tag}: the refusal `{text}` does not name the pair"
                        );
                        continue;
                    }
                };
                assert!(runs_on, "{tag} was accepted");
                let pre_dir = root.join(tag.replace(' ', "-"));
                if method.pretrains() {
                    let r = finished(
                        pretrain(&config, &pre_dir, &RunControl::default())
                            .unwrap_or_else(|e| panic!("{tag}: {}", chain(&e))),
                    );
                    assert_eq!(r.phase, "pretrain");
                    assert!(
                        updated(&pre_dir, backbone),
                        "{tag}: no backbone update in pretraining"
                    );
                } else {
                    let err = pretrain(&config, &pre_dir, &RunControl::default()).unwrap_err();
                    assert!(
                        err.to_string().contains("does not pretrain"),
                        "{tag}: {err}"
                    );
                }
                let task = domain.tasks[0];
                let ft = load(
                    "",
                    &[refs.as_slice(), &[&format!("env.task={task}")]].concat(),
                );
                let ft_dir = root.join(format!("{}-ft", tag.replace(' ', "-")));
                let from = method.pretrains().then_some(pre_dir.as_path());
                match (
                    backbone,
                    finetune(&ft, from, &ft_dir, &RunControl::default()),
                ) {
                    (BackboneKind::Told | BackboneKind::None, Ok(outcome)) => {
                        let r = finished(outcome);
                        assert!(r.eval_return.unwrap().is_finite(), "{tag}");
                        assert!(updated(&ft_dir, backbone), "{tag}: no update in finetuning");
                        ran += 1;
                    }
                    (BackboneKind::Told | BackboneKind::None, Err(e)) => {
                        panic!("{tag}: finetuning failed: {}", chain(&e))
                    }
                    (BackboneKind::State, Ok(_)) => panic!("{tag}: the state backbone finetuned"),
                    (BackboneKind::State, Err(e)) => {
                        let text = e.to_string();
                        assert!(
                            text.contains("state") && text.contains("told"),
                            "{tag}: {text}"
                        );
                    }
                }
            }
        }
    }
    assert!(ran >= 5 * 11, "only {ran} finetuning runs");
    let _ = std::fs::remove_dir_all(root);
}
