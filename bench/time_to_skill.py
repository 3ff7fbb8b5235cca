"""bench/time_to_skill: the wall time of the four used-by commands at their defaults, two versions of the code side by
side in one run (issue 41).

Per seed N and per version (a git revision, installed from ``git archive`` into a folder of its own, so each version
runs its own committed code), in a registry of its own, exactly the commands a user types:

    csql train --task reach-left --seed N
    csql train --task avoid-obstacle --seed N
    csql compose reach-left avoid-obstacle
    csql eval reach-left+avoid-obstacle --task reach-left+avoid-obstacle --episodes 50 --json

(``--registry``, ``--threads 1``, ``OMP_NUM_THREADS=1`` and ``--quiet`` change where and how fast, not what is
learned.) Kept per command: the
wall time; per seed: the trained entries' final evaluation success and the composed policy's 50-episode rates, so
that a speed-up that changed what is learned shows. Each (seed, version) pair is a Ray Tune trial (embedded local Ray,
one CPU per trial; two at once on a 2-core machine, the seed's two versions together, so both see the same load).

    python bench/time_to_skill.py --before c4098d1 --seeds 3 --seed-start 20     # ~45 min on 2 cores
Writes bench/results/<name>.json and <name>.png.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import RESULTS, command, machine, write_json  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
REACH, AVOID = "reach-left", "avoid-obstacle"
COMBINED = f"{REACH}+{AVOID}"
COMMANDS = ("train reach-left", "train avoid-obstacle", "compose", "eval")
RATES = ("reached_without_collision_rate", "collision_rate", "success_rate")
LAUNCH = "import sys; from composable_sql.cli.main import main; sys.argv[0] = 'csql'; main()"


def commands(seed: int, registry: str) -> dict[str, list[str]]:
    """The four used-by commands of one seed (``csql`` argument lists), in order."""
    where = ["--registry", registry, "--threads", "1"]
    return {
        "train reach-left": ["train", "--task", REACH, "--seed", str(seed), *where, "--quiet"],
        "train avoid-obstacle": ["train", "--task", AVOID, "--seed", str(seed), *where, "--quiet"],
        "compose": ["compose", REACH, AVOID, *where],
        "eval": ["eval", COMBINED, "--task", COMBINED, "--registry", registry, "--episodes", "50", "--json"],
    }


def install(rev: str, work: Path) -> Path:
    """The package at git revision ``rev`` installed (no dependencies) into ``work/site-<sha>``; returns that folder."""
    sha = subprocess.run(["git", "rev-parse", "--short", rev], cwd=ROOT, capture_output=True, text=True, check=True)
    site = work / f"site-{sha.stdout.strip()}"
    if (site / "composable_sql" / "cli" / "main.py").is_file():
        return site
    src = work / f"src-{sha.stdout.strip()}"
    src.mkdir(parents=True, exist_ok=True)
    archive = subprocess.run(["git", "archive", rev], cwd=ROOT, capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(src)], input=archive, check=True)
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "--target",
                    str(site), str(src)], check=True, capture_output=True)
    return site


def run_trial(config: dict) -> None:
    """A Ray Tune trial: the four commands of one seed with one version's code, in a fresh registry; reports one
    ``result`` (JSON: per command its wall time, the evaluation, the trained entries' final success)."""
    from ray import tune

    seed, version, work = int(config["seed"]), str(config["version"]), Path(config["work"])
    here = work / f"{version}-seed{seed}"
    registry = here / "registry"
    if registry.exists():  # a trial that died part-way starts again from an empty registry
        import shutil

        shutil.rmtree(registry)
    registry.mkdir(parents=True)
    # one torch thread for every command (csql eval has no --threads): two trials share the 2 cores
    env = {**os.environ, "PYTHONPATH": str(config["site"]), "CSQL_DEBUG": "", "OMP_NUM_THREADS": "1"}
    out: dict = {"seed": seed, "version": version, "rev": config["rev"], "wall_s": {}}
    for step, args in commands(seed, str(registry)).items():
        t0 = time.perf_counter()
        # cwd: a folder without the checkout's packages, so PYTHONPATH's installed version is the one imported
        done = subprocess.run([sys.executable, "-c", LAUNCH, *args], capture_output=True, text=True, env=env,
                              cwd=here)
        out["wall_s"][step] = round(time.perf_counter() - t0, 1)
        if done.returncode != 0:
            raise RuntimeError(f"{version} seed {seed}: csql {' '.join(args)} failed: {done.stderr.strip()[-2000:]}")
        if step == "eval":
            out["eval"] = {k: v for k, v in json.loads(done.stdout).items() if not isinstance(v, (list, dict))}
    out["trained"] = {}
    for task in (REACH, AVOID):
        card = json.loads((registry / task / "1" / "card.json").read_text())
        final = (card.get("curve") or [{}])[-1]
        out["trained"][task] = {"success_rate": final.get("success_rate"), "mean_return": final.get("mean_return"),
                                "train_wall_s": card.get("train_wall_s"), "eval_points": len(card.get("curve") or [])}
    tune.report({"result": json.dumps(out)})


def summarize(trials: list[dict], versions: list[str]) -> dict:
    """Per version: mean wall time per command (and the four together) with its 95% bootstrap interval over seeds,
    the success rates' means and intervals; the after/before ratio of the total; whether every seed's rates agree."""
    from composable_sql.sweep.stats import describe

    out: dict = {}
    for v in versions:
        rows = sorted((t for t in trials if t["version"] == v), key=lambda t: t["seed"])
        walls = {c: [t["wall_s"][c] for t in rows] for c in COMMANDS}
        walls["total"] = [sum(t["wall_s"][c] for c in COMMANDS) for t in rows]
        rates = {f"eval {r}": [t["eval"][r] for t in rows] for r in RATES}
        rates.update({f"{task} success_rate": [t["trained"][task]["success_rate"] for t in rows]
                      for task in (REACH, AVOID)})
        out[v] = {"seeds": [t["seed"] for t in rows],
                  "wall_s": {c: {**describe([x]), "per_seed": x} for c, x in walls.items()},
                  "rates": {k: {**describe([x]), "per_seed": x} for k, x in rates.items()}}
    if len(versions) == 2 and all(out[v]["seeds"] for v in versions):
        b, a = versions
        out["total_ratio_after_over_before"] = out[a]["wall_s"]["total"]["mean"] / out[b]["wall_s"]["total"]["mean"]
        out["per_command_ratio"] = {c: out[a]["wall_s"][c]["mean"] / out[b]["wall_s"][c]["mean"] for c in COMMANDS}
        same = [s for s in out[a]["seeds"] if s in out[b]["seeds"]]
        out["rates_equal_per_seed"] = all(
            out[a]["rates"][k]["per_seed"][out[a]["seeds"].index(s)]
            == out[b]["rates"][k]["per_seed"][out[b]["seeds"].index(s)] for k in out[a]["rates"] for s in same)
    return out


def plot(summary: dict, versions: list[str], path: Path, title: str) -> None:
    """Mean wall time per command, one bar per version, with the interval over seeds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3.8))
    xs = np.arange(len(COMMANDS) + 1)
    for i, v in enumerate(versions):
        rows = [summary[v]["wall_s"][c] for c in (*COMMANDS, "total")]
        means = np.array([r["mean"] for r in rows])
        err = np.array([[r["mean"] - r["ci_low"], r["ci_high"] - r["mean"]] for r in rows]).T
        ax.bar(xs + (i - 0.5) * 0.4, means, 0.4, yerr=err, capsize=3, label=v)
    ax.set_xticks(xs, [*COMMANDS, "all four"])
    ax.set_ylabel("wall time, s (mean over seeds, 95% CI)")
    ax.legend()
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--before", required=True, help="git revision of the code to compare against")
    ap.add_argument("--after", default="HEAD", help="git revision of the code measured (default: HEAD)")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--seed-start", type=int, default=20, help="first seed (0-19 were used to tune and test the arm)")
    ap.add_argument("--jobs", type=int, default=2, help="trials at once (CPUs of the embedded Ray)")
    ap.add_argument("--work", default="/tmp/csql_time_to_skill", help="installed versions, registries, Ray's folder")
    ap.add_argument("--address", default=None, help="an existing Ray cluster (default: an embedded local Ray)")
    ap.add_argument("--name", default="time_to_skill")
    ap.add_argument("--report", action="store_true",
                    help="write the JSON and figure from the trials the experiment has finished so far; run nothing")
    args = ap.parse_args()
    if args.seeds <= 0 or args.jobs <= 0:
        raise SystemExit("--seeds and --jobs must be positive")
    import ray
    from ray import tune

    work = Path(args.work).resolve()
    work.mkdir(parents=True, exist_ok=True)
    revs = {}
    for label, rev in (("before", args.before), ("after", args.after)):
        sha = subprocess.run(["git", "rev-parse", "--short", rev], cwd=ROOT, capture_output=True, text=True)
        if sha.returncode != 0:
            raise SystemExit(f"--{label}: {rev!r} is not a git revision of this checkout")
        revs[label] = sha.stdout.strip()
    experiment = work / args.name
    if args.report:
        if not tune.Tuner.can_restore(str(experiment)):
            raise SystemExit(f"--report: no experiment at {experiment}")
        found = tune.ExperimentAnalysis(str(experiment)).trials
        trials = [json.loads(t.last_result["result"]) for t in found if "result" in (t.last_result or {})]
        if not trials:
            raise SystemExit(f"--report: no trial of {experiment} has finished")
        return write_report(trials, args, revs, None, planned=len(found))
    sites = {label: str(install(rev, work)) for label, rev in revs.items()}
    t0 = time.perf_counter()
    if args.address:
        ray.init(address=args.address)
    else:
        from composable_sql.sweep.runner import start_local_ray, temp_dir

        start_local_ray(args.jobs, temp_dir(str(work)))  # csql sweep's embedded Ray
    trainable = tune.with_resources(_flat, {"cpu": 1})
    if tune.Tuner.can_restore(str(experiment)):
        tuner = tune.Tuner.restore(str(experiment), trainable, resume_errored=True)
    else:
        # seeds outer, versions inner: a seed's two versions run at the same time, under the same load
        pairs = [{"seed": s, "version": v, "rev": revs[v], "site": sites[v]}
                 for s in range(args.seed_start, args.seed_start + args.seeds) for v in ("before", "after")]
        space = {"pair": tune.grid_search(pairs), "work": str(work)}
        tuner = tune.Tuner(trainable, param_space=space,
                           run_config=tune.RunConfig(name=args.name, storage_path=str(work), verbose=1))
    results = tuner.fit()
    errors = [str(r.error).splitlines()[0] for r in results if r.error]
    if errors:
        raise SystemExit(f"{len(errors)} trial(s) failed (run the same command again to retry them): {errors[0]}")
    write_report([json.loads(r.metrics["result"]) for r in results], args, revs, t0, planned=len(results))


def write_report(trials: list[dict], args, revs: dict, t0: float | None, planned: int) -> None:
    """bench/results/<name>.json (every trial's numbers, the summary, command, machine) and its figure; only the seeds
    both versions finished are summarized. ``t0``: when the run started (None for ``--report``, which runs nothing)."""
    both = sorted({t["seed"] for t in trials if t["version"] == "before"} & {t["seed"] for t in trials
                                                                             if t["version"] == "after"})
    trials = sorted((t for t in trials if t["seed"] in both), key=lambda t: (t["seed"], t["version"]))
    summary = summarize(trials, ["before", "after"])
    payload = {"benchmark": "time_to_skill", "command": command(), "machine": machine(), "config": vars(args),
               "revisions": revs, "commands": {k: "csql " + " ".join(v) for k, v in commands(0, "REG").items()},
               "trials_planned": planned, "seeds_finished": both,
               "wall_s": None if t0 is None else round(time.perf_counter() - t0, 1), "summary": summary,
               "trials": trials}
    print(f"wrote {write_json(args.name, payload)}")
    plot(summary, ["before", "after"], RESULTS / f"{args.name}.png",
         f"{args.name}: the four used-by commands at their defaults, before ({revs['before']}) and after "
         f"({revs['after']}),\nseeds {', '.join(map(str, both))}, two trials at once, one torch thread each")
    print(f"wrote {RESULTS / f'{args.name}.png'}")
    print(json.dumps({k: v for k, v in summary.items() if k not in ("before", "after")}, indent=1))


def _flat(config: dict) -> None:
    """The trial with its grid point's fields flattened (``pair`` holds seed, version, rev and site)."""
    run_trial({**config["pair"], "work": config["work"]})


if __name__ == "__main__":
    main()
