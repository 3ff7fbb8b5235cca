"""Stable-Baselines3 peers in a sweep (``--algo sb3-sac``): the SAC run of ``bench/manipulation.py``, imported.

That code path (SB3 SAC with its defaults, evaluated deterministically on the same episode seeds as ours, at the
same budget points) lives in the source checkout's ``bench/`` folder; a sweep reuses it rather than keeping a
second copy, so peers need a source checkout and ``pip install 'composable-sql[bench]'``. There is no SB3 DDPG
code path in the benchmarks, so there is no ``sb3-ddpg`` peer. Peer runs are not checkpointed (a dead peer trial
starts again) and leave no registry entry (SB3 models are not policies of this format).
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from pathlib import Path

from composable_sql.errors import CsqlError


def _source_root() -> Path:
    import composable_sql

    return Path(composable_sql.__file__).resolve().parent.parent


def source_module(name: str):
    """A module of the source checkout this package runs from (``bench.manipulation``), or None outside one."""
    root = _source_root()
    if not (root / (name.replace(".", "/") + ".py")).is_file():
        return None
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    return importlib.import_module(name)


def bench_manipulation():
    """``bench.manipulation`` of the source checkout (the SAC code path of the benchmarks)."""
    module = source_module("bench.manipulation")
    if module is None:
        raise CsqlError("--algo sb3-sac runs bench/manipulation.py's SAC, which only a source checkout has "
                        f"(no {_source_root() / 'bench' / 'manipulation.py'})")
    return module


def check_peer(algo: str) -> None:
    """``algo`` can run here (before any trial starts)."""
    if algo != "sb3-sac":
        raise CsqlError(f"unknown peer {algo!r}; the Stable-Baselines3 peer is sb3-sac")
    if importlib.util.find_spec("stable_baselines3") is None:
        raise CsqlError(f"--algo {algo} needs Stable-Baselines3: pip install 'composable-sql[bench]'")
    bench_manipulation()


def eval_points(tcfg) -> list[int]:
    """The steps at which the training loop evaluates (``training.train``): multiples of eval_every and the end."""
    every, steps = tcfg.eval_every, tcfg.steps
    points = list(range(every, steps + 1, every)) if every else []
    return points if points and points[-1] == steps else [*points, steps]


def run_peer(trial, tcfg, threads: int) -> dict:
    """Train and evaluate the peer; returns ``{"curve": [...], "wall_s": ...}`` (rows as ours: step, train_wall_s,
    success_rate, mean_return and the task's extra metrics)."""
    bench = bench_manipulation()
    row = bench.run_sac(trial.task, trial.seed, eval_points(tcfg), tcfg.eval_episodes, threads)
    return {"curve": row["curve"], "wall_s": row["wall_s"]}
