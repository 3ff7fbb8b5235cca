"""The multi-goal 2-D point task of the Soft Q-Learning paper (reference constants).

State: position in [-7, 7]^2; action: velocity in [-1, 1]^2; s' = clip(s + a).
Start ~ N(0, 0.1^2 I). Four goals (5,0), (-5,0), (0,5), (0,-5) of radius 1.
r = -30 ||a||^2 - min_i ||s' - g_i||^2, plus 10 and termination on reaching a goal.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

GOALS = np.array([[5.0, 0.0], [-5.0, 0.0], [0.0, 5.0], [0.0, -5.0]])
GOAL_NAMES = ("+x", "-x", "+y", "-y")


class MultiGoalEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(
        self,
        bound: float = 7.0,
        init_sigma: float = 0.1,
        action_cost: float = 30.0,
        distance_cost: float = 1.0,
        goal_reward: float = 10.0,
        goal_radius: float = 1.0,
    ):
        self.bound, self.init_sigma = bound, init_sigma
        self.action_cost, self.distance_cost = action_cost, distance_cost
        self.goal_reward, self.goal_radius = goal_reward, goal_radius
        self.goals = GOALS.copy()
        self.observation_space = spaces.Box(-bound, bound, shape=(2,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.pos = np.zeros(2)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.pos = np.clip(
            self.init_sigma * self.np_random.standard_normal(2), -self.bound, self.bound
        )
        return self.pos.astype(np.float32), {"pos": self.pos.copy()}

    def step(self, action):
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(2), -1.0, 1.0)
        self.pos = np.clip(self.pos + a, -self.bound, self.bound)
        dist = np.linalg.norm(self.pos - self.goals, axis=1)
        terms = {
            "action_cost": -self.action_cost * float(a @ a),
            "distance_cost": -self.distance_cost * float(dist.min() ** 2),
            "goal_bonus": 0.0,
        }
        goal = int(dist.argmin()) if dist.min() < self.goal_radius else -1
        if goal >= 0:
            terms["goal_bonus"] = self.goal_reward
        info = {
            "pos": self.pos.copy(),
            "goal": goal,
            "success": goal >= 0,
            "reward_terms": terms,
        }
        return self.pos.astype(np.float32), float(sum(terms.values())), goal >= 0, False, info


def multigoal_metrics(final_infos: list[dict]) -> dict:
    """goal_counts: episodes ending at each goal; goals_reached: distinct goals reached."""
    counts = {name: 0 for name in GOAL_NAMES}
    for info in final_infos:
        g = info.get("goal", -1)
        if g >= 0:
            counts[GOAL_NAMES[g]] += 1
    return {"goals_reached": sum(c > 0 for c in counts.values()), "goal_counts": counts}
