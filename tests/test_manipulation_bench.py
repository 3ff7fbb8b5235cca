"""bench/manipulation as a sweep definition (its trials, its report's wall times) and the SB3 SAC peer it runs."""

from __future__ import annotations

import sys
import tempfile

import pytest

import bench.manipulation as bm
from composable_sql.sweep.peers import eval_points, run_sb3, run_sb3_sac
from composable_sql.training.loop import TrainConfig


def test_peer_evaluates_where_the_training_loop_does():
    assert eval_points(TrainConfig(steps=50_000, eval_every=10_000)) == [10_000, 20_000, 30_000, 40_000, 50_000]
    assert eval_points(TrainConfig(steps=10_000, eval_every=4_000)) == [4_000, 8_000, 10_000]
    assert eval_points(TrainConfig(steps=700, eval_every=0)) == [700]


def test_sb3_sac_peer_gives_a_row_per_point_and_repeats_exactly(monkeypatch, tmp_path):
    pytest.importorskip("stable_baselines3")
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # where SB3's default logger would make its folder
    first = run_sb3_sac("multigoal", 0, [150, 300], 2, 1)
    assert not list(tmp_path.glob("SB3-*"))  # no SB3-<time> folder left behind
    again = run_sb3_sac("multigoal", 0, [150, 300], 2, 1)
    assert [c["step"] for c in first["curve"]] == [150, 300]
    assert set(first["curve"][0]) == {"step", "train_wall_s", "success_rate", "mean_return"}
    assert 0 < first["curve"][0]["train_wall_s"] < first["curve"][1]["train_wall_s"]
    # SB3 seeds its own RNGs and is evaluated deterministically on fixed episode seeds: the same numbers again
    assert [c["mean_return"] for c in first["curve"]] == [c["mean_return"] for c in again["curve"]]


def test_sb3_ddpg_peer_explores_with_noise_and_repeats_exactly():
    pytest.importorskip("stable_baselines3")
    first = run_sb3("sb3-ddpg", "multigoal", 0, [150, 300], 2, 1)
    again = run_sb3("sb3-ddpg", "multigoal", 0, [150, 300], 2, 1)
    assert [c["step"] for c in first["curve"]] == [150, 300]
    assert [c["mean_return"] for c in first["curve"]] == [c["mean_return"] for c in again["curve"]]
    other = run_sb3("sb3-sac", "multigoal", 0, [150, 300], 2, 1)
    assert [c["mean_return"] for c in first["curve"]] != [c["mean_return"] for c in other["curve"]]


def test_the_sweep_is_tasks_x_seeds_x_ours_and_sac_with_the_evaluation_asked_for(monkeypatch, capsys, tmp_path):
    monkeypatch.setattr(sys, "argv", ["manipulation.py", "--tasks", "mw/reach-v3,reach-left", "--seeds", "0-1",
                                      "--steps", "10000", "--eval-every", "5000", "--work", str(tmp_path),
                                      "--dry-run"])
    bm.main()
    lines = capsys.readouterr().out.splitlines()
    assert lines[-1].startswith("8 trials")
    trials = [ln.split(maxsplit=1)[1] for ln in lines if " | " in ln]
    assert trials[0] == "mw/reach-v3 | sql | seed 0" and trials[-1] == "reach-left | sb3-sac | seed 1"
    from composable_sql.sweep.plan import build_plan

    opts = bm.sweep_options(bm.argparse.Namespace(tasks="mw/reach-v3", seeds="3", steps=None, eval_every=None,
                                                  eval_episodes=20))
    opts.out = str(tmp_path / "sweep")
    plan = build_plan(opts)
    assert [(t.algo, t.steps, t.sets) for t in plan.trials] == [("sql", None, ("eval_episodes=20",)),
                                                                ("sb3-sac", None, ("eval_episodes=20",))]


@pytest.mark.parametrize("argv, message", [
    (["--tasks", "nope"], "error: unknown task 'nope'"),
    (["--eval-episodes", "0"], "eval_episodes=0: must be >= 1"),
    (["--greedy", "-1"], "error: --greedy must be between 0 and"),
])
def test_a_bad_input_is_one_line_and_nothing_runs(monkeypatch, tmp_path, argv, message):
    monkeypatch.setattr(sys, "argv", ["manipulation.py", *argv, "--work", str(tmp_path / "w"), "--dry-run"])
    with pytest.raises(SystemExit) as e:
        bm.main()
    assert message in str(e.value) and "\n" not in str(e.value)
    assert not (tmp_path / "w").exists()


def test_wall_times_are_per_budget_with_ours_over_the_baselines_on_shared_seeds():
    def run(setting: str, seed: int, walls: list[float]) -> dict:
        curve = [{"step": 10 * (i + 1), "train_wall_s": w, "success_rate": 0.0, "mean_return": 0.0}
                 for i, w in enumerate(walls)]
        return {"task": "t", "setting": setting, "algo": setting, "seed": seed, "curve": curve, "final": curve[-1]}

    runs = [run("sql", 0, [1.0, 2.0]), run("sql", 1, [3.0, 4.0]), run("sql", 2, [9.0, 9.0]),
            run("sb3-sac", 0, [2.0, 4.0]), run("sb3-sac", 1, [6.0, 8.0])]
    out = bm.wall_times({"runs": runs})["t"]
    ours = {r["step"]: r for r in out["sql"]}
    assert ours[20]["train_wall_s"]["mean"] == pytest.approx(5.0)  # all three seeds
    assert ours[20]["ratio_to_baseline"] == pytest.approx(3.0 / 6.0) and ours[20]["ratio_seeds"] == [0, 1]
    assert "ratio_to_baseline" not in out["sb3-sac"][0]
