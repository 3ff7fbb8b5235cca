"""Pre-filling a replay with another entry's stored transitions, relabelled (``csql train --prefill``)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from composable_sql.errors import CsqlError
from composable_sql.learners.replay import ReplayBuffer
from composable_sql.tasks import get_task, make_env
from composable_sql.training.prefill import check_prefill_run, relabelled
from tests.helpers import TINY_SQL

runner = CliRunner()
TINY = [x for s in TINY_SQL for x in ("--set", s)] + ["--set", "warmup_steps=50", "--set", "learning_starts=50"]


def _app():
    from composable_sql.cli.main import app

    return app


@pytest.mark.parametrize("task", ["reach-left", "avoid-obstacle", "push-forward", "explore",
                                  "reach-left+avoid-obstacle"])
def test_relabelled_rewards_are_the_env_rewards(task):
    """The task's reward recomputed from stored (obs, act, next_obs) rows equals what the env paid."""
    env = make_env(task)
    rng = np.random.default_rng(0)
    rows = {"obs": [], "act": [], "next_obs": [], "terminated": []}
    paid = []
    obs, _ = env.reset(seed=3)
    for _ in range(40):
        act = rng.uniform(-1, 1, 3).astype(np.float32)
        nxt, r, term, _, _ = env.step(act)
        for k, v in zip(rows, (obs, act, nxt, term), strict=True):
            rows[k].append(v)
        paid.append(r)
        obs = nxt
    out = relabelled({k: np.asarray(v) for k, v in rows.items()}, get_task(task))
    assert out["rew"].dtype == np.float32 and out["rew"].shape == (40,)
    assert np.abs(np.asarray(paid)).max() > 0.1  # the rewards are not all zero, so the comparison says something
    np.testing.assert_allclose(out["rew"], paid, rtol=1e-5, atol=1e-4)


def test_a_task_that_cannot_relabel_is_refused():
    with pytest.raises(CsqlError, match="cannot relabel"):
        relabelled({"obs": np.zeros((1, 2))}, get_task("multigoal"))


def test_prefilled_rows_are_one_step_windows_and_bootstrap():
    """Pre-filled rows are shuffled, not episodes: an n-step window that starts at one ends there; the TD target
    still bootstraps on them (terminated 0) and the env steps after them chain as usual."""
    buf = ReplayBuffer(2, 1, 100)
    buf.add_rows({"obs": np.zeros((3, 2)), "act": np.zeros((3, 1)), "rew": np.ones(3),
                  "next_obs": np.ones((3, 2)), "terminated": np.zeros(3)})
    for _ in range(3):
        buf.add(np.zeros(2), np.zeros(1), 2.0, np.zeros(2), False, False)
    rew, _, m = buf.n_step_window(np.arange(6), 3, 0.5)
    assert m.tolist() == [1, 1, 1, 3, 2, 1]
    assert rew.tolist() == [1.0, 1.0, 1.0, 2 + 1 + 0.5, 2 + 1, 2.0]
    batch = buf.sample(64, np.random.default_rng(0), torch.device("cpu"))
    assert batch["terminated"].sum() == 0


@pytest.fixture(scope="module")
def explore_registry(tmp_path_factory):
    reg = tmp_path_factory.mktemp("prefill-registry")
    res = runner.invoke(_app(), ["train", "--task", "explore", "--steps", "120", "--eval-episodes", "1",
                                 "--registry", str(reg), "--quiet", "--set", "state_sample=100", *TINY])
    assert res.exit_code == 0, res.output
    return reg


def test_train_with_prefill_records_the_source(explore_registry):
    reg = explore_registry
    res = runner.invoke(_app(), ["train", "--task", "avoid-obstacle", "--steps", "60", "--eval-episodes", "1",
                                 "--registry", str(reg), "--quiet", "--prefill", "explore", *TINY])
    assert res.exit_code == 0, res.output
    assert "pre-filled the replay with 100 transitions of explore@1 (task explore)" in res.stdout
    card = json.loads((reg / "avoid-obstacle" / "1" / "card.json").read_text())
    source = json.loads((reg / "explore" / "1" / "card.json").read_text())
    assert card["prefill"] == {"ref": "explore@1", "task": "explore", "transitions": 100, "env_steps": 120,
                               "transitions_sha256": source["files"]["replay_transitions.safetensors"]}
    assert card["train_steps"] == 60  # its own env steps only
    res = runner.invoke(_app(), ["registry", "show", "avoid-obstacle", "--registry", str(reg)])
    assert res.exit_code == 0 and "prefill" in res.stdout and "explore@1" in res.stdout, res.output


def test_an_unknown_prefill_source_is_one_line(explore_registry):
    res = runner.invoke(_app(), ["train", "--task", "avoid-obstacle", "--steps", "60", "--registry",
                                 str(explore_registry), "--quiet", "--prefill", "no-such-entry"])
    assert res.exit_code == 1 and "no-such-entry" in res.output and "Traceback" not in res.output, res.output
    assert res.output.startswith("error:") and len(res.output.strip().splitlines()) == 1


def test_prefill_with_resume_is_refused():
    from composable_sql.training.algos import train_on_task

    rows = {"obs": np.zeros((1, 12)), "act": np.zeros((1, 3)), "rew": np.zeros(1), "next_obs": np.zeros((1, 12)),
            "terminated": np.zeros(1)}
    with pytest.raises(CsqlError, match="already holds what was pre-filled"):
        train_on_task("avoid-obstacle", "sql", steps=10, prefill=rows, resume="x.ckpt")
    with pytest.raises(CsqlError, match="needs a continuous algo, not 'soft-q'"):
        check_prefill_run("discrete", "soft-q", None)


def test_prefill_from_other_spaces_or_a_task_that_cannot_relabel_is_refused(explore_registry, tmp_path):
    res = runner.invoke(_app(), ["train", "--task", "multigoal", "--steps", "60", "--registry", str(explore_registry),
                                 "--quiet", "--prefill", "explore"])
    assert res.exit_code == 1 and "cannot relabel" in res.output, res.output
    res = runner.invoke(_app(), ["train", "--task", "multigoal", "--steps", "60", "--out", str(tmp_path / "mg"),
                                 "--quiet", "--eval-episodes", "1", *TINY])
    assert res.exit_code == 0, res.output
    res = runner.invoke(_app(), ["train", "--task", "avoid-obstacle", "--steps", "60", "--registry",
                                 str(explore_registry), "--quiet", "--prefill", str(tmp_path / "mg")])
    assert res.exit_code == 1 and "does not fit this task" in res.output, res.output


@pytest.mark.parametrize(("task", "message"), [
    ("multigoal", "does not share 'avoid-obstacle''s dynamics"),
    ("no-such-task", "its task 'no-such-task' is not known here"),
])
def test_prefill_from_another_simulator_setup_is_refused(explore_registry, tmp_path, task, message):
    """Fitting spaces are not enough: a source whose card names a task of other dynamics (or an unknown task) is
    refused in one line, and nothing is trained or stored."""
    import shutil

    src = tmp_path / "src"
    shutil.copytree(explore_registry / "explore" / "1", src)
    card = json.loads((src / "card.json").read_text())
    (src / "card.json").write_text(json.dumps({**card, "task": task}))
    before = sorted(p.name for p in explore_registry.iterdir())
    res = runner.invoke(_app(), ["train", "--task", "avoid-obstacle", "--steps", "60", "--registry",
                                 str(explore_registry), "--quiet", "--prefill", str(src), "--name", "dyn-check"])
    assert res.exit_code == 1 and message in res.output and "Traceback" not in res.output, res.output
    assert res.output.startswith("error:") and len(res.output.strip().splitlines()) == 1
    assert sorted(p.name for p in explore_registry.iterdir()) == before


def test_prefill_between_arm_family_tasks_and_their_combinations_shares_dynamics():
    from composable_sql.training.prefill import check_same_dynamics

    for source in ("explore", "reach-left", "push-forward", "reach-left+avoid-obstacle"):
        check_same_dynamics(source, get_task("avoid-obstacle"), "x")
        check_same_dynamics(source, get_task("reach-right+avoid-obstacle"), "x")
    with pytest.raises(CsqlError, match="dynamics"):
        check_same_dynamics("reach-left+multigoal", get_task("avoid-obstacle"), "x")
    with pytest.raises(CsqlError, match="names no task"):
        check_same_dynamics(None, get_task("avoid-obstacle"), "x")
