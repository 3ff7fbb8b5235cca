"""Soft values and the soft Bellman target (DESIGN §2).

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
    """Importance-sampled continuous soft value (DESIGN §2).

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


def tanh_gaussian_log_prob(a: Tensor, mean: Tensor, log_std: Tensor, eps: float = 1e-6) -> Tensor:
    """log density of a = tanh(u), u ~ N(mean, exp(log_std)^2) per dimension.

    a: [B, M, D]; mean, log_std: [B, 1, D]. Returns [B, M]:
    log N(atanh a; mean, std) - sum_d log(1 - a_d^2)  (change of variables).
    """
    a = a.clamp(-1 + eps, 1 - eps)
    u = torch.atanh(a)
    z = (u - mean) / log_std.exp()
    log_n = -0.5 * z.pow(2) - log_std - 0.5 * math.log(2 * math.pi)
    return (log_n - torch.log1p(-a.pow(2))).sum(-1)


def sampler_proposal(
    particles: Tensor,
    n: int,
    generator: torch.Generator,
    uniform_mix: float = 0.2,
    min_log_std: float = -3.0,
) -> tuple[Tensor, Tensor]:
    """A proposal fitted to the sampler's own particles, with a known density.

    The amortized sampler has no tractable density, so we moment-match a tanh-Gaussian
    to atanh of its particles per state, and mix it with the uniform box density
    (a defensive mixture: weights stay bounded where the fit is poor).
      q(a) = uniform_mix * 2^-D + (1 - uniform_mix) * TanhN(a; mu, sigma)
    particles: [B, K, D] in (-1, 1). Returns (actions [B, n, D], log q(actions) [B, n]).
    """
    b, _, d = particles.shape
    u = torch.atanh(particles.clamp(-0.999, 0.999))
    mean = u.mean(1, keepdim=True)
    log_std = u.std(1, keepdim=True).clamp_min(math.exp(min_log_std)).log()
    dev = particles.device
    gauss = torch.tanh(mean + log_std.exp() * torch.randn(b, n, d, generator=generator, device=dev))
    unif = sample_uniform_actions(b, n, d, generator, dev)
    pick = torch.rand(b, n, 1, generator=generator, device=dev) < uniform_mix
    actions = torch.where(pick, unif, gauss).clamp(-0.999999, 0.999999)
    log_u = torch.full((b, n), uniform_log_prob(d), device=dev)
    log_g = tanh_gaussian_log_prob(actions, mean, log_std)
    log_q = torch.logaddexp(log_u + math.log(uniform_mix), log_g + math.log1p(-uniform_mix))
    return actions, log_q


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


def soft_path_correction(v_mid: Tensor, q_mid: Tensor, discount_mid: Tensor) -> Tensor:
    """The soft n-step return's correction: sum_{0<k<m} gamma^k (V(s_k) - Q(s_k, a_k)).

    For the energy policy pi(a|s) = exp((Q(s, a) - V(s)) / alpha), V(s_k) - Q(s_k, a_k) = -alpha log pi(a_k|s_k)
    for *any* action a_k, so (path consistency, Nachum et al. 2017; DESIGN §2)
      Q(s_0, a_0) = sum_{k<m} gamma^k r_k + sum_{0<k<m} gamma^k (V(s_k) - Q(s_k, a_k)) + gamma^m V(s_m)
    holds at the soft fixed point whatever actions the replay took: added to the m-step reward sum it makes the
    n-step target free of the replayed actions' bias. Equivalently, it is the 1-step target plus the discounted
    TD errors r_k + gamma V(s_{k+1}) - Q(s_k, a_k) of the window's later steps.
    v_mid, q_mid: [B, n-1] at s_1 .. s_{n-1}; discount_mid: [B, n-1], gamma^k inside the window and 0 past its
    end (k >= m). Returns [B].
    """
    return (discount_mid * (v_mid - q_mid)).sum(-1)
