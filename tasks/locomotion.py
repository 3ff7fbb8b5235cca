"""Exploration / pretraining tasks on gymnasium's MuJoCo robots (issue 6): a swimmer and an ant.

All are our own ``gym.Env`` wrappers around gymnasium's ``SwimmerEnv`` / ``AntEnv`` (imported
lazily inside the factories, so ``import composable_sql.tasks`` stays cheap). Observations
are float32; the time limit of ``make_env`` truncates at the horizon; ``info['reward_terms']``
sums exactly to the reward (units: reward per step).

``swimmer-finish`` (Soft Q-Learning paper, the multi-modal exploration task). Swimmer-v5
dynamics (dt = 0.04 s); per step

    r = (|x_t| - |x_{t-1}|) / dt  -  1e-4 ||a||^2  +  B * [x crosses x_finish at this step]

with x the swimmer's centre of mass and x = 0 the start line (terms ``speed``, ``ctrl``,
``finish_bonus``; B = ``FINISH_BONUS`` = 10, given once per episode). The first term is the
speed away from the start line, in either direction: |v_x| while the swimmer moves away, -|v_x|
while it comes back, so over an episode it telescopes to (|x_T| - |x_0|) / dt and swinging back
and forth earns nothing (an earlier |v_x| reward paid for that: a DDPG run earned return 98 for
0.28 m of net travel, docs/exploration.md). Swimming either way earns the same speed reward
(two modes); only the forward one reaches the bonus. The centre of mass, not
gymnasium's front tip: |v_x| of the tip pays for wiggling in place (measured: uniform-random
actions earn mean |v_tip| 0.33 m/s but |v_com| 0.036 m/s; a 3k-step SQL run already found
the wiggle, return 1026 for 0.75 m of displacement), while the centre of mass only moves
by pushing on the fluid. The line is at x = ``FINISH_X`` = 1.5 m (start ~0): a forward
swimmer at a modest 0.05 m/s (a weak gait; good Swimmer policies do 0.1-0.3 m/s) crosses it
in 30 s = 750 of the 1000 steps, while uniform-random actions do not reach it (see
docs/exploration.md for the measurement). Horizon 1000 (gymnasium's Swimmer). The
observation puts x (absolute, m) and a crossed flag (0/1) in front of Swimmer-v5's 8
values, so the one-off bonus is a Markov reward: 10-d. Never terminated. ``info``:
``x_position`` (centre of mass), ``x_displacement`` (from the reset position), ``crossed``,
``success`` = crossed.

``ant-any`` / ``ant-hallway`` / ``ant-umaze``: Ant-v5 dynamics (dt = 0.05 s), one
observation for all three (so a policy pretrained on ant-any starts the others): qpos
with the torso xy (15) + qvel (14) = 29-d, no contact forces. The torso can become
unhealthy (z outside [0.2, 1.0], gymnasium's range: flipped or jumping): that is a real
end, ``terminated=True``; the horizon (1000) truncates.

- ``ant-any`` (pretraining): r = ||v_xy|| (torso speed in any direction, term ``speed``)
  + 1 while healthy (``healthy``) - 0.5 ||a||^2 (``ctrl``), gymnasium's healthy/ctrl weights.
- ``ant-hallway``: walls around a straight corridor (4 m wide) from the start (0, 0) to the
  goal (8, 0). ``ant-umaze``: the U maze of D4RL/gymnasium-robotics (cells of 4 m) from
  (0, 0) to the goal (0, -8) in the other arm, around the wall between them (x in
  [-2, 6], y in [-6, -2]). Reward: ``progress`` = (d_{t-1} - d_t) / dt with d the
  torso's distance to the goal (velocity toward it, the same units as ant-any's speed so
  a pretrained Q transfers; sums to d_0 - d_T over an episode, i.e. -distance shaping),
  + ``healthy`` + ``ctrl`` as above, + ``goal_bonus`` = 10 per step within 1 m of the goal
  (Markov in the observed xy). ``success``: within 1 m of the goal at any step.
"""

from __future__ import annotations

from functools import lru_cache

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from composable_sql.tasks.catalog import TaskSpec, register_task

# -- swimmer-finish ---------------------------------------------------------------
FINISH_X = 1.5
"""x of the finish line (m), ahead (+x) of the start."""
FINISH_BONUS = 10.0
"""One-off reward when the body first passes FINISH_X."""
SWIMMER_HORIZON = 1000


class SwimmerFinishEnv(gym.Env):
    """Swimmer-v5 rewarded for its speed away from x = 0 plus a one-off bonus at the finish line (module docstring)."""

    metadata = {"render_modes": []}

    def __init__(self, finish_x: float = FINISH_X, finish_bonus: float = FINISH_BONUS, ctrl_cost_weight: float = 1e-4):
        # deferred: gymnasium's MuJoCo envs, only when one is made
        from gymnasium.envs.mujoco.swimmer_v5 import SwimmerEnv

        self._env = SwimmerEnv(ctrl_cost_weight=ctrl_cost_weight)
        self.finish_x, self.finish_bonus = float(finish_x), float(finish_bonus)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(10,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.crossed, self.x_start, self.x = False, 0.0, 0.0

    @property
    def dt(self) -> float:
        return float(self._env.dt)

    def com_x(self) -> float:
        """x of the centre of mass, sum_i m_i x_i / sum_i m_i, from the current qpos (kinematics recomputed)."""
        import mujoco  # deferred: MuJoCo, only when a scene is drawn

        model, data = self._env.model, self._env.data
        mujoco.mj_kinematics(model, data)  # after mj_step, xipos still holds the pre-integration pose
        mass = model.body_mass[1:]
        return float(mass @ data.xipos[1:, 0] / mass.sum())

    def _obs(self, inner: np.ndarray) -> np.ndarray:
        return np.concatenate([[self.x, float(self.crossed)], inner]).astype(np.float32)

    def _info(self) -> dict:
        x = self.x
        return {"x_position": x, "x_displacement": x - self.x_start, "crossed": self.crossed, "success": self.crossed}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        inner, _ = self._env.reset(seed=int(self.np_random.integers(2**31 - 1)))
        self.x = self.com_x()
        self.crossed, self.x_start = False, self.x
        return self._obs(inner), self._info()

    def step(self, action):
        a = np.clip(np.asarray(action, np.float64).reshape(2), -1.0, 1.0)
        x_before = self.x
        inner, _, _, _, raw = self._env.step(a)
        self.x = x = self.com_x()
        v_x = (x - x_before) / self.dt  # centre-of-mass x velocity over the step
        newly = (not self.crossed) and x >= self.finish_x
        self.crossed = self.crossed or newly
        terms = {
            # speed away from the start line x = 0, either direction: (|x_t| - |x_{t-1}|) / dt
            "speed": (abs(x) - abs(x_before)) / self.dt,
            "ctrl": float(raw["reward_ctrl"]),  # -w ||a||^2 (gymnasium's)
            "finish_bonus": self.finish_bonus if newly else 0.0,  # once, when x first reaches the line
        }
        info = {**self._info(), "x_velocity": v_x, "reward_terms": terms}
        return self._obs(inner), float(sum(terms.values())), False, False, info

    def close(self) -> None:
        self._env.close()


def swimmer_metrics(final_infos: list[dict]) -> dict:
    """Fractions of episodes ending forward (x_displacement > 0) and having crossed; mean displacement (m)."""
    disp = np.array([float(i["x_displacement"]) for i in final_infos])
    return {
        "forward_fraction": float(np.mean(disp > 0)),
        "crossed_fraction": float(np.mean([bool(i["crossed"]) for i in final_infos])),
        "mean_x_displacement": float(disp.mean()),
    }


# -- ant tasks ----------------------------------------------------------------------
ANT_HORIZON = 1000
GOAL_RADIUS = 1.0
"""Success radius around the goal (m)."""
GOAL_BONUS = 10.0
"""Reward per step within GOAL_RADIUS of the goal."""
CELL = 4.0
"""Maze cell size (m), as gymnasium-robotics' ant mazes."""
WALL_HALF_HEIGHT = 0.75
"""Walls rise to 1.5 m, above the torso's healthy range (z <= 1)."""

# '#' wall cell, 'S' start (put at the origin), 'G' goal; rows run from +y (top) to -y.
HALLWAY = ("#####",
           "#S.G#",
           "#####")
UMAZE = ("#####",
         "#S..#",
         "###.#",
         "#G..#",
         "#####")


def maze_layout(rows: tuple[str, ...], cell: float = CELL) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(wall cell centres [n, 2], start xy, goal xy) in metres, with the start cell at the origin.

    Cell (row i, column j) has centre ((j - j_S) * cell, -(i - i_S) * cell).
    """
    cells = {ch: [(i, j) for i, r in enumerate(rows) for j, c in enumerate(r) if c == ch] for ch in "#SG"}
    if len(cells["S"]) != 1 or len(cells["G"]) != 1:
        raise ValueError("a maze needs exactly one 'S' and one 'G'")
    (si, sj), (gi, gj) = cells["S"][0], cells["G"][0]

    def centre(i: int, j: int) -> tuple[float, float]:
        return ((j - sj) * cell, -(i - si) * cell)

    walls = np.array([centre(i, j) for i, j in cells["#"]], np.float64).reshape(-1, 2)
    return walls, np.zeros(2), np.array(centre(gi, gj), np.float64)


@lru_cache(maxsize=1)
def _walled_ant_class():
    """AntEnv whose model gets box walls through mujoco.MjSpec (defined lazily: imports mujoco)."""
    import mujoco  # deferred: MuJoCo, only when a scene is drawn
    from gymnasium.envs.mujoco.ant_v5 import AntEnv  # deferred: gymnasium's MuJoCo envs, only when one is made

    class WalledAntEnv(AntEnv):
        def __init__(self, walls: np.ndarray, cell: float, **kwargs):
            self._walls, self._cell = walls, cell
            super().__init__(**kwargs)

        def _initialize_simulation(self):
            spec = mujoco.MjSpec.from_file(self.fullpath)
            half = self._cell / 2
            for k, (x, y) in enumerate(self._walls):
                spec.worldbody.add_geom(
                    name=f"wall_{k}", type=mujoco.mjtGeom.mjGEOM_BOX, pos=[x, y, WALL_HALF_HEIGHT],
                    size=[half, half, WALL_HALF_HEIGHT], contype=1, conaffinity=1, rgba=[0.5, 0.5, 0.6, 1],
                )
            model = spec.compile()
            model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.width)
            model.vis.global_.offheight = max(model.vis.global_.offheight, self.height)
            return model, mujoco.MjData(model)

    return WalledAntEnv


class AntTaskEnv(gym.Env):
    """Ant-v5 with speed-in-any-direction (``maze=None``) or a maze with a goal (module docstring)."""

    metadata = {"render_modes": []}

    def __init__(self, maze: tuple[str, ...] | None = None, cell: float = CELL):
        kw = dict(exclude_current_positions_from_observation=False, include_cfrc_ext_in_observation=False)
        self.maze = maze
        if maze is None:
            from gymnasium.envs.mujoco.ant_v5 import AntEnv  # deferred: gymnasium's MuJoCo envs, only when one is made

            self._env = AntEnv(**kw)
            self.walls, self.goal = np.zeros((0, 2)), None
        else:
            self.walls, _, self.goal = maze_layout(maze, cell)
            self._env = _walled_ant_class()(self.walls, cell, **kw)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(29,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(8,), dtype=np.float32)
        self.reached = False

    @property
    def dt(self) -> float:
        return float(self._env.dt)

    def _xy(self) -> np.ndarray:
        return self._env.data.qpos[0:2].copy()

    def _distance(self) -> float:
        return float(np.linalg.norm(self._xy() - self.goal))

    def _info(self) -> dict:
        xy = self._xy()
        info = {"x_position": float(xy[0]), "y_position": float(xy[1])}
        if self.goal is not None:
            info.update(goal_distance=self._distance(), success=self.reached)
        return info

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        obs, _ = self._env.reset(seed=int(self.np_random.integers(2**31 - 1)))
        self.reached = False
        return obs.astype(np.float32), self._info()

    def step(self, action):
        a = np.clip(np.asarray(action, np.float64).reshape(8), -1.0, 1.0)
        d_before = self._distance() if self.goal is not None else 0.0
        obs, _, terminated, _, raw = self._env.step(a)
        terms = {"healthy": float(raw["reward_survive"]), "ctrl": float(raw["reward_ctrl"])}
        if self.goal is None:
            # ||v_xy||: speed in any direction in the plane
            terms["speed"] = float(np.hypot(raw["x_velocity"], raw["y_velocity"]))
        else:
            d = self._distance()
            terms["progress"] = (d_before - d) / self.dt  # velocity toward the goal = -d(distance)/dt
            inside = d <= GOAL_RADIUS
            terms["goal_bonus"] = GOAL_BONUS if inside else 0.0
            self.reached = self.reached or inside
        info = {**self._info(), "reward_terms": terms}
        return obs.astype(np.float32), float(sum(terms.values())), bool(terminated), False, info

    def close(self) -> None:
        self._env.close()


def ant_goal_metrics(final_infos: list[dict]) -> dict:
    """Mean final distance of the torso to the goal (m)."""
    return {"final_goal_distance": float(np.mean([float(i["goal_distance"]) for i in final_infos]))}


def ant_any_metrics(final_infos: list[dict]) -> dict:
    """Mean final distance of the torso from the origin (m)."""
    return {"final_distance_from_start": float(np.mean([np.hypot(i["x_position"], i["y_position"])
                                                        for i in final_infos]))}


register_task(TaskSpec(
    name="swimmer-finish", factory=SwimmerFinishEnv, horizon=SWIMMER_HORIZON,
    description="Swimmer: speed away from x = 0 either way + one-off bonus at the line x = 1.5 m (exploration)",
    # alpha 0.03 (the reference's reward scale 30 for Swimmer): in a quick 8k-step check (seed 0) it beat 0.1,
    # eval return 36 vs 27 (random actions: ~27), under the earlier |v_x| reward; see docs/exploration.md
    default_alpha=0.03, default_steps=100_000, reward_terms=("speed", "ctrl", "finish_bonus"),
    metrics=swimmer_metrics, train_overrides={"eval_every": 10_000, "eval_episodes": 5},
))
_ANT = dict(horizon=ANT_HORIZON, default_alpha=0.1, default_steps=300_000,
            train_overrides={"eval_every": 20_000, "eval_episodes": 5})
register_task(TaskSpec(
    name="ant-any", factory=AntTaskEnv, description="Ant: torso speed in any direction (pretraining)",
    reward_terms=("healthy", "ctrl", "speed"), metrics=ant_any_metrics, **_ANT,
))
register_task(TaskSpec(
    name="ant-hallway", factory=lambda **kw: AntTaskEnv(maze=HALLWAY, **kw),
    description="Ant in a walled 4 m corridor: reach (8, 0)",
    reward_terms=("healthy", "ctrl", "progress", "goal_bonus"), metrics=ant_goal_metrics, **_ANT,
))
register_task(TaskSpec(
    name="ant-umaze", factory=lambda **kw: AntTaskEnv(maze=UMAZE, **kw),
    description="Ant in a U maze: reach (0, -8) in the other arm",
    reward_terms=("healthy", "ctrl", "progress", "goal_bonus"), metrics=ant_goal_metrics, **_ANT,
))
