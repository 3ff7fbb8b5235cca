"""The training loop of the tabular learners (soft-q, q-learning): a backup after every env step, no replay."""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable

import gymnasium as gym
import numpy as np

from composable_sql.evaluation import rollout, step_success, summarize
from composable_sql.learners.tabular import TabularLearner
from composable_sql.seeding import TRAIN_EPISODES, episode_seed
from composable_sql.training.loop import TrainConfig, TrainResult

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
    t, episode, ep_ret, ep_len, ep_success = 0, 0, 0.0, 0, False
    obs, _ = env.reset(seed=episode_seed(cfg.seed, TRAIN_EPISODES, episode))
    stop = False
    while t < cfg.steps and not stop:
        # 1. act: uniform during warm-up, then the learner's rule
        action = int(env.action_space.sample()) if t < cfg.warmup_steps else learner.act(obs)
        next_obs, reward, terminated, truncated, info = env.step(action)
        # 2. back up the visited pair (truncation bootstraps; termination does not)
        learner.update(obs, action, float(reward), next_obs, terminated)
        t, ep_ret, ep_len = t + 1, ep_ret + float(reward), ep_len + 1
        ep_success = ep_success or step_success(info)  # at some step: the rule evaluation counts by
        if terminated or truncated:
            row = {"step": t, "return": ep_ret, "length": ep_len, "success": ep_success}
            result.episodes.append(row)
            recent.append(row)
            if on_episode is not None and on_episode(row, env) is False:
                stop = True
            episode, ep_ret, ep_len, ep_success = episode + 1, 0.0, 0, False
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
