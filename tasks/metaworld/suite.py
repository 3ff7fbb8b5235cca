"""Every Meta-World v3 task by name: ``mw/<task>`` (e.g. ``mw/reach-v3``, ``mw/push-v3``).

A thin gymnasium wrapper of our own (not Meta-World's ``gym.make`` stack) so that
``reset(seed=s)`` reproduces an episode: the seed picks one of the MT1 benchmark's 50
pre-sampled goals for the task and seeds the simulator. Observations are the 39-d
goal-observable Sawyer state as float32 (hand xyz, gripper, two object slots, the previous
frame's 18 values, goal xyz; shared by all tasks, so one policy's spaces fit every task);
actions are 4-d in [-1, 1]. ``info['success']`` is Meta-World's own flag. Episodes end by
truncation at 500 steps (Meta-World's ``max_path_length``): never terminated.

Defaults (``LEARNER_OVERRIDES``, on every ``mw/<task>``): alpha 0.3, Polyak targets (tau 0.005, every update),
5-step TD targets whose n falls to 1 over the first 30 000 updates, reward centering (step size 0.001) and the
discount 0.95. The ``mw-*`` variants (``metaworld_variants``) keep 1-step targets; the single-goal reaches take the
n-step schedule but neither the centering nor the discount 0.95. How they were chosen, with every run:
docs/results/manipulation.md.
"""

from __future__ import annotations

from functools import lru_cache, partial

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from composable_sql.errors import CsqlError
from composable_sql.tasks.catalog import TaskSpec, register_resolver

MW_PREFIX = "mw/"
HORIZON = 500
LEARNER_OVERRIDES = {"target_tau": 0.005, "target_update_interval": 1, "n_step": 5, "n_step_decay_steps": 30_000,
                     "reward_center": 0.001, "gamma": 0.95}
"""Every mw/<task>'s learner defaults (module docstring)."""


@lru_cache(maxsize=1)
def mw_task_names() -> tuple[str, ...]:
    """The Meta-World v3 task names (imports metaworld on first use)."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS  # deferred: Meta-World takes ~1 s to import

    return tuple(sorted(ALL_V3_ENVIRONMENTS))


class MetaWorldEnv(gym.Env):
    """One Meta-World v3 task with a goal chosen by the reset seed (see module docstring)."""

    metadata = {"render_modes": []}

    def __init__(self, env_name: str = "reach-v3", benchmark_seed: int = 0):
        import metaworld  # deferred: Meta-World takes ~1 s to import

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
