"""Every Meta-World v3 task by name: ``mw/<task>`` (e.g. ``mw/reach-v3``, ``mw/push-v3``).

A thin gymnasium wrapper of our own (not Meta-World's ``gym.make`` stack) so that
``reset(seed=s)`` reproduces an episode: the seed picks one of the MT1 benchmark's 50
pre-sampled goals for the task and seeds the simulator. Observations are the 39-d
goal-observable Sawyer state as float32 (hand xyz, gripper, two object slots, the previous
frame's 18 values, goal xyz; shared by all tasks, so one policy's spaces fit every task);
actions are 4-d in [-1, 1]. ``info['success']`` is Meta-World's own flag. Episodes end by
truncation at 500 steps (Meta-World's ``max_path_length``): never terminated.

Defaults: alpha 0.3, Polyak targets, n-step targets, reward centering, the discount 0.95; lightly tuned on
reach-v3 only. Alpha 0.3 against the earlier 0.1 (3 seeds, ``bench/manipulation --name manipulation_mw_alpha``):
success 0.13 / 0.38 / 0.67 vs 0.07 / 0.22 / 0.33 at 10k / 20k / 30k steps; 1.0 and 3.0 (2-seed screen) and 0.01
(one 20k-step check) learned less.
n-step TD targets on top (3 seeds; ``--name manipulation_mw_nstep``, ``manipulation_mw_n5_50k``,
``manipulation_mw_ndecay``), success at 10k / 20k / 30k / 40k / 50k steps: 1-step 0.13 / 0.38 / 0.67 / 0.70 /
0.85; 5-step 0.35 / 0.42 / 0.67 / 0.65 / 0.63 (faster early, lower late); 5-step with n falling to 1 over
30k updates (the default) 0.33 / 0.48 / 0.62 / 0.78 / 0.73; SB3 SAC 0.27 / 0.58 / 0.53 / 0.78 / 0.68.
3 and 10 steps learned less than 5. Reward centering on top (``reward_center=0.001``: the TD target's rewards minus
a running mean; 9 seeds, ``manipulation_mw_center9``, SAC in the same runs): sampled 0.20 / 0.42 / 0.48 / 0.62 /
0.77, greedy (best of 64) 0.23 / 0.50 / 0.57 / 0.69 / 0.78, SB3 SAC (deterministic) 0.05 / 0.31 / 0.44 / 0.69 /
0.72; the 9-seed run without it (Xeon) 0.25 / 0.40 / 0.43 / 0.53 / 0.56 sampled. The default since then; with
seeds 9-11 (``manipulation_mw_center12``, 12 seeds) sampled 0.19 / 0.35 / 0.41 / 0.55 / 0.67, greedy 0.21 / 0.40 /
0.53 / 0.65 / 0.68, SAC 0.06 / 0.35 / 0.50 / 0.70 / 0.73. The discount 0.95 on top (the reference's 0.99 before; the
same 12 seeds, ``manipulation_mw_gamma12``; SAC at its own 0.99): greedy 0.25 / 0.59 / 0.73 / 0.84 / 0.88, sampled
0.25 / 0.58 / 0.56 / 0.74 / 0.90, at least SAC at every point in both modes; 0.97 (2 seeds) was in between.
The ``mw-*`` variants (``metaworld_variants``) keep 1-step targets; the single-goal reaches take mw/reach-v3's
n-step schedule but neither the centering (their fine-tuning runs set it with ``--set reward_center=0.001``) nor
the discount 0.95 (their results were made at 0.99).
A late alpha anneal (0.3 held 15k updates, then to 0.03 over 25k; 9 seeds) and that with the sampler proposal
(6-8 seeds) fixed some seeds and broke others (README Results, ``manipulation_mw_anneal*``): not adopted.
"""

from __future__ import annotations

from functools import lru_cache, partial

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from composable_sql.errors import CsqlError
from composable_sql.tasks.registry import TaskSpec, register_resolver

MW_PREFIX = "mw/"
HORIZON = 500
LEARNER_OVERRIDES = {"target_tau": 0.005, "target_update_interval": 1, "n_step": 5, "n_step_decay_steps": 30_000,
                     "reward_center": 0.001, "gamma": 0.95}
"""Every mw/<task>'s learner defaults. Polyak targets: on reach-v3 (seed 0, 20k steps) eval return 2414 vs 1895 with
hard copies every 1000; 5-step TD targets, n down to 1 over the first 30k updates, reward centering (step size
0.001) and the discount 0.95: see the module docstring."""


@lru_cache(maxsize=1)
def mw_task_names() -> tuple[str, ...]:
    """The Meta-World v3 task names (imports metaworld on first use)."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    return tuple(sorted(ALL_V3_ENVIRONMENTS))


class MetaWorldEnv(gym.Env):
    """One Meta-World v3 task with a goal chosen by the reset seed (see module docstring)."""

    metadata = {"render_modes": []}

    def __init__(self, env_name: str = "reach-v3", benchmark_seed: int = 0):
        import metaworld

        self.env_name = env_name
        mt1 = metaworld.MT1(env_name, seed=benchmark_seed)  # the benchmark's 50 goals of this task
        self._env = mt1.train_classes[env_name]()
        self._tasks = list(mt1.train_tasks)
        self._env.set_task(self._tasks[0])
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(39,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.task_index = int(self.np_random.integers(len(self._tasks)))
        self._env.set_task(self._tasks[self.task_index])
        self._env.seed(int(self.np_random.integers(2**31 - 1)))
        obs, info = self._env.reset()
        return np.asarray(obs, np.float32), {**info, "task_index": self.task_index}

    def step(self, action):
        a = np.clip(np.asarray(action, np.float32).reshape(4), -1.0, 1.0)
        obs, reward, _, _, info = self._env.step(a)
        info = {**info, "success": bool(info.get("success", 0.0)), "reward_terms": {"reward": float(reward)},
                "eef_pos": np.asarray(obs[0:3], np.float64),  # hand xyz (for recordings)
                "target": np.asarray(obs[36:39], np.float64)}  # goal xyz (goal-observable layout)
        return np.asarray(obs, np.float32), float(reward), False, False, info

    def mujoco_model_data(self):
        """(mujoco.MjModel, mujoco.MjData) of the simulation, for drawing the scene (recording.py)."""
        return self._env.model, self._env.data

    def close(self) -> None:
        self._env.close()


def _resolve(name: str) -> TaskSpec | None:
    if not name.startswith(MW_PREFIX):
        return None
    env_name = name[len(MW_PREFIX):]
    try:
        known = mw_task_names()
    except ImportError:
        raise CsqlError(f"task {name!r} needs Meta-World: pip install metaworld==3.1.1") from None
    if env_name not in known:
        raise CsqlError(f"unknown Meta-World task {env_name!r}; known: {', '.join(known)}")
    return TaskSpec(
        name=name,
        factory=partial(MetaWorldEnv, env_name),
        horizon=HORIZON,
        description=f"Meta-World {env_name} (Sawyer, 39-d obs, goal by reset seed)",
        default_alpha=0.3,  # see the module docstring
        default_steps=50_000,
        reward_terms=("reward",),
        learner_overrides=dict(LEARNER_OVERRIDES),
        train_overrides={"eval_every": 10_000, "eval_episodes": 10},
    )


register_resolver(_resolve)
