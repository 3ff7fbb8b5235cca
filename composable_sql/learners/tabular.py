"""Tabular soft Q-learning and hard (epsilon-greedy) Q-learning, sharing one learner and one loop.

Both apply the sample-based Bellman backup to the visited pair after every step,

  Q(s, a) <- Q(s, a) + lr_n * (y - Q(s, a)),   y = r + gamma * (1 - terminated) * V(s')

with V(s') = alpha * logsumexp_a' Q(s', a') / alpha (soft, docs/design.md) or max_a' Q(s', a')
(hard, alpha = 0), and lr_n = lr / n(s, a)^lr_power after the n-th visit (lr_power in
(0.5, 1] gives the Robbins-Monro conditions; 0 is a constant step). Soft Q-learning
acts by sampling pi = softmax(Q(s, .) / alpha); hard Q-learning acts epsilon-greedily
(ties broken uniformly). Truncation by the time limit bootstraps like any step.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from composable_sql.evaluation import rollout, summarize
from composable_sql.models.discrete_policies import TabularPolicy
from composable_sql.seeding import TRAIN_EPISODES, episode_seed
from composable_sql.training.loop import TrainConfig, TrainResult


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


EpisodeHook = Callable[[dict, gym.Env], bool | None]
"""Called after each training episode with its row and the env; return False to stop."""


def train_tabular(
    learner: TabularLearner,
    env: gym.Env,
    cfg: TrainConfig,
    eval_env: gym.Env | None = None,
    metrics_fn=None,
    progress: Callable[[int, dict], None] | None = None,
    on_episode: EpisodeHook | None = None,
) -> TrainResult:
    """Act, back up, repeat, for ``cfg.steps`` env steps (or until ``on_episode`` says stop).

    Uses ``cfg.steps``, ``warmup_steps`` (uniform actions), ``eval_every``/``eval_episodes``
    (rollouts of ``learner.policy`` on ``eval_env``, if given) and ``seed`` (episode resets);
    the replay settings of ``TrainConfig`` do not apply to the online tabular update.
    Episode rows: step, return, length, success; curve rows: step, train_episodes, wall_s,
    train_wall_s and the evaluation summary.
    """
    result = TrainResult()
    env.action_space.seed(cfg.seed)
    start = time.perf_counter()
    eval_time, rate_t0, rate_clock = 0.0, 0, start
    recent: deque = deque(maxlen=20)
    t, episode, ep_ret, ep_len = 0, 0, 0.0, 0
    obs, _ = env.reset(seed=episode_seed(cfg.seed, TRAIN_EPISODES, episode))
    stop = False
    while t < cfg.steps and not stop:
        # 1. act: uniform during warm-up, then the learner's rule
        action = int(env.action_space.sample()) if t < cfg.warmup_steps else learner.act(obs)
        next_obs, reward, terminated, truncated, info = env.step(action)
        # 2. back up the visited pair (truncation bootstraps; termination does not)
        learner.update(obs, action, float(reward), next_obs, terminated)
        t, ep_ret, ep_len = t + 1, ep_ret + float(reward), ep_len + 1
        if terminated or truncated:
            row = {"step": t, "return": ep_ret, "length": ep_len, "success": bool(info.get("success", False))}
            result.episodes.append(row)
            recent.append(row)
            if on_episode is not None and on_episode(row, env) is False:
                stop = True
            episode, ep_ret, ep_len = episode + 1, 0.0, 0
            obs, _ = env.reset(seed=episode_seed(cfg.seed, TRAIN_EPISODES, episode))
        else:
            obs = next_obs
        # 3. evaluate the current policy on its own env and seeds
        if eval_env is not None and ((cfg.eval_every and t % cfg.eval_every == 0) or t == cfg.steps or stop):
            e0 = time.perf_counter()
            ev = summarize(rollout(learner.policy, eval_env, cfg.eval_episodes, cfg.seed + 7919), metrics_fn)
            eval_time += time.perf_counter() - e0
            wall = time.perf_counter() - start
            result.curve.append(
                {"step": t, "train_episodes": episode, "wall_s": wall, "train_wall_s": wall - eval_time, **ev}
            )
        if progress is not None and (t % 500 == 0 or t == cfg.steps):
            now = time.perf_counter()
            stats = {"steps_per_s": (t - rate_t0) / max(now - rate_clock, 1e-9)}
            rate_t0, rate_clock = t, now
            if recent:
                stats["return"] = float(np.mean([r["return"] for r in recent]))
                stats["success"] = float(np.mean([r["success"] for r in recent]))
            progress(t, stats)
    result.steps, result.wall_s = t, time.perf_counter() - start
    result.final = result.curve[-1] if result.curve else {}
    return result
