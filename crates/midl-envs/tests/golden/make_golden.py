#!/usr/bin/env python3
"""Generates the golden trajectories under this folder with Python dm_control.

Not needed by the tests, which only read the JSON files it writes. Run it from anywhere:

    python3 make_golden.py

It builds a throwaway virtual environment in a temporary folder, installs the pinned
mujoco==3.17.0, dm-control==1.0.50 and gymnasium==1.4.0 from the Python package registry into
it, re-runs itself there, and writes one `<domain>_<task>.json` per task next to this file
(Swimmer-v5 as `swimmer_forward.json`, URLB's jaco reach as `jaco_<task>.json`).

Each file holds a few short trajectories. A trajectory starts from a physics state (qpos,
qvel), set the way dm_control's `reset_context` leaves it (data reset, qpos and qvel set,
mj_forward), and records the observation after that reset, then per step the action, the
reward and the flat observation (dm_control's observation dict in order). The first
trajectory's state is dm_control's own seeded reset; the others are states reached by random
actions, so that the tests also cover moving states. midl's seeding differs from
dm_control's, which is why the state is carried rather than the seed.

URLB's jaco reach is no package: `jaco_task` assembles it from dm_control's composer parts as
URLB's `custom_dmc_tasks/jaco.py` does (rl-facts §2.3). Its initial state (the finger closure,
the IK-placed arm, the settled brick) is carried the same way: `qpos` holds the robot's 9 joint
positions, `prop` the brick's pose (`pos`, `quat` of its free joint) and `qvel` all 15
velocities (the brick's linear and angular velocity last).
"""

import json
import os
import subprocess
import sys
import tempfile

MUJOCO = "mujoco==3.17.0"
DM_CONTROL = "dm-control==1.0.50"
GYMNASIUM = "gymnasium==1.4.0"
EXTRAS = ["imageio", "packaging"]  # imported by gymnasium.envs.mujoco, not in its wheel's deps
HERE = os.path.dirname(os.path.abspath(__file__))
STEPS = 20
WARMUPS = [None, 150, 400]  # None: dm_control's reset state; n: after n random steps


def bootstrap():
    with tempfile.TemporaryDirectory(prefix="midl-golden-") as tmp:
        venv = os.path.join(tmp, "venv")
        subprocess.run([sys.executable, "-m", "venv", venv], check=True)
        python = os.path.join(venv, "bin", "python")
        subprocess.run([python, "-m", "pip", "install", "--quiet", MUJOCO, DM_CONTROL,
                        GYMNASIUM, *EXTRAS],
                       check=True)
        env = dict(os.environ, MIDL_GOLDEN_INSIDE="1", MUJOCO_GL="disable")
        subprocess.run([python, os.path.abspath(__file__)], check=True, env=env)


def flat(obs):
    import numpy as np
    return np.concatenate([np.asarray(v, dtype=np.float64).ravel() for v in obs.values()])


def walker_flip_reward(physics):
    """URLB's walker flip (custom_dmc_tasks/walker.py): the suite walker's stand reward
    times (5 move + 1)/6, move = tol(torso subtree angular momentum about y, (5, inf),
    margin 5, value 0, linear)."""
    from dm_control.utils import rewards
    standing = rewards.tolerance(physics.torso_height(), bounds=(1.2, float("inf")),
                                 margin=0.6)
    upright = (1 + physics.torso_upright()) / 2
    stand = (3 * standing + upright) / 4
    move = rewards.tolerance(physics.named.data.subtree_angmom["torso"][1],
                             bounds=(5, float("inf")), margin=5, value_at_margin=0,
                             sigmoid="linear")
    return stand * (5 * move + 1) / 6


def quadruped_upright(physics):
    from dm_control.utils import rewards
    return rewards.tolerance(physics.torso_upright(), bounds=(1.0, float("inf")),
                             sigmoid="linear", margin=2.0, value_at_margin=0)


def quadruped_stand_reward(physics):
    """URLB's quadruped stand (custom_dmc_tasks/quadruped.py): the upright term alone."""
    return float(quadruped_upright(physics))


def quadruped_jump_reward(physics):
    """URLB's quadruped jump: upright times tol(z of the `center_of_mass` subtreecom sensor,
    (1, inf), margin 1, value 0.5, linear)."""
    from dm_control.utils import rewards
    height = physics.named.data.sensordata["center_of_mass"][2]
    jump = rewards.tolerance(height, bounds=(1.0, float("inf")), margin=1.0,
                             value_at_margin=0.5, sigmoid="linear")
    return float(quadruped_upright(physics)) * jump


# (domain, task): (how to load it, a reward override or None)
TASKS = {
    ("walker", "stand"): (("walker", "stand"), None),
    ("walker", "walk"): (("walker", "walk"), None),
    ("walker", "run"): (("walker", "run"), None),
    # URLB's flip is not in the suite; its physics and observation are the suite walker's.
    ("walker", "flip"): (("walker", "walk"), walker_flip_reward),
    ("quadruped", "walk"): (("quadruped", "walk"), None),
    ("quadruped", "run"): (("quadruped", "run"), None),
    # URLB's stand and jump use the walk model (floor 10) with their own rewards.
    ("quadruped", "stand"): (("quadruped", "walk"), quadruped_stand_reward),
    ("quadruped", "jump"): (("quadruped", "walk"), quadruped_jump_reward),
    ("humanoid", "stand"): (("humanoid", "stand"), None),
    ("humanoid", "walk"): (("humanoid", "walk"), None),
    ("humanoid", "run"): (("humanoid", "run"), None),
}


JACO_TASKS = {"reach_top_left": (-0.09, 0.09), "reach_top_right": (0.09, 0.09),
              "reach_bottom_left": (-0.09, -0.09), "reach_bottom_right": (0.09, -0.09)}
# A jaco episode has 250 steps. "near": the pinch site put by IK 7 cm above the brick, so that
# the rewards are far from 0 (random actions from a random start rarely come close).
JACO_WARMUPS = [None, 100, 200, "near"]


def jaco_task(task):
    """URLB's reach task with the Duplo target (use_site=False) and PERFECT_FEATURES."""
    from dm_control import composer
    from dm_control.composer import initializers
    from dm_control.composer.variation import distributions
    from dm_control.entities import props
    from dm_control.manipulation.shared import (arenas, cameras, constants, observations,
                                                robots, workspaces)
    from dm_control.utils import rewards
    import numpy as np
    settings = observations.PERFECT_FEATURES
    x, y = JACO_TASKS[task]
    z = 0.001  # _PROP_Z_OFFSET

    class Reach(composer.Task):
        def __init__(self):
            self._arena = arenas.Standard()
            self._arm = robots.make_arm(obs_settings=settings)
            self._hand = robots.make_hand(obs_settings=settings)
            self._prop = props.Duplo(observable_options=observations.make_options(
                settings, observations.FREEPROP_OBSERVABLES))
            self._arm.attach(self._hand)
            self._arena.attach_offset(self._arm, offset=robots.ARM_OFFSET)
            self.control_timestep = constants.CONTROL_TIMESTEP
            tcp_box = ((-0.1, -0.1, 0.2), (0.1, 0.1, 0.4))
            self._tcp = initializers.ToolCenterPointInitializer(
                self._hand, self._arm, position=distributions.Uniform(*tcp_box),
                quaternion=workspaces.DOWN_QUATERNION)
            self._observables = cameras.add_camera_observables(
                self._arena, settings, cameras.FRONT_CLOSE)
            workspaces.add_target_site(body=self._prop.mjcf_model.worldbody, radius=0.05,
                                       visible=False, rgba=constants.RED, name="target_site")
            self._target = self._arena.add_free_entity(self._prop)
            self._placer = initializers.PropPlacer(
                props=[self._prop], position=distributions.Uniform((x, y, z), (x, y, z)),
                quaternion=workspaces.uniform_z_rotation, settle_physics=True)
            world = self._arena.mjcf_model.worldbody
            workspaces.add_bbox_site(body=world, lower=tcp_box[0], upper=tcp_box[1],
                                     rgba=constants.GREEN, name="tcp_spawn_area")
            workspaces.add_bbox_site(body=world, lower=(-0.1, -0.1, z), upper=(0.1, 0.1, z),
                                     rgba=constants.BLUE, name="target_spawn_area")

        @property
        def root_entity(self):
            return self._arena

        @property
        def task_observables(self):
            return self._observables

        def get_reward(self, physics):
            hand = physics.bind(self._hand.tool_center_point).xpos
            target = physics.bind(self._target).xpos
            return rewards.tolerance(np.linalg.norm(hand - target), bounds=(0, 0.05),
                                     margin=0.05)

        def initialize_episode(self, physics, random_state):
            self._hand.set_grasp(physics, close_factors=random_state.uniform())
            self._tcp(physics, random_state)
            self._placer(physics, random_state)

    return Reach()


def jaco_model_facts(physics):
    """What midl's MjSpec-built jaco model must share with the one composer compiles: sizes,
    options, the body tree with masses and inertias, geoms, joints, actuators, and every body's
    world position in the first trajectory's initial state (after mj_forward)."""
    import numpy as np
    m, d = physics.model, physics.data
    facts = {k: int(getattr(m, k)) for k in
             ["nq", "nv", "nu", "nbody", "ngeom", "nsite", "nsensor", "nsensordata", "njnt"]}
    facts["timestep"] = float(m.opt.timestep)
    facts["disableflags"] = int(m.opt.disableflags)
    facts["noslip_iterations"] = int(m.opt.noslip_iterations)
    facts["cone"] = int(m.opt.cone)
    for k in ["body_parentid", "body_mass", "body_pos", "body_quat", "body_inertia", "geom_bodyid",
              "geom_type", "geom_size", "geom_friction", "geom_solref", "geom_solimp",
              "geom_contype", "geom_conaffinity", "jnt_range", "dof_armature", "dof_damping",
              "dof_frictionloss", "actuator_ctrlrange", "actuator_forcerange",
              "actuator_gainprm", "actuator_biasprm"]:
        facts[k] = np.asarray(getattr(m, k), dtype=np.float64).ravel().tolist()
    facts["xpos"] = np.asarray(d.xpos).ravel().tolist()
    return facts


def generate_jaco():
    """URLB's jaco reach: a composer Environment with time limit 10 s, as URLB's `make`."""
    from dm_control import composer
    import numpy as np
    for index, task in enumerate(JACO_TASKS):
        trajectories = []
        for k, warmup in enumerate(JACO_WARMUPS):
            seed = 7000 + 10 * index + k
            env = composer.Environment(jaco_task(task), time_limit=10.0, random_state=seed)
            rng = np.random.RandomState(seed + 7)
            spec = env.action_spec()
            scale = (spec.maximum - spec.minimum) / 2.0
            shift = spec.minimum + scale
            env.reset()
            if k == 0:
                # The episode length: steps until the time limit ends it.
                steps = 0
                while not env.step(shift).last():
                    steps += 1
                assert steps + 1 == 250, steps
                env.reset()
            if warmup == "near":
                from dm_control.manipulation.shared import workspaces
                brick = env.physics.data.qpos[9:12]
                reach = env.task
                assert reach._arm.set_site_to_xpos(
                    env.physics, rng, reach._hand.tool_center_point,
                    np.array([brick[0], brick[1], 0.07]), workspaces.DOWN_QUATERNION)
            elif warmup is not None:
                for _ in range(warmup):
                    env.step(shift + scale * rng.uniform(-1, 1, spec.shape))
            qpos = env.physics.data.qpos.copy()
            qvel = env.physics.data.qvel.copy()
            # Composer recompiles the model at every reset, so `env.physics` is read anew.
            env.reset()
            physics = env.physics
            with physics.reset_context():
                physics.data.qpos[:] = qpos
                physics.data.qvel[:] = qvel
            env._observation_updater.reset(env._physics_proxy, env._random_state)
            initial_obs = flat(env._observation_updater.get_observation())
            if index == 0 and k == 0:
                model = jaco_model_facts(physics)
            actions, rewards_, observations = [], [], []
            for _ in range(STEPS):
                a = rng.uniform(-1, 1, spec.shape)
                ts = env.step(shift + scale * a)
                actions.append(a.tolist())
                rewards_.append(float(ts.reward))
                observations.append(flat(ts.observation).tolist())
            trajectories.append({
                "qpos": qpos[:9].tolist(), "qvel": qvel.tolist(),
                "prop": {"pos": qpos[9:12].tolist(), "quat": qpos[12:16].tolist()},
                "initial_obs": initial_obs.tolist(), "actions": actions,
                "rewards": rewards_, "obs": observations,
            })
        out = {"domain": "jaco", "task": task, "mujoco": "3.17.0", "dm_control": "1.0.50",
               "trajectories": trajectories}
        if index == 0:
            out["model"] = model
        path = os.path.join(HERE, f"jaco_{task}.json")
        with open(path, "w") as f:
            json.dump(out, f, separators=(",", ":"))
            f.write("\n")
        print("wrote", os.path.basename(path))


def generate():
    import mujoco
    import numpy as np
    from dm_control import suite
    assert mujoco.__version__ == "3.17.0", mujoco.__version__
    only = sys.argv[1:]  # optional domain names: regenerate only those
    for index, ((domain, task), ((load_domain, load_task), reward_fn)) in enumerate(TASKS.items()):
        if only and domain not in only:
            continue
        trajectories = []
        for k, warmup in enumerate(WARMUPS):
            seed = 1000 * index + k
            env = suite.load(load_domain, load_task, task_kwargs={"random": seed})
            rng = np.random.RandomState(seed + 7)
            spec = env.action_spec()
            # URLB's action_scale: a in [-1, 1] -> min + (a + 1) (max - min) / 2.
            scale = (spec.maximum - spec.minimum) / 2.0
            shift = spec.minimum + scale
            env.reset()
            physics = env.physics
            if warmup is not None:
                for _ in range(warmup):
                    env.step(shift + scale * rng.uniform(-1, 1, spec.shape))
            qpos = physics.data.qpos.copy()
            qvel = physics.data.qvel.copy()
            env.reset()
            with physics.reset_context():
                physics.data.qpos[:] = qpos
                physics.data.qvel[:] = qvel
            initial_obs = flat(env.task.get_observation(physics))
            actions, rewards_, observations = [], [], []
            for _ in range(STEPS):
                a = rng.uniform(-1, 1, spec.shape)
                ts = env.step(shift + scale * a)
                reward = ts.reward if reward_fn is None else reward_fn(physics)
                actions.append(a.tolist())
                rewards_.append(float(reward))
                observations.append(flat(ts.observation).tolist())
            trajectories.append({
                "qpos": qpos.tolist(), "qvel": qvel.tolist(),
                "initial_obs": initial_obs.tolist(), "actions": actions,
                "rewards": rewards_, "obs": observations,
            })
        out = {"domain": domain, "task": task, "mujoco": "3.17.0", "dm_control": "1.0.50",
               "trajectories": trajectories}
        path = os.path.join(HERE, f"{domain}_{task}.json")
        with open(path, "w") as f:
            json.dump(out, f, separators=(",", ":"))
            f.write("\n")
        print("wrote", os.path.basename(path))


def generate_swimmer():
    """Gymnasium's Swimmer-v5 with its default arguments. A trajectory's start is set as
    `reset` then `set_state(qpos, qvel)` (mj_resetData, qpos and qvel, mj_forward)."""
    import gymnasium
    import numpy as np
    trajectories = []
    for k, warmup in enumerate(WARMUPS):
        seed = 9000 + k
        env = gymnasium.make("Swimmer-v5").unwrapped
        rng = np.random.RandomState(seed + 7)
        env.reset(seed=seed)
        if warmup is not None:
            for _ in range(warmup):
                env.step(rng.uniform(-1, 1, 2))
        qpos = env.data.qpos.copy()
        qvel = env.data.qvel.copy()
        env.reset(seed=seed)
        env.set_state(qpos, qvel)
        initial_obs = env._get_obs()
        actions, rewards_, observations = [], [], []
        for _ in range(STEPS):
            a = rng.uniform(-1, 1, 2)
            obs, reward, terminated, truncated, _ = env.step(a)
            assert not terminated
            actions.append(a.tolist())
            rewards_.append(float(reward))
            observations.append(np.asarray(obs, dtype=np.float64).tolist())
        trajectories.append({
            "qpos": qpos.tolist(), "qvel": qvel.tolist(),
            "initial_obs": initial_obs.tolist(), "actions": actions,
            "rewards": rewards_, "obs": observations,
        })
    out = {"domain": "swimmer", "task": "forward", "mujoco": "3.17.0", "gymnasium": "1.4.0",
           "trajectories": trajectories}
    path = os.path.join(HERE, "swimmer_forward.json")
    with open(path, "w") as f:
        json.dump(out, f, separators=(",", ":"))
        f.write("\n")
    print("wrote", os.path.basename(path))


if __name__ == "__main__":
    if os.environ.get("MIDL_GOLDEN_INSIDE") == "1":
        generate()
        if not sys.argv[1:] or "swimmer" in sys.argv[1:]:
            generate_swimmer()
        if not sys.argv[1:] or "jaco" in sys.argv[1:]:
            generate_jaco()
    else:
        bootstrap()
