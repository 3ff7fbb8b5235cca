"""Q(s, a) MLP and the amortized sampler a = tanh(f(s, xi)).

Both take the state once per row and any number of action/noise particles per state:
the first layer is split, W [s; a] = W_s s + W_a a, so the state half is computed once
and broadcast over particles (same function as concatenation, fewer FLOPs).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn


def _hidden_stack(hidden: Sequence[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for h_in, h_out in zip(hidden[:-1], hidden[1:], strict=True):
        layers += [nn.Linear(h_in, h_out), nn.ReLU()]
    return nn.Sequential(*layers)


class PairMLP(nn.Module):
    """MLP over (state, particle) pairs: g(s, x) with s [B, S] and x [B, K, X] or [B, X]."""

    def __init__(self, state_dim: int, other_dim: int, hidden: Sequence[int], out_dim: int):
        super().__init__()
        if not hidden:
            raise ValueError("hidden must list at least one layer size")
        self.state_in = nn.Linear(state_dim, hidden[0])
        self.other_in = nn.Linear(other_dim, hidden[0], bias=False)
        self.body = _hidden_stack(hidden)
        self.head = nn.Linear(hidden[-1], out_dim)

    def forward(self, state: Tensor, other: Tensor) -> Tensor:
        hs = self.state_in(state)  # [B, H]
        if other.dim() == state.dim() + 1:  # particles: [B, K, X]
            hs = hs.unsqueeze(-2)
        h = torch.relu(hs + self.other_in(other))
        return self.head(self.body(h))


class QNetwork(nn.Module):
    """Soft Q-function Q(s, a) in reward units.

    forward(obs [B, S], act [B, A]) -> [B]; or act [B, K, A] -> [B, K].
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int]):
        super().__init__()
        self.net = PairMLP(obs_dim, act_dim, hidden, 1)

    def forward(self, obs: Tensor, act: Tensor) -> Tensor:
        return self.net(obs, act).squeeze(-1)


class Sampler(nn.Module):
    """Amortized sampler a = tanh(f_phi(s, xi)), xi ~ N(0, I) of the action's size.

    forward(obs [B, S], xi [B, K, A]) -> actions [B, K, A] in (-1, 1); xi [B, A] -> [B, A].
    With xi = 0 it is a deterministic actor (used by the DDPG baseline).
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int]):
        super().__init__()
        self.act_dim = act_dim
        self.net = PairMLP(obs_dim, act_dim, hidden, act_dim)

    def forward(self, obs: Tensor, xi: Tensor) -> Tensor:
        return torch.tanh(self.net(obs, xi))


PARTICLE_ROWS = 4096
"""Rows (states x particles) per chunk when a network is evaluated on many particles of many states at once."""


def states_per_chunk(particles: int, rows: int = PARTICLE_ROWS) -> int:
    """States per chunk so that a chunk holds about ``rows`` (state, particle) rows: activations of a few MB stay in
    the CPU's caches (on 2 CPU cores, C of ``composition.correction`` on 33 000 x 128 rows took 1.5 s in chunks of
    4096 rows against 2.3 s in chunks of 65 536, with the same values)."""
    return max(1, rows // max(1, int(particles)))


def fused_adam_ok(device: torch.device) -> bool:
    """Fused Adam (one kernel per step) exists for CPU and CUDA; ~3x faster step on CPU."""
    return device.type in ("cpu", "cuda")


@torch.no_grad()
def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """theta' <- tau theta + (1 - tau) theta' (tau = 1: a hard copy)."""
    for p_t, p in zip(target.parameters(), source.parameters(), strict=True):
        p_t.lerp_(p, tau)
