"""The plain math inside the benchmarks (no training): what their JSON numbers mean."""

from __future__ import annotations

import numpy as np
import pytest

from bench.explore_paths import direction_concentration
from bench.finetune import curve_stats, parse_tasks


def test_concentration_is_one_for_a_single_direction_and_near_zero_for_opposite_pairs():
    starts = np.zeros((4, 3))
    same = np.array([[1.0, 0, 0], [2.0, 0, 0], [0.5, 0, 0], [3.0, 0, 0]])  # lengths differ, direction does not
    assert direction_concentration(starts, same) == pytest.approx(1.0)
    spread = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 2.0, 0], [0, -2.0, 0]])
    assert direction_concentration(starts, spread) == pytest.approx(0.0, abs=1e-12)
    two = np.array([[1.0, 0, 0], [0, 1.0, 0]])  # 90 degrees apart: ||(1/2, 1/2)|| = 1/sqrt(2)
    assert direction_concentration(np.zeros((2, 3)), two) == pytest.approx(2**-0.5)


def test_curve_stats_first_hit_final_and_auc():
    curve = [{"step": s, "success_rate": r} for s, r in ((1000, 0.1), (2000, 0.8), (3000, 0.6))]
    out = curve_stats(curve)
    assert out["steps_to_threshold"] == 2000
    assert out["final_success"] == 0.6
    assert out["auc"] == pytest.approx(0.5)
    assert curve_stats([{"step": 1000, "success_rate": 0.79}])["steps_to_threshold"] is None


def test_finetune_tasks_option_parses_and_refuses_bad_families_and_tasks():
    assert parse_tasks(["metaworld=mw/drawer-close-v3, mw/push-v3,mw/drawer-close-v3"], ["metaworld"]) == \
        {"metaworld": ("mw/drawer-close-v3", "mw/push-v3")}
    assert parse_tasks([], ["metaworld"]) == {}
    for item, families, message in (("metaworld", ["metaworld"], "takes FAMILY=T1,T2"),
                                    ("robosuite=reach-right", ["metaworld"], "not a pretrained family"),
                                    ("compose=reach-left", ["compose"], "not a pretrained family"),
                                    ("metaworld=mw/nope-v3", ["metaworld"], "unknown Meta-World task"),
                                    ("metaworld=mw-explore", ["metaworld"], "is the pretraining task")):
        with pytest.raises(SystemExit, match=message):
            parse_tasks([item], families)
    with pytest.raises(SystemExit, match="metaworld given twice"):
        parse_tasks(["metaworld=mw/push-v3", "metaworld=mw/reach-v3"], ["metaworld"])


def test_swimmer_crossing_steps_come_from_the_path_and_the_evaluation_curve():
    import bench.swimmer as bs

    assert bs.first_crossing_step(np.array([0.0, 1.0, 1.5, 2.0, 1.0]), 1.5) == 2  # x_2 first reaches the line
    assert bs.first_crossing_step(np.array([1.6, 1.0, 1.4]), 1.5) is None  # the reset state is not a step
    curve = [{"step": 100, "crossed_fraction": 0.0}, {"step": 200, "crossed_fraction": 0.2},
             {"step": 300, "crossed_fraction": 0.0}]
    assert bs.first_crossed_eval_step(curve) == 200
    assert bs.first_crossed_eval_step(curve[:1]) is None


def test_swimmer_summary_is_over_seeds_of_each_algo():
    import bench.swimmer as bs

    rows = [{"algo": "sql", "seed": s, "direction": d, "crossed": c, "mean_final_x_displacement": x,
             "first_crossed_eval_step": None} for s, d, c, x in
            ((0, "forward", True, 2.0), (1, "backward", False, -1.0), (2, "forward", False, 0.5))]
    out = bs.summarize(rows)["sql"]
    assert out["forward"]["mean"] == pytest.approx(2 / 3) and out["crossed"]["mean"] == pytest.approx(1 / 3)
    assert out["forward_and_crossed"]["n"] == 3 and out["forward_and_crossed"]["mean"] == pytest.approx(1 / 3)
    assert out["mean_final_x_displacement"]["mean"] == pytest.approx(0.5)
    assert out["mean_final_x_displacement"]["ci_low"] >= -1.0 and out["mean_final_x_displacement"]["ci_high"] <= 2.0


def test_multigoal_report_reads_the_first_evaluation_with_all_four_goals():
    import bench.multigoal as mg

    curve = [{"step": s, "train_wall_s": w, "goals_reached": g, "success_rate": 0.5, "mean_return": 1.0,
              "goal_counts": {"+x": g}} for s, w, g in ((500, 1.0, 2), (1000, 2.04, 4), (1500, 3.0, 3))]
    run = {"key": "k", "algo": "sql", "seed": 0, "entry": "e@1", "curve": curve}
    row = mg.analyse_run(run)
    assert row["first_step_all_four"] == 1000 and row["first_train_wall_s_all_four"] == 2.0
    assert row["goals_reached"] == 3 and row["goal_counts"] == {"+x": 3}
    never = mg.analyse_run({**run, "seed": 1, "curve": curve[:1]})
    assert never["first_step_all_four"] is None
    out = mg.summarize([row, never])["sql"]
    assert out["seeds_all_four_goals"] == 0 and out["first_step_all_four_per_seed"] == [1000, None]
    assert out["first_step_all_four_reached_seeds"]["n"] == 1  # over the seeds that reached all four
    assert mg.summarize([never])["sql"]["first_step_all_four_reached_seeds"] is None


def test_explore_paths_labels_and_summary_per_setting():
    import bench.explore_paths as ep

    assert ep.policy_label({"algo": "sql", "grid": {"alpha": "1.0"}}) == "SQL alpha=1"
    assert ep.policy_label({"algo": "ddpg", "grid": {}}) == "DDPG"
    rows = [{"label": "DDPG", "seed": s, "concentration_R": r, "mean_final_distance": 0.5, "mean_return": 10.0}
            for s, r in ((0, 0.9), (1, 0.7))]
    out = ep.summarize(rows)["DDPG"]
    assert out["concentration_R"]["mean"] == pytest.approx(0.8) and out["concentration_R_per_seed"] == [0.9, 0.7]
    assert out["seeds"] == [0, 1] and out["mean_return"]["n"] == 2


def test_compose_arm_summary_is_over_seeds_with_scipys_bootstrap_and_iqm():
    from scipy.stats import bootstrap, trim_mean

    import bench.compose_arm as ca

    rng = np.random.default_rng(3)
    rates = rng.uniform(0.6, 1.0, size=7)
    seeds = [{"seed": i, "wall_s": dict.fromkeys(ca.STEPS, 10.0),
              "eval": {k: {"reached_without_collision_rate": float(r), "collision_rate": 0.0, "success_rate": 0.5,
                           "greedy": 64 if k == "eval" else 0, "episodes": 100} for k in ("eval", "eval sampled")}}
             for i, r in enumerate(rates)]
    out = ca.summarize(seeds)["eval"]
    got = out["reached_without_collision_rate"]
    assert got["mean"] == pytest.approx(rates.mean()) and got["iqm"] == pytest.approx(trim_mean(rates, 0.25))
    ref = bootstrap((rates,), np.mean, method="percentile", n_resamples=10_000, random_state=np.random.default_rng(9))
    assert got["ci95"][0] == pytest.approx(ref.confidence_interval.low, abs=0.01)
    assert got["ci95"][1] == pytest.approx(ref.confidence_interval.high, abs=0.01)
    assert out["seeds_below_0.90"] == int((rates < 0.9).sum()) and out["greedy"] == 64
    assert out["goal_met"] == bool(rates.mean() >= 0.9)
    assert ca.summarize(seeds)["wall_s_mean"]["four used-by commands"] == 40.0


def test_finetune_measures_censor_misses_at_the_budget_and_check_the_half_rule():
    from bench.finetune import measures

    def run(init, seed, hit):
        curve = [{"step": s, "success_rate": 1.0 if hit is not None and s >= hit else 0.0}
                 for s in range(1000, 7000, 1000)]
        return {"task": "t", "setting": f"sql init={init}", "grid": {"init": init}, "seed": seed, "steps": 6000,
                "curve": curve}

    names = {"pre@1": "maxent", "scratch": "scratch"}
    runs = [run("pre@1", 0, 1000), run("pre@1", 1, 2000), run("scratch", 0, None), run("scratch", 1, 4000)]
    m = measures(runs, names, 500)["t"]
    assert m["scratch"]["steps_to_threshold"] == [None, 4000] and m["scratch"]["reached_threshold"] == 1
    assert m["scratch"]["steps_to_threshold_censored"]["mean"] == 5000  # (6000 + 4000) / 2
    assert m["maxent"]["steps_to_threshold_censored"]["mean"] == 1500
    assert m["maxent"]["auc"]["mean"] == pytest.approx((1.0 + 5 / 6) / 2)
    assert m["maxent_at_most_half_of_scratch"] is True
    runs[1] = run("pre@1", 1, None)  # one MaxEnt seed that never got there fails the rule
    assert measures(runs, names, 500)["t"]["maxent_at_most_half_of_scratch"] is False


def test_finetune_bench_refuses_an_unknown_family_before_anything_runs(monkeypatch, tmp_path):
    import bench.finetune as ft

    monkeypatch.setattr("sys.argv", ["finetune.py", "--families", "metaworld,nope", "--work", str(tmp_path)])
    with pytest.raises(SystemExit, match="unknown family 'nope'; known: "):
        ft.main()
    assert list(tmp_path.iterdir()) == []


def test_finetune_bench_refuses_a_bad_set_before_any_run(monkeypatch, tmp_path):
    import bench.finetune as ft

    for bad, why in (("reward_center=-1", "reward_center=-1.0: must be in"), ("no_such=1", "no_such"),
                     ("hidden=64,64", "--set hidden: a fine-tuning trial's networks come from its init")):
        monkeypatch.setattr("sys.argv", ["finetune.py", "--families", "robosuite", "--set", bad,
                                         "--work", str(tmp_path / "w")])
        with pytest.raises(SystemExit, match=why):
            ft.main()  # before the pretraining sweep: nothing is written
        assert not (tmp_path / "w").exists()


def test_ant_maze_first_success_censoring_and_the_claims_verdict():
    import bench.ant_maze as am

    def run(init, seed, hit, steps=6000):
        curve = [{"step": s, "success_rate": 0.4 if hit is not None and s >= hit else 0.0,
                  "final_goal_distance": 1.0 if hit is not None and s >= hit else 5.0} for s in range(1000, 7000, 1000)]
        return {"task": "ant-hallway", "setting": init, "grid": {"init": init}, "seed": seed, "steps": steps,
                "curve": curve}

    assert am.first_success_step(run("x", 0, 3000)["curve"]) == 3000
    assert am.first_success_step(run("x", 0, None)["curve"]) is None
    names = {"sql@1": "maxent", "ddpg@1": "ddpg", "scratch": "scratch"}
    runs = [run("sql@1", s, 1000) for s in range(3)] + [run("ddpg@1", s, 4000) for s in range(3)] + \
        [run("scratch", 0, None), run("scratch", 1, 5000), run("scratch", 2, 3000)]
    m = am.measures(runs, names)["ant-hallway"]
    assert m["scratch"]["first_success_step"] == [None, 5000, 3000] and m["scratch"]["reached"] == 2
    assert m["scratch"]["first_success_censored"]["mean"] == pytest.approx((6000 + 5000 + 3000) / 3)
    assert m["maxent"]["final_goal_distance"]["mean"] == 1.0
    assert m["scratch"]["final_goal_distance"]["mean"] == pytest.approx((5 + 1 + 1) / 3)
    assert m["maxent_minus"]["ddpg"]["mean"] == -3000
    assert m["claim"] == "met"  # every paired difference below zero on every seed
    runs[0] = run("sql@1", 0, None)  # one SQL seed without a success: ahead on the means, not on every seed
    assert am.measures(runs, names)["ant-hallway"]["claim"] == "ahead, not separated"
    runs = [run("sql@1", s, 5000) for s in range(3)] + runs[3:]
    assert am.measures(runs, names)["ant-hallway"]["claim"] == "not met"
