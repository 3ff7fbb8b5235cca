"""csql plot on continuous tasks other than multigoal: the plain helpers, and a figure from a tiny policy."""

from __future__ import annotations

import json

import numpy as np
from typer.testing import CliRunner

from composable_sql.cli.main import app
from composable_sql.figures.continuous import curve_points, episode_outcome, plot_continuous
from composable_sql.storage.policy_folder import load_policy
from composable_sql.tasks import make_env
from tests.helpers import TINY_SQL

runner = CliRunner()


def test_episode_outcome_puts_a_collision_before_success():
    assert episode_outcome(True, {"collided": True}) == "collided"
    assert episode_outcome(True, {"collided": False}) == "success"
    assert episode_outcome(False, {}) == "neither"


def test_curve_points_keeps_evaluation_rows_only():
    curve = [{"step": 100, "mean_return": -3.0, "success_rate": 0.5}, {"step": 200, "mean_return": -1.0},
             {"iteration": 5, "loss": 0.1}]  # a composed entry's sampler-fit row has no step / mean_return
    steps, success, returns = curve_points(curve)
    assert steps.tolist() == [100.0, 200.0] and returns.tolist() == [-3.0, -1.0]
    assert success[0] == 0.5 and np.isnan(success[1])
    assert all(len(a) == 0 for a in curve_points(None))


def test_plot_draws_a_point_task_policy_with_its_curve(tmp_path):
    out = tmp_path / "pt"
    res = runner.invoke(app, ["train", "--task", "point-reach-left", "--steps", "120", "--out", str(out), "--quiet",
                              "--eval-every", "60", "--eval-episodes", "2", "--set", "warmup_steps=50",
                              "--set", "learning_starts=50", *[f"--set={s}" for s in TINY_SQL]])
    assert res.exit_code == 0, res.output
    assert f"plot:     csql plot {out} --task point-reach-left -o {out}/plot.png" in res.stdout
    assert len(json.loads((out / "card.json").read_text())["curve"]) == 2
    png = tmp_path / "pt.png"
    res = runner.invoke(app, ["plot", str(out), "-o", str(png), "--episodes", "3", "--greedy", "4"])
    assert res.exit_code == 0, res.output
    assert png.read_bytes()[:4] == b"\x89PNG"
    res = runner.invoke(app, ["plot", str(out), "-o", str(tmp_path / "g.png"), "--greedy", "-1"])
    assert res.exit_code == 1 and "--greedy must be between 0 and 4096" in res.output
    policy, _ = load_policy(out)  # a card without a training curve (a composed entry's): the returns panel only
    drawn = plot_continuous(policy, make_env("point-reach-left"), tmp_path / "nocurve.png", episodes=2, curve=[])
    assert drawn.read_bytes()[:4] == b"\x89PNG"
