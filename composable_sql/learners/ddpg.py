"""Deterministic baseline: DDPG with Ornstein-Uhlenbeck exploration noise.

Same networks as soft Q-learning (the actor is the sampler network evaluated at
xi = 0, so a DDPG policy is an ``EnergyPolicy`` with noise_scale 0 and can be
saved, evaluated and used as a fine-tuning init exactly like a soft one).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from composable_sql.maxent.soft_value import soft_bellman_target
from composable_sql.models.energy_policy import EnergyPolicy
from composable_sql.models.networks import fused_adam_ok as _fused
from composable_sql.models.networks import soft_update
from composable_sql.seeding import seeded


@dataclass
class DDPGConfig:
    """Hyperparameters of the DDPG baseline; every field is a ``--set key=value``."""

    gamma: float = 0.99
    """Discount factor."""
    hidden: tuple[int, ...] = (128, 128)
    """Hidden layer sizes of critic and actor."""
    qf_lr: float = 3e-4
    """Adam learning rate of the critic."""
    actor_lr: float = 3e-4
    """Adam learning rate of the actor."""
    batch_size: int = 128
    """Transitions per gradient step."""
    replay_size: int = 1_000_000
    """Replay buffer capacity."""
    tau: float = 0.01
    """Polyak rate of the target critic and target actor, every step."""
    ou_theta: float = 0.15
    """OU noise mean reversion."""
    ou_sigma: float = 0.3
    """OU noise scale (actions are in [-1, 1])."""
    alpha: float = 1.0
    """Only recorded on the policy (so it can seed a soft fine-tune); unused by DDPG."""


class OUNoise:
    """x_{t+1} = x_t + theta (0 - x_t) + sigma N(0, 1); reset at episode start."""

    def __init__(self, dim: int, theta: float, sigma: float, rng: np.random.Generator):
        self.theta, self.sigma, self.rng = theta, sigma, rng
        self.x = np.zeros(dim)

    def reset(self) -> None:
        self.x[:] = 0.0

    def __call__(self) -> np.ndarray:
        self.x = self.x - self.theta * self.x + self.sigma * self.rng.standard_normal(self.x.shape)
        return self.x


class DDPGLearner:
    """Critic: Q(s,a) <- r + gamma (1-term) Q'(s', mu'(s')); actor: max_a Q(s, mu(s))."""

    algo = "ddpg"

    def __init__(self, obs_dim: int, act_dim: int, cfg: DDPGConfig, device: str, seed: int):
        self.cfg = cfg
        self.device = torch.device(device)
        with seeded(seed):  # parameter initialisation; the caller's global RNG is left alone
            self.policy = EnergyPolicy(obs_dim, act_dim, cfg.hidden, cfg.alpha, cfg.gamma, noise_scale=0.0)
        self.policy.to(self.device)
        self.q_target = copy.deepcopy(self.policy.q).requires_grad_(False)
        self.actor_target = copy.deepcopy(self.policy.sampler).requires_grad_(False)
        self.q_opt = torch.optim.Adam(self.policy.q.parameters(), lr=cfg.qf_lr, fused=_fused(self.device))
        self.a_opt = torch.optim.Adam(self.policy.sampler.parameters(), lr=cfg.actor_lr, fused=_fused(self.device))
        self.rng = np.random.default_rng(seed + 3)
        self.ou = OUNoise(act_dim, cfg.ou_theta, cfg.ou_sigma, self.rng)
        self.updates = 0

    @property
    def alpha(self) -> float:
        return self.policy.alpha

    def _mu(self, actor: torch.nn.Module, obs: Tensor) -> Tensor:
        return actor(obs, torch.zeros(obs.shape[0], self.policy.act_dim, device=obs.device))

    def act(self, obs, deterministic: bool = False):
        a = self.policy.act(obs, None, deterministic=True)
        return a if deterministic else np.clip(a + self.ou(), -1.0, 1.0).astype(np.float32)

    def episode_start(self) -> None:
        self.ou.reset()

    def td_target(self, batch: dict[str, Tensor]) -> Tensor:
        """y = r + gamma (1 - terminated) Q'(s', mu'(s')) from the target critic and actor."""
        with torch.no_grad():
            q_next = self.q_target(batch["next_obs"], self._mu(self.actor_target, batch["next_obs"]))
            return soft_bellman_target(batch["rew"], batch["terminated"], q_next, self.cfg.gamma)

    def update(self, batch: dict[str, Tensor]) -> dict[str, float]:
        cfg, pol = self.cfg, self.policy
        y = self.td_target(batch)
        q = pol.q(batch["obs"], batch["act"])
        q_loss = 0.5 * (q - y).pow(2).mean()
        self.q_opt.zero_grad(set_to_none=True)
        q_loss.backward()
        self.q_opt.step()

        a_loss = -pol.q(batch["obs"], self._mu(pol.sampler, batch["obs"])).mean()
        self.a_opt.zero_grad(set_to_none=True)
        a_loss.backward()
        self.a_opt.step()

        soft_update(self.q_target, pol.q, cfg.tau)
        soft_update(self.actor_target, pol.sampler, cfg.tau)
        self.updates += 1
        return {"q_loss": q_loss.detach(), "q_mean": q.detach().mean()}

    def state_dict(self) -> dict:
        return {
            "policy": self.policy.state_dict(),
            "q_target": self.q_target.state_dict(),
            "actor_target": self.actor_target.state_dict(),
            "q_opt": self.q_opt.state_dict(),
            "a_opt": self.a_opt.state_dict(),
            "rng": self.rng.bit_generator.state,
            "ou": torch.from_numpy(self.ou.x.copy()),
            "updates": self.updates,
        }

    def load_state_dict(self, state: dict) -> None:
        self.policy.load_state_dict(state["policy"])
        self.q_target.load_state_dict(state["q_target"])
        self.actor_target.load_state_dict(state["actor_target"])
        self.q_opt.load_state_dict(state["q_opt"])
        self.a_opt.load_state_dict(state["a_opt"])
        self.rng.bit_generator.state = state["rng"]
        self.ou.x = state["ou"].numpy().copy()
        self.updates = int(state["updates"])
