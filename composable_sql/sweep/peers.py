"""Stable-Baselines3 peers in a sweep (``--algo sb3-sac``, ``sb3-ddpg``): SB3 SAC or DDPG trained and evaluated
beside ours.

SB3 SAC runs with its own defaults (``SAC("MlpPolicy", env, seed=seed)``: 2x256, batch 256, automatic entropy,
learning_starts 100); SB3 DDPG with its own defaults (400x300, batch 256, learning_starts 100) plus Gaussian action
noise of standard deviation 0.1 per action dimension (SB3's DDPG adds no noise unless given some; 0.1 is its
documented example). Both train on the task's env and are evaluated deterministically (the mean or actor action,
as SB3's ``evaluate_policy`` does) by the same ``composable_sql.evaluation.rollout`` as ours, on the same episode reset
seeds as the training loop's evaluation (``seed + 7919``) and at the same steps (``eval_every``, ``eval_episodes``).
An episode is a success if ``info['success']`` was true at any step, as for ours. It needs
``pip install 'composable-sql[bench]'`` (Stable-Baselines3). Peer runs are not
checkpointed (a dead peer trial starts again) and leave no registry entry (SB3 models are not policies of this
format).
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
import time
from pathlib import Path

import numpy as np

import composable_sql
from composable_sql.errors import CsqlError
from composable_sql.tasks import get_task, make_env

PEERS = ("sb3-sac", "sb3-ddpg")
"""The Stable-Baselines3 peers ``--algo`` takes."""
DDPG_NOISE = 0.1
"""Standard deviation of sb3-ddpg's Gaussian exploration noise, per action dimension."""
EVAL_SEED = 7919
"""The training loop's evaluation seed offset (``training.loop.train`` evaluates with ``seed + 7919``)."""
ROW_FIELDS = ("step", "train_wall_s", "success_rate", "mean_return", "collision_rate", "final_distance")
"""What a peer's curve row keeps of an evaluation (the task's extra metrics where it has them)."""


def _source_root() -> Path:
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
    if algo not in PEERS:
        raise CsqlError(f"unknown peer {algo!r}; the Stable-Baselines3 peers are {', '.join(PEERS)}")
    if importlib.util.find_spec("stable_baselines3") is None:
        raise CsqlError(f"{algo} needs Stable-Baselines3: pip install 'composable-sql[bench]'", field="algo")


def eval_points(tcfg) -> list[int]:
    """The steps at which the training loop evaluates (``training.loop.train``): multiples of eval_every and the end."""
    every, steps = tcfg.eval_every, tcfg.steps
    points = list(range(every, steps + 1, every)) if every else []
    return points if points and points[-1] == steps else [*points, steps]


class SB3Policy:
    """What ``composable_sql.evaluation.rollout`` needs from a policy: ``device`` and ``act`` (SB3's ``predict``)."""

    def __init__(self, model, deterministic: bool = True):
        import torch  # deferred: torch (this module is imported without it)

        self.model, self.device, self.deterministic = model, torch.device("cpu"), deterministic

    def act(self, obs, generator=None, deterministic: bool = False):
        action, _ = self.model.predict(obs, deterministic=self.deterministic)
        return action


def without_log_folder(model):
    """``model`` with a logger that writes nothing: SB3's default one makes an empty ``SB3-<time>`` folder in the
    temp dir at every ``learn``."""
    from stable_baselines3.common.logger import Logger  # optional: Stable-Baselines3 (bench extra)

    model.set_logger(Logger(folder=None, output_formats=[]))
    return model


def _model(algo: str, env, seed: int):
    """The SB3 model of a peer, at SB3's defaults (sb3-ddpg: with ``DDPG_NOISE``)."""
    if algo == "sb3-ddpg":
        from stable_baselines3 import DDPG  # optional: Stable-Baselines3 (bench extra)
        from stable_baselines3.common.noise import NormalActionNoise  # optional: Stable-Baselines3 (bench extra)

        n = env.action_space.shape[0]
        noise = NormalActionNoise(np.zeros(n), DDPG_NOISE * np.ones(n))
        return without_log_folder(DDPG("MlpPolicy", env, action_noise=noise, seed=seed, verbose=0, device="cpu"))
    from stable_baselines3 import SAC  # optional: Stable-Baselines3 (bench extra)

    return without_log_folder(SAC("MlpPolicy", env, seed=seed, verbose=0, device="cpu"))


def run_sb3_sac(task: str, seed: int, points: list[int], episodes: int, threads: int) -> dict:
    """SB3 SAC's run of :func:`run_sb3`."""
    return run_sb3("sb3-sac", task, seed, points, episodes, threads)


def run_sb3(algo: str, task: str, seed: int, points: list[int], episodes: int, threads: int) -> dict:
    """Train the SB3 peer ``algo`` (its defaults) on ``task`` up to each of ``points`` in turn and evaluate it
    deterministically on ``episodes`` episodes after each; returns ``{"curve": [...], "wall_s": ...}``, a row per
    point (``ROW_FIELDS``; ``train_wall_s``: the time in ``learn``, evaluation excluded)."""
    import torch  # deferred: torch (this module is imported without it)

    torch.set_num_threads(threads)
    from composable_sql.evaluation import rollout, summarize  # deferred: loads torch; this module imports without it

    spec = get_task(task)
    env, eval_env = make_env(task), make_env(task)
    env.reset(seed=seed)
    model = _model(algo, env, seed)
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
    return run_sb3(trial.algo, trial.task, trial.seed, eval_points(tcfg), tcfg.eval_episodes, threads)
