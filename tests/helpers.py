"""Small shared pieces for tests (tiny configs so learners run in a second)."""

import torch

from composable_sql.learners.sql import SQLConfig

TINY_SQL = ["hidden=32,32", "batch_size=32", "kernel_particles=8", "value_particles=8", "target_update_interval=50"]


def tiny_sql_config(**kw) -> SQLConfig:
    base = dict(hidden=(32, 32), batch_size=32, kernel_particles=8, value_particles=8, target_update_interval=50)
    base.update(kw)
    return SQLConfig(**base)

UNBOUNDED_WARNING = r".*A Box observation space (minimum|maximum) value is -?infinity"
"""gymnasium check_env's warning for an observation Box without bounds (raw MuJoCo states): the one warning tests of
such tasks let through; every other check_env warning is an error."""


def nested_tensors(obj, prefix: str = "", numbers: bool = False) -> dict[str, torch.Tensor]:
    """Every tensor of a nested state dict by dotted key; ``numbers``: ints and floats too, as 0-d float64 tensors
    (a step count, the reward-centering mean)."""
    if isinstance(obj, torch.Tensor):
        return {prefix: obj}
    if numbers and isinstance(obj, (int, float)) and not isinstance(obj, bool):
        return {prefix: torch.tensor(obj, dtype=torch.float64)}
    out: dict[str, torch.Tensor] = {}
    if isinstance(obj, dict):
        for k, v in obj.items():
            out.update(nested_tensors(v, f"{prefix}.{k}" if prefix else str(k), numbers))
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            out.update(nested_tensors(v, f"{prefix}.{i}", numbers))
    return out
