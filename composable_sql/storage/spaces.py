"""Observation/action spaces as JSON, and the check that a policy fits an env."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from composable_sql.errors import CsqlError


def space_to_json(space: gym.Space) -> dict:
    """A JSON description of a Box or Discrete space (what the card stores)."""
    if isinstance(space, gym.spaces.Box):
        return {
            "type": "Box",
            "shape": list(space.shape),
            "low": np.asarray(space.low, np.float64).round(6).tolist(),
            "high": np.asarray(space.high, np.float64).round(6).tolist(),
            "dtype": str(space.dtype),
        }
    if isinstance(space, gym.spaces.Discrete):
        return {"type": "Discrete", "n": int(space.n)}
    raise CsqlError(f"unsupported space {space}; csql handles Box and Discrete spaces")


def check_spaces(card: dict, env: gym.Env, what: str = "policy") -> None:
    """Raise a CsqlError naming the mismatch if the card's spaces are not the env's."""
    for key, space in (("observation_space", env.observation_space), ("action_space", env.action_space)):
        want, have = card.get(key), space_to_json(space)
        if want is None:
            raise CsqlError(f"{what} card has no {key}")
        for field in ("type", "shape", "n", "low", "high"):
            if want.get(field) != have.get(field):
                label = key.replace("_", " ")
                raise CsqlError(
                    f"{what} does not fit this task: {label} {field} is {_short(want.get(field))} "
                    f"in the {what} but {_short(have.get(field))} in the task"
                )


def _short(v) -> str:
    s = str(v)
    return s if len(s) <= 60 else s[:57] + "..."
