"""Stable-Baselines3 peers in a sweep (``--algo sb3-sac``): SB3 SAC trained and evaluated beside ours.

SB3 SAC runs with its own defaults (``SAC("MlpPolicy", env, seed=seed)``: 2x256, batch 256, automatic entropy,
learning_starts 100) on the task's env, and is evaluated deterministically (its mean action, as SB3's
``evaluate_policy`` does) by the same ``composable_sql.evaluation.rollout`` as ours, on the same episode reset
seeds as the training loop's evaluation (``seed + 7919``) and at the same steps (``eval_every``, ``eval_episodes``).
An episode is a success if ``info['success']`` was true at any step, as for ours. It needs
``pip install 'composable-sql[bench]'`` (Stable-Baselines3). There is no ``sb3-ddpg`` peer. Peer runs are not
checkpointed (a dead peer trial starts again) and leave no registry entry (SB3 models are not policies of this
format).
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
import time
from pathlib import Path

from composable_sql.errors import CsqlError

EVAL_SEED = 7919
"""The training loop's evaluation seed offset (``training.train`` evaluates with ``seed + 7919``)."""
ROW_FIELDS = ("step", "train_wall_s", "success_rate", "mean_return", "collision_rate", "final_distance")
"""What a peer's curve row keeps of an evaluation (the task's extra metrics where it has them)."""


def _source_root() -> Path:
    import composable_sql

    return Path(composable_sql.__file__).resolve().parent.parent


def source_module(name: str):
    """A module of the source checkout this package runs from (``bench.common``), or None outside one."""
    root = _source_root()
    if not (root / (name.replace(".", "/") + ".py")).is_file():
        return None
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    return importlib.import_module(name)


def check_peer(algo: str) -> None:
    """``algo`` can run here (before any trial starts)."""
    if algo != "sb3-sac":
        raise CsqlError(f"unknown peer {algo!r}; the Stable-Baselines3 peer is sb3-sac")
    if importlib.util.find_spec("stable_baselines3") is None:
        raise CsqlError(f"--algo {algo} needs Stable-Baselines3: pip install 'composable-sql[bench]'")


def eval_points(tcfg) -> list[int]:
    """The steps at which the training loop evaluates (``training.train``): multiples of eval_every and the end."""
    every, steps = tcfg.eval_every, tcfg.steps
    points = list(range(every, steps + 1, every)) if every else []
    return points if points and points[-1] == steps else [*points, steps]


class SB3Policy:
    """What ``composable_sql.evaluation.rollout`` needs from a policy: ``device`` and ``act`` (SB3's ``predict``)."""

    def __init__(self, model, deterministic: bool = True):
        import torch

        self.model, self.device, self.deterministic = model, torch.device("cpu"), deterministic

    def act(self, obs, generator=None, deterministic: bool = False):
        action, _ = self.model.predict(obs, deterministic=self.deterministic)
        return action


def run_sb3_sac(task: str, seed: int, points: list[int], episodes: int, threads: int) -> dict:
    """Train SB3 SAC (its defaults) on ``task`` up to each of ``points`` in turn and evaluate it deterministically on
    ``episodes`` episodes after each; returns ``{"curve": [...], "wall_s": ...}``, a row per point (``ROW_FIELDS``;
    ``train_wall_s``: the time in ``learn``, evaluation excluded)."""
    import torch

    torch.set_num_threads(threads)
    from stable_baselines3 import SAC

    from composable_sql.evaluation import rollout, summarize
    from composable_sql.tasks import get_task, make_env

    spec = get_task(task)
    env, eval_env = make_env(task), make_env(task)
    env.reset(seed=seed)
    model = SAC("MlpPolicy", env, seed=seed, verbose=0, device="cpu")
    curve, t_train, done, t0 = [], 0.0, 0, time.perf_counter()
    for p in points:
        s0 = time.perf_counter()
        model.learn(total_timesteps=p - done, reset_num_timesteps=done == 0, progress_bar=False)
        t_train += time.perf_counter() - s0
        done = p
        ev = summarize(rollout(SB3Policy(model), eval_env, episodes, seed + EVAL_SEED), spec.metrics)
        row = {"step": p, "train_wall_s": t_train, **ev}
        curve.append({k: row[k] for k in ROW_FIELDS if k in row})
    return {"curve": curve, "wall_s": round(time.perf_counter() - t0, 1)}


def run_peer(trial, tcfg, threads: int) -> dict:
    """Train and evaluate the peer of a sweep trial; returns ``{"curve": [...], "wall_s": ...}`` (rows as ours: step,
    train_wall_s, success_rate, mean_return and the task's extra metrics)."""
    check_peer(trial.algo)
    return run_sb3_sac(trial.task, trial.seed, eval_points(tcfg), tcfg.eval_episodes, threads)
