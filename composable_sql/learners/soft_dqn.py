"""Neural discrete soft Q-learning (DQN-style): replay, target network, soft value targets.

For mazes too large to tabulate: Q(s, .) = MLP(row, col of the cell) (``CoordQPolicy``).
One update on a replay minibatch (docs/design.md, sums instead of integrals):

  y = r + gamma * (1 - terminated) * V_target(s'),  V_target(s') = alpha logsumexp_a Q_target(s', a) / alpha
  loss = 0.5 * (Q(s, a) - y)^2      (mean over the batch; gradient norm clipped at ``GRAD_CLIP``)

with Q_target a hard copy every ``target_update_interval`` updates (or Polyak with
``target_tau`` < 1). Acting samples pi = softmax(Q(s, .) / alpha). Runs in the generic
replay loop ``training.loop.train`` (so checkpoints and resume work as for SQL).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
from torch import Tensor

from composable_sql.maxent.soft_value import soft_bellman_target, soft_value_discrete
from composable_sql.models.discrete_policies import CoordQPolicy
from composable_sql.models.networks import soft_update
from composable_sql.seeding import seeded

FOURIER = 4
"""The Q-network's input: (row, col) and their sin/cos at frequencies 1..4 (``CoordQPolicy``, sharper value edges
along walls)."""
GRAD_CLIP = 10.0
"""The gradient norm of each Q step is clipped to this."""


@dataclass
class SoftDQNConfig:
    """Hyperparameters of the neural discrete soft Q-learner; every field is a ``--set key=value``."""

    alpha: float = 0.01
    """Temperature (reward units per nat); the policy samples softmax(Q / alpha)."""
    gamma: float = 0.99
    """Discount factor."""
    hidden: tuple[int, ...] = (128, 128)
    """Hidden layer sizes of the Q network (ReLU MLP on the cell's coordinates and their sin/cos features)."""
    lr: float = 1e-3
    """Adam learning rate."""
    batch_size: int = 64
    """Transitions per gradient step."""
    replay_size: int = 100_000
    """Replay buffer capacity (transitions)."""
    target_update_interval: int = 50
    """Gradient steps between target-network updates."""
    target_tau: float = 1.0
    """Target update: 1.0 = hard copy; < 1 = Polyak averaging with this rate."""


class SoftDQNLearner:
    """The update rule: owns the policy network, its target copy and the optimizer."""

    algo = "soft-dqn"

    def __init__(self, n_states: int, n_actions: int, height: int, width: int, cfg: SoftDQNConfig,
                 device: str, seed: int):
        self.cfg = cfg
        self.device = torch.device(device)
        with seeded(seed):  # parameter initialisation; the caller's global RNG is left alone
            self.policy = CoordQPolicy(
                n_states, n_actions, height, width, cfg.hidden, cfg.alpha, cfg.gamma, FOURIER
            )
        self.policy.to(self.device)
        self.q_target = copy.deepcopy(self.policy.net).requires_grad_(False)
        self.opt = torch.optim.Adam(self.policy.net.parameters(), lr=cfg.lr)
        self.act_gen = torch.Generator(device=self.device).manual_seed(seed + 2)  # acting noise
        self.updates = 0

    def act(self, obs, deterministic: bool = False):
        return self.policy.act(obs, self.act_gen, deterministic)

    def td_target(self, batch: dict[str, Tensor]) -> Tensor:
        """y = r + gamma (1 - terminated) alpha logsumexp_a Q_target(s', a) / alpha, [B]."""
        with torch.no_grad():
            nxt = batch["next_obs"].reshape(-1).long()
            q_next = self.q_target(self.policy.features(nxt))  # [B, A]
            v_next = soft_value_discrete(q_next, self.cfg.alpha)  # [B]
            return soft_bellman_target(batch["rew"], batch["terminated"], v_next, self.cfg.gamma)

    def q_loss(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """0.5 (Q(s, a) - y)^2, mean over the batch. Returns (loss, Q(s, a) [B])."""
        y = self.td_target(batch)
        q = self.policy.q_value(batch["obs"], batch["act"])
        assert q.shape == y.shape, (q.shape, y.shape)
        return 0.5 * (q - y).pow(2).mean(), q

    def update(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        loss, q = self.q_loss(batch)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.policy.net.parameters(), GRAD_CLIP)
        self.opt.step()
        self.updates += 1
        if self.updates % self.cfg.target_update_interval == 0:
            soft_update(self.q_target, self.policy.net, self.cfg.target_tau)  # tau = 1: a hard copy
        return {"q_loss": loss.detach(), "q_mean": q.detach().mean()}

    def state_dict(self) -> dict:
        return {
            "policy": self.policy.state_dict(),
            "q_target": self.q_target.state_dict(),
            "opt": self.opt.state_dict(),
            "act_gen": self.act_gen.get_state(),
            "updates": self.updates,
        }

    def load_state_dict(self, state: dict) -> None:
        self.policy.load_state_dict(state["policy"])
        self.q_target.load_state_dict(state["q_target"])
        self.opt.load_state_dict(state["opt"])
        self.act_gen.set_state(state["act_gen"])
        self.updates = int(state["updates"])
