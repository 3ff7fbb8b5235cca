"""A run survives being killed, and a failed write damages nothing (issue 38).

Checkpoints are written like registry entries (a unique temp, fsync, atomic rename); a pickle in a ``--resume``
file is never run; ``csql train`` / ``csql finetune`` killed with SIGKILL (tests/crash_runner.py) during a
checkpoint write, during the registry save or mid-run, then resumed, end with the parameters of a run never
interrupted and no partial entry; a full disk or a read-only registry root during a save is a one-line error
that leaves what is stored as it was and no temp folder.
"""

from __future__ import annotations

import errno
import os
import pickle
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from typer.testing import CliRunner

import composable_sql.storage.policy_folder as policy_folder
import composable_sql.training.loop as training
from composable_sql.cli.main import app
from composable_sql.errors import CsqlError
from composable_sql.models.energy_policy import EnergyPolicy
from composable_sql.storage.atomic import host_tag, temp_suffix
from composable_sql.storage.registry import Registry
from composable_sql.training.algos import train_on_task
from tests.helpers import TINY_SQL, nested_tensors

REPO = Path(__file__).resolve().parents[1]
runner = CliRunner()
LOOP = {"warmup_steps": 40, "learning_starts": 40, "eval_every": 0, "eval_episodes": 1, "checkpoint_every": 40}
TRAIN = ["train", "--task", "multigoal", "--steps", "120", "--seed", "0", "--eval-every", "0", "--eval-episodes",
         "1", "--threads", "1", "--quiet",
         *[f"--set={s}" for s in [*TINY_SQL, "learning_starts=40", "warmup_steps=40"]]]
"""A tiny csql train (gradient steps from step 40)."""
EVERY_40 = ["--checkpoint-every", "40"]
"""With TRAIN: checkpoints at steps 40, 80 and 120."""


def _csql(args: list[str], kill: tuple[str, int] | None = None) -> subprocess.CompletedProcess:
    """``csql ARGS`` in a subprocess (its own interpreter: a kill takes nothing of the test with it)."""
    cmd = [sys.executable, "-m", "tests.crash_runner", kill[0], str(kill[1])] if kill else \
        [sys.executable, "-m", "composable_sql.cli.main"]
    env = {**os.environ, "PYTHONPATH": str(REPO), "COLUMNS": "200"}
    return subprocess.run([*cmd, *args], cwd=REPO, env=env, capture_output=True, text=True, timeout=600)


def _assert_same_tensors(a: dict, b: dict) -> None:
    ta, tb = nested_tensors(a), nested_tensors(b)
    assert ta.keys() == tb.keys()
    for k in ta:
        assert torch.equal(ta[k], tb[k]), f"{k} differs"


def _checkpoint(path: Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)


def _step(path: Path) -> int:
    import json

    return json.loads(_checkpoint(path)["loop"])["t"]


def _temps(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if ".tmp-" in p.name)


# --------------------------------------------------------------------------- checkpoint writes (in-process)
def _run(tmp_path: Path, steps: int = 80, **kw):
    return train_on_task("multigoal", "sql", steps=steps, seed=0, overrides=TINY_SQL, train_overrides=LOOP,
                         checkpoint=tmp_path / "run.ckpt", **kw)


def test_a_checkpoint_write_that_fails_leaves_the_previous_checkpoint_whole_and_no_temp(tmp_path, monkeypatch):
    real_save, calls = torch.save, []

    def full_disk(obj, f, *args, **kwargs):  # the second checkpoint: half its bytes, then the disk is full
        calls.append(getattr(f, "name", f))
        if len(calls) < 2:
            return real_save(obj, f, *args, **kwargs)
        f.write(b"PK\x03\x04 half a checkpoint")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(training.torch, "save", full_disk)
    with pytest.raises(CsqlError) as err:
        _run(tmp_path)
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(f"could not write the checkpoint {tmp_path / 'run.ckpt'}")
    assert "No space left on device" in msg and "the previous checkpoint, if any, is unchanged" in msg
    assert all(".run.ckpt.tmp-" in str(name) and name != str(tmp_path / "run.ckpt") for name in calls)
    assert len(set(calls)) == 2  # a new temp name per write
    assert _step(tmp_path / "run.ckpt") == 40 and _temps(tmp_path) == []
    monkeypatch.undo()
    resumed = _run(tmp_path, resume=tmp_path / "run.ckpt")  # and it resumes
    assert resumed.result.steps == 80


def test_temps_of_dead_writers_are_swept_and_a_live_or_foreign_ones_kept(tmp_path):
    prefix = ".run.ckpt.tmp-"
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    names = {
        "dead": f"{prefix}{dead.stdout.strip()}-0123456789ab-{host_tag()}",
        "alive": f"{prefix}{os.getppid()}-0123456789ab-{host_tag()}",
        "foreign": f"{prefix}{dead.stdout.strip()}-0123456789ab-another.host",
        "mine": f"{prefix}{temp_suffix()}",
    }
    for name in names.values():
        (tmp_path / name).write_bytes(b"partial")
    _run(tmp_path, steps=40)
    assert _temps(tmp_path) == sorted(names[k] for k in ("alive", "foreign", "mine"))
    assert _step(tmp_path / "run.ckpt") == 40


class RunsCode:
    """Unpickling this runs ``exec`` (it writes the file ``marker``): what a hostile checkpoint would do."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return exec, (f"open({str(self.marker)!r}, 'w').write('ran')",)


@pytest.mark.parametrize("kind", ["torch", "pickle"])
def test_a_pickled_object_in_a_resume_file_is_refused_without_running_it(tmp_path, kind):
    marker, evil = tmp_path / "ran.txt", tmp_path / "evil.ckpt"
    payload = {"format": "csql-checkpoint-1", "meta": RunsCode(marker), "learner": {}}
    if kind == "torch":
        torch.save(payload, evil)
    else:
        evil.write_bytes(pickle.dumps(payload))
    with pytest.raises(CsqlError, match="is not a readable csql checkpoint"):
        training.check_checkpoint_file(evil)
    res = runner.invoke(app, [*TRAIN, "--out", str(tmp_path / "p"), "--resume", str(evil)])
    assert res.exit_code == 1 and len(res.stderr.strip().splitlines()) == 1, res.output
    assert res.stderr.startswith(f"error: {evil} is not a readable csql checkpoint")
    assert not marker.exists() and not (tmp_path / "p").exists()
    pickle.loads(pickle.dumps(RunsCode(marker)))  # the file really would have run code
    assert marker.read_text() == "ran"


# --------------------------------------------------------------------------- SIGKILL, then --resume (subprocesses)
@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> Path:
    """The run never interrupted: its registry (multigoal@1) and its final checkpoint (ck.pt)."""
    root = tmp_path_factory.mktemp("uninterrupted")
    res = _csql([*TRAIN, *EVERY_40, "--registry", str(root / "reg"), "--checkpoint", str(root / "ck.pt")])
    assert res.returncode == 0, res.stderr
    return root


def _assert_same_run(run: Path, baseline: Path, name: str = "multigoal") -> None:
    reg, base = Registry(run / "reg"), Registry(baseline / "reg")
    assert [e.ref for e in reg.entries()] == [f"{name}@1"]  # one whole entry, no partial one
    assert reg.verify() == [(f"{name}@1", True, "ok")]
    assert not [p for p in reg.root.iterdir() if ".tmp-" in p.name]  # a killed save's temp is swept by the next
    got = load_file(reg.path(name, 1) / policy_folder.WEIGHTS_FILE)
    want = load_file(base.path(name, 1) / policy_folder.WEIGHTS_FILE)
    _assert_same_tensors(got, want)
    ck, ck0 = _checkpoint(run / "ck.pt"), _checkpoint(baseline / "ck.pt")
    _assert_same_tensors(ck["learner"], ck0["learner"])  # networks, optimizers, generators
    _assert_same_tensors(ck["replay"], ck0["replay"])
    assert ck["rng"] == ck0["rng"]
    assert _temps(run) == []


@pytest.mark.slow
@pytest.mark.parametrize("kill, resumes_at", [
    (("checkpoint-write", 2), 40),  # killed writing the step-80 checkpoint: the step-40 one is whole
    (("step", 100), 80),  # mid-run, between checkpoints
    (("registry-save", 1), 120),  # after the run, in the middle of writing the entry
], ids=["during-checkpoint-write", "mid-run", "during-registry-save"])
def test_a_killed_train_resumed_ends_as_the_uninterrupted_run(uninterrupted, tmp_path, kill, resumes_at):
    args = [*TRAIN, *EVERY_40, "--registry", str(tmp_path / "reg"), "--checkpoint", str(tmp_path / "ck.pt")]
    res = _csql(args, kill)
    assert res.returncode == -signal.SIGKILL, res.stderr
    assert Registry(tmp_path / "reg").entries() == []  # nothing half-saved is visible
    assert _step(tmp_path / "ck.pt") == resumes_at  # the previous checkpoint is whole
    res = _csql([*args, "--resume", str(tmp_path / "ck.pt")])
    assert res.returncode == 0, res.stderr
    _assert_same_run(tmp_path, uninterrupted)


FINETUNE = ["finetune", "--task", "multigoal", "--steps", "80", "--seed", "1", "--eval-every", "0",
            "--eval-episodes", "1", "--checkpoint-every", "40", "--threads", "1", "--quiet", "--name", "ft",
            *[f"--set={s}" for s in TINY_SQL if not s.startswith("hidden")], "--set=learning_starts=20"]


@pytest.mark.slow
def test_a_killed_finetune_resumed_ends_as_the_uninterrupted_one(uninterrupted, tmp_path):
    init = ["--init", str(Registry(uninterrupted / "reg").path("multigoal", 1))]
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    res = _csql([*FINETUNE, *init, "--registry", str(tmp_path / "a" / "reg"), "--checkpoint",
                 str(tmp_path / "a" / "ck.pt")])
    assert res.returncode == 0, res.stderr
    args = [*FINETUNE, *init, "--registry", str(tmp_path / "b" / "reg"), "--checkpoint", str(tmp_path / "b" / "ck.pt")]
    res = _csql(args, ("checkpoint-write", 2))
    assert res.returncode == -signal.SIGKILL, res.stderr
    assert _step(tmp_path / "b" / "ck.pt") == 40
    res = _csql([*args, "--resume", str(tmp_path / "b" / "ck.pt")])
    assert res.returncode == 0, res.stderr
    _assert_same_run(tmp_path / "b", tmp_path / "a", name="ft")


# --------------------------------------------------------------------------- a full disk, a read-only root
@pytest.fixture
def policy() -> EnergyPolicy:
    torch.manual_seed(0)
    return EnergyPolicy(2, 2, (8,), 1.0, 0.9)


def _stored(reg: Registry) -> dict[str, bytes]:
    """Every file under the root but the lock, by relative path: what a failed save must leave as it was."""
    return {str(p.relative_to(reg.root)): p.read_bytes() for p in sorted(reg.root.rglob("*"))
            if p.is_file() and p.name != ".lock"}


@pytest.mark.parametrize("where", ["weights", "card", "marker"])
def test_a_full_disk_during_a_save_is_one_line_and_damages_nothing(tmp_path, monkeypatch, policy, where):
    reg = Registry(tmp_path / "reg")
    reg.save("a", policy, {"task": "multigoal"}, np.zeros((4, 2), np.float32))
    before = _stored(reg)

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    if where == "weights":
        monkeypatch.setattr(policy_folder, "save_file", full)
    elif where == "card":
        import composable_sql.storage.registry as registry

        monkeypatch.setattr(registry, "_set_card_version", full)
    else:
        import composable_sql.storage.registry as registry

        monkeypatch.setattr(registry, "_write_marker", full)
    with pytest.raises(CsqlError) as err:
        reg.save("a", policy, {"task": "multigoal"}, np.zeros((4, 2), np.float32))
    msg = str(err.value)
    assert "\n" not in msg and msg == (f"could not save 'a' in the registry {reg.root} (No space left on device); "
                                       "nothing was stored")
    assert _stored(reg) == before and [e.ref for e in reg.entries()] == ["a@1"]
    assert not [p for p in reg.root.iterdir() if ".tmp-" in p.name]  # the temp folder is cleaned
    monkeypatch.undo()
    assert reg.save("a", policy, {"task": "multigoal"}).version == 2  # and the next save works


def test_a_full_disk_during_the_save_of_csql_train_is_one_line(tmp_path, monkeypatch):
    root = tmp_path / "reg"

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(policy_folder, "save_file", full)
    res = runner.invoke(app, [*TRAIN[:4], "60", *TRAIN[5:], "--registry", str(root)])
    assert res.exit_code == 1, res.output
    assert res.stderr.strip().splitlines()[-1] == (f"error: could not save 'multigoal' in the registry {root} "
                                                   "(No space left on device); nothing was stored")
    assert Registry(root).entries() == [] and not [p for p in root.iterdir() if ".tmp-" in p.name]


def test_a_read_only_registry_root_during_a_save_is_one_line_and_damages_nothing(tmp_path, monkeypatch, policy):
    """A root remounted read-only after the run started (the CLI checks it is writable before the run)."""
    reg = Registry(tmp_path / "reg")
    reg.save("a", policy, {"task": "multigoal"})
    before = _stored(reg)
    real_mkdir = Path.mkdir

    def read_only(self, *args, **kwargs):
        if self.parent == reg.root and ".tmp-" in self.name:  # the save's temp folder
            raise OSError(errno.EROFS, "Read-only file system", str(self))
        return real_mkdir(self, *args, **kwargs)

    monkeypatch.setattr(Path, "mkdir", read_only)
    with pytest.raises(CsqlError, match=r"could not save 'a' in the registry .* \(Read-only file system: .*\.tmp-"):
        reg.save("a", policy, {"task": "multigoal"})
    assert _stored(reg) == before and not [p for p in reg.root.iterdir() if ".tmp-" in p.name]


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root writes into read-only folders")
def test_a_really_read_only_registry_root_is_one_line(tmp_path, policy):
    reg = Registry(tmp_path / "reg")
    reg.save("a", policy, {"task": "multigoal"})
    before = _stored(reg)
    reg.root.chmod(0o555)
    try:
        with pytest.raises(CsqlError, match="could not save 'a' in the registry"):
            reg.save("a", policy, {"task": "multigoal"})
    finally:
        reg.root.chmod(0o755)
    assert _stored(reg) == before
