"""EnergyPolicy: what acts and what is published (Q-function + amortized sampler).

pi(a|s) = exp((Q(s, a) - V(s)) / alpha) is represented by Q; the sampler draws from it.
The learner (``learners.sql.SoftQLearner``, ``learners.ddpg.DDPGLearner``) owns optimizers and replay.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor, nn

from composable_sql.maxent.soft_value import sample_uniform_actions, soft_value_importance, uniform_log_prob
from composable_sql.models.networks import QNetwork, Sampler


class EnergyPolicy(nn.Module):
    """Soft Q-function Q(s, a) with an amortized sampler for pi ∝ exp(Q / alpha).

    noise_scale multiplies the sampler's noise xi: 1 for soft Q-learning, 0 for a
    deterministic actor (DDPG), which then always acts with xi = 0.

    noise_bank (optional, [M, A]): xi is drawn uniformly from the first ``noise_bank_size``
    rows of this fixed set instead of N(0, I) (fine-tuning's "shrinking the set of noise
    samples", ``composable_sql.training.finetune``). A non-persistent buffer: not in the weights; the
    spec carries the active rows, so a saved policy samples from the bank it was trained with.
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden: Sequence[int],
        alpha: float,
        gamma: float,
        noise_scale: float = 1.0,
        sampler_hidden: Sequence[int] | None = None,
        noise_bank: Sequence[Sequence[float]] | Tensor | None = None,
    ):
        super().__init__()
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.hidden = tuple(hidden)
        self.sampler_hidden = tuple(sampler_hidden or hidden)
        self.alpha, self.gamma, self.noise_scale = float(alpha), float(gamma), float(noise_scale)
        self.q = QNetwork(obs_dim, act_dim, self.hidden)
        self.sampler = Sampler(obs_dim, act_dim, self.sampler_hidden)
        self.register_buffer("noise_bank", None, persistent=False)
        self.noise_bank_size = 0
        if noise_bank is not None:
            self.set_noise_bank(torch.as_tensor(noise_bank, dtype=torch.float32))

    def set_noise_bank(self, bank: Tensor | None, size: int | None = None) -> None:
        """Draw xi from ``bank`` [M, A] (its first ``size`` rows, default all); None: back to N(0, I)."""
        if bank is None:
            self.noise_bank, self.noise_bank_size = None, 0
            return
        bank = torch.as_tensor(bank, dtype=torch.float32).reshape(-1, self.act_dim)
        if bank.shape[0] < 1:
            raise ValueError("a noise bank needs at least one row")
        self.noise_bank = bank.to(self.device)
        self.noise_bank_size = bank.shape[0] if size is None else int(size)
        if not 1 <= self.noise_bank_size <= bank.shape[0]:
            raise ValueError(f"noise bank size {self.noise_bank_size} not in [1, {bank.shape[0]}]")

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def q_value(self, obs: Tensor, act: Tensor) -> Tensor:
        """Q(s, a): obs [B, S], act [B, A] -> [B] or [B, K, A] -> [B, K]."""
        return self.q(obs, act)

    def noise(self, shape: tuple[int, ...], generator: torch.Generator | None) -> Tensor:
        """xi [*shape, A]: N(0, I), or uniform over the active rows of the noise bank; times noise_scale."""
        if self.noise_bank is None:
            xi = torch.randn(*shape, self.act_dim, generator=generator, device=self.device)
        else:
            idx = torch.randint(0, self.noise_bank_size, shape, generator=generator, device=self.device)
            xi = self.noise_bank[idx]
        return xi * self.noise_scale

    def sample(self, obs: Tensor, n: int, generator: torch.Generator | None = None) -> Tensor:
        """n sampler particles per state: obs [B, S] -> [B, n, A]."""
        return self.sampler(obs, self.noise((obs.shape[0], n), generator))

    def candidates(self, obs: Tensor, n: int, generator: torch.Generator | None = None) -> Tensor:
        """Proposal actions for greedy acting: n sampler particles per state, [B, S] -> [B, n, A]."""
        return self.sample(obs, n, generator)

    @torch.no_grad()
    def act(
        self, obs: np.ndarray, generator: torch.Generator | None = None, deterministic: bool = False,
        greedy: int = 0,
    ) -> np.ndarray:
        """One action per observation (numpy in, numpy out; [S] -> [A] or [B, S] -> [B, A]).

        deterministic=True acts with xi = 0 (the sampler's "mode"-like output).
        greedy=N > 0: a = argmax_{a_j} Q(s, a_j) over the N-per-source ``candidates`` (best of N:
        the energy's choice among actions the sampler(s) propose; alpha -> 0 within their support).
        """
        single = obs.ndim == 1
        o = torch.as_tensor(np.atleast_2d(obs), dtype=torch.float32, device=self.device)
        if greedy > 0:
            cand = self.candidates(o, int(greedy), generator)  # [B, K, A]
            best = self.q_value(o, cand).argmax(dim=1)  # [B]
            a = cand[torch.arange(o.shape[0], device=self.device), best].cpu().numpy()
            return a[0] if single else a
        if deterministic:
            xi = torch.zeros(o.shape[0], self.act_dim, device=self.device)
        else:
            xi = self.noise((o.shape[0],), generator)
        a = self.sampler(o, xi).cpu().numpy()
        return a[0] if single else a

    def soft_value(self, obs: Tensor, n: int = 64, generator: torch.Generator | None = None) -> Tensor:
        """Importance-sampled V(s) = alpha log INT exp(Q/alpha) da, obs [B, S] -> [B]: n actions uniform on
        [-1, 1]^A (log q = -A log 2, the reference's proposal)."""
        actions = sample_uniform_actions(obs.shape[0], n, self.act_dim, generator, obs.device)
        return soft_value_importance(self.q_value(obs, actions), self.alpha, uniform_log_prob(self.act_dim))

    def spec(self) -> dict:
        """Everything needed to rebuild this module before loading its weights."""
        out = {
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "hidden": list(self.hidden),
            "sampler_hidden": list(self.sampler_hidden),
            "alpha": self.alpha,
            "gamma": self.gamma,
            "noise_scale": self.noise_scale,
        }
        if self.noise_bank is not None:  # only the active rows: what the policy samples from
            out["noise_bank"] = self.noise_bank[: self.noise_bank_size].cpu().tolist()
        return out

