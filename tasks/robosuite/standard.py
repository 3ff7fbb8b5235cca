"""The standard robosuite tasks by name: ``rs/<Env>`` (``rs/Lift``, ``rs/Stack``, ``rs/Door``, any robosuite env).

Our own gymnasium wrapper (robosuite's GymWrapper reports the horizon as terminated, keeps
float64 observations and ignores ``reset(seed=)``): Panda arm(s)
with the default gripper and OSC_POSITION deltas at 20 Hz (action: 3 per arm + the gripper, in
[-1, 1]); the observation is every ``robot<i>_proprio-state`` followed by ``object-state``,
concatenated as float32; robosuite's dense (``reward_shaping=True``) reward, declared as the one
term ``reward``; ``info['success']`` is ``env._check_success()``. Episodes are truncated at
``HORIZON`` steps, never terminated. ``reset(seed=s)`` reseeds robosuite's own generator in place
(placement samplers and joint noise draw from it), so an episode is reproduced exactly.

Defaults (alpha, steps) are starting points, not tuned here.
"""

from __future__ import annotations

from functools import lru_cache, partial

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from composable_sql.errors import CsqlError
from composable_sql.tasks.catalog import TaskSpec, register_resolver

RS_PREFIX = "rs/"
HORIZON = 500
CONTROL_FREQ = 20


@lru_cache(maxsize=1)
def rs_env_names() -> tuple[str, ...]:
    """robosuite's own environment names (imports robosuite on first use; our family scene excluded)."""
    from composable_sql.tasks.robosuite.scene import import_robosuite  # deferred: imports robosuite (1-2 s)

    suite = import_robosuite()
    return tuple(sorted(n for n in suite.ALL_ENVIRONMENTS if n != "ComposableScene"))


def robots_for(env_name: str) -> list[str]:
    """One Panda per arm the env needs (TwoArm* envs take two)."""
    return ["Panda", "Panda"] if env_name.startswith("TwoArm") else ["Panda"]


class RobosuiteEnv(gym.Env):
    """One standard robosuite env behind a gymnasium API (see module docstring)."""

    metadata = {"render_modes": []}

    def __init__(self, env_name: str = "Lift", horizon: int = HORIZON):
        # deferred: imports robosuite (1-2 s)
        from composable_sql.tasks.robosuite.scene import import_robosuite, osc_position_config

        suite = import_robosuite()
        self.env_name = env_name
        self.robots = robots_for(env_name)
        try:
            self._env = suite.make(
                env_name, robots=self.robots if len(self.robots) > 1 else self.robots[0],
                controller_configs=osc_position_config("Panda"), has_renderer=False,
                has_offscreen_renderer=False, use_camera_obs=False, use_object_obs=True, reward_shaping=True,
                hard_reset=False, control_freq=CONTROL_FREQ, horizon=horizon, ignore_done=True,
            )
        except (AssertionError, ValueError, TypeError) as e:  # robosuite's own argument checks
            raise CsqlError(f"robosuite env {env_name!r} cannot be built with Panda + OSC_POSITION: {e}") from None
        self._keys = [f"robot{i}_proprio-state" for i in range(len(self.robots))] + ["object-state"]
        obs = self._obs(self._env.reset())
        low, high = self._env.action_spec
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=obs.shape, dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=np.shape(low), dtype=np.float32)
        self._action_low, self._action_high = np.asarray(low, np.float64), np.asarray(high, np.float64)

    def _obs(self, raw: dict) -> np.ndarray:
        return np.concatenate([np.asarray(raw[k], np.float64).ravel() for k in self._keys if k in raw]).astype(
            np.float32
        )

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        fresh = np.random.default_rng(int(self.np_random.integers(2**63 - 1)))
        self._env.rng.bit_generator.state = fresh.bit_generator.state  # in place: samplers hold this object
        return self._obs(self._env.reset()), {"success": False}

    def step(self, action):
        a = np.clip(np.asarray(action, np.float64).reshape(self.action_space.shape), -1.0, 1.0)
        raw, reward, _, _ = self._env.step(np.clip(a, self._action_low, self._action_high))
        info = {"success": bool(self._env._check_success()), "reward_terms": {"reward": float(reward)}}
        return self._obs(raw), float(reward), False, False, info

    def close(self) -> None:
        self._env.close()

    def mujoco_model_data(self):
        """The raw ``mujoco.MjModel`` and ``mujoco.MjData`` of the simulation."""
        return self._env.sim.model._model, self._env.sim.data._data


def _resolve(name: str) -> TaskSpec | None:
    if not name.startswith(RS_PREFIX):
        return None
    env_name = name[len(RS_PREFIX):]
    try:
        known = rs_env_names()
    except ImportError:
        raise CsqlError(f"task {name!r} needs robosuite: pip install robosuite==1.5.2") from None
    if env_name not in known:
        raise CsqlError(f"unknown robosuite env {env_name!r}; known: {', '.join(known)}")
    return TaskSpec(
        name=name,
        factory=partial(RobosuiteEnv, env_name),
        horizon=HORIZON,
        description=f"robosuite {env_name} (Panda, OSC_POSITION, proprio + object state)",
        default_alpha=0.1,
        default_steps=50_000,
        reward_terms=("reward",),
        train_overrides={"eval_every": 10_000, "eval_episodes": 5},
    )


register_resolver(_resolve)
