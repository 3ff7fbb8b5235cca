"""The issue-5 user path through the CLI on the robot arm, tiny and fixed-seed:

csql train --task reach-left / avoid-obstacle -> csql compose reach-left avoid-obstacle ->
csql eval / csql rollout on reach-left+avoid-obstacle, the recording read back.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
import rerun.dataframe as rdf
from typer.testing import CliRunner

from composable_sql.tasks import get_task
from tests.helpers import TINY_SQL

runner = CliRunner()
GOLDEN = Path(__file__).parent / "golden" / "registry" / "golden-multigoal" / "1"
TINY = [x for s in TINY_SQL for x in ("--set", s)] + ["--set", "warmup_steps=50", "--set", "learning_starts=50"]
HORIZON = get_task("reach-left").horizon


def _app():
    from composable_sql.cli.main import app

    return app


@pytest.fixture
def strict_rerun():
    """Rerun warnings are errors inside the test, and only there (as tests/test_recording.py's fixture)."""
    rr.set_strict_mode(True)
    yield
    rr.set_strict_mode(False)


@pytest.fixture(scope="module")
def arm_registry(tmp_path_factory):
    """Two tiny trained entries (150 env steps each, one evaluation episode) in a fresh registry."""
    reg = tmp_path_factory.mktemp("arm-registry")
    for task in ("reach-left", "avoid-obstacle"):
        res = runner.invoke(_app(), ["train", "--task", task, "--steps", "150", "--eval-episodes", "1",
                                     "--registry", str(reg), "--quiet", *TINY])
        assert res.exit_code == 0, res.output
        assert "csql eval" in res.stdout
        assert f"watch:    csql rollout {reg / task / '1'} --task {task}" in res.stdout  # how to look at it
        assert f"plot:     csql plot {reg / task / '1'} --task {task} -o {task}-v1.png" in res.stdout
    return reg


def test_train_saves_entries_with_the_task_card(arm_registry):
    for task in ("reach-left", "avoid-obstacle"):
        card = json.loads((arm_registry / task / "1" / "card.json").read_text())
        assert card["task"] == task and card["kind"] == "trained" and card["train_steps"] == 150
        assert card["observation_space"]["shape"] == [12] and card["action_space"]["shape"] == [3]
        assert "collision_rate" in card["metrics"]


def test_compose_then_rollout_on_the_combined_task_writes_a_readable_recording(arm_registry, tmp_path, strict_rerun):
    res = runner.invoke(_app(), ["compose", "reach-left", "avoid-obstacle", "--registry", str(arm_registry),
                                 "--fit-steps", "5", "--eval-episodes", "1", "--bound-iterations", "1"])
    assert res.exit_code == 0, res.output
    composed = arm_registry / "reach-left+avoid-obstacle" / "1"
    card = json.loads((composed / "card.json").read_text())
    assert card["kind"] == "composed" and card["task"] == "reach-left+avoid-obstacle"
    assert [p["task"] for p in card["parents"]] == ["reach-left", "avoid-obstacle"]

    rrd = tmp_path / "composed.rrd"
    res = runner.invoke(_app(), ["rollout", str(composed), "--task", "reach-left+avoid-obstacle", "--rrd", str(rrd),
                                 "--divergence-every", "25"])
    assert res.exit_code == 0, res.output
    rec = rdf.load_recording(str(rrd))
    paths = {c.entity_path for c in rec.schema().component_columns()}
    assert "/reward/total" in paths and any(p.startswith("/value/q_parts/") for p in paths)
    assert sum(p.startswith("/world/bodies/") for p in paths) > 10  # the arm scene (of the first constituent)
    assert {"/world/markers/obstacle", "/world/markers/target"} <= paths
    table = rec.view(index="step", contents="/reward/total").select().read_all()
    assert table.num_rows == HORIZON  # one row per env step of the single episode
    col = next(n for n in table.column_names if n.startswith("/reward/total"))
    values = np.concatenate([np.asarray(v, float).ravel() for v in table.column(col).to_pylist()])
    assert np.isfinite(values).all()


def test_plot_draws_arm_paths_on_the_combined_task(arm_registry, tmp_path):
    png = tmp_path / "reach.png"
    res = runner.invoke(_app(), ["plot", "reach-left", "--registry", str(arm_registry), "--task",
                                 "reach-left+avoid-obstacle", "-o", str(png), "--episodes", "2", "--greedy", "4"])
    assert res.exit_code == 0, res.output
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_a_policy_of_other_spaces_is_refused_on_an_arm_task(tmp_path):
    for cmd in (["eval", str(GOLDEN), "--task", "reach-left"],
                ["rollout", str(GOLDEN), "--task", "reach-left", "--rrd", str(tmp_path / "x.rrd")]):
        res = runner.invoke(_app(), cmd)
        assert res.exit_code == 1, res.output
        assert res.stderr.startswith("error:") and len(res.stderr.strip().splitlines()) == 1
        assert "observation space" in res.stderr
    assert not (tmp_path / "x.rrd").exists()
