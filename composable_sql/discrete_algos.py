"""The discrete-action algos: ``soft-q`` and ``q-learning`` (tabular), ``soft-dqn`` (neural).

Importing this module registers them with ``composable_sql.algos`` (which imports it
at its end) and registers the discrete policy classes with ``policy_io``.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from composable_sql.algos import Algo, TrainOutput, register_algo, train_replay_learner
from composable_sql.errors import CsqlError
from composable_sql.soft_dqn import SoftDQNConfig, SoftDQNLearner
from composable_sql.tabular import QLearningConfig, SoftQConfig, TabularLearner, train_tabular


def _discrete_sizes(env: gym.Env, spec) -> tuple[int, int]:
    """(n_states, n_actions) of an env with Discrete observations and actions, else a CsqlError."""
    obs, act = env.observation_space, env.action_space
    if not isinstance(act, gym.spaces.Discrete):
        raise CsqlError(f"task {spec.name!r} has continuous actions; use sql or ddpg")
    if not isinstance(obs, gym.spaces.Discrete):
        raise CsqlError(f"task {spec.name!r} has non-discrete observations; discrete algos need cell indices")
    return int(obs.n), int(act.n)


def _tabular_train(spec, cfg, tcfg, env_fn, device, progress, checkpoint, resume, meta) -> TrainOutput:
    if checkpoint is not None or resume is not None:
        raise CsqlError("tabular learners (soft-q, q-learning) take no --checkpoint/--resume; a run takes seconds")
    env = env_fn()
    n_states, n_actions = _discrete_sizes(env, spec)
    try:
        learner = TabularLearner.from_config(cfg, n_states, n_actions, tcfg.seed)
    except ValueError as e:
        raise CsqlError(str(e)) from None
    result = train_tabular(learner, env, tcfg, eval_env=env_fn(), metrics_fn=spec.metrics, progress=progress)
    visited = np.flatnonzero(learner.visits.sum(1) > 0)
    rng = np.random.default_rng(tcfg.seed)
    states = rng.permutation(visited)[: tcfg.state_sample].astype(np.float32).reshape(-1, 1)
    return TrainOutput(learner.policy, result, states, cfg, tcfg)


def _soft_dqn_train(spec, cfg, tcfg, env_fn, device, progress, checkpoint, resume, meta) -> TrainOutput:
    env = env_fn()
    n_states, n_actions = _discrete_sizes(env, spec)
    base = env.unwrapped
    height, width = getattr(base, "height", 1), getattr(base, "width", n_states)
    if not cfg.gamma < 1 or not cfg.alpha > 0 or not cfg.hidden:
        raise CsqlError(f"soft-dqn needs 0 < alpha, gamma < 1 and a hidden layer (got {cfg})")
    learner = SoftDQNLearner(n_states, n_actions, height, width, cfg, device, tcfg.seed)
    return train_replay_learner(learner, spec, cfg, tcfg, env_fn, progress, checkpoint, resume, meta)


register_algo(Algo("soft-q", SoftQConfig, "discrete", _tabular_train, "tabular soft Q-learning, softmax(Q/alpha)",
                   replay=False))
register_algo(Algo("q-learning", QLearningConfig, "discrete", _tabular_train, "tabular Q-learning, epsilon-greedy",
                   replay=False))
register_algo(Algo("soft-dqn", SoftDQNConfig, "discrete", _soft_dqn_train, "neural soft Q-learning on cell coords"))
