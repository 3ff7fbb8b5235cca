"""The arm scene's geometry and timing (world frame, metres), shared by the scene and every task of the family;
no robosuite import here (``scene`` imports robosuite when it is imported)."""

TABLE_TOP = (0.0, 0.0, 0.8)
"""Table-top centre (robosuite's table_offset)."""
TABLE_FULL_SIZE = (0.8, 0.8, 0.05)
CONTROL_FREQ = 20
HORIZON = 100
JOINT_NOISE = 0.05
"""Std (rad) of the Gaussian noise added to each initial joint angle at reset (eef std ~2-3.5 cm per axis)."""
COLUMN_XY = (-0.16, 0.20)
"""(x, y) of the column axis: on the straight line from the start pose (y = 0) to the left region."""
COLUMN_RADIUS = 0.04
COLUMN_HEIGHT = 0.40
"""The column axis runs from the table surface up to 0.40 m above it (z = 0.8 ... 1.2)."""
EEF_RADIUS = 0.05
"""Radius of the end-effector sphere used for the geometric collision (the Panda flange/link 7)."""
CUBE_HALF = 0.022
CUBE_XY = (0.05, -0.05)
CUBE_JITTER = 0.02
"""The cube starts at CUBE_XY + U(-CUBE_JITTER, CUBE_JITTER) per axis, on the table."""
