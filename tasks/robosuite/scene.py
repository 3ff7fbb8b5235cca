"""The one robosuite scene of the composable manipulation family (docs/manipulation.md).

A Panda arm with no gripper (``gripper_types=None``: 3-D OSC_POSITION delta actions) on the
standard table, a free 4.4 cm cube on the table and a fixed, *visual* column (a capsule that
nothing touches physically) standing between the start pose and the left target region.
"Collision" with the column is geometric: the end-effector sphere (radius ``EEF_RADIUS``)
overlapping the column capsule (see ``tasks/robosuite/arm_family.py: column_clearance``).

This module imports robosuite (1-2 s) at import time; ``composable_sql.tasks`` imports it
lazily, only when a family env is made. The geometry constants live in
``tasks/robosuite/geometry.py`` (cheap to import). Positions are MuJoCo world coordinates in
metres: x forward (away from the robot base), y to the robot's left, z up; the table top is
at z = 0.8.
"""

from __future__ import annotations

import importlib.util
import logging
import sys
import types
from pathlib import Path

import numpy as np

from composable_sql.tasks.robosuite.geometry import (
    COLUMN_HEIGHT,
    COLUMN_RADIUS,
    COLUMN_XY,
    CONTROL_FREQ,
    CUBE_HALF,
    CUBE_JITTER,
    CUBE_XY,
    JOINT_NOISE,
    TABLE_FULL_SIZE,
    TABLE_TOP,
)


def import_robosuite():
    """Import robosuite with its console logging at ERROR (its import prints harmless warnings).

    robosuite reads ``robosuite.macros_private`` if present; a stand-in module with
    ``CONSOLE_LOGGING_LEVEL = "ERROR"`` silences the "no private macro file", robosuite_models
    and mink messages. Left alone if robosuite is imported already or a real file exists.
    """
    if "robosuite" not in sys.modules and "robosuite.macros_private" not in sys.modules:
        spec = importlib.util.find_spec("robosuite")  # locates the package without importing it
        folder = Path(spec.origin).parent if spec is not None and spec.origin else None
        if folder is not None and not (folder / "macros_private.py").exists():
            private = types.ModuleType("robosuite.macros_private")
            private.CONSOLE_LOGGING_LEVEL = "ERROR"  # type: ignore[attr-defined]
            private.FILE_LOGGING_LEVEL = None  # type: ignore[attr-defined]
            sys.modules["robosuite.macros_private"] = private
    import robosuite  # deferred: robosuite takes 1-2 s to import

    logging.getLogger("robosuite_logs").setLevel(logging.ERROR)
    return robosuite


def osc_position_config(robot: str = "Panda") -> dict:
    """The composite controller config of OSC_POSITION deltas for one arm (the part config, wrapped)."""
    import_robosuite()
    from robosuite.controllers import load_part_controller_config  # deferred: robosuite takes 1-2 s to import

    # deferred: robosuite takes 1-2 s to import
    from robosuite.controllers.composite.composite_controller_factory import refactor_composite_controller_config

    part = load_part_controller_config(default_controller="OSC_POSITION")
    return refactor_composite_controller_config(part, robot, ["right"])


robosuite = import_robosuite()
from robosuite.environments.manipulation.manipulation_env import ManipulationEnv  # noqa: E402
from robosuite.models.arenas import TableArena  # noqa: E402
from robosuite.models.objects import BoxObject, CapsuleObject  # noqa: E402
from robosuite.models.tasks import ManipulationTask  # noqa: E402
from robosuite.utils.mjcf_utils import array_to_string  # noqa: E402


class ComposableScene(ManipulationEnv):
    """Panda (no gripper) + table + cube + visual column; reward 0 (the gymnasium wrapper computes rewards).

    Registered with robosuite by its metaclass, so ``robosuite.make("ComposableScene", ...)`` works
    once this module is imported; ``make_scene`` builds it with the family's fixed settings.
    """

    def __init__(self, robots="Panda", **kwargs):
        self.table_full_size = TABLE_FULL_SIZE
        self.table_offset = np.array(TABLE_TOP)
        super().__init__(robots=robots, **kwargs)

    # -- model ------------------------------------------------------------------
    def _load_model(self):
        super()._load_model()
        robot = self.robots[0].robot_model
        robot.set_base_xpos(robot.base_xpos_offset["table"](self.table_full_size[0]))
        arena = TableArena(table_full_size=self.table_full_size, table_offset=self.table_offset)
        arena.set_origin([0, 0, 0])
        self.cube = BoxObject(name="cube", size=[CUBE_HALF] * 3, rgba=[0.85, 0.15, 0.1, 1.0])
        # capsule size = (radius, half length of the axis); visual only, no joints: it never moves
        self.column = CapsuleObject(
            name="column", size=[COLUMN_RADIUS, COLUMN_HEIGHT / 2], rgba=[0.2, 0.4, 0.9, 0.6],
            obj_type="visual", joints=None,
        )
        column_centre = np.array([COLUMN_XY[0], COLUMN_XY[1], TABLE_TOP[2] + COLUMN_HEIGHT / 2])
        self.column.get_obj().set("pos", array_to_string(column_centre))
        self.model = ManipulationTask(
            mujoco_arena=arena, mujoco_robots=[robot], mujoco_objects=[self.cube, self.column],
        )

    def _setup_references(self):
        super()._setup_references()
        self.cube_body_id = self.sim.model.body_name2id(self.cube.root_body)
        self.column_body_id = self.sim.model.body_name2id(self.column.root_body)
        self.eef_site_name = self.sim.model.site_id2name(self.robots[0].eef_site_id["right"])

    def _reset_internal(self):
        """Robot joints: robosuite's init noise (N(0, JOINT_NOISE^2) rad per joint); cube: nominal + uniform jitter."""
        super()._reset_internal()
        xy = np.asarray(CUBE_XY) + self.rng.uniform(-CUBE_JITTER, CUBE_JITTER, 2)
        pos = np.array([xy[0], xy[1], TABLE_TOP[2] + CUBE_HALF])
        self.sim.data.set_joint_qpos(self.cube.joints[0], np.concatenate([pos, [1.0, 0.0, 0.0, 0.0]]))
        self.sim.forward()

    def reward(self, action=None) -> float:
        return 0.0

    def _check_success(self) -> bool:
        return False

    # -- state, world frame -------------------------------------------------------
    def eef_pos(self) -> np.ndarray:
        return np.array(self.sim.data.site_xpos[self.robots[0].eef_site_id["right"]])

    def eef_vel(self) -> np.ndarray:
        """Linear velocity of the end-effector site, m/s (site Jacobian times qvel)."""
        return np.array(self.sim.data.get_site_xvelp(self.eef_site_name))

    def cube_pos(self) -> np.ndarray:
        return np.array(self.sim.data.body_xpos[self.cube_body_id])


def make_scene(horizon: int, seed: int | None = None) -> ComposableScene:
    """The scene with the family's settings: OSC_POSITION, 20 Hz, no rendering, ``hard_reset=False``.

    ``ignore_done=True``: our wrapper owns the time limit (robosuite's own horizon would raise
    on the step after it).
    """
    return robosuite.make(
        "ComposableScene", robots="Panda", gripper_types=None, controller_configs=osc_position_config("Panda"),
        has_renderer=False, has_offscreen_renderer=False, use_camera_obs=False, hard_reset=False,
        control_freq=CONTROL_FREQ, horizon=horizon, ignore_done=True, seed=seed,
        initialization_noise={"magnitude": JOINT_NOISE, "type": "gaussian"},
    )
