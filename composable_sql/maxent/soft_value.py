"""Soft values and the soft Bellman target (docs/design.md).

Every estimator goes through ``logsumexp``; Q is never exponentiated directly.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor


def soft_value_discrete(q: Tensor, alpha: float, dim: int = -1) -> Tensor:
    """Exact soft value of discrete actions: V = alpha * logsumexp_a(Q(s, a) / alpha).

    q: [..., A] Q-values (reward units); returns [...] in reward units.
    """
    return alpha * torch.logsumexp(q / alpha, dim=dim)


def soft_value_importance(q: Tensor, alpha: float, log_proposal: Tensor | float) -> Tensor:
    """Importance-sampled continuous soft value (docs/design.md).

    V(s) ~= alpha * [ logsumexp_j(Q(s, a_j)/alpha - log q(a_j)) - log M ]

    q: [B, M] Q-values of M actions a_j ~ q(.|s) per state; log_proposal: log q(a_j),
    [B, M] or a scalar (uniform proposal). Returns [B] in reward units. The estimator
    is biased low by Jensen (log of a mean), consistent as M grows.
    """
    m = q.shape[-1]
    return alpha * (torch.logsumexp(q / alpha - log_proposal, dim=-1) - math.log(m))


def uniform_log_prob(action_dim: int) -> float:
    """log density of the uniform proposal on the box [-1, 1]^D: -D log 2."""
    return -action_dim * math.log(2.0)


def sample_uniform_actions(
    batch: int, n: int, action_dim: int, generator: torch.Generator, device: torch.device
) -> Tensor:
    """[batch, n, action_dim] actions uniform on [-1, 1]^D (the reference TD proposal)."""
    u = torch.rand(batch, n, action_dim, generator=generator, device=device)
    return 2.0 * u - 1.0


def soft_bellman_target(
    reward: Tensor, terminated: Tensor, next_value: Tensor, gamma: float | Tensor
) -> Tensor:
    """y = r + gamma * (1 - terminated) * V(s') (``gamma`` a float, or [B] per-row gamma^m for n-step).

    Truncation by a time limit is not termination: only ``terminated`` stops the
    bootstrap. All tensors [B]; reward units.
    """
    return reward + gamma * (1.0 - terminated) * next_value


def centered_return(reward: Tensor, discount: Tensor | float, gamma: float, reward_mean: float) -> Tensor:
    """Reward centering (Naik et al. 2024): R^(m) - r_bar sum_{k<m} gamma^k = R^(m) - r_bar (1 - gamma^m) / (1 - gamma).

    ``reward`` [B] is the m-step return sum_{k<m} gamma^k r_{t+k} (m = 1: r_t) and ``discount`` gamma^m per row (or
    the float gamma for 1-step rows). Subtracting a constant r_bar from every reward shifts the soft Q by
    -r_bar / (1 - gamma) and leaves the optimal policy unchanged when no state is terminal (time-limit truncation only);
    with terminal states it changes the task (ending early gains up to r_bar / (1 - gamma) against going on).
    """
    return reward - reward_mean * discounted_steps(discount, gamma)


def batch_reward_mean(reward: Tensor, discount: Tensor | float, gamma: float) -> float:
    """Mean per-step reward of a batch of m-step returns: mean_i R_i / sum_{k<m_i} gamma^k (1-step rows: mean r)."""
    return float((reward / discounted_steps(discount, gamma)).mean())


def discounted_steps(discount: Tensor | float, gamma: float) -> Tensor | float:
    """sum_{k<m} gamma^k = (1 - gamma^m) / (1 - gamma), from ``discount`` = gamma^m (gamma < 1)."""
    return (1.0 - discount) / (1.0 - gamma)

