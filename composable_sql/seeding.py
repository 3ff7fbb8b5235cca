"""Seeds derived from (run seed, stream, index), so episodes are reproducible one by one."""

from __future__ import annotations

import numpy as np

TRAIN_EPISODES, EVAL_EPISODES = 0, 1


def episode_seed(seed: int, stream: int, index: int) -> int:
    """A 31-bit seed for episode ``index`` of ``stream`` (training or evaluation)."""
    return int(np.random.SeedSequence([seed, stream, index]).generate_state(1)[0] >> 1)
