//! The suite targets: one row each. Adding a target is a row here (and its config file).

use super::paper::{TABLE_3, TABLE_4, URLB_EXPERTS};
use super::{Column, Scale, Target};

/// URLB's model-free agents run on no world model: the DDPG agent alone.
const MODEL_FREE: &[&str] = &["backbone=none"];

const fn pretrained(method: &'static str, label: &'static str) -> Column {
    Column {
        name: method,
        method,
        label,
        pretrains: true,
        sets: &[],
    }
}

const fn model_free(method: &'static str, label: &'static str) -> Column {
    Column {
        name: method,
        method,
        label,
        pretrains: true,
        sets: MODEL_FREE,
    }
}

/// TD-MPC from scratch on the task reward, with the finetuning budget.
const ORACLE: Column = Column {
    name: "oracle",
    method: "oracle",
    label: "Oracle",
    pretrains: false,
    sets: &[],
};

/// A few hundred agent steps per phase at tiny sizes, in episodes of 200 environment steps:
/// every network 8 to 16 wide, batches of 16, MPPI with 16 samples × 2 iterations, URLB's
/// rewards at their smallest (as midl-agents' mujoco and model-free tests run them).
const MUJOCO_SMOKE: &[&str] = &[
    "preset=small",
    "env.episode_length=200",
    "told.latent_dim=8",
    "told.enc_dim=16",
    "told.mlp_dim=16",
    "ensemble.gate.hidden=[8]",
    "agent.hidden_dim=16",
    "planner.num_samples=16",
    "planner.num_elites=4",
    "planner.iterations=2",
    "pretrain.steps=1000",
    "pretrain.seed_steps=200",
    "pretrain.batch_size=16",
    "pretrain.agent_batch_size=16",
    "pretrain.replay_capacity=2000",
    "finetune.steps=1000",
    "finetune.seed_steps=200",
    "finetune.batch_size=16",
    "finetune.agent_batch_size=16",
    "finetune.replay_capacity=2000",
    "finetune.eval_episodes=1",
    "reward_settings.disagreement.member={ kind = \"mlp\", hidden = [16], activation = \"relu\", residual = false }",
    "reward_settings.diayn.hidden=[16]",
    "reward_settings.aps.hidden=[16]",
    "reward_settings.aps.init_steps=100",
    "reward_settings.aps.lstsq_samples=64",
    "reward_settings.aps.regress_every=20",
    "reward_settings.cic.hidden=[16]",
    "reward_settings.cic.skill_dim=8",
];

const SMOKE_ABOUT: &str = "checks the whole path in minutes (tiny networks, episodes of 200 \
                           environment steps; its returns say nothing about the methods):";

/// The smoke scale of every MuJoCo target.
const MUJOCO_SMOKE_SCALE: Scale = Scale {
    name: "smoke",
    about: SMOKE_ABOUT,
    seeds: 1,
    pretrain_steps: 1000,
    finetune_steps: 1000,
    sets: MUJOCO_SMOKE,
};

/// An ablation of MIDL: its pretraining with `sets` on top, under its own name.
const fn ablation(
    name: &'static str,
    label: &'static str,
    sets: &'static [&'static str],
) -> Column {
    Column {
        name,
        method: "midl",
        label,
        pretrains: true,
        sets,
    }
}

/// Every suite target, in the order `cargo xtask help` lists them.
pub(crate) static TARGETS: [Target; 4] = [
    Target {
        name: "native",
        default_domains: &[],
        suite: "native",
        title: "Native domains: pretraining and finetuning on TD-MPC",
        config: "configs/native.toml",
        features: &[],
        columns: &[pretrained("midl", "MIDL"), pretrained("ump", "UMP"), ORACLE],
        scales: &[
            Scale {
                name: "smoke",
                about: "checks the pipeline in a few minutes:",
                seeds: 1,
                pretrain_steps: 2000,
                finetune_steps: 2000,
                sets: &[
                    "pretrain.steps=2000",
                    "finetune.steps=2000",
                    "finetune.updates=2",
                    "pretrain.seed_steps=1000",
                    "finetune.seed_steps=1000",
                    "finetune.eval_episodes=1",
                ],
            },
            Scale {
                name: "small",
                about: "about an hour on two cores:",
                seeds: 3,
                pretrain_steps: 15_000,
                finetune_steps: 10_000,
                // Two TOLD updates per agent step while finetuning, the same for all three
                // methods: two let the Oracle solve cart-pole swing-up in 10 000 steps.
                sets: &[
                    "pretrain.steps=15000",
                    "finetune.steps=10000",
                    "finetune.updates=2",
                    "pretrain.seed_steps=1000",
                    "finetune.seed_steps=1000",
                    "finetune.eval_episodes=2",
                ],
            },
        ],
        default_scale: "small",
        published: None,
        experts: &[],
        normaliser: None,
        about: "MIDL and UMP finetune from their own reward-free pretraining (Algorithm 1) on \
                the TD-MPC backbone; the Oracle is TD-MPC from scratch on the task reward, with \
                the same finetuning budget. The paper reports no native domain: this is the \
                experiment's outcome at this budget, reported as it came out, far below the \
                paper's (2M pretraining and 100k finetuning steps on URLB).",
    },
    Target {
        name: "urlb",
        default_domains: &[],
        suite: "urlb",
        title: "URLB: walker, quadruped and jaco (paper Section 4.3, Table 3)",
        config: "configs/urlb.toml",
        features: &["mujoco"],
        columns: &[
            model_free("diayn", "DIAYN"),
            model_free("aps", "APS"),
            model_free("disagreement", "Disagreement"),
            model_free("cic", "CIC"),
            pretrained("ump", "UMP"),
            pretrained("euclid", "EUCLID"),
            pretrained("midl", "MIDL"),
            ORACLE,
        ],
        scales: &[
            MUJOCO_SMOKE_SCALE,
            Scale {
                name: "small",
                about: "the config's small preset, sized for two CPU cores (hours per domain):",
                seeds: 3,
                pretrain_steps: 20_000,
                finetune_steps: 10_000,
                sets: &["preset=small"],
            },
            Scale {
                name: "paper",
                about: "the paper's settings (Table 9, H.1), for a cluster (--slurm):",
                seeds: 5,
                pretrain_steps: 2_000_000,
                finetune_steps: 100_000,
                sets: &["preset=paper"],
            },
        ],
        default_scale: "small",
        published: Some(&TABLE_3),
        experts: URLB_EXPERTS,
        normaliser: Some("cic"),
        about: "DIAYN, APS, Disagreement and CIC are URLB's model-free agents (DDPG alone, \
                `backbone = \"none\"`), which pretrain on their intrinsic reward and finetune \
                on the task reward; UMP, EUCLID and MIDL pretrain the TD-MPC backbone and \
                their skills without rewards (Algorithm 1) and finetune by planning with it \
                (Algorithm 2); the Oracle is TD-MPC from scratch on the task reward, with the \
                same finetuning budget (the paper's Oracle trains for 2M steps).",
    },
    Target {
        name: "humanoid",
        default_domains: &[],
        suite: "humanoid",
        title: "Humanoid: stand, walk and run (paper Section 4.4, Table 4)",
        config: "configs/humanoid.toml",
        features: &["mujoco"],
        columns: &[
            model_free("disagreement", "Disagreement"),
            pretrained("ump", "UMP"),
            pretrained("euclid", "EUCLID"),
            pretrained("midl", "MIDL"),
        ],
        scales: &[
            MUJOCO_SMOKE_SCALE,
            Scale {
                name: "small",
                about: "the config's small preset, sized for two CPU cores (hours):",
                seeds: 3,
                pretrain_steps: 20_000,
                finetune_steps: 15_000,
                sets: &["preset=small"],
            },
            Scale {
                name: "paper",
                about: "the paper's settings (Table 9, H.1: 150k finetuning steps on humanoid), \
                        for a cluster (--slurm):",
                seeds: 5,
                pretrain_steps: 2_000_000,
                finetune_steps: 150_000,
                sets: &["preset=paper"],
            },
        ],
        default_scale: "small",
        published: Some(&TABLE_4),
        experts: &[],
        normaliser: Some("ump"),
        about: "Disagreement is URLB's model-free agent (DDPG alone, `backbone = \"none\"`); \
                UMP, EUCLID and MIDL pretrain the TD-MPC backbone and their skills without \
                rewards (Algorithm 1) and finetune by planning with it (Algorithm 2).",
    },
    Target {
        name: "ablations",
        default_domains: &["walker"],
        suite: "urlb",
        title: "Ablations of MIDL on URLB's walker: Eq. 8's terms, the gate, the number of skills",
        config: "configs/urlb.toml",
        features: &["mujoco"],
        columns: &[
            pretrained("midl", "MIDL"),
            ablation("midl-beta0", "β = 0", &["reward_settings.midl.beta=0"]),
            ablation(
                "midl-no-mixture",
                "no mixture term",
                &["reward_settings.midl.mixture=none"],
            ),
            ablation(
                "midl-uniform",
                "uniform mixing",
                &["reward_settings.midl.mixture=uniform"],
            ),
            ablation("midl-z2", "2 skills", &["ensemble.num_members=2"]),
            ablation("midl-z8", "8 skills", &["ensemble.num_members=8"]),
        ],
        scales: &[
            MUJOCO_SMOKE_SCALE,
            Scale {
                name: "small",
                about: "the config's small preset, sized for two CPU cores (hours):",
                seeds: 3,
                pretrain_steps: 20_000,
                finetune_steps: 10_000,
                sets: &["preset=small"],
            },
        ],
        default_scale: "small",
        published: None,
        experts: URLB_EXPERTS,
        normaliser: Some("midl"),
        about: "MIDL as in `reproduce urlb`, and the same with one part changed each: Eq. 8 \
                without its disagreement term (β = 0), without its mixture term (the skill's \
                own log-likelihood alone), with the uniform average of the members in place of \
                the gated mixture, and with 2 or 8 skills instead of 4 (`ensemble.num_members`, \
                one latent member per skill). Only the pretraining reward or the ensemble \
                changes; every run finetunes by planning with its own pretrained model \
                (Algorithm 2). `--domains` picks other URLB domains.",
    },
];
