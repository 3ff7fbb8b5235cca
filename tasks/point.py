"""2-D point-mass tasks made to be composed (in the spirit of the paper's pusher experiment).

All share one dynamics, so their Q-functions can be added: position s in [-7, 7]^2,
action = velocity a in [-1, 1]^2, s' = clip(s + a), start ~ N(0, 0.5^2 I), horizon 30,
never terminated (a time limit truncates). Only the reward differs, one term each
(reward units, reported in ``info['reward_terms']``):

- ``point-reach-left``:  x_distance = -|x' + 5|    (reach x = -5, any y); success |x' + 5| < 0.5
- ``point-reach-up``:    y_distance = -|y' - 5|    (reach y = +5, any x); success |y' - 5| < 0.5
- ``point-avoid-disc``:  disc_penalty = -10 inside the disc ||s' - (-2.5, 2.5)|| < 1.5, else 0;
  success: the disc has not been entered in this episode

Combined tasks (``point-reach-left+point-reach-up``, ``...+point-avoid-disc``) are built by
``composable_sql.tasks.combined``: the combined target of the two reaches is (-5, 5).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from composable_sql.tasks.catalog import TaskSpec, register_task

TARGET_X, TARGET_Y = -5.0, 5.0
DISC_CENTER, DISC_RADIUS, DISC_COST = np.array([-2.5, 2.5]), 1.5, 10.0
SUCCESS_RADIUS = 0.5


class PointEnv(gym.Env):
    """The shared point-mass dynamics with one of the rewards above (``reward``: left | up | avoid)."""

    metadata = {"render_modes": []}
    REWARDS = ("left", "up", "avoid")

    def __init__(self, reward: str = "left", bound: float = 7.0, init_sigma: float = 0.5):
        if reward not in self.REWARDS:
            raise ValueError(f"reward must be one of {self.REWARDS} (got {reward!r})")
        self.reward, self.bound, self.init_sigma = reward, float(bound), float(init_sigma)
        self.observation_space = spaces.Box(-self.bound, self.bound, shape=(2,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.pos = np.zeros(2)
        self.entered = False

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.pos = np.clip(self.init_sigma * self.np_random.standard_normal(2), -self.bound, self.bound)
        self.entered = False
        return self.pos.astype(np.float32), {"pos": self.pos.copy()}

    def step(self, action):
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(2), -1.0, 1.0)
        self.pos = np.clip(self.pos + a, -self.bound, self.bound)
        x, y = self.pos
        in_disc = bool(np.linalg.norm(self.pos - DISC_CENTER) < DISC_RADIUS)
        self.entered = self.entered or in_disc
        if self.reward == "left":
            terms, success = {"x_distance": -abs(x - TARGET_X)}, abs(x - TARGET_X) < SUCCESS_RADIUS
        elif self.reward == "up":
            terms, success = {"y_distance": -abs(y - TARGET_Y)}, abs(y - TARGET_Y) < SUCCESS_RADIUS
        else:
            terms, success = {"disc_penalty": -DISC_COST if in_disc else 0.0}, not self.entered
        info = {"pos": self.pos.copy(), "success": bool(success), "in_disc": in_disc, "reward_terms": terms}
        return self.pos.astype(np.float32), float(sum(terms.values())), False, False, info


def point_metrics(final_infos: list[dict]) -> dict:
    """Means over episodes of the final position's distance to (-5, 5) and of |x + 5|, |y - 5| (position units)."""
    pos = np.array([info["pos"] for info in final_infos]).reshape(-1, 2)
    dist = np.linalg.norm(pos - np.array([TARGET_X, TARGET_Y]), axis=1)
    return {
        "final_distance_to_target": float(dist.mean()),
        "final_x_error": float(np.abs(pos[:, 0] - TARGET_X).mean()),
        "final_y_error": float(np.abs(pos[:, 1] - TARGET_Y).mean()),
    }


_POINT = dict(horizon=30, default_alpha=1.0, default_steps=4000, metrics=point_metrics,
              learner_overrides={"gamma": 0.9, "hidden": (64, 64), "batch_size": 64, "target_update_interval": 200,
                                 "qf_lr": 1e-3, "sampler_lr": 1e-3},
              train_overrides={"warmup_steps": 500, "learning_starts": 500, "eval_every": 2000, "eval_episodes": 10})

for _name, _reward, _term, _desc in (
    ("point-reach-left", "left", "x_distance", "2-D point: reach x = -5 (any y)"),
    ("point-reach-up", "up", "y_distance", "2-D point: reach y = +5 (any x)"),
    ("point-avoid-disc", "avoid", "disc_penalty", "2-D point: stay out of the disc at (-2.5, 2.5), r = 1.5"),
):
    register_task(TaskSpec(name=_name, factory=lambda _r=_reward, **kw: PointEnv(reward=_r, **kw),
                           description=_desc, reward_terms=(_term,), **_POINT))
