"""Soft Q-learning with an amortized SVGD sampler (Haarnoja et al. 2017; docs/design.md).

One update = a Q step (soft Bellman target from a target network) + a sampler step
(amortized SVGD toward pi ∝ exp(Q / alpha)). Defaults are the reference values of
softqlearning ``examples/mujoco_all_sql.py``.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
from torch import Tensor

from composable_sql.maxent.soft_value import (
    batch_reward_mean,
    centered_return,
    sample_uniform_actions,
    soft_bellman_target,
    soft_value_importance,
    uniform_log_prob,
)
from composable_sql.maxent.svgd import energy_sampler_loss
from composable_sql.maxent.temperature import FixedAlpha, LogLinearAlpha
from composable_sql.models.energy_policy import EnergyPolicy
from composable_sql.models.networks import fused_adam_ok as _fused
from composable_sql.models.networks import soft_update
from composable_sql.seeding import seeded


@dataclass
class SQLConfig:
    """Hyperparameters of soft Q-learning; every field is a ``--set key=value`` on the CLI."""

    alpha: float = 1.0
    """Temperature (reward units); the reference's reward_scale is 1/alpha."""
    gamma: float = 0.99
    """Discount factor."""
    hidden: tuple[int, ...] = (128, 128)
    """Hidden layer sizes of the Q network and of the sampler (ReLU MLPs)."""
    qf_lr: float = 3e-4
    """Adam learning rate of the Q network."""
    sampler_lr: float = 3e-4
    """Adam learning rate of the sampler."""
    batch_size: int = 128
    """Transitions per gradient step."""
    replay_size: int = 1_000_000
    """Replay buffer capacity (transitions)."""
    value_particles: int = 16
    """M: actions per next state, uniform on [-1, 1]^A (the reference's proposal), in the importance-sampled soft
    value of the TD target."""
    kernel_particles: int = 16
    """K: sampler particles per state in the SVGD step (fixed + updated)."""
    kernel_update_ratio: float = 0.5
    """Fraction of the K particles that are updated; the rest are the fixed set (the reference's 0.5)."""
    target_update_interval: int = 1000
    """Gradient steps between target-network updates."""
    target_tau: float = 1.0
    """Target update: 1.0 = hard copy (reference); < 1 = Polyak averaging with this rate."""
    n_step: int = 1
    """n-step TD targets: y = sum_{k<n} gamma^k r_{t+k} + gamma^n V(s_{t+n}), cut at an episode's end.
    Uncorrected: the actions after t are the replayed ones, and their entropy terms are left out."""
    n_step_decay_steps: int = 0
    """0: n stays n_step. > 0: n falls linearly from n_step to 1 over this many gradient steps (rounded)."""
    reward_center: float = 0.0
    """0: off. > 0: reward centering (Naik et al. 2024): the TD target's rewards are r - r_bar, r_bar a running mean
    of the replayed per-step rewards, r_bar <- r_bar + beta (batch mean - r_bar) with beta = this value (first batch:
    r_bar = its mean). Q then learns Q - r_bar / (1 - gamma); the optimal policy is unchanged on tasks without terminal
    states (``maxent.soft_value.centered_return``)."""


def n_step_at(n: int, decay_steps: int, t: int) -> int:
    """n(t) = round(n - (n - 1) min(t / K, 1)) for K = decay_steps > 0 (n at t = 0, 1 from t = K); n for K = 0."""
    if decay_steps <= 0:
        return n
    return max(1, round(n - (n - 1) * min(t / decay_steps, 1.0)))


class SoftQLearner:
    """The update rule: owns the policy (Q + sampler), the target Q and the optimizers."""

    algo = "sql"

    def __init__(
        self, obs_dim: int, act_dim: int, cfg: SQLConfig, device: str, seed: int, policy: EnergyPolicy | None = None
    ):
        """``policy``: start from these networks (fine-tuning; trained in place) instead of a fresh init."""
        self.cfg = cfg
        self.device = torch.device(device)
        if policy is None:
            with seeded(seed):  # parameter initialisation; the caller's global RNG is left alone
                self.policy = EnergyPolicy(obs_dim, act_dim, cfg.hidden, cfg.alpha, cfg.gamma).to(self.device)
        else:
            if (policy.obs_dim, policy.act_dim) != (obs_dim, act_dim):
                raise ValueError(f"policy is {policy.obs_dim}->{policy.act_dim}-d, the learner {obs_dim}->{act_dim}-d")
            self.policy = policy.to(self.device)
        self.q_target = copy.deepcopy(self.policy.q).requires_grad_(False)
        self.q_opt = torch.optim.Adam(self.policy.q.parameters(), lr=cfg.qf_lr, fused=_fused(self.device))
        self.s_opt = torch.optim.Adam(self.policy.sampler.parameters(), lr=cfg.sampler_lr, fused=_fused(self.device))
        self.gen = torch.Generator(device=self.device).manual_seed(seed + 1)  # update noise
        self.act_gen = torch.Generator(device=self.device).manual_seed(seed + 2)  # acting noise
        # alpha(t): fixed when training from scratch; fine-tuning replaces this with its log-linear anneal
        # (temperature.LogLinearAlpha, ``training.finetune.FinetuneLearner``)
        self.alpha_schedule: FixedAlpha | LogLinearAlpha = FixedAlpha(cfg.alpha)
        self.updates = 0
        self.reward_mean: float | None = None  # r_bar of reward centering (None until the first batch, or off)

    @property
    def alpha(self) -> float:
        return self.policy.alpha

    @property
    def n_step(self) -> int:
        """Steps of the next update's TD target (the training loop samples n-step windows from the replay)."""
        return n_step_at(self.cfg.n_step, self.cfg.n_step_decay_steps, self.updates)

    @property
    def gamma(self) -> float:
        return self.cfg.gamma

    def act(self, obs, deterministic: bool = False):
        return self.policy.act(obs, self.act_gen, deterministic)

    # -- Q step ---------------------------------------------------------------
    def td_target(self, batch: dict[str, Tensor]) -> Tensor:
        """y = r + gamma (1 - term) V_target(s'), V by importance sampling over M actions.

        An n-step batch (``discount`` = gamma^m per row, ``rew`` the m-step return, ``next_obs`` s_{t+m})
        gives y = R_t^(m) + gamma^m (1 - term) V_target(s_{t+m}).
        """
        with torch.no_grad():
            rew = self._centered(batch)
            v_next = self._target_value(batch["next_obs"])
            return soft_bellman_target(rew, batch["terminated"], v_next, batch.get("discount", self.cfg.gamma))

    def _centered(self, batch: dict[str, Tensor]) -> Tensor:
        """The batch's (m-step) rewards, minus r_bar sum_{k<m} gamma^k with reward centering on (r_bar updated here)."""
        beta, gamma = self.cfg.reward_center, self.cfg.gamma
        if beta <= 0:
            return batch["rew"]
        disc = batch.get("discount", gamma)
        mean = batch_reward_mean(batch["rew"], disc, gamma)  # one host sync per update (CUDA)
        self.reward_mean = mean if self.reward_mean is None else self.reward_mean + beta * (mean - self.reward_mean)
        return centered_return(batch["rew"], disc, gamma, self.reward_mean)

    def _target_value(self, obs: Tensor) -> Tensor:
        """V'(s) [B] = alpha log mean_j [exp(Q'(s, a_j) / alpha) / q(a_j)], a_j ~ q = U[-1, 1]^A (q = 2^-A),
        j < M = ``value_particles`` (``maxent.soft_value.soft_value_importance``)."""
        acts = sample_uniform_actions(obs.shape[0], self.cfg.value_particles, self.policy.act_dim, self.gen,
                                      obs.device)
        return soft_value_importance(self.q_target(obs, acts), self.alpha, uniform_log_prob(self.policy.act_dim))

    def q_loss(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """0.5 (Q(s, a) - y)^2, mean over the batch. Returns (loss, Q(s, a))."""
        y = self.td_target(batch)
        q = self.policy.q(batch["obs"], batch["act"])
        assert q.shape == y.shape, (q.shape, y.shape)
        return 0.5 * (q - y).pow(2).mean(), q

    # -- sampler step -----------------------------------------------------------
    def sampler_loss(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        """Amortized SVGD surrogate on K particles per state, log p = Q / alpha + sum_d log(1 - a_d^2) (the
        reference's tanh correction). Returns (loss, direction)."""
        cfg = self.cfg
        return energy_sampler_loss(self.policy, obs, cfg.kernel_particles, self.gen, cfg.kernel_update_ratio)

    def update(self, batch: dict[str, Tensor]) -> dict[str, float]:
        """One Q step and one sampler step; periodic target update."""
        cfg = self.cfg
        self.policy.alpha = self.alpha_schedule(self.updates)
        q_loss, q = self.q_loss(batch)
        self.q_opt.zero_grad(set_to_none=True)
        q_loss.backward()
        self.q_opt.step()

        s_loss, _ = self.sampler_loss(batch["obs"])
        self.s_opt.zero_grad(set_to_none=True)
        s_loss.backward()
        self.s_opt.step()

        self.updates += 1
        self.policy.alpha = self.alpha_schedule(self.updates)  # alpha(t) after t updates (the saved policy's)
        if self.updates % cfg.target_update_interval == 0:
            self.update_target()
        return {"q_loss": q_loss.detach(), "q_mean": q.detach().mean()}

    def update_target(self) -> None:
        """Hard copy (tau = 1) or Polyak: theta' <- tau theta + (1 - tau) theta'."""
        soft_update(self.q_target, self.policy.q, self.cfg.target_tau)

    # -- checkpoint -------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "policy": self.policy.state_dict(),
            "q_target": self.q_target.state_dict(),
            "q_opt": self.q_opt.state_dict(),
            "s_opt": self.s_opt.state_dict(),
            "gen": self.gen.get_state(),
            "act_gen": self.act_gen.get_state(),
            "updates": self.updates,
            "alpha": self.policy.alpha,
            **({} if self.reward_mean is None else {"reward_mean": self.reward_mean}),
        }

    def load_state_dict(self, state: dict) -> None:
        self.policy.load_state_dict(state["policy"])
        self.q_target.load_state_dict(state["q_target"])
        self.q_opt.load_state_dict(state["q_opt"])
        self.s_opt.load_state_dict(state["s_opt"])
        self.gen.set_state(state["gen"])
        self.act_gen.set_state(state["act_gen"])
        self.updates = int(state["updates"])
        self.policy.alpha = float(state["alpha"])
        self.reward_mean = state.get("reward_mean")
