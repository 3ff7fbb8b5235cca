"""Meta-World pretraining / fine-tuning variants that share every Meta-World task's spaces.

Both are the Sawyer reach scene (``SawyerReachEnvV3`` subclassed, with
our own ``_random_reset_space`` / ``goal_space``, ``_partially_observable = False``,
``_set_task_called``, ``_freeze_rand_vec = False`` with ``seeded_rand_vec``), wrapped the way
``mw/<task>`` is (composable_sql.tasks.metaworld.suite): the 39-d goal-observable float32
observation (hand xyz [0:3], gripper [3], object slots [4:18], previous frame [18:36], goal
[36:39]) and the 4-d action in [-1, 1], so one policy starts any ``mw/<task>``.
``reset(seed=s)`` seeds the simulator (``self.seed``), which draws the puck and goal from
the variant's spaces: same seed, same episode. Episodes end by truncation at 500 steps
(Meta-World's ``max_path_length``), never terminated.

- ``mw-explore`` (broad pretraining): per step
      r = 100 ||h_t - h_{t-1}||  -  OUTSIDE_COST * 100 * dist(h_t, W)
  with h the hand (tcp) position in m, so both terms are in cm per step: ``hand_speed``
  (at most ~1.7: the action moves the mocap by <= 1 cm per axis) and ``outside_penalty``
  (dist to the workspace box W, x in [-0.3, 0.3], y in [0.45, 0.85], z in [0.05, 0.35], 0
  inside; the arm itself can reach further, x +-0.5, y 0.4-1.0, z 0.05-0.5). Every direction
  of motion pays the same, so at each state the soft-optimal policy spreads over all the
  directions that stay inside W (a MaxEnt learner keeps them) while a deterministic one
  commits to one. No success notion (``success`` is always False); the goal slot still
  shows a reach goal drawn as in reach-v3, so pretraining sees the goal inputs vary.
- ``mw-reach-left``: Meta-World's reach reward and success (tcp within 5 cm of the goal,
  reward in [0, 10]; term ``reward``) with the goal drawn only on the left part of the
  workspace: x in [-0.3, -0.1] (the robot's left: it faces +y), y in [0.6, 0.9],
  z in [0.05, 0.3] (reach-v3's own goals: x in [-0.1, 0.1], y in [0.8, 0.9]).
- ``mw-reach-point-left`` / ``mw-reach-point-right``: the same reward and success with **one fixed goal**,
  (-0.2, 0.7, 0.15) / (0.2, 0.7, 0.15) m, on every reset (the puck still varies): Meta-World's
  single-task setting, and the analog of the paper's fine-tuning targets (one specific direction
  after "run in any direction"). The hand starts near (0, 0.6, 0.2), so each goal is ~0.23 m away,
  as far as reach-v3's goals are on average; both lie inside ``mw-explore``'s workspace box W.
"""

from __future__ import annotations

from functools import lru_cache, partial

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from composable_sql.tasks.catalog import TaskSpec, register_task
from composable_sql.tasks.metaworld.suite import LEARNER_OVERRIDES as MW_LEARNER_OVERRIDES

HORIZON = 500
WORKSPACE_LOW = np.array([-0.3, 0.45, 0.05])
WORKSPACE_HIGH = np.array([0.3, 0.85, 0.35])
OUTSIDE_COST = 1.0
"""Penalty per cm outside the workspace box (the speed term is at most ~1.7 cm per step)."""
LEFT_GOAL_LOW = np.array([-0.3, 0.6, 0.05])
LEFT_GOAL_HIGH = np.array([-0.1, 0.9, 0.3])
POINT_GOALS = {"reach-point-left": np.array([-0.2, 0.7, 0.15]), "reach-point-right": np.array([0.2, 0.7, 0.15])}
"""The fixed goal of each single-goal variant (m)."""
REACH_GOAL_LOW = np.array([-0.1, 0.8, 0.05])
REACH_GOAL_HIGH = np.array([0.1, 0.9, 0.3])
GOAL_BOXES = {"explore": (REACH_GOAL_LOW, REACH_GOAL_HIGH), "reach-left": (LEFT_GOAL_LOW, LEFT_GOAL_HIGH),
              **{name: (goal, goal) for name, goal in POINT_GOALS.items()}}
"""Each variant's goal box (low, high), m; a single-goal variant's box is its point."""
OBJ_LOW = np.array([-0.1, 0.6, 0.02])
OBJ_HIGH = np.array([0.1, 0.7, 0.02])


def outside_distance(pos: np.ndarray, low: np.ndarray = WORKSPACE_LOW, high: np.ndarray = WORKSPACE_HIGH) -> float:
    """Euclidean distance from ``pos`` to the box [low, high] (0 inside): ||max(low - p, 0, p - high)||."""
    p = np.asarray(pos, np.float64)
    return float(np.linalg.norm(np.maximum(np.maximum(low - p, 0.0), p - high)))


def explore_terms(hand_before: np.ndarray, hand_after: np.ndarray) -> dict[str, float]:
    """mw-explore's reward terms (cm per step): speed of the hand in any direction, minus the outside penalty."""
    return {
        "hand_speed": 100.0 * float(np.linalg.norm(np.asarray(hand_after) - np.asarray(hand_before))),
        "outside_penalty": -OUTSIDE_COST * 100.0 * outside_distance(hand_after),
    }


@lru_cache(maxsize=1)
def _reach_variant_class():
    """SawyerReachEnvV3 with its goal drawn from a box of ours (defined lazily: imports metaworld)."""
    from gymnasium.spaces import Box  # deferred: gymnasium's MuJoCo envs, only when one is made
    from metaworld.envs.sawyer_reach_v3 import SawyerReachEnvV3  # deferred: Meta-World takes ~1 s to import

    class ReachVariantEnv(SawyerReachEnvV3):
        def __init__(self, goal_low: np.ndarray, goal_high: np.ndarray):
            super().__init__()
            self._random_reset_space = Box(np.hstack((OBJ_LOW, goal_low)), np.hstack((OBJ_HIGH, goal_high)),
                                           dtype=np.float64)
            self.goal_space = Box(np.asarray(goal_low, np.float64), np.asarray(goal_high, np.float64),
                                  dtype=np.float64)
            self._partially_observable = False  # the goal xyz is in obs[36:39]
            if "sawyer_observation_space" in self.__dict__:  # a cached_property: recompute with the new goal space
                del self.sawyer_observation_space
            self.observation_space = self.sawyer_observation_space
            self._set_task_called = True  # no MT1 task: our own spaces draw the goal
            self._freeze_rand_vec = False
            self.seeded_rand_vec = True  # draws from self.np_random, set by self.seed(...)

    return ReachVariantEnv


class MetaWorldVariantEnv(gym.Env):
    """``mw-explore`` (``variant='explore'``), ``mw-reach-left`` (``'reach-left'``) or a single-goal reach
    (``'reach-point-left'``, ``'reach-point-right'``); see the module docstring."""

    metadata = {"render_modes": []}
    VARIANTS = tuple(GOAL_BOXES)

    def __init__(self, variant: str = "explore"):
        if variant not in self.VARIANTS:
            raise ValueError(f"variant must be one of {self.VARIANTS} (got {variant!r})")
        self.variant = variant
        self._env = _reach_variant_class()(*GOAL_BOXES[variant])
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(39,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)
        self.hand = np.zeros(3)
        self.hand_start = np.zeros(3)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._env.seed(int(self.np_random.integers(2**31 - 1)))  # SawyerXYZEnv.reset ignores its seed argument
        obs, info = self._env.reset()
        self.hand = self.hand_start = np.array(self._env.tcp_center, np.float64)
        return np.asarray(obs, np.float32), {**info, "goal": np.asarray(obs[36:39], np.float64)}

    def step(self, action):
        a = np.clip(np.asarray(action, np.float32).reshape(4), -1.0, 1.0)
        obs, reward, _, _, info = self._env.step(a)
        before, self.hand = self.hand, np.array(self._env.tcp_center, np.float64)
        if self.variant == "explore":
            terms = explore_terms(before, self.hand)
            success = False
        else:
            terms = {"reward": float(reward)}
            success = bool(info.get("success", 0.0))
        info = {**info, "success": success, "hand_pos": self.hand.copy(), "reward_terms": terms,
                "outside": outside_distance(self.hand) > 0.0,
                "hand_travel": float(np.linalg.norm(self.hand - self.hand_start)),
                "eef_pos": np.asarray(obs[0:3], np.float64),  # hand xyz (for recordings)
                "target": np.asarray(obs[36:39], np.float64)}  # goal xyz (goal-observable layout)
        return np.asarray(obs, np.float32), float(sum(terms.values())), False, False, info

    def mujoco_model_data(self):
        """(mujoco.MjModel, mujoco.MjData) of the simulation, for drawing the scene (recording.py)."""
        return self._env.model, self._env.data

    def close(self) -> None:
        self._env.close()


def explore_metrics(final_infos: list[dict]) -> dict:
    """Mean final distance of the hand from where it started (m), and the fraction of episodes ending outside W."""
    return {
        "final_hand_travel": float(np.mean([float(i["hand_travel"]) for i in final_infos])),
        "final_outside_fraction": float(np.mean([bool(i["outside"]) for i in final_infos])),
    }


def reach_metrics(final_infos: list[dict]) -> dict:
    """Mean final hand-to-goal distance (m; Meta-World's ``obj_to_target`` for reach)."""
    return {"final_goal_distance": float(np.mean([float(i["obj_to_target"]) for i in final_infos]))}


# the same loop and learner defaults as mw/<task> (Polyak targets: the lead's reach-v3 check, metaworld/suite.py)
_MW = dict(horizon=HORIZON, default_steps=50_000, train_overrides={"eval_every": 10_000, "eval_episodes": 10},
           learner_overrides={"target_tau": 0.005, "target_update_interval": 1})
register_task(TaskSpec(
    name="mw-explore", factory=lambda **kw: MetaWorldVariantEnv("explore", **kw),
    description="Meta-World Sawyer: hand speed in any direction inside the workspace (pretraining, 39-d obs)",
    default_alpha=0.1, reward_terms=("hand_speed", "outside_penalty"), metrics=explore_metrics, **_MW,
))
register_task(TaskSpec(
    name="mw-reach-left", factory=lambda **kw: MetaWorldVariantEnv("reach-left", **kw),
    description="Meta-World reach with the goal on the left (x in [-0.3, -0.1]), 39-d obs",
    # reach-v3's reward on a left goal: reach-v3's alpha (0.3, metaworld/suite.py)
    default_alpha=0.3, reward_terms=("reward",), metrics=reach_metrics, **_MW,
))
for _variant, _goal in POINT_GOALS.items():
    register_task(TaskSpec(
        name=f"mw-{_variant}", factory=partial(MetaWorldVariantEnv, _variant),
        description=f"Meta-World reach with one fixed goal at {tuple(float(x) for x in _goal)}, 39-d obs",
        default_alpha=0.3, reward_terms=("reward",), metrics=reach_metrics,
        # mw/reach-v3's 5-step targets falling to 1, without its reward centering and discount 0.95 (these results
        # predate them: gamma 0.99)
        **{**_MW, "learner_overrides": {k: v for k, v in MW_LEARNER_OVERRIDES.items()
                                        if k not in ("reward_center", "gamma")}},
    ))
