"""Roll a policy out on a task and summarise: returns, success, task metrics."""

from __future__ import annotations

from dataclasses import dataclass, field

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
) -> Rollouts:
    """``episodes`` episodes; episode i resets with a seed derived from (seed, i).

    An episode is a success if ``info['success']`` (or ``is_success``) was true at any step.

    The policy's noise comes from its own generator seeded by ``seed``, so an
    evaluation does not disturb (and is not disturbed by) a training run. ``greedy=N > 0``
    acts best-of-N by Q (continuous energy policies, ``EnergyPolicy.act``).
    """
    gen = torch.Generator(device=policy.device).manual_seed(seed)
    out = Rollouts()
    for i in range(episodes):
        obs, info = env.reset(seed=episode_seed(seed, EVAL_EPISODES, i))
        path, ret, length, success = [obs], 0.0, 0, False
        while True:
            action = act(policy, obs, gen, deterministic, greedy)
            obs, reward, terminated, truncated, info = env.step(action)
            ret += float(reward)
            length += 1
            success = success or bool(info.get("success", info.get("is_success", False)))
            if keep_paths:
                path.append(obs)
            if terminated or truncated:
                break
        out.returns.append(ret)
        out.lengths.append(length)
        out.successes.append(success)
        out.final_infos.append(info)
        if keep_paths:
            out.paths.append(np.asarray(path))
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
