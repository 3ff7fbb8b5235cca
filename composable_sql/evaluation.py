"""Roll a policy out on a task and summarise: returns, success, task metrics.

``rollout`` is the one episode loop of evaluation (``csql eval``, the evaluations during training, the
recorder ``recording.recorder.record_rollouts``, ``bench/compose_point``): reset with a seed, act, step, stop on
terminated or truncated. What a caller adds per step or per episode goes in through its hooks; ``step_success``
is the success rule it shares with the training loops.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from composable_sql.seeding import EVAL_EPISODES, episode_seed


@dataclass
class Rollouts:
    returns: list[float] = field(default_factory=list)
    lengths: list[int] = field(default_factory=list)
    successes: list[bool] = field(default_factory=list)
    final_infos: list[dict] = field(default_factory=list)
    paths: list[np.ndarray] = field(default_factory=list)
    """Observations of each episode, [T+1, S] (kept when ``keep_paths``)."""


ResetHook = Callable[[int, int, Any, dict], None]
"""``on_reset(episode, reset_seed, obs, info)``: after episode ``episode``'s ``env.reset(seed=reset_seed)``."""
StepHook = Callable[[int, Any, Any, float, dict], None]
"""``on_step(episode, obs, action, reward, info)``: after each ``env.step``; ``obs`` is the observation the action
was chosen at, ``reward`` and ``info`` what the step returned."""
EpisodeHook = Callable[[int, bool, dict], None]
"""``on_episode(episode, success, final_info)``: after the episode's last step (its row already in ``Rollouts``)."""


def step_success(info: dict) -> bool:
    """Whether one step's ``info`` reports success: ``info['success']``, or ``info['is_success']`` (gymnasium-robotics'
    key) when there is no ``success``; neither: False.

    The success rule of an episode, the same in training (``training.loop``, ``training.tabular_loop``) and
    evaluation (``rollout``, hence ``csql eval``, the recorder): an episode is a success if this was true after
    any of its steps (``success = success or step_success(info)``), not only after the last one.
    """
    return bool(info.get("success", info.get("is_success", False)))


def act(policy, obs, generator, deterministic: bool = False, greedy: int = 0):
    """policy.act with ``greedy`` passed only when asked for (discrete policies have no greedy=N)."""
    if greedy:
        return policy.act(obs, generator, deterministic, greedy=greedy)
    return policy.act(obs, generator, deterministic)


def rollout(
    policy,
    env: gym.Env,
    episodes: int,
    seed: int,
    deterministic: bool = False,
    keep_paths: bool = False,
    greedy: int = 0,
    *,
    reset_seed: Callable[[int], int] | None = None,
    success: Callable[[dict], bool] = step_success,
    on_reset: ResetHook | None = None,
    on_step: StepHook | None = None,
    on_episode: EpisodeHook | None = None,
) -> Rollouts:
    """``episodes`` episodes; episode i resets with a seed derived from (seed, i).

    An episode is a success if ``success(info)`` was true after any of its steps (default ``step_success``).

    The policy's noise comes from its own generator seeded by ``seed``, so an
    evaluation does not disturb (and is not disturbed by) a training run. ``greedy=N > 0``
    acts best-of-N by Q (continuous energy policies, ``EnergyPolicy.act``).
    ``reset_seed(i)``, if given, is episode i's reset seed instead of ``episode_seed(seed, EVAL_EPISODES, i)``
    (a benchmark's own seeds). The hooks (``ResetHook``, ``StepHook``, ``EpisodeHook``) only watch: they are
    called in order on the loop's own values, so an episode is the same with or without them.
    """
    gen = torch.Generator(device=policy.device).manual_seed(seed)
    out = Rollouts()
    for i in range(episodes):
        ep_seed = episode_seed(seed, EVAL_EPISODES, i) if reset_seed is None else reset_seed(i)
        obs, info = env.reset(seed=ep_seed)
        if on_reset is not None:
            on_reset(i, ep_seed, obs, info)
        path, ret, length, succeeded = [obs], 0.0, 0, False
        while True:
            action = act(policy, obs, gen, deterministic, greedy)
            next_obs, reward, terminated, truncated, info = env.step(action)
            ret += float(reward)
            length += 1
            succeeded = succeeded or bool(success(info))
            if on_step is not None:
                on_step(i, obs, action, float(reward), info)
            obs = next_obs
            if keep_paths:
                path.append(obs)
            if terminated or truncated:
                break
        out.returns.append(ret)
        out.lengths.append(length)
        out.successes.append(succeeded)
        out.final_infos.append(info)
        if keep_paths:
            out.paths.append(np.asarray(path))
        if on_episode is not None:
            on_episode(i, succeeded, info)
    return out


def summarize(r: Rollouts, metrics_fn=None) -> dict:
    """episodes, mean/std return, mean length, success_rate (+ the task's own metrics)."""
    out = {
        "episodes": len(r.returns),
        "mean_return": float(np.mean(r.returns)),
        "std_return": float(np.std(r.returns)),
        "mean_length": float(np.mean(r.lengths)),
        "success_rate": float(np.mean(r.successes)),
    }
    if metrics_fn is not None:
        out.update(metrics_fn(r.final_infos))
    return out
