"""Energy-based policies over a finite action set: pi(a|s) = softmax(Q(s, .) / alpha).

Two Q representations share one interface (what acts, what is saved, what composes):
``TabularPolicy`` holds a table Q [S, A]; ``CoordQPolicy`` is an MLP on a cell's
(row, col) coordinates (the soft DQN's network). alpha = 0 is the hard (greedy)
policy of Q-learning, ties split evenly. Both save as a policy folder (card +
safetensors) through ``storage.policy_folder``; the card says ``action: discrete``.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor, nn


def cells_tensor(obs, device: torch.device) -> Tensor:
    """Observations (cell indices: int, numpy [B] or [B, 1], tensor) -> long tensor [B]."""
    if isinstance(obs, Tensor):
        return obs.to(device).reshape(-1).long()
    return torch.as_tensor(np.asarray(obs).reshape(-1).astype(np.int64), device=device)


class DiscreteEnergyPolicy(nn.Module):
    """pi(a|s) = exp((Q(s, a) - V(s)) / alpha), V = alpha logsumexp_a(Q(s, a) / alpha) (docs/design.md).

    Subclasses implement ``q_values(cells [B]) -> [B, A]``. alpha = 0: V = max_a Q and
    pi uniform over the argmax set.
    """

    def __init__(self, n_states: int, n_actions: int, alpha: float, gamma: float):
        super().__init__()
        if alpha < 0:
            raise ValueError(f"alpha must be >= 0 (got {alpha})")
        self.n_states, self.n_actions = int(n_states), int(n_actions)
        self.alpha, self.gamma = float(alpha), float(gamma)

    @property
    def device(self) -> torch.device:
        return next(itertools.chain(self.parameters(), self.buffers())).device  # cheap: per env step

    def q_values(self, cells: Tensor) -> Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def q_value(self, obs, act: Tensor) -> Tensor:
        """Q(s, a): cells [B], actions [B] (long) -> [B] reward units."""
        q = self.q_values(cells_tensor(obs, self.device))
        return q.gather(1, act.reshape(-1, 1).long().to(q.device)).squeeze(1)

    def soft_value(self, obs) -> Tensor:
        """V(s) = alpha logsumexp_a(Q(s, a) / alpha) (max_a Q at alpha = 0): cells [B] -> [B]."""
        q = self.q_values(cells_tensor(obs, self.device))
        if self.alpha == 0:
            return q.max(-1).values
        return self.alpha * torch.logsumexp(q / self.alpha, dim=-1)

    def probs(self, obs) -> Tensor:
        """pi(.|s): cells [B] -> [B, A], rows summing to 1 (softmax of Q/alpha; greedy at 0)."""
        q = self.q_values(cells_tensor(obs, self.device))
        if self.alpha == 0:
            best = (q >= q.max(-1, keepdim=True).values).to(q.dtype)
            return best / best.sum(-1, keepdim=True)
        return torch.softmax(q / self.alpha, dim=-1)

    @torch.no_grad()
    def act(self, obs, generator: torch.Generator | None = None, deterministic: bool = False):
        """One action per observation, numpy in and out (scalar -> int64 scalar, [B] -> [B]).

        deterministic=True: argmax_a Q (lowest index on ties); else a ~ pi(.|s).
        """
        single = np.ndim(obs) == 0
        cells = cells_tensor(obs, self.device)
        if deterministic:
            a = self.q_values(cells).argmax(-1)
        else:
            a = torch.multinomial(self.probs(cells), 1, generator=generator).squeeze(1)
        out = a.cpu().numpy().astype(np.int64)
        return out[0] if single else out

    def spec(self) -> dict:
        return {"n_states": self.n_states, "n_actions": self.n_actions, "alpha": self.alpha, "gamma": self.gamma}


class TabularPolicy(DiscreteEnergyPolicy):
    """Q as a table, a float64 buffer ``q`` [S, A] (reward units)."""

    may_hold_neg_inf = ("q",)
    """-inf in the table: an action never worth taking (``storage.policy_folder.check_weights`` allows it)."""

    def __init__(self, n_states: int, n_actions: int, alpha: float, gamma: float, q: np.ndarray | None = None):
        super().__init__(n_states, n_actions, alpha, gamma)
        table = torch.zeros(n_states, n_actions, dtype=torch.float64)
        if q is not None:
            table = torch.as_tensor(np.asarray(q, np.float64)).clone()
            assert table.shape == (n_states, n_actions), table.shape
        self.register_buffer("q", table)

    def q_values(self, cells: Tensor) -> Tensor:
        return self.q[cells]


class CoordQPolicy(DiscreteEnergyPolicy):
    """Q(s, .) = MLP(x(s)) with x(s) = (row, col) scaled to [-1, 1], s = row * width + col.

    The input is the cell's coordinates, so the network generalises across neighbouring
    cells of mazes too large to tabulate. ``fourier`` > 0 appends sin/cos features of
    the coordinates at frequencies 1..fourier (sharper value edges along walls).
    """

    def __init__(
        self,
        n_states: int,
        n_actions: int,
        height: int,
        width: int,
        hidden: Sequence[int],
        alpha: float,
        gamma: float,
        fourier: int = 0,
    ):
        super().__init__(n_states, n_actions, alpha, gamma)
        if height * width != n_states:
            raise ValueError(f"height * width = {height * width} but n_states = {n_states}")
        self.height, self.width, self.hidden, self.fourier = int(height), int(width), tuple(hidden), int(fourier)
        in_dim = 2 + 4 * self.fourier
        layers: list[nn.Module] = []
        for h_in, h_out in zip((in_dim, *self.hidden[:-1]), self.hidden, strict=True):
            layers += [nn.Linear(h_in, h_out), nn.ReLU()]
        layers.append(nn.Linear(self.hidden[-1] if self.hidden else in_dim, n_actions))
        self.net = nn.Sequential(*layers)

    def features(self, cells: Tensor) -> Tensor:
        """cells [B] -> [B, 2 + 4 * fourier]: (row, col) in [-1, 1] (+ sin/cos(k pi x))."""
        row = torch.div(cells, self.width, rounding_mode="floor").float()
        col = (cells % self.width).float()
        x = torch.stack([row / max(self.height - 1, 1), col / max(self.width - 1, 1)], -1) * 2 - 1
        if self.fourier:
            k = torch.arange(1, self.fourier + 1, device=x.device, dtype=x.dtype) * torch.pi
            z = (x.unsqueeze(-1) * k).flatten(1)  # [B, 2 * fourier]
            x = torch.cat([x, torch.sin(z), torch.cos(z)], -1)
        return x

    def q_values(self, cells: Tensor) -> Tensor:
        return self.net(self.features(cells))

    def spec(self) -> dict:
        return {
            **super().spec(),
            "height": self.height,
            "width": self.width,
            "hidden": list(self.hidden),
            "fourier": self.fourier,
        }
