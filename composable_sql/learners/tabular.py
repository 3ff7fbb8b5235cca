"""Tabular soft Q-learning and hard (epsilon-greedy) Q-learning, sharing one learner (its loop: training.tabular_loop).

Both apply the sample-based Bellman backup to the visited pair after every step,

  Q(s, a) <- Q(s, a) + lr_n * (y - Q(s, a)),   y = r + gamma * (1 - terminated) * V(s')

with V(s') = alpha * logsumexp_a' Q(s', a') / alpha (soft, docs/design.md) or max_a' Q(s', a')
(hard, alpha = 0), and lr_n = lr / n(s, a)^lr_power after the n-th visit (lr_power in
(0.5, 1] gives the Robbins-Monro conditions; 0 is a constant step). Soft Q-learning
acts by sampling pi = softmax(Q(s, .) / alpha); hard Q-learning acts epsilon-greedily
(ties broken uniformly). Truncation by the time limit bootstraps like any step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from composable_sql.models.discrete_policies import TabularPolicy


@dataclass
class SoftQConfig:
    """Tabular soft Q-learning; every field is a ``--set key=value`` on the CLI."""

    alpha: float = 0.01
    """Temperature (reward units per nat); the policy samples softmax(Q / alpha)."""
    gamma: float = 0.99
    """Discount factor."""
    lr: float = 0.5
    """Step size of the tabular update (before the visit-count decay)."""
    lr_power: float = 0.0
    """Step size lr / n(s, a)^lr_power after the n-th visit of (s, a); 0 = constant."""
    q_init: float = 0.0
    """Initial value of every Q(s, a) (reward units)."""


@dataclass
class QLearningConfig:
    """Tabular hard Q-learning with epsilon-greedy exploration (the alpha -> 0 baseline)."""

    gamma: float = 0.99
    """Discount factor."""
    lr: float = 0.5
    """Step size of the tabular update (before the visit-count decay)."""
    lr_power: float = 0.0
    """Step size lr / n(s, a)^lr_power after the n-th visit of (s, a); 0 = constant."""
    epsilon: float = 0.1
    """Probability of a uniformly random action."""
    q_init: float = 0.0
    """Initial value of every Q(s, a) (reward units)."""


class TabularLearner:
    """Q table [S, A] (float64), visit counts and the acting rule; alpha = 0 is hard Q-learning."""

    def __init__(
        self,
        n_states: int,
        n_actions: int,
        gamma: float,
        alpha: float = 0.0,
        epsilon: float = 0.0,
        lr: float = 0.5,
        lr_power: float = 0.0,
        q_init: float = 0.0,
        seed: int = 0,
    ):
        if alpha < 0 or not 0 <= epsilon <= 1 or not 0 < lr <= 1 or lr_power < 0 or not 0 <= gamma < 1:
            raise ValueError(
                f"need alpha >= 0, 0 <= epsilon <= 1, 0 < lr <= 1, lr_power >= 0, 0 <= gamma < 1 "
                f"(got alpha={alpha}, epsilon={epsilon}, lr={lr}, lr_power={lr_power}, gamma={gamma})"
            )
        self.n_states, self.n_actions = n_states, n_actions
        self.gamma, self.alpha, self.epsilon = float(gamma), float(alpha), float(epsilon)
        self.lr, self.lr_power = float(lr), float(lr_power)
        self.q = np.full((n_states, n_actions), float(q_init))
        self.visits = np.zeros((n_states, n_actions), np.int64)
        self.rng = np.random.default_rng(seed)  # acting noise only

    @classmethod
    def from_config(cls, cfg: SoftQConfig | QLearningConfig, n_states: int, n_actions: int, seed: int):
        return cls(
            n_states, n_actions, cfg.gamma,
            alpha=getattr(cfg, "alpha", 0.0), epsilon=getattr(cfg, "epsilon", 0.0),
            lr=cfg.lr, lr_power=cfg.lr_power, q_init=cfg.q_init, seed=seed,
        )

    def value(self, s: int) -> float:
        """V(s): alpha logsumexp(Q(s, .) / alpha) (soft) or max_a Q(s, a) (hard), reward units."""
        row = self.q[s]
        m = row.max()
        if self.alpha == 0:
            return float(m)
        return float(m + self.alpha * np.log(np.exp((row - m) / self.alpha).sum()))

    def probs(self, s: int) -> np.ndarray:
        """The acting distribution at s, [A]: softmax(Q/alpha), or epsilon-greedy with ties split."""
        row = self.q[s]
        if self.alpha > 0:
            z = np.exp((row - row.max()) / self.alpha)
            return z / z.sum()
        best = (row >= row.max()).astype(np.float64)
        return self.epsilon / self.n_actions + (1 - self.epsilon) * best / best.sum()

    def act(self, s) -> int:
        """Sample an action from ``probs(s)`` with the learner's own generator."""
        p = self.probs(int(s))
        return int(min(np.searchsorted(np.cumsum(p), self.rng.random() * p.sum(), side="right"), self.n_actions - 1))

    def update(self, s, a, r: float, s2, terminated: bool) -> float:
        """One backup of Q(s, a) toward y = r + gamma (1 - terminated) V(s'); returns y - Q(s, a)."""
        s, a, s2 = int(s), int(a), int(s2)
        y = r + (0.0 if terminated else self.gamma * self.value(s2))
        self.visits[s, a] += 1
        step = self.lr / self.visits[s, a] ** self.lr_power if self.lr_power else self.lr
        td = y - self.q[s, a]
        self.q[s, a] += step * td
        return float(td)

    @property
    def policy(self) -> TabularPolicy:
        """A snapshot of the current Q as a policy module (alpha 0: greedy, without epsilon)."""
        return TabularPolicy(self.n_states, self.n_actions, self.alpha, self.gamma, self.q)
