"""Small shared pieces for tests (tiny configs so learners run in a second)."""

from composable_sql.sql import SQLConfig

TINY_SQL = ["hidden=32,32", "batch_size=32", "kernel_particles=8", "value_particles=8", "target_update_interval=50"]


def tiny_sql_config(**kw) -> SQLConfig:
    base = dict(hidden=(32, 32), batch_size=32, kernel_particles=8, value_particles=8, target_update_interval=50)
    base.update(kw)
    return SQLConfig(**base)

UNBOUNDED_WARNING = r".*A Box observation space (minimum|maximum) value is -?infinity"
"""gymnasium check_env's warning for an observation Box without bounds (raw MuJoCo states): the one warning tests of
such tasks let through; every other check_env warning is an error."""
