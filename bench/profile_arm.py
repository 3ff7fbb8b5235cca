"""bench/profile_arm: where the time of one default arm run goes, by phase, per env step (issue 41).

Runs ``csql train --task reach-left`` (or ``--task``) in this process exactly as a user types it (defaults: the
packaged pre-fill, the task's steps, evaluation and state sample, torch's default threads, the progress lines;
``--steps`` for a shorter run), with timers wrapped around the methods each phase calls:

- env step: ``env.step`` of the training env; acting: the learner's ``act``; replay: ``ReplayBuffer.add`` and
  ``sample``; Q update: from the start of ``q_loss`` to the start of ``sampler_loss`` (forward, backward, Adam step);
  sampler update: from there to the end of ``update`` (with the periodic target copy);
- evaluation: the loop's periodic ``rollout`` (its own env steps and acting included); progress: the progress
  callback; checkpoint; save: ``Registry.save`` of the entry; start: building the envs and loading the pre-fill;
- other: the rest of the command's wall time (the loop's bookkeeping, the CLI's output).

    python bench/profile_arm.py --name profile_arm_before
    python bench/profile_arm.py --site /tmp/csql_time_to_skill/site-c4098d1 --name profile_arm_before   # a version
"""

from __future__ import annotations

import argparse
import functools
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import command, machine, write_json  # noqa: E402

TIMES: dict[str, float] = defaultdict(float)
CALLS: dict[str, int] = defaultdict(int)
STATE = {"in_eval": False, "q_start": None, "s_start": None}


def timed(phase: str, fn):
    """``fn`` with its wall time added to ``phase`` (nested phases are subtracted by the caller's bookkeeping)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            TIMES[phase] += time.perf_counter() - t0
            CALLS[phase] += 1

    return wrapper


def install(task: str) -> None:
    """Wrap the methods each phase calls (class attributes: every instance the command makes is timed)."""
    import composable_sql.training.loop as loop
    from composable_sql.learners.replay import ReplayBuffer
    from composable_sql.learners.sql import SoftQLearner
    from composable_sql.storage.registry import Registry
    from composable_sql.tasks import get_task, make_env
    from composable_sql.training import prefill

    env_cls = type(make_env(task).unwrapped)
    step = env_cls.step

    def env_step(self, action):
        if STATE["in_eval"]:
            return step(self, action)
        return timed("env step", step)(self, action)

    env_cls.step = env_step
    SoftQLearner.act = timed("acting", SoftQLearner.act)
    ReplayBuffer.add = timed("replay add", ReplayBuffer.add)
    ReplayBuffer.sample = timed("replay sample", ReplayBuffer.sample)
    q_loss, s_loss, update = SoftQLearner.q_loss, SoftQLearner.sampler_loss, SoftQLearner.update

    def q_loss_timed(self, batch):
        STATE["q_start"] = time.perf_counter()
        return q_loss(self, batch)

    def s_loss_timed(self, obs):
        STATE["s_start"] = time.perf_counter()
        TIMES["Q update"] += STATE["s_start"] - STATE["q_start"]
        return s_loss(self, obs)

    def update_timed(self, batch):
        out = update(self, batch)
        TIMES["sampler update"] += time.perf_counter() - STATE["s_start"]
        CALLS["updates"] += 1
        return out

    SoftQLearner.q_loss, SoftQLearner.sampler_loss, SoftQLearner.update = q_loss_timed, s_loss_timed, update_timed
    rollout = loop.rollout

    def eval_rollout(*args, **kwargs):
        STATE["in_eval"] = True
        try:
            return timed("evaluation", rollout)(*args, **kwargs)
        finally:
            STATE["in_eval"] = False

    loop.rollout = eval_rollout
    loop._save_checkpoint = timed("checkpoint", loop._save_checkpoint)
    train = loop.train

    def train_timed(*args, progress=None, **kwargs):
        return train(*args, progress=timed("progress", progress) if progress else None, **kwargs)

    loop.train = train_timed
    Registry.save = timed("save entry", Registry.save)
    prefill.packaged_prefill = timed("start: pre-fill", prefill.packaged_prefill)
    get_task(task)  # registered before the command starts (not timed: the CLI imports it in any case)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="reach-left")
    ap.add_argument("--steps", type=int, default=None, help="env steps (default: the task's)")
    ap.add_argument("--name", default="profile_arm")
    ap.add_argument("--site", default=None,
                    help="profile the package installed in this folder (e.g. one of bench/time_to_skill's installed "
                         "versions) instead of this checkout's")
    args = ap.parse_args()
    if args.site:
        sys.path.insert(0, str(Path(args.site).resolve()))  # ahead of the checkout: its composable_sql is imported
    install(args.task)
    from composable_sql.cli.main import app
    from composable_sql.tasks import get_task

    steps = args.steps or get_task(args.task).default_steps
    with tempfile.TemporaryDirectory() as reg:
        argv = ["train", "--task", args.task, "--registry", reg, *(["--steps", str(steps)] * bool(args.steps))]
        t0 = time.perf_counter()
        try:
            app(argv, standalone_mode=False)
        except SystemExit as e:
            if e.code:
                raise
        total = time.perf_counter() - t0
    phases = ["env step", "acting", "replay add", "replay sample", "Q update", "sampler update", "evaluation",
              "progress", "checkpoint", "save entry", "start: pre-fill"]
    rows = {p: round(TIMES[p], 3) for p in phases}
    rows["other"] = round(total - sum(TIMES[p] for p in phases), 3)
    per_step = {p: round(1000 * s / steps, 3) for p, s in rows.items()}
    import composable_sql

    result = {"benchmark": "profile_arm", "command": command(), "machine": machine(), "task": args.task,
              "package": str(Path(composable_sql.__file__).parent),
              "steps": steps, "updates": CALLS["updates"], "total_s": round(total, 2),
              "seconds": rows, "ms_per_env_step": per_step, "calls": dict(CALLS)}
    path = write_json(args.name, result)
    print(f"{args.task}, {steps} env steps, {CALLS['updates']} updates: {total:.1f} s "
          f"({1000 * total / steps:.2f} ms per env step); {path}")
    for p, s in rows.items():
        print(f"  {p:16s} {s:8.1f} s  {per_step[p]:6.2f} ms/step  {100 * s / total:5.1f}%")


if __name__ == "__main__":
    main()
