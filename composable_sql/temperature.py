"""Temperature (alpha) strategies: fixed, log-linear annealing (fine-tuning, DESIGN §2), adapted to a spread."""

from __future__ import annotations

import math
from dataclasses import dataclass

from torch import Tensor


@dataclass(frozen=True)
class FixedAlpha:
    """alpha(t) = alpha for every gradient step t."""

    alpha: float

    def __call__(self, step: int) -> float:
        return self.alpha


@dataclass(frozen=True)
class LogLinearAlpha:
    """log alpha moves linearly from log(start) to log(end) over ``steps`` steps after ``delay`` steps, then stays:

    alpha(t) = exp( log a0 + clip((t - D) / K, 0, 1) * (log a1 - log a0) )
    """

    start: float
    end: float
    steps: int
    delay: int = 0

    def __call__(self, step: int) -> float:
        frac = 1.0 if self.steps <= 0 else min(max(step - self.delay, 0) / self.steps, 1.0)
        if frac >= 1.0:
            return self.end  # exactly the final value (no exp(log()) round-off on cards)
        return math.exp(math.log(self.start) + frac * (math.log(self.end) - math.log(self.start)))


def particle_log_spread(particles: Tensor, eps: float = 1e-6) -> Tensor:
    """S = mean over states b and action dims d of log std_k(a_bkd), for particles [B, K, D] (K >= 2).

    The log of the geometric-mean per-dimension spread of a policy's samples at each state:
    the entropy of a factorised Gaussian with those stds is D (S + 0.5 log(2 pi e)).
    """
    if particles.dim() != 3 or particles.shape[1] < 2:
        raise ValueError(f"particles must be [B, K >= 2, D], got {tuple(particles.shape)}")
    return particles.std(dim=1).clamp_min(eps).log().mean()


class SpreadAlpha:
    """alpha adapted so the policy's sample spread tracks a target (SAC's temperature dual, on a spread).

    SAC minimises J(log alpha) = log alpha * (H(pi) - H_target). An energy policy's entropy has no closed
    form, so the sampler's log spread S (``particle_log_spread``) stands in for H / D:

      g_t = S_t - log(target)                         (dJ / d log alpha)
      log alpha <- clip(log alpha - Adam_lr(g_t), log alpha_min, log alpha_max)

    A wider-than-target policy lowers alpha (pi ∝ exp(Q / alpha) sharpens), a narrower one raises it.
    Called like a schedule: ``ctrl(t)`` is the current alpha (t is ignored); ``observe(S)`` takes one step.
    """

    def __init__(self, alpha: float, target: float, lr: float = 3e-4,
                 alpha_min: float = 1e-4, alpha_max: float = 100.0):
        if not alpha > 0 or not 0 < target < 1 or not lr > 0:
            raise ValueError(f"need alpha > 0, 0 < target < 1, lr > 0 (got {alpha}, {target}, {lr})")
        self.log_alpha = math.log(alpha)
        self.log_target = math.log(target)
        self.lr = lr
        self.bounds = (math.log(alpha_min), math.log(alpha_max))
        self.m, self.v, self.t = 0.0, 0.0, 0  # Adam moments (beta 0.9, 0.999)

    def __call__(self, step: int) -> float:
        return math.exp(self.log_alpha)

    def observe(self, log_spread: float) -> float:
        """One Adam step on log alpha with gradient S - log(target); returns the new alpha."""
        g = float(log_spread) - self.log_target
        self.t += 1
        self.m = 0.9 * self.m + 0.1 * g
        self.v = 0.999 * self.v + 0.001 * g * g
        m_hat, v_hat = self.m / (1 - 0.9 ** self.t), self.v / (1 - 0.999 ** self.t)
        step = self.lr * m_hat / (math.sqrt(v_hat) + 1e-8)
        self.log_alpha = min(max(self.log_alpha - step, self.bounds[0]), self.bounds[1])
        return math.exp(self.log_alpha)

    def state_dict(self) -> dict:
        return {"log_alpha": self.log_alpha, "m": self.m, "v": self.v, "t": self.t}

    def load_state_dict(self, state: dict) -> None:
        self.log_alpha, self.m, self.v, self.t = (float(state["log_alpha"]), float(state["m"]),
                                                  float(state["v"]), int(state["t"]))
