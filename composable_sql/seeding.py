"""Seeds derived from (run seed, stream, index), so episodes are reproducible one by one; seeded row samples."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import torch

from composable_sql.errors import CsqlError

TRAIN_EPISODES, EVAL_EPISODES = 0, 1
MAX_SEED = 2**32 - 1
"""Seeds are passed to numpy, torch and the simulators; 32 bits fit all of them (and seed + offsets)."""


def check_seed(seed: int) -> int:
    """A run seed between 0 and ``MAX_SEED`` (a CsqlError naming the field ``seed`` otherwise)."""
    if not 0 <= seed <= MAX_SEED:
        raise CsqlError(f"must be between 0 and {MAX_SEED} (got {seed})", field="seed")
    return seed


def episode_seed(seed: int, stream: int, index: int) -> int:
    """A 31-bit seed for episode ``index`` of ``stream`` (training or evaluation)."""
    return int(np.random.SeedSequence([seed, stream, index]).generate_state(1)[0] >> 1)


@contextmanager
def seeded(seed: int, device: torch.device | str = "cpu") -> Iterator[None]:
    """Seed torch's global RNG inside the block (parameter init), then restore the caller's state."""
    dev = torch.device(device)
    with torch.random.fork_rng(devices=[dev] if dev.type == "cuda" else []):
        torch.manual_seed(seed)
        yield


def random_rows(arrays: dict[str, np.ndarray], n: int | None, seed: int) -> dict[str, np.ndarray]:
    """All rows when there are at most ``n`` (or ``n`` is None), else a seeded random ``n`` of them, order kept."""
    rows = len(next(iter(arrays.values())))
    if n is None or rows <= n:
        return arrays
    idx = np.sort(np.random.default_rng(seed).choice(rows, size=int(n), replace=False))
    return {k: np.asarray(v)[idx] for k, v in arrays.items()}
