"""csql sweep on a real local Ray (one session for the module: Ray's start is the slow part), and its statistics.

The sweep tests share one 2-CPU Ray session, started by the ``ray_session`` fixture with the sweep's own
``start_local_ray``; the in-process sweeps use it as it is, the killed driver joins it with ``--address``.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from composable_sql.cli.main import app
from tests.helpers import TINY_SQL

ray = pytest.importorskip("ray")
scipy_stats = pytest.importorskip("scipy.stats")

runner = CliRunner()
LOOP = ["learning_starts=100", "warmup_steps=100", "eval_every=100", "eval_episodes=2"]
SETS = [*LOOP, *TINY_SQL]


def sweep_args(task: str = "multigoal", seeds: str = "0-1", steps: str = "600", sets: list[str] = SETS) -> list[str]:
    """2 seeds x 2 alphas on multigoal, tiny networks; a checkpoint (and a report) every 100 steps."""
    return ["sweep", "--task", task, "--seeds", seeds, "--grid", "alpha=1,10", "--steps", steps,
            *(f"--set={s}" for s in sets)]


SWEEP = sweep_args()


def _events(out: Path) -> list[dict]:
    path = out / "attempts.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines()] if path.is_file() else []


def _weights(registry: Path, ref: str) -> dict:
    from safetensors.torch import load_file

    from composable_sql.storage.registry import Registry

    return load_file(str(Registry(registry).resolve(ref) / "weights.safetensors"))


def _same_weights(a: dict, b: dict) -> bool:
    import torch

    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def _metrics(curve: list[dict]) -> list[tuple]:
    return [(r["step"], r["mean_return"], r["success_rate"]) for r in curve]


@pytest.fixture(scope="module")
def ray_session():
    from composable_sql.sweep.runner import start_local_ray

    temp = tempfile.mkdtemp(prefix="csqlt-")  # short: Ray's socket paths live under it
    start_local_ray(2, temp)
    yield ray.get_runtime_context().gcs_address
    ray.shutdown()
    shutil.rmtree(temp, ignore_errors=True)


@pytest.fixture(scope="module")
def sweep_a(ray_session, tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "a"
    res = runner.invoke(app, [*SWEEP, "--out", str(out)])
    assert res.exit_code == 0, res.output
    return out


# --------------------------------------------------------------------------- no Ray needed
def test_dry_run_lists_every_trial(tmp_path):
    args = sweep_args(sets=[s for s in SETS if s != "hidden=32,32"])
    res = runner.invoke(app, [*args, "--grid", "hidden=16,16;32,32", "--out", str(tmp_path / "d"), "--dry-run"])
    assert res.exit_code == 0, res.output
    assert "8 trials" in res.output and "multigoal | sql alpha=10 hidden=32,32 | seed 1" in res.output
    assert "multigoal-sql-alpha10-hidden32x32-s1" in res.output and not (tmp_path / "d").exists()


@pytest.mark.parametrize("change, extra, message", [
    ({"task": "nope"}, [], "unknown task 'nope'"),
    ({}, ["--grid", "bogus=1,2"], "--grid bogus: unknown field of algo sql"),
    ({}, ["--set", "bogus=1"], "--set bogus: unknown field of algo sql"),
    ({}, ["--grid", "gamma="], "--grid 'gamma=': no values"),
    ({}, ["--grid", "qf_lr=0.001,abc"], "qf_lr=abc: expected float"),
    ({"seeds": "5-2"}, [], "--seeds '5-2': the range 5-2 ends before it starts"),
    ({}, ["--address", "127.0.0.1:1"], "--address 127.0.0.1:1: no Ray cluster answers there"),
])
def test_bad_input_is_one_line_before_any_trial(tmp_path, change, extra, message):
    out = tmp_path / "bad"
    res = runner.invoke(app, [*sweep_args(**change), *extra, "--out", str(out)])
    assert res.exit_code == 1, res.output
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], res.output
    assert not out.exists()  # nothing was written, no trial started


def test_toml_config_gives_the_same_trials_as_flags(tmp_path):
    out = tmp_path / "t"
    flags = runner.invoke(app, [*sweep_args(), "--out", str(out), "--dry-run"])
    toml = tmp_path / "sweep.toml"
    toml.write_text(f'task = "multigoal"\nseeds = "0-1"\nsteps = 600\nout = "{out}"\n[grid]\nalpha = [1, 10]\n'
                    "[set]\n" + "".join(f"{k} = {v if v.replace('.', '').isdigit() else repr(v)}\n"
                                         for k, v in (s.split("=", 1) for s in SETS)))
    from_file = runner.invoke(app, ["sweep", "--config", str(toml), "--dry-run"])
    assert flags.exit_code == 0 and from_file.exit_code == 0, from_file.output
    assert flags.output == from_file.output and "4 trials" in flags.output
    both = runner.invoke(app, ["sweep", "--config", str(toml), "--steps", "5", "--dry-run"])
    assert both.exit_code == 1 and "steps is given both in --config and as a flag" in both.output


def test_entry_names_never_collide():
    from composable_sql.sweep.grid import expand

    trials = expand(["mw/reach-v3"], ["sql"], [0], [("value_proposal", ["x y", "x-y"]), ("qf_lr", ["1e-3"])], [],
                    None)  # both values make the slug x-y: a hash of the setting tells them apart
    names = [t.entry for t in trials]
    assert len(set(names)) == 2 and all(n.startswith("mw/reach-v3-sql-value-proposalx-y-qf-lr1e-3-") and
                                        n.endswith("-s0") for n in names), names
    long = expand(["multigoal"], ["sql"], [3], [("value_proposal", ["v" * 200])], [], None)[0].entry
    assert len(long) <= 120 and long.endswith("-s3")


def test_report_pairs_seeds_and_pools_tasks():
    from composable_sql.sweep.report import build_report

    def run(task, setting, seed, success):
        curve = [{"step": 10, "success_rate": success / 2, "mean_return": -1.0},
                 {"step": 20, "success_rate": success, "mean_return": success - 1}]
        return {"task": task, "setting": setting, "algo": "sql", "grid": {}, "seed": seed, "curve": curve,
                "final": curve[-1]}

    runs = [run(t, s, seed, v) for t in ("a", "b") for s, v0 in (("base", 0.2), ("new", 0.6))
            for seed, v in ((0, v0), (1, v0 + 0.2))]
    rep = build_report({"format": "csql-sweep-results-1", "runs": runs}, "base", n_resamples=500)
    new = rep["tasks"]["a"]["new"]
    assert [p["step"] for p in new["budgets"]] == [10, 20] and new["final"]["final_steps"] == [20]
    assert new["final"]["success_vs_baseline"]["mean"] == pytest.approx(0.4)
    assert new["final"]["success_vs_baseline"]["ci_low"] == pytest.approx(0.4)  # the same gain on every seed
    assert rep["all_tasks"]["new"]["success"]["n"] == 4
    assert rep["all_tasks"]["new"]["success_vs_baseline"]["mean"] == pytest.approx(0.4)


def test_iqm_is_scipy_trim_mean():
    from composable_sql.sweep.stats import iqm

    rng = np.random.default_rng(0)
    for n in range(1, 21):
        x = rng.normal(size=n) * rng.uniform(0.1, 10)
        assert iqm(x) == pytest.approx(scipy_stats.trim_mean(x, 0.25), rel=1e-12, abs=1e-12)


def test_bootstrap_matches_scipy_percentile():
    from composable_sql.sweep.stats import bootstrap_ci

    rng = np.random.default_rng(1)
    x, y = rng.normal(0.5, 0.2, size=10), rng.normal(-3.0, 2.0, size=7)
    ref = scipy_stats.bootstrap((x,), np.mean, method="percentile", n_resamples=20_000, random_state=2)
    low, high = bootstrap_ci([x], "mean", n_resamples=20_000, seed=3)
    width = ref.confidence_interval.high - ref.confidence_interval.low
    assert low == pytest.approx(ref.confidence_interval.low, abs=0.05 * width)
    assert high == pytest.approx(ref.confidence_interval.high, abs=0.05 * width)

    def pooled(a, b, axis=-1):  # stratified: scipy resamples each task's seeds on their own
        return np.concatenate([a, b], axis=axis).mean(axis=axis)

    ref = scipy_stats.bootstrap((x, y), pooled, method="percentile", n_resamples=20_000, random_state=4)
    low, high = bootstrap_ci([x, y], "mean", n_resamples=20_000, seed=5)
    width = ref.confidence_interval.high - ref.confidence_interval.low
    assert low == pytest.approx(ref.confidence_interval.low, abs=0.05 * width)
    assert high == pytest.approx(ref.confidence_interval.high, abs=0.05 * width)


def test_paired_difference_pairs_seeds():
    from composable_sql.sweep.stats import paired_difference

    d = paired_difference([{0: 1.0, 1: 2.0, 2: 5.0}], [{0: 0.5, 1: 1.0, 3: 9.0}], n_resamples=1000)
    assert d["n"] == 2 and d["mean"] == pytest.approx(0.75) and 0.5 <= d["ci_low"] <= d["ci_high"] <= 1.0


# --------------------------------------------------------------------------- on Ray
def test_sweep_trials_equal_plain_train_on_task_runs(sweep_a):
    import torch

    from composable_sql.training.algos import train_on_task

    results = json.loads((sweep_a / "results.json").read_text())
    assert results["complete"] and len(results["runs"]) == 4
    assert results["command"] and results["machine"]["git_commit"] and results["sweep"]["ray"] == ray.__version__
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as in the trials (--threads-per-trial 1)
    try:
        for run in results["runs"]:
            alone = train_on_task("multigoal", "sql", 600, run["seed"], None, [*SETS, f"alpha={run['grid']['alpha']}"])
            saved = _weights(sweep_a / "registry", run["entry"])
            assert _same_weights(saved, {k: v.cpu() for k, v in alone.policy.state_dict().items()}), run["key"]
            assert _metrics(run["curve"]) == _metrics(alone.result.curve)
    finally:
        torch.set_num_threads(threads)
    trial_dirs = sorted((sweep_a / "tune").glob("t-*"))
    assert len(trial_dirs) == 4 and all(len(list(d.glob("checkpoint_*"))) == 1 for d in trial_dirs)  # pruned
    assert sorted(r["entry"] for r in results["runs"]) == [
        "multigoal-sql-alpha1-s0@1", "multigoal-sql-alpha1-s1@1", "multigoal-sql-alpha10-s0@1",
        "multigoal-sql-alpha10-s1@1"]


def test_sweep_report_tables_json_and_figure(sweep_a, tmp_path):
    res = runner.invoke(app, ["sweep-report", str(sweep_a), "--json", "--baseline", "sql alpha=10",
                              "--resamples", "500"])
    assert res.exit_code == 0, res.output
    rep = json.loads(res.stdout)
    alpha1 = rep["tasks"]["multigoal"]["sql alpha=1"]
    assert rep["baseline"] == "sql alpha=10" and alpha1["seeds"] == [0, 1]
    assert [p["step"] for p in alpha1["budgets"]] == [100, 200, 300, 400, 500, 600]
    final = alpha1["final"]
    assert final["success"]["n"] == 2 and final["return"]["ci_low"] <= final["return"]["mean"] <= \
        final["return"]["ci_high"]
    assert final["return_vs_baseline"]["n"] == 2
    fig = tmp_path / "curves.png"
    res = runner.invoke(app, ["sweep-report", str(sweep_a), "--baseline", "sql-alpha10", "-o", str(fig)])
    assert res.exit_code == 0, res.output
    assert "multigoal: return over seeds" in res.output and "return minus sql alpha=10's" in res.output
    assert fig.read_bytes()[:4] == b"\x89PNG"


def test_rerun_with_other_settings_is_refused(sweep_a):
    res = runner.invoke(app, [*sweep_args(steps="700"), "--out", str(sweep_a)])
    assert res.exit_code == 1 and "holds a sweep with other settings" in res.output, res.output


def _tune_state(out: Path) -> dict[str, tuple[str, int]]:
    """trial key -> (status, step of its latest registered checkpoint) in the experiment state Tune saved (what a
    restore reads). A report that carries a checkpoint sets the trial's last result at once, but Tune registers the
    checkpoint only when the worker's save task returns: a state saved in between shows a last result one
    evaluation ahead of the checkpoint a restore uses."""
    from ray.tune.trainable.metadata import _TrainingRunMetadata

    from composable_sql.sweep.grid import Trial

    files = sorted((out / "tune").glob("experiment_state-*.json"), key=lambda f: f.stat().st_mtime)
    try:
        state = json.loads(files[-1].read_text()) if files else {"trial_data": []}
    except (ValueError, OSError):  # being written
        return {}
    seen = {}
    for trial_json, meta_json in state["trial_data"]:
        trial = json.loads(trial_json) if isinstance(trial_json, str) else trial_json
        manager = _TrainingRunMetadata.from_json_state(meta_json).checkpoint_manager
        latest = manager.latest_checkpoint_result if manager is not None else None
        step = int(latest.metrics.get("step") or 0) if latest is not None else 0
        seen[Trial.from_dict(trial["config"]["trial"]).key] = (trial["status"], step)
    return seen


def _kill_when_resumable(proc: subprocess.Popen, out: Path, timeout: float = 400) -> dict[str, tuple[str, int]]:
    """SIGKILL the driver once a trial has ended and Tune's saved state has another one running with a checkpoint
    part-way, and with it the workers of the trials still running (as a crash of the machine would: on a shared Ray
    a worker outlives its driver for a while and could finish its trial); returns that state."""
    t0 = time.time()
    while time.time() - t0 < timeout:
        assert proc.poll() is None, "the sweep ended before it could be killed"
        ended = {e["trial"] for e in _events(out) if e["event"] == "end"}
        state = _tune_state(out)
        if ended and any(status == "RUNNING" and 0 < step < 600 and key not in ended
                         for key, (status, step) in state.items()):
            proc.send_signal(signal.SIGKILL)
            proc.wait()
            events = _events(out)
            done = {e["trial"] for e in events if e["event"] == "end"}
            for pid in {e["pid"] for e in events if e["event"] == "start" and e["trial"] not in done}:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
            return state
        time.sleep(0.05)
    proc.kill()
    pytest.fail("no moment to kill the sweep came")


def test_killed_driver_resumes_with_the_same_command(sweep_a, ray_session, tmp_path):
    out = tmp_path / "b"
    cmd = [sys.executable, "-m", "composable_sql.cli.main", *SWEEP, "--out", str(out), "--address", ray_session]
    env = {**os.environ, "RAY_ADDRESS": ""}
    with open(tmp_path / "first.log", "w") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
        state = _kill_when_resumable(proc, out)
    before = _events(out)
    ended_before = {e["trial"] for e in before if e["event"] == "end"}
    assert not (out / "results.json").exists()
    again = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert again.returncode == 0, again.stdout + again.stderr
    ev = _events(out)
    after = ev[len(before):]
    assert len({e["trial"] for e in ev}) == 4
    for key in {e["trial"] for e in ev}:
        mine = [e for e in ev if e["trial"] == key]
        assert len([e for e in mine if e["event"] == "end"]) == 1, mine  # every trial ends, once
        starts = [e["step"] for e in after if e["trial"] == key and e["event"] == "start"]
        if key in ended_before:  # a finished trial is not run again (at most found saved: "skip")
            assert not starts, mine
        status, step = state.get(key, ("PENDING", 0))
        if status == "RUNNING" and step > 0:  # killed part-way: it goes on from its checkpoint, never from 0
            assert all(s >= step for s in starts), (mine, state)
    # the kill left a trial half-way: it went on from its checkpoint, or (its worker having saved the entry before it
    # died) it was found saved; never trained again from step 0 (above)
    resumed = [e for e in after if (e["event"] == "start" and e["step"] > 0) or e["event"] == "skip"]
    assert resumed, (ev, state)
    a = {r["key"]: r for r in json.loads((sweep_a / "results.json").read_text())["runs"]}
    b = {r["key"]: r for r in json.loads((out / "results.json").read_text())["runs"]}
    assert a.keys() == b.keys()
    for key, run in b.items():  # the same parameters and evaluations as the uninterrupted sweep
        assert _same_weights(_weights(out / "registry", run["entry"]), _weights(sweep_a / "registry", a[key]["entry"]))
        assert _metrics(run["curve"]) == _metrics(a[key]["curve"])


def test_four_trials_save_into_one_registry_at_once(ray_session, tmp_path):
    from composable_sql.storage.registry import Registry
    from composable_sql.sweep.grid import expand

    trials = expand(["multigoal"], ["sql"], [0, 1], [("alpha", ["1", "10"])], ["eval_episodes=1", *TINY_SQL], 40)
    registry, gate = tmp_path / "registry", tmp_path / "gate"
    gate.mkdir()

    @ray.remote(num_cpus=0.5)
    def train_and_save(trial_dict: dict) -> tuple[str, float]:
        from composable_sql.sweep.grid import Trial
        from composable_sql.sweep.trial import save_trial_entry
        from composable_sql.training.algos import train_on_task

        trial = Trial.from_dict(trial_dict)
        out = train_on_task(trial.task, trial.algo, trial.steps, trial.seed, None, trial.overrides)
        (gate / trial.entry).touch()
        while len(list(gate.iterdir())) < 4:  # all four trained: save together
            time.sleep(0.01)
        entry = save_trial_entry(str(registry), trial, out, {"id": "test", "command": "test"})
        return entry.ref, time.time()

    refs = ray.get([train_and_save.remote(t.to_dict()) for t in trials], timeout=300)
    assert sorted(r for r, _ in refs) == sorted(f"{t.entry}@1" for t in trials)
    assert max(t for _, t in refs) - min(t for _, t in refs) < 5  # saved at about the same moment
    checks = Registry(registry).verify()
    assert len(checks) == 4 and all(ok for _, ok, _ in checks), checks
    assert not [p for p in registry.iterdir() if p.name.startswith(".tmp-")]


# --------------------------------------------------------------------------- fine-tuning sweeps (--init)
FT_SETS = [s for s in SETS if s != "hidden=32,32"]  # the networks come from the init
FT_INIT = "multigoal-sql-alpha1-s0@1"  # trained by sweep_a


def finetune_args(registry: Path, out: Path, init: str = f"{FT_INIT},scratch", task: str = "multigoal",
                  extra: tuple[str, ...] = ()) -> list[str]:
    """2 seeds x (sweep_a's alpha=1 seed-0 entry, scratch) on multigoal, 400 steps, a report every 100."""
    return ["sweep", "--task", task, "--seeds", "0-1", "--init", init, "--steps", "400", "--registry", str(registry),
            "--out", str(out), *(f"--set={s}" for s in FT_SETS), *extra]


@pytest.fixture(scope="module")
def finetune_registry(sweep_a, tmp_path_factory):
    """A copy of sweep_a's registry: the inits of the fine-tuning sweeps, and where their entries go."""
    reg = tmp_path_factory.mktemp("ftreg") / "registry"
    shutil.copytree(sweep_a / "registry", reg)
    return reg


@pytest.fixture(scope="module")
def finetune_sweep(finetune_registry, tmp_path_factory):
    out = tmp_path_factory.mktemp("ftsweep") / "f"
    res = runner.invoke(app, finetune_args(finetune_registry, out))
    assert res.exit_code == 0, res.output
    return out


def test_finetune_dry_run_names_each_init(finetune_registry, tmp_path):
    pt = tmp_path / "init.pt"
    from composable_sql.storage.registry import Registry

    Registry(finetune_registry).export(FT_INIT, pt)
    res = runner.invoke(app, finetune_args(finetune_registry, tmp_path / "d", f"multigoal-sql-alpha10-s1,{pt},scratch",
                                           extra=("--dry-run",)))
    assert res.exit_code == 0, res.output
    assert "6 trials" in res.output and not (tmp_path / "d").exists()
    assert "multigoal | sql init=multigoal-sql-alpha10-s1@1 | seed 1" in res.output  # the latest version, resolved
    assert f"multigoal | sql init={pt} | seed 0" in res.output and "multigoal | sql init=scratch | seed 1" in res.output
    assert "-> multigoal-sql-initmultigoal-sql-alpha10-s1-1-s1" in res.output


@pytest.mark.parametrize("init, task, extra, message", [
    ("nope", "multigoal", (), "--init nope: no policy folder or .pt file there, and no entry 'nope' in the sweep's"),
    (f"{FT_INIT[:-2]}@9", "multigoal", (), "has no version 9 in the registry"),
    ("scratch,scratch", "multigoal", (), "'scratch' is given twice"),
    (FT_INIT, "multigoal", ("--algo", "ddpg"), "--init fine-tunes with soft Q-learning, as csql finetune does"),
    (FT_INIT, "multigoal", ("--grid", "init=a,b"), "--grid init: give the inits with --init A,B"),
    (FT_INIT, "multigoal", ("--set", "hidden=8,8"), "--set hidden: a fine-tuning trial's networks come from its init"),
    (FT_INIT, "multigoal", ("--grid", "alpha=1,2"), "--grid alpha: a fine-tuning trial's alpha starts at its init's"),
    (FT_INIT, "reach-right", (), f"cannot fine-tune {FT_INIT} on reach-right"),
])
def test_finetune_bad_input_is_one_line_before_any_trial(finetune_registry, tmp_path, init, task, extra, message):
    out = tmp_path / "bad"
    res = runner.invoke(app, finetune_args(finetune_registry, out, init, task, extra))
    assert res.exit_code == 1, res.output
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], res.output
    assert not out.exists()


def test_finetune_sweep_trials_equal_plain_finetune_calls(finetune_sweep, finetune_registry):
    import torch

    from composable_sql.storage.registry import Registry
    from composable_sql.training.algos import train_on_task
    from composable_sql.training.finetune import plan_finetune, run_finetune

    results = json.loads((finetune_sweep / "results.json").read_text())
    assert results["complete"] and [r["setting"] for r in results["runs"]] == [
        f"sql init={FT_INIT}", f"sql init={FT_INIT}", "sql init=scratch", "sql init=scratch"]
    reg = Registry(finetune_registry)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as in the trials (--threads-per-trial 1)
    try:
        for run in results["runs"]:
            if run["grid"]["init"] == "scratch":  # an ordinary csql train run
                alone = train_on_task("multigoal", "sql", 400, run["seed"], None, FT_SETS)
            else:  # csql finetune --init FT_INIT --task multigoal --steps 400 --seed S --set ...
                plan = plan_finetune(FT_INIT, "multigoal", 400, run["seed"], overrides=FT_SETS, registry=reg)
                alone = run_finetune(plan)
                card = reg.show(run["entry"])
                assert card["kind"] == "finetuned" and card["parents"][0]["ref"] == FT_INIT
                assert card["sweep"]["trial"] == run["key"] and card["finetune"]["alpha"]["final"] == 1e-3
            saved = _weights(finetune_registry, run["entry"])
            assert _same_weights(saved, {k: v.cpu() for k, v in alone.policy.state_dict().items()}), run["key"]
            assert _metrics(run["curve"]) == _metrics(alone.result.curve)
            assert [c["step"] for c in run["curve"]] == [100, 200, 300, 400]
    finally:
        torch.set_num_threads(threads)
    trial_dirs = sorted((finetune_sweep / "tune").glob("t-*"))
    assert len(trial_dirs) == 4 and all(len(list(d.glob("checkpoint_*"))) == 1 for d in trial_dirs)  # checkpointed
    assert sorted(r["entry"] for r in results["runs"]) == [
        "multigoal-sql-initmultigoal-sql-alpha1-s0-1-s0@1", "multigoal-sql-initmultigoal-sql-alpha1-s0-1-s1@1",
        "multigoal-sql-initscratch-s0@1", "multigoal-sql-initscratch-s1@1"]
    res = runner.invoke(app, ["sweep-report", str(finetune_sweep), "--json", "--baseline", "sql init=scratch",
                              "--resamples", "200"])
    assert res.exit_code == 0, res.output
    rep = json.loads(res.stdout)["tasks"]["multigoal"][f"sql init={FT_INIT}"]
    assert rep["seeds"] == [0, 1] and rep["final"]["success_vs_baseline"]["n"] == 2
