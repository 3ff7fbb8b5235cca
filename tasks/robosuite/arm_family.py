"""The composable robosuite task family: one scene, one observation, eight rewards (docs/manipulation.md).

Every task steps the same scene (``tasks/robosuite/scene.py``: Panda without gripper, OSC_POSITION
deltas at 20 Hz, a cube, a visual column), so their Q-functions can be added (``a+b`` combined
tasks) and a policy trained on one can be fine-tuned on another. They differ only in reward and
success. All positions are MuJoCo world coordinates in metres (x forward, y left, z up; the table
top is at z = 0.8).

Observation (float32, 12-d): eef position [0:3], eef linear velocity (m/s) [3:6], cube position
[6:9], cube minus eef [9:12]. Action: 3-d in [-1, 1], the OSC_POSITION delta (x1 = 5 cm target
shift per step). Episodes: ``HORIZON`` = 100 control steps (5 s), truncated, never terminated.

This module is cheap to import: robosuite is imported when the first env is made.
"""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from composable_sql.errors import CsqlError
from composable_sql.tasks.catalog import TaskSpec, register_task
from composable_sql.tasks.exploration_data import ARM_EXPLORE
from composable_sql.tasks.robosuite.geometry import (  # the scene's geometry, shared by every task of the family
    COLUMN_HEIGHT,
    COLUMN_RADIUS,
    COLUMN_XY,
    EEF_RADIUS,
    HORIZON,
    TABLE_TOP,
)

WORKSPACE = (np.array([-0.40, -0.50, 0.82]), np.array([0.25, 0.50, 1.40]))
"""(low, high) corners of the workspace box (explore's bound; the drawn extent of the target slabs)."""

# -- rewards (all per control step) ------------------------------------------------------------
REGION_HALF_WIDTH = 0.05
"""A target region is the slab |p_axis - target| < 0.05 m; the other two coordinates are free."""
REACH_SCALE = 10.0
"""Reward per metre of distance to the target plane (the start is 0.4 m from the left/right planes: -4 per step)."""
AVOID_MARGIN = 0.15
PROXIMITY_SCALE = 10.0
CONTACT_PENALTY = 10.0
PUSH_EEF_SCALE = 2.0
PUSH_CUBE_SCALE = 10.0
SPEED_SCALE = 4.0
"""Reward per m/s of eef speed (full-action speed is ~0.26 m/s, so ~1 per step)."""
OUTSIDE_SCALE = 10.0

AXES = {"x": 0, "y": 1, "z": 2}


# -- plain math (no simulator) ---------------------------------------------------------------
def segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Euclidean distance from point p to the segment [a, b]: ||p - (a + clip(t, 0, 1)(b - a))||."""
    p, a, b = (np.asarray(v, np.float64) for v in (p, a, b))
    ab = b - a
    t = float(np.clip(np.dot(p - a, ab) / max(float(np.dot(ab, ab)), 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + t * ab)))


def column_axis() -> tuple[np.ndarray, np.ndarray]:
    """Bottom and top of the column axis (world frame)."""
    x, y = COLUMN_XY
    return np.array([x, y, TABLE_TOP[2]]), np.array([x, y, TABLE_TOP[2] + COLUMN_HEIGHT])


def column_clearance(eef: np.ndarray) -> float:
    """Gap between the eef sphere and the column capsule (m): d(eef, axis) - r_column - r_eef; < 0 = collision."""
    return segment_distance(eef, *column_axis()) - COLUMN_RADIUS - EEF_RADIUS


def box_distance(p: np.ndarray, low: np.ndarray, high: np.ndarray) -> float:
    """Distance (m) from p to the box [low, high]: ||max(low - p, 0, p - high)||; 0 inside."""
    p = np.asarray(p, np.float64)
    return float(np.linalg.norm(np.maximum(np.maximum(low - p, 0.0), p - high)))


def reach_terms(eef: np.ndarray, axis: int, target: float) -> dict[str, float]:
    """r = -REACH_SCALE * |eef_axis - target| (distance to the target plane, m)."""
    return {"distance": -REACH_SCALE * abs(float(eef[axis]) - target)}


def avoid_terms(clearance: float) -> dict[str, float]:
    """r = -PROXIMITY_SCALE * max(0, margin - clearance) - CONTACT_PENALTY * [clearance < 0]."""
    return {
        "proximity": -PROXIMITY_SCALE * max(0.0, AVOID_MARGIN - clearance),
        "contact": -CONTACT_PENALTY if clearance < 0.0 else 0.0,
    }


def push_terms(eef: np.ndarray, cube: np.ndarray, axis: int, target: float) -> dict[str, float]:
    """r = -PUSH_EEF_SCALE * ||eef - cube|| - PUSH_CUBE_SCALE * |cube_axis - target| (m)."""
    return {
        "eef_to_cube": -PUSH_EEF_SCALE * float(np.linalg.norm(np.asarray(eef) - np.asarray(cube))),
        "cube_to_region": -PUSH_CUBE_SCALE * abs(float(cube[axis]) - target),
    }


def explore_terms(eef: np.ndarray, vel: np.ndarray) -> dict[str, float]:
    """r = SPEED_SCALE * ||v_eef|| (m/s) - OUTSIDE_SCALE * distance outside the workspace box (m)."""
    return {
        "speed": SPEED_SCALE * float(np.linalg.norm(vel)),
        "outside": -OUTSIDE_SCALE * box_distance(eef, *WORKSPACE),
    }


def task_terms(kind: str, axis: int | None, target: float | None, eef, vel, cube) -> dict[str, float]:
    """The reward terms of a family task of ``kind`` at the state reached by a step (eef, its velocity, cube)."""
    if kind == "reach":
        return reach_terms(eef, axis, target)
    if kind == "push":
        return push_terms(eef, cube, axis, target)
    if kind == "avoid":
        return avoid_terms(column_clearance(eef))
    return explore_terms(eef, vel)


def stored_rewards(task: str) -> Callable:
    """``TaskSpec.relabel`` of a family task: every reward is a function of the next observation
    [eef, eef velocity, cube, cube - eef] (exact up to its float32 rounding)."""
    kind, axis, target = FAMILY[task]

    def relabel(obs, act, next_obs) -> np.ndarray:
        rows = np.asarray(next_obs, np.float64)
        return np.array([sum(task_terms(kind, axis, target, r[0:3], r[3:6], r[6:9]).values()) for r in rows],
                        np.float32)

    return relabel


# -- the tasks -------------------------------------------------------------------------------
# name -> (kind, axis, target value along the axis); reach targets the eef, push targets the cube
FAMILY: dict[str, tuple[str, int | None, float | None]] = {
    "reach-left": ("reach", AXES["y"], 0.40),
    "reach-right": ("reach", AXES["y"], -0.40),
    "reach-forward": ("reach", AXES["x"], 0.15),
    "avoid-obstacle": ("avoid", None, None),
    "push-left": ("push", AXES["y"], 0.15),
    "push-forward": ("push", AXES["x"], 0.20),
    "explore": ("explore", None, None),
}
TERMS = {
    "reach": ("distance",),
    "avoid": ("proximity", "contact"),
    "push": ("eef_to_cube", "cube_to_region"),
    "explore": ("speed", "outside"),
}

OBS_LOW = np.array([-2.0] * 3 + [-5.0] * 3 + [-2.0] * 3 + [-4.0] * 3, np.float32)
OBS_HIGH = -OBS_LOW


def observation(eef: np.ndarray, vel: np.ndarray, cube: np.ndarray) -> np.ndarray:
    """[eef (3), eef velocity (3), cube (3), cube - eef (3)], float32, clipped into the observation box."""
    obs = np.concatenate([eef, vel, cube, np.asarray(cube) - np.asarray(eef)]).astype(np.float32)
    return np.clip(obs, OBS_LOW, OBS_HIGH)


def region_box(axis: int, target: float) -> tuple[np.ndarray, np.ndarray]:
    """Centre and half sizes of a target slab, drawn over the workspace box."""
    low, high = WORKSPACE
    centre, half = (low + high) / 2, (high - low) / 2
    centre[axis], half[axis] = target, REGION_HALF_WIDTH
    return centre, half


class ManipulationEnv(gym.Env):
    """One task of the family on the shared scene (the bare env; ``make_env`` adds the time limit).

    ``reset(seed=s)`` reseeds robosuite's own generator (joint noise, cube jitter) from the
    gymnasium ``np_random`` in place, so an episode is reproduced exactly.
    """

    metadata = {"render_modes": []}

    def __init__(self, task: str = "reach-left", horizon: int = HORIZON, scene=None):
        if task not in FAMILY:
            raise CsqlError(f"unknown manipulation task {task!r}; known: {', '.join(FAMILY)}")
        if horizon <= 0:
            raise CsqlError(f"horizon must be a positive number of steps (got {horizon})")
        self.task, self.horizon = task, int(horizon)
        self.kind, self.axis, self.target = FAMILY[task]
        if scene is None:  # suite.make costs ~1 s; pass ``scene=other.scene`` to reuse one (not concurrently)
            from composable_sql.tasks.robosuite.scene import make_scene  # deferred: imports robosuite (1-2 s)

            scene = make_scene(horizon=self.horizon)
        self.scene = scene
        self.observation_space = spaces.Box(OBS_LOW, OBS_HIGH, dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)
        self.t, self.collided, self.reached = 0, False, False

    # -- gymnasium API ------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        fresh = np.random.default_rng(int(self.np_random.integers(2**63 - 1)))
        self.scene.rng.bit_generator.state = fresh.bit_generator.state  # in place: samplers hold this object
        self.scene.reset()
        return self.view_reset()

    def view(self, task: str) -> ManipulationEnv:
        """Another task of the family on this env's scene (the same dynamics, one simulator): a combined task resets
        and steps this env, and asks each view for its own part of the same start and step (``view_reset``,
        ``view_step``). A view never resets or steps the scene itself."""
        return ManipulationEnv(task=task, horizon=self.horizon, scene=self.scene)

    def view_reset(self):
        """This task's start on the scene as it stands (just reset): observation and info."""
        self.t, self.collided, self.reached = 0, False, False
        eef = self.scene.eef_pos()
        info = {"eef_pos": eef, "cube_pos": self.scene.cube_pos(), "collision": False, "success": False,
                "clearance": column_clearance(eef)}
        if self.kind == "reach":
            info["target"] = region_box(self.axis, self.target)[0]
        return self._obs(), info

    def step(self, action):
        a = np.clip(np.asarray(action, np.float64).reshape(3), -1.0, 1.0)
        self.scene.step(a)
        return self.view_step()

    def view_step(self):
        """This task's part of the step the scene has just taken: observation, reward, flags and info."""
        self.t += 1
        eef, vel, cube = self.scene.eef_pos(), self.scene.eef_vel(), self.scene.cube_pos()
        clearance = column_clearance(eef)
        collision = clearance < 0.0
        self.collided = self.collided or collision
        info = {"eef_pos": eef, "cube_pos": cube, "collision": bool(collision), "collided": self.collided,
                "clearance": clearance}
        terms = task_terms(self.kind, self.axis, self.target, eef, vel, cube)
        if self.kind == "reach":
            info["distance_to_target"] = abs(float(eef[self.axis]) - self.target)
            info["target"] = region_box(self.axis, self.target)[0]
            success = info["distance_to_target"] < REGION_HALF_WIDTH
        elif self.kind == "push":
            info["distance_to_target"] = abs(float(cube[self.axis]) - self.target)
            info["target"] = region_box(self.axis, self.target)[0]
            success = info["distance_to_target"] < REGION_HALF_WIDTH
        elif self.kind == "avoid":
            # decided only when the episode has run its course: True at the horizon step if never collided
            success = self.t >= self.horizon and not self.collided
        else:
            success = False
        info["reward_terms"], info["success"] = terms, bool(success)
        if self.kind in ("reach", "push"):  # the target region was entered at some step of this episode
            self.reached = self.reached or bool(success)
            info["reached"] = self.reached
        return self._obs(eef, vel, cube), float(sum(terms.values())), False, False, info

    def close(self) -> None:
        self.scene.close()

    # -- for recorders ------------------------------------------------------------------------
    def mujoco_model_data(self):
        """The raw ``mujoco.MjModel`` and ``mujoco.MjData`` of the simulation."""
        return self.scene.sim.model._model, self.scene.sim.data._data

    def markers(self) -> dict[str, dict]:
        """Obstacle capsule, target slab (reach/push) and workspace box, world frame, metres."""
        bottom, top = column_axis()
        low, high = WORKSPACE
        out = {
            "obstacle": {"kind": "capsule", "pos": ((bottom + top) / 2).tolist(), "radius": COLUMN_RADIUS,
                         "half_length": COLUMN_HEIGHT / 2, "axis": [0.0, 0.0, 1.0]},
            "workspace": {"kind": "box", "pos": ((low + high) / 2).tolist(), "half_sizes": ((high - low) / 2).tolist()},
        }
        if self.axis is not None:
            centre, half = region_box(self.axis, self.target)
            out["target"] = {"kind": "box", "pos": centre.tolist(), "half_sizes": half.tolist(),
                             "of": "eef" if self.kind == "reach" else "cube"}
        return out

    def _obs(self, eef=None, vel=None, cube=None) -> np.ndarray:
        eef = self.scene.eef_pos() if eef is None else eef
        vel = self.scene.eef_vel() if vel is None else vel
        cube = self.scene.cube_pos() if cube is None else cube
        return observation(eef, vel, cube)


def manipulation_metrics(final_infos: list[dict]) -> dict:
    """Collision rate (episodes that ever touched the column), final clearance and distance to target (m).

    Tasks with a target region add ``reached_rate`` (the region was entered at some step) and
    ``reached_without_collision_rate`` (entered, and the column never touched: "reach while avoiding",
    ``bench/compose_arm``'s success; the task's own ``success`` asks to be in the region at the last step).
    A combined task's last info carries its first constituent's keys; the others are looked up in ``parts``.
    """
    out = {
        "collision_rate": float(np.mean([bool(i.get("collided", False)) for i in final_infos])),
        "final_clearance": float(np.mean([float(i.get("clearance", np.nan)) for i in final_infos])),
    }
    dists = [float(i["distance_to_target"]) for i in final_infos if "distance_to_target" in i]
    if dists:
        out["final_distance_to_target"] = float(np.mean(dists))
    reached = [_reached(i) for i in final_infos]
    if final_infos and None not in reached:
        collided = [bool(i.get("collided", False)) for i in final_infos]
        out["reached_rate"] = float(np.mean(reached))
        out["reached_without_collision_rate"] = float(np.mean(
            [r and not c for r, c in zip(reached, collided, strict=True)]))
    return out


def _reached(info: dict) -> bool | None:
    """Whether every target region of the episode was entered (None: no part of the task has one)."""
    flags = [bool(i["reached"]) for i in [info, *info.get("parts", {}).values()] if "reached" in i]
    return all(flags) if flags else None


DESCRIPTIONS = {
    "reach-left": "Panda: bring the eef to the slab y = +0.40 m (x, z free); a column stands in the way",
    "reach-right": "Panda: bring the eef to the slab y = -0.40 m (x, z free)",
    "reach-forward": "Panda: bring the eef to the slab x = +0.15 m (y, z free)",
    "avoid-obstacle": "Panda: keep the eef clear of the column (no goal)",
    "push-left": "Panda: push the cube to the slab y = +0.15 m",
    "push-forward": "Panda: push the cube to the slab x = +0.20 m",
    "explore": "Panda: move the eef fast in any direction, inside the workspace box (for pretraining)",
}

STATE_SAMPLE = 25_000
"""States and transitions a family entry stores, so that ``csql compose`` fits the divergence correction on (nearly)
every transition the constituents saw (with the packaged 15 000-transition pre-fill: avoid-obstacle's whole replay,
a random 25 000 of reach-left's 31 000). The registry cuts a sample that would pass its size limit."""
DEFAULTS = dict(
    horizon=HORIZON, default_alpha=0.1, metrics=manipulation_metrics,
    dynamics="robosuite Panda OSC_POSITION, table, cube, visual column",  # one scene for the whole family
    train_overrides={"warmup_steps": 1000, "learning_starts": 1000, "eval_every": 4000, "eval_episodes": 10,
                     "state_sample": STATE_SAMPLE},
)
DEFAULT_STEPS = {"reach": 8000, "avoid": 10_000, "push": 15_000, "explore": 15_000}
TASK_STEPS = {"reach-left": 16_000}
"""Suggested training steps (``TASK_STEPS`` overrides the kind's); the arm composition's measured budgets and how they
were found: docs/results/compose_arm.md."""

def _factory(task: str) -> Callable[..., gym.Env]:
    return lambda **kw: ManipulationEnv(task=task, **kw)


for _name, (_kind, _axis, _target) in FAMILY.items():
    register_task(TaskSpec(name=_name, factory=_factory(_name), description=DESCRIPTIONS[_name],
                           reward_terms=TERMS[_kind], default_steps=TASK_STEPS.get(_name, DEFAULT_STEPS[_kind]),
                           relabel=stored_rewards(_name), default_prefill=None if _kind == "explore" else ARM_EXPLORE,
                           **DEFAULTS))
