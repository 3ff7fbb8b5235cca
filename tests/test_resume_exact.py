"""A resumed run is bit-exact: the same tensors as the run never stopped (issue 38).

Each test trains N steps without a stop, and the same run stopped after a periodic ``checkpoint_every``
checkpoint taken mid-episode, then resumed from it to N; every tensor of the two final checkpoints (networks,
optimizers, generators, replay) is ``torch.equal``, and the loop's RNG, episodes and evaluations are the same.

- in-process, on the fast ``multigoal`` task: n-step targets whose n falls during the run, reward centering, a
  pre-filled replay, and all three at once, and a ``csql finetune`` run on a point task with n-step targets and
  centering (each run is stopped by an exception from its progress callback);
- across processes (``csql train`` killed with SIGKILL by tests/crash_runner.py, resumed by another ``csql train
  --resume``) on real MuJoCo simulations: ``mw/reach-v3`` (its own defaults: 5-step targets falling to 1, reward
  centering), stopped in its second episode, whose start the fresh process re-simulates; and ``reach-left`` (a
  robosuite arm task) with its default pre-fill from the packaged exploration data and n-step targets.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from composable_sql.cli.main import app
from composable_sql.tasks import make_env
from composable_sql.training.algos import train_on_task
from tests.helpers import nested_tensors

REPO = Path(__file__).resolve().parents[1]
TINY = ["hidden=16,16", "batch_size=16", "kernel_particles=4", "value_particles=4", "target_update_interval=25"]
"""Networks and batches so small that a few hundred updates take about a second."""


# --------------------------------------------------------------------------- comparing two runs
def _assert_same_tensors(got: dict, want: dict, what: str) -> None:
    tg, tw = nested_tensors(got, numbers=True), nested_tensors(want, numbers=True)
    assert tg.keys() == tw.keys(), f"{what}: other keys"
    differ = [k for k in tw if not (tg[k].shape == tw[k].shape and torch.equal(tg[k], tw[k]))]
    assert not differ, f"{what}: {differ[:5]} differ"


def _without_clock(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in ("wall_s", "train_wall_s")} for r in rows]


def _loop(ck: dict) -> dict:
    return json.loads(ck["loop"])


def _assert_same_run(got: Path, want: Path) -> None:
    """The two final checkpoints hold the same run: every tensor equal, the same RNG, episodes and evaluations."""
    a, b = (torch.load(p, map_location="cpu", weights_only=True) for p in (got, want))
    assert _loop(a)["t"] == _loop(b)["t"]
    _assert_same_tensors(a["learner"], b["learner"], "learner")  # networks, optimizers, generators, r_bar, updates
    _assert_same_tensors(a["replay"], b["replay"], "replay")
    assert a["rng"] == b["rng"]
    assert _loop(a)["episodes"] == _loop(b)["episodes"]
    assert _without_clock(_loop(a)["curve"]) == _without_clock(_loop(b)["curve"])
    assert torch.equal(a["ep_actions"], b["ep_actions"])


# --------------------------------------------------------------------------- in-process, multigoal
class Stop(Exception):
    """Raised from the progress callback: the run stops at once, as if killed between two steps."""


def _stop_at(step: int):
    def progress(t: int, _stats: dict) -> None:
        if t >= step:
            raise Stop

    return progress


def _multigoal_rows(n: int, seed: int) -> dict[str, np.ndarray]:
    """``n`` transitions of random actions on multigoal, shuffled: a stand-in for another entry's stored ones."""
    env, rng = make_env("multigoal"), np.random.default_rng(seed)
    rows: dict[str, list] = {k: [] for k in ("obs", "act", "rew", "next_obs", "terminated")}
    obs, _ = env.reset(seed=seed)
    while len(rows["obs"]) < n:
        act = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
        nxt, rew, term, trunc, _ = env.step(act)
        for k, v in zip(rows, (obs, act, rew, nxt, term), strict=True):
            rows[k].append(v)
        obs = env.reset()[0] if term or trunc else nxt
    order = rng.permutation(n)
    return {k: np.asarray(v, np.float32)[order] for k, v in rows.items()}


LOOP = {"warmup_steps": 40, "learning_starts": 40, "eval_every": 50, "eval_episodes": 1, "checkpoint_every": 35}
"""multigoal (horizon 30): checkpoints at 35, 70, 105, 140 (step 20 of episode 4), ...; evaluations at 50, 100, 150
(after the checkpoint the run resumes from) and at the end."""
CASES = {
    "plain": [],
    "n-step": ["n_step=4", "n_step_decay_steps=200"],  # n falls 4 -> 1 during the run, 2 at the resume point
    "centering": ["reward_center=0.05"],
    "pre-filled": [],
    "all": ["n_step=4", "n_step_decay_steps=200", "reward_center=0.05"],
}


@pytest.mark.parametrize("case", list(CASES))
def test_a_run_resumed_from_a_periodic_mid_episode_checkpoint_is_bit_exact(tmp_path, case):
    sets = [*TINY, *CASES[case]]
    prefill = _multigoal_rows(300, seed=5) if case in ("pre-filled", "all") else None

    def run(steps: int = 180, **kw):
        return train_on_task("multigoal", "sql", steps=steps, seed=3, overrides=sets, train_overrides=LOOP,
                             prefill=prefill if "resume" not in kw else None, **kw)

    full = run(checkpoint=tmp_path / "full.ckpt")
    with pytest.raises(Stop):  # stopped at step 150: the step-140 checkpoint (mid-episode) is the last
        run(checkpoint=tmp_path / "ck.ckpt", progress=_stop_at(150))
    stopped = torch.load(tmp_path / "ck.ckpt", weights_only=True)
    assert (_loop(stopped)["t"], _loop(stopped)["ep_len"], len(stopped["ep_actions"])) == (140, 20, 20)
    if case in ("n-step", "all"):
        from composable_sql.learners.sql import n_step_at

        assert n_step_at(4, 200, stopped["learner"]["updates"]) > 1  # the resumed updates sample n-step windows
    if case in ("centering", "all"):
        assert stopped["learner"]["reward_mean"] != 0.0
    if prefill is not None:
        assert int(stopped["replay"]["size"]) == 300 + 140
    resumed = run(checkpoint=tmp_path / "ck.ckpt", resume=tmp_path / "ck.ckpt")
    assert torch.equal(torch.cat([p.flatten() for p in full.policy.state_dict().values()]),
                       torch.cat([p.flatten() for p in resumed.policy.state_dict().values()]))
    assert full.reward_mean == resumed.reward_mean
    _assert_same_run(tmp_path / "ck.ckpt", tmp_path / "full.ckpt")


@pytest.fixture(scope="module")
def init_entry(tmp_path_factory) -> Path:
    """A registry with a tiny soft point-reach-left entry to fine-tune from."""
    root = tmp_path_factory.mktemp("init")
    res = CliRunner().invoke(app, ["train", "--task", "point-reach-left", "--steps", "60", "--eval-every", "0",
                                   "--eval-episodes", "1", "--quiet", "--registry", str(root),
                                   *[f"--set={s}" for s in [*TINY, "learning_starts=30", "warmup_steps=30"]]])
    assert res.exit_code == 0, res.output
    return root


def test_a_finetune_with_n_step_targets_and_centering_resumed_mid_episode_is_bit_exact(init_entry, tmp_path):
    """csql finetune's loop (alpha annealing, a shrinking noise bank) with n-step targets and reward centering:
    point-reach-up (horizon 30), stopped at 150, resumed from the step-140 checkpoint."""
    from composable_sql.training.finetune import plan_finetune, run_finetune

    def plan():
        return plan_finetune("point-reach-left", "point-reach-up", steps=180, seed=2, alpha_final=0.01,
                             noise_samples=8, noise_samples_final=2, registry=init_entry,
                             overrides=[*TINY[1:], "n_step=4", "n_step_decay_steps=200", "reward_center=0.05"],
                             train_overrides=LOOP)

    full = run_finetune(plan(), checkpoint=tmp_path / "full.ckpt")
    with pytest.raises(Stop):
        run_finetune(plan(), checkpoint=tmp_path / "ck.ckpt", progress=_stop_at(150))
    stopped = torch.load(tmp_path / "ck.ckpt", weights_only=True)
    assert (_loop(stopped)["t"], _loop(stopped)["ep_len"]) == (140, 20)
    assert stopped["learner"]["reward_mean"] != 0.0
    resumed = run_finetune(plan(), checkpoint=tmp_path / "ck.ckpt", resume=tmp_path / "ck.ckpt")
    assert full.reward_mean == resumed.reward_mean and full.policy.alpha == resumed.policy.alpha
    _assert_same_run(tmp_path / "ck.ckpt", tmp_path / "full.ckpt")


# --------------------------------------------------------------------------- across processes, MuJoCo
def _csql(args: list[str], kill_at_step: int | None = None) -> subprocess.CompletedProcess:
    """``csql ARGS`` in its own interpreter, SIGKILLed at its ``kill_at_step``-th replay row if given (before it is
    stored: pre-filled rows count too)."""
    cmd = [sys.executable, "-m", "tests.crash_runner", "step", str(kill_at_step)] if kill_at_step else \
        [sys.executable, "-m", "composable_sql.cli.main"]
    env = {**os.environ, "PYTHONPATH": str(REPO), "COLUMNS": "200"}
    return subprocess.run([*cmd, *args], cwd=REPO, env=env, capture_output=True, text=True, timeout=600)


def _killed_and_resumed(tmp_path: Path, args: list[str], kill_at_step: int, resumes_at: int, ep_len: int) -> None:
    """``csql train ARGS`` uninterrupted (in this process), then killed at ``kill_at_step`` and resumed in a fresh
    process: the same final checkpoint."""
    full = ["--registry", str(tmp_path / "a"), "--checkpoint", str(tmp_path / "full.ckpt")]
    res = CliRunner().invoke(app, [*args, *full])
    assert res.exit_code == 0, res.output
    mine = [*args, "--registry", str(tmp_path / "b"), "--checkpoint", str(tmp_path / "ck.ckpt")]
    res = _csql(mine, kill_at_step)
    assert res.returncode == -signal.SIGKILL, res.stderr
    stopped = _loop(torch.load(tmp_path / "ck.ckpt", weights_only=True))
    assert (stopped["t"], stopped["ep_len"]) == (resumes_at, ep_len)  # mid-episode: re-simulated on resume
    res = _csql([*mine, "--resume", str(tmp_path / "ck.ckpt")])
    assert res.returncode == 0, res.stderr
    _assert_same_run(tmp_path / "ck.ckpt", tmp_path / "full.ckpt")


def _train(task: str, steps: int, sets: list[str], every: int, eval_every: int) -> list[str]:
    return ["train", "--task", task, "--steps", str(steps), "--seed", "1", "--eval-every", str(eval_every),
            "--eval-episodes", "1", "--checkpoint-every", str(every), "--threads", "1", "--quiet",
            *[f"--set={s}" for s in sets]]


@pytest.mark.slow
def test_metaworld_killed_in_its_second_episode_resumes_bit_exact_in_another_process(tmp_path):
    """mw/reach-v3 (horizon 500) with its defaults: 5-step targets (falling over 1000 updates here: n = 3 at the
    stop), reward centering, discount 0.95, Polyak targets. Checkpoints at 260 and 520; killed at 540, so the
    fresh process resets episode 1 and re-simulates its first 20 steps; evaluations at 300 and 600."""
    sets = [*TINY[:-1], "n_step_decay_steps=1000", "replay_size=1000", "warmup_steps=100", "learning_starts=100"]
    _killed_and_resumed(tmp_path, _train("mw/reach-v3", 600, sets, 260, 300), 540, 520, 20)


@pytest.mark.slow
def test_a_pre_filled_arm_run_killed_mid_episode_resumes_bit_exact_in_another_process(tmp_path):
    """reach-left (robosuite, horizon 100) pre-filled with the packaged arm exploration data (its default) and
    3-step targets: checkpoints at 60 and 120, killed at 130 (episode 1, step 20), resumed to 150."""
    from composable_sql.tasks.exploration_data import ARM_EXPLORE, load_exploration_data

    rows = len(load_exploration_data(ARM_EXPLORE)[0]["obs"])  # stored before step 1: the kill counts them
    sets = [*TINY, "n_step=3", f"replay_size={rows + 200}", "warmup_steps=20", "learning_starts=20"]
    _killed_and_resumed(tmp_path, _train("reach-left", 150, sets, 60, 0), rows + 130, 120, 20)
