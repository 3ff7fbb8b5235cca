"""Temperature (alpha) strategies: fixed (training from scratch), log-linear annealing (fine-tuning, docs/design.md)."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class FixedAlpha:
    """alpha(t) = alpha for every gradient step t."""

    alpha: float

    def __call__(self, step: int) -> float:
        return self.alpha


@dataclass(frozen=True)
class LogLinearAlpha:
    """log alpha moves linearly from log(start) to log(end) over ``steps`` steps, then stays:

    alpha(t) = exp( log a0 + min(t / K, 1) * (log a1 - log a0) )
    """

    start: float
    end: float
    steps: int

    def __call__(self, step: int) -> float:
        frac = 1.0 if self.steps <= 0 else min(max(step, 0) / self.steps, 1.0)
        if frac >= 1.0:
            return self.end  # exactly the final value (no exp(log()) round-off on cards)
        return math.exp(math.log(self.start) + frac * (math.log(self.end) - math.log(self.start)))
