"""The plain math inside the benchmarks (no training): what their JSON numbers mean."""

from __future__ import annotations

import numpy as np
import pytest

from bench.explore_paths import direction_concentration
from bench.finetune import check_sets, curve_stats, parse_tasks, read_partial, summarize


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


def test_summarize_censors_misses_at_the_budget_and_checks_the_half_rule():
    def run(init, seed, hit):
        return {"task": "t", "init": init, "seed": seed, "steps_to_threshold": hit, "final_success": 1.0, "auc": 0.5}

    runs = [run("maxent", 0, 1000), run("maxent", 1, 2000), run("scratch", 0, None), run("scratch", 1, 4000)]
    s = summarize(runs, {"t": 6000})["t"]
    assert s["scratch"]["steps_to_threshold_mean_censored"] == 5000  # (6000 + 4000) / 2
    assert s["maxent"]["steps_to_threshold_mean_censored"] == 1500
    assert s["maxent_at_most_half_of_scratch"] is True
    runs[1] = run("maxent", 1, None)  # one MaxEnt seed that never got there fails the rule
    assert summarize(runs, {"t": 6000})["t"]["maxent_at_most_half_of_scratch"] is False


def test_read_partial_keeps_the_last_row_per_run_and_per_pretrained_policy(tmp_path):
    import json

    rows = [{"pretrained": {"family": "f", "algo": "sql", "path": "a"}},
            {"task": "t", "init": "maxent", "seed": 0, "auc": 0.1},
            {"task": "t", "init": "maxent", "seed": 0, "auc": 0.7},
            {"task": "t", "init": "scratch", "seed": 0, "auc": 0.2},
            {"pretrained": {"family": "f", "algo": "sql", "path": "b"}}]
    path = tmp_path / "x.partial.jsonl"
    path.write_text("\n".join(json.dumps(r) for r in rows) + "\n\n")
    pre, runs = read_partial(str(path))
    assert [p["path"] for p in pre] == ["b"]
    assert sorted((r["init"], r["auc"]) for r in runs) == [("maxent", 0.7), ("scratch", 0.2)]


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


def test_finetune_bench_refuses_an_unknown_family_before_anything_runs(monkeypatch, tmp_path):
    import bench.finetune as ft

    monkeypatch.setattr("sys.argv", ["finetune.py", "--families", "metaworld,nope", "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="unknown family 'nope'; known: "):
        ft.main()
    assert list(tmp_path.iterdir()) == []


def test_manipulation_sql_variants_are_valid_configs_of_our_learner():
    from bench.manipulation import SQL_VARIANTS
    from composable_sql.algos import prepare

    _, _, cfg, _, _ = prepare("reach-left", "sql", overrides=SQL_VARIANTS["sql-h256"])
    assert cfg.hidden == (256, 256) and cfg.batch_size == 256
    _, _, default, _, _ = prepare("reach-left", "sql", overrides=SQL_VARIANTS["sql"])
    assert default.hidden != cfg.hidden
    _, _, big, _, _ = prepare("mw/reach-v3", "sql", overrides=SQL_VARIANTS["sql-h256"])
    assert big.hidden == (256, 256) and big.target_tau == 0.005  # task defaults kept
    for sets in SQL_VARIANTS.values():  # every variant is a valid --set list (none names a removed option)
        prepare("mw/reach-v3", "sql", overrides=sets)


def test_manipulation_both_modes_and_greedy_add_their_evaluations_to_every_point(monkeypatch):
    import bench.manipulation as bm
    from tests.helpers import TINY_SQL

    # a tiny variant that acts with its sampler and updates from step 10, so the second evaluation
    # would show in the sampled numbers if it touched the learner's noise or networks
    monkeypatch.setitem(bm.SQL_VARIANTS, "tiny", [*TINY_SQL, "warmup_steps=10", "learning_starts=10"])
    row = bm.run_ours("multigoal", 0, [30, 60], 2, 1, "tiny", both_modes=True, greedy=8)
    assert [c["step"] for c in row["curve"]] == [30, 60]
    assert all(c["other_mode"] == "deterministic" and 0 <= c["other_success_rate"] <= 1 for c in row["curve"])
    assert all(c["greedy_n"] == 8 and 0 <= c["greedy_success_rate"] <= 1 for c in row["curve"])
    plain = bm.run_ours("multigoal", 0, [30, 60], 2, 1, "tiny")
    assert "other_success_rate" not in plain["curve"][0] and "greedy_success_rate" not in plain["curve"][0]
    # the extra evaluations leave training alone: the sampled-mode numbers are the same
    assert [c["mean_return"] for c in plain["curve"]] == [c["mean_return"] for c in row["curve"]]
    # and they are other evaluations: xi = 0 and best-of-8 act differently from the sampled policy
    sampled, xi0 = ([c[k] for c in row["curve"]] for k in ("mean_return", "other_mean_return"))
    assert xi0 != sampled
    assert [c["greedy_mean_return"] for c in row["curve"]] not in (sampled, xi0)
    table = bm.summary([row])["multigoal"]["tiny"]
    assert table["other_mode"] == "deterministic" and len(table["other_success_mean"]) == 2
    assert table["greedy_n"] == 8 and len(table["greedy_return_mean"]) == 2
    assert "other_mode" not in bm.summary([plain])["multigoal"]["tiny"]
    assert "greedy_n" not in bm.summary([plain])["multigoal"]["tiny"]


def test_manipulation_variants_parse_and_bad_specs_are_refused():
    import bench.manipulation as bm

    got = bm.parse_variants(["sql-a1:alpha=1.0", "sql-n3: alpha=1.0; n_step=3 ;"])
    assert got == {"sql-a1": ["alpha=1.0"], "sql-n3": ["alpha=1.0", "n_step=3"]}
    for bad in ["sql-a1", "sql-a1:", "sql-a1:alpha", ":alpha=1", "sql:alpha=1", "a,b:alpha=1"]:
        with pytest.raises(ValueError, match="--variant"):
            bm.parse_variants([bad])
    with pytest.raises(ValueError, match="taken"):
        bm.parse_variants(["x:alpha=1", "x:alpha=2"])


def test_manipulation_a_bad_variant_setting_stops_before_any_run(monkeypatch, capsys):
    import sys

    import bench.manipulation as bm

    monkeypatch.setattr(sys, "argv", ["manipulation.py", "--tasks", "multigoal", "--variant", "x:alpha=-1",
                                      "--learners", "x", "--name", "never_written"])
    with pytest.raises(SystemExit) as e:
        bm.main()
    assert e.value.code == 2 and "--variant x: alpha must be > 0" in capsys.readouterr().err
    assert not (bm.RESULTS / "never_written.partial.jsonl").exists()


def test_manipulation_merge_selects_relabels_and_refuses_a_seed_twice(monkeypatch, tmp_path):
    import json

    import bench.manipulation as bm

    def row(learner: str, seed: int, success: float) -> dict:
        return {"learner": learner, "task": "t", "seed": seed,
                "curve": [{"step": 10, "success_rate": success, "mean_return": 1.0, "train_wall_s": 2.0}]}

    monkeypatch.setattr(bm, "RESULTS", tmp_path)
    monkeypatch.setattr(bm, "plot", lambda runs, path: None)
    monkeypatch.setattr(bm, "write_json", lambda name, payload: (tmp_path / f"{name}.json").write_text(
        json.dumps(payload)) and tmp_path / f"{name}.json")
    base = {"command": "c", "machine": {}, "wall_s": 1.0, "config": {}}
    (tmp_path / "a.json").write_text(json.dumps({**base, "runs": [row("sql-x", 0, 1.0), row("sac", 0, 0.0),
                                                                  row("sql", 0, 0.9)]}))
    (tmp_path / "b.json").write_text(json.dumps({**base, "runs": [row("sql", 1, 0.0), row("sac", 1, 1.0)]}))
    assert bm.parse_part("a:sql-x=sql+sac") == ("a", {"sql-x": "sql", "sac": "sac"})
    assert bm.parse_part("a") == ("a", None)
    bm.merge(["a:sql-x=sql+sac", "b"], "m")
    out = json.loads((tmp_path / "m.json").read_text())
    assert sorted((r["learner"], r["seed"]) for r in out["runs"]) == [("sac", 0), ("sac", 1), ("sql", 0), ("sql", 1)]
    assert out["summary"]["t"]["sql"]["success_mean"] == [0.5]  # sql-x's 1.0 and b's 0.0; a's own sql dropped
    with pytest.raises(SystemExit, match="sql on t seed 0 twice"):
        bm.merge(["a", "a:sql-x=sql"], "m2")
    with pytest.raises(SystemExit, match="has no runs of sqlx"):
        bm.merge(["a:sqlx=sql"], "m2")
    later = row("sql", 2, 1.0)
    later["curve"][0]["step"] = 20
    (tmp_path / "c.json").write_text(json.dumps({**base, "runs": [later]}))
    with pytest.raises(SystemExit, match="other evaluation points"):
        bm.merge(["b", "c"], "m2")
    assert not (tmp_path / "m2.json").exists()


def test_manipulation_merge_takes_a_merged_part_and_names_a_missing_one(monkeypatch, tmp_path):
    import json

    import bench.manipulation as bm

    run = {"learner": "sql", "task": "t", "seed": 0,
           "curve": [{"step": 10, "success_rate": 1.0, "mean_return": 1.0, "train_wall_s": 2.0}]}
    monkeypatch.setattr(bm, "RESULTS", tmp_path)
    monkeypatch.setattr(bm, "plot", lambda runs, path: None)
    monkeypatch.setattr(bm, "write_json", lambda name, payload: (tmp_path / f"{name}.json").write_text(
        json.dumps(payload)) and tmp_path / f"{name}.json")
    # a merged file has no machine / wall_s / config of its own, only where its parts came from
    (tmp_path / "m.json").write_text(json.dumps({"command": "c", "merged_from": [{"name": "x"}], "runs": [run]}))
    (tmp_path / "p.partial.jsonl").write_text(json.dumps({**run, "seed": 1}) + "\n")
    bm.merge(["m", "p.partial"], "out")
    out = json.loads((tmp_path / "out.json").read_text())
    assert out["merged_from"][0]["merged_from"] == [{"name": "x"}] and len(out["runs"]) == 2
    with pytest.raises(SystemExit, match="no .*nope.json"):
        bm.merge(["m", "nope"], "out2")
    with pytest.raises(SystemExit, match="NAME.partial for"):
        bm.merge(["p.partial.jsonl"], "out2")
    assert not (tmp_path / "out2.json").exists()


def test_swimmer_merge_refuses_a_repeated_seed_and_other_settings(monkeypatch, tmp_path):
    import json

    import bench.swimmer as bs

    cfg = {"steps": 100, "eval_every": 50, "sql_alpha": 0.03, "final_episodes": 5, "reward": "r"}
    monkeypatch.setattr(bs, "RESULTS", tmp_path)
    (tmp_path / "a.json").write_text(json.dumps({"config": cfg, "runs": [{"algo": "sql", "seed": 1},
                                                                         {"algo": "ddpg", "seed": 0}]}))
    (tmp_path / "b.json").write_text(json.dumps({"config": cfg, "runs": [{"algo": "sql", "seed": 0}]}))
    other = {"config": {**cfg, "steps": 200}, "runs": [{"algo": "sql", "seed": 5}]}
    (tmp_path / "c.json").write_text(json.dumps(other))
    runs, sources = bs.merged_runs(["a", "b"])
    assert [(r["seed"], r["algo"]) for r in runs] == [(0, "ddpg"), (0, "sql"), (1, "sql")] and len(sources) == 2
    with pytest.raises(ValueError, match="sql seed 1 is in more than one"):
        bs.merged_runs(["a", "a"])
    with pytest.raises(ValueError, match="c has steps=200, a 100"):
        bs.merged_runs(["a", "c"])
    with pytest.raises(ValueError, match="no .*d.json"):
        bs.merged_runs(["a", "d"])


def test_finetune_bench_refuses_a_bad_set_before_any_run():
    check_sets([], ["reach-right"])
    check_sets(["reward_center=0.001"], ["reach-right"])
    for bad, why in (("reward_center=-1", "reward_center=-1.0: must be in"), ("no_such=1", "no_such"),
                     ("hidden=64,64", "--set hidden: the networks come from the init")):
        with pytest.raises(SystemExit, match=why):
            check_sets([bad], ["reach-right"])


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
