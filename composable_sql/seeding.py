"""Seeds derived from (run seed, stream, index), so episodes are reproducible one by one."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import torch

TRAIN_EPISODES, EVAL_EPISODES = 0, 1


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
