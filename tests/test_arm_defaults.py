"""The used-by commands on the arm take their measured defaults, and say so (tiny budgets, fixed seeds):

csql train --task reach-left / avoid-obstacle   -> pre-filled from the packaged arm exploration data
csql compose reach-left avoid-obstacle          -> the divergence correction fitted, the card acting greedily
csql eval reach-left+avoid-obstacle             -> best of 64 by energy, the card's acting mode
"""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from composable_sql.tasks.exploration_data import ARM_EXPLORE, load_exploration_data
from tests.helpers import TINY_SQL

pytestmark = pytest.mark.slow
runner = CliRunner()
TINY = [x for s in TINY_SQL for x in ("--set", s)] + ["--set", "warmup_steps=50", "--set", "learning_starts=50"]
COMBINED = "reach-left+avoid-obstacle"
COMPOSE_TINY = ["--fit-steps", "3", "--eval-episodes", "1", "--bound-iterations", "1", "--correction-iterations", "1"]


def _app():
    from composable_sql.cli.main import app

    return app


def _card(reg, name: str, version: int = 1) -> dict:
    return json.loads((reg / name / str(version) / "card.json").read_text())


@pytest.fixture(scope="module")
def used_by(tmp_path_factory):
    """The four commands with no flags but tiny budgets and a registry of their own; their outputs."""
    reg = tmp_path_factory.mktemp("defaults-registry")
    printed = {}
    for task in ("reach-left", "avoid-obstacle"):
        res = runner.invoke(_app(), ["train", "--task", task, "--steps", "120", "--eval-episodes", "1", "--registry",
                                     str(reg), "--quiet", *TINY])
        assert res.exit_code == 0, res.output
        printed[task] = res.stdout
    res = runner.invoke(_app(), ["compose", "reach-left", "avoid-obstacle", "--registry", str(reg), *COMPOSE_TINY])
    assert res.exit_code == 0, res.output
    printed["compose"] = res.stdout
    res = runner.invoke(_app(), ["eval", COMBINED, "--task", COMBINED, "--registry", str(reg), "--episodes", "1"])
    assert res.exit_code == 0, res.output
    printed["eval"] = res.stdout
    return reg, printed


def test_arm_training_is_prefilled_from_the_packaged_exploration_data_and_says_so(used_by):
    reg, printed = used_by
    data, made = load_exploration_data(ARM_EXPLORE)
    n = len(data["obs"])
    assert made["task"] == "explore" and n == made["env_steps"] == made["transitions"]
    for task in ("reach-left", "avoid-obstacle"):
        assert f"pre-filled the replay with {n} transitions of the packaged {ARM_EXPLORE} data" in printed[task]
        assert "--no-prefill" in printed[task]
        record = _card(reg, task)["prefill"]
        assert record["ref"] == f"packaged:{ARM_EXPLORE}" and record["transitions"] == n
        assert record["transitions_sha256"] == made["sha256"]
        assert _card(reg, task)["train_steps"] == 120  # the budget counts this run's own env steps only


def test_compose_fits_the_correction_and_records_greedy_acting_by_default(used_by):
    reg, printed = used_by
    card = _card(reg, COMBINED)
    parents = [_card(reg, t) for t in ("reach-left", "avoid-obstacle")]
    n_trans = sum(120 + p["prefill"]["transitions"] for p in parents)  # each parent stores its whole replay here
    assert card["correction"] is not None and card["correction"]["transitions"] == n_trans
    assert f"C fitted on {n_trans} transitions" in printed["compose"]
    assert card["fit"]["steps_before_correction"] == 3
    assert card["acting"] == {"greedy": 64} and card["metrics"]["greedy"] == 64
    assert "acting" in printed["compose"] and "best of 64 per sampler by energy" in printed["compose"]


def test_eval_acts_in_the_cards_mode_unless_told(used_by):
    reg, printed = used_by
    assert "acting greedily: best of 64 per sampler by energy" in printed["eval"]
    for flags, want in (([], 64), (["--greedy", "0"], 0), (["--greedy", "8"], 8)):
        res = runner.invoke(_app(), ["eval", COMBINED, "--task", COMBINED, "--registry", str(reg), "--episodes", "1",
                                     "--json", *flags])
        assert res.exit_code == 0, res.output
        assert json.loads(res.stdout)["greedy"] == want
    trained = runner.invoke(_app(), ["eval", "reach-left", "--registry", str(reg), "--episodes", "1", "--json"])
    assert trained.exit_code == 0 and json.loads(trained.stdout)["greedy"] == 0  # a trained entry samples


def test_each_default_has_a_flag_that_turns_it_off(used_by, tmp_path):
    reg, _ = used_by
    res = runner.invoke(_app(), ["train", "--task", "avoid-obstacle", "--steps", "60", "--eval-episodes", "1",
                                 "--registry", str(reg), "--quiet", "--no-prefill", "--name", "avoid-bare", *TINY])
    assert res.exit_code == 0, res.output
    assert "pre-filled" not in res.stdout and "prefill" not in _card(reg, "avoid-bare")
    res = runner.invoke(_app(), ["compose", "reach-left", "avoid-obstacle", "--registry", str(reg), "--no-correct",
                                 "--name", "plain-sum", *COMPOSE_TINY])
    assert res.exit_code == 0, res.output
    assert _card(reg, "plain-sum")["correction"] is None and "C fitted" not in res.stdout
    res = runner.invoke(_app(), ["train", "--task", "reach-left", "--registry", str(reg), "--prefill", "avoid-bare",
                                 "--no-prefill"])
    assert res.exit_code == 1 and res.stderr.startswith("error:") and "not both" in res.stderr
    assert sorted(p.name for p in reg.iterdir() if not p.name.startswith(".")) == sorted(
        ["reach-left", "avoid-obstacle", COMBINED, "avoid-bare", "plain-sum"])  # the refusal stored nothing


def test_a_parent_without_transitions_composes_without_the_correction_and_says_why(used_by):
    reg, _ = used_by
    res = runner.invoke(_app(), ["train", "--task", "reach-left", "--steps", "60", "--eval-episodes", "1",
                                 "--registry", str(reg), "--quiet", "--name", "reach-nosample", "--set",
                                 "state_sample=0", *TINY])
    assert res.exit_code == 0, res.output
    res = runner.invoke(_app(), ["compose", "reach-nosample", "avoid-obstacle", "--registry", str(reg),
                                 "--name", "no-correction", "--fit-steps", "0", "--eval-episodes", "0",
                                 "--no-bounds"])
    assert res.exit_code == 0, res.output
    card = _card(reg, "no-correction")
    assert card["correction"] is None
    assert any("no divergence correction" in n and "reach-nosample" in n for n in card["notes"])
    res = runner.invoke(_app(), ["compose", "reach-nosample", "avoid-obstacle", "--registry", str(reg),
                                 "--name", "forced", "--fit-steps", "0", "--correct"])
    assert res.exit_code == 1 and "transition sample" in res.stderr


def test_weights_that_do_not_sum_to_one_compose_without_the_correction_and_say_why(used_by):
    reg, _ = used_by
    res = runner.invoke(_app(), ["compose", "reach-left", "avoid-obstacle", "--registry", str(reg), "--weights", "1,1",
                                 "--name", "summed", "--fit-steps", "0", "--eval-episodes", "0", "--no-bounds"])
    assert res.exit_code == 0, res.output
    card = _card(reg, "summed")
    assert card["correction"] is None and "the weights sum to 2, not 1" in " ".join(card["notes"])
