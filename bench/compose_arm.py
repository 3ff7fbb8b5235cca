"""bench/compose_arm: "reach while avoiding an obstacle" on the arm, through the commands a user types.

Per seed N, in a registry of its own, exactly the used-by commands at their defaults (``--seed N`` on the two
trainings; ``--registry``, ``--threads 1`` and ``--quiet`` change where and how fast, not what is learned):

    csql train --task reach-left --seed N
    csql train --task avoid-obstacle --seed N
    csql compose reach-left avoid-obstacle
    csql eval reach-left+avoid-obstacle --task reach-left+avoid-obstacle --json
    csql eval reach-left+avoid-obstacle --task reach-left+avoid-obstacle --json --greedy 0   # sampled, for reference

Every number is what ``csql eval`` reports (its default: 100 episodes, acting in the card's mode): the goal's
``reached_without_collision_rate`` (the left region entered, the column never touched), ``collision_rate`` and the
strict ``success_rate`` (in the region at the last step, never touched). Goal: reached without collision >= 0.90
and collisions <= 0.05 on the mean over seeds, with zero env steps after composing. The wall time of each command
is kept (two seeds run at once, one torch thread each, on a 2-core machine).

Seeds run as Ray Tune trials (embedded local Ray, one CPU per trial; ``--address`` for a cluster). A stopped run
resumes with the same command: finished seeds are not rerun.

    python bench/compose_arm.py --seeds 10 --seed-start 10 --jobs 2          # ~1 h on 2 cores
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

REACH, AVOID = "reach-left", "avoid-obstacle"
COMBINED = f"{REACH}+{AVOID}"
STEPS = ("train reach-left", "train avoid-obstacle", "compose", "eval", "eval sampled")
RATES = ("reached_without_collision_rate", "collision_rate", "success_rate")
GOAL = {"reached_without_collision_rate": 0.90, "collision_rate": 0.05}


def commands(seed: int, registry: str) -> dict[str, list[str]]:
    """The used-by commands of one seed (``csql`` argument lists), in order."""
    where = ["--registry", registry, "--threads", "1"]
    evaluate = ["eval", COMBINED, "--task", COMBINED, "--registry", registry, "--json"]
    return {
        "train reach-left": ["train", "--task", REACH, "--seed", str(seed), *where, "--quiet"],
        "train avoid-obstacle": ["train", "--task", AVOID, "--seed", str(seed), *where, "--quiet"],
        "compose": ["compose", REACH, AVOID, *where],
        "eval": evaluate,
        "eval sampled": [*evaluate, "--greedy", "0"],
    }


def run_seed(config: dict) -> None:
    """A Ray Tune trial: the commands of seed ``config['seed']`` in a fresh registry under ``config['work']``; reports
    one ``result`` (JSON: per command its wall time, the evaluations, what the cards say)."""
    from ray import tune

    seed, work = int(config["seed"]), Path(config["work"])
    registry = work / f"seed{seed}" / "registry"
    if registry.exists():  # a trial that died part-way starts its seed again from an empty registry
        import shutil

        shutil.rmtree(registry)
    registry.mkdir(parents=True)
    csql = str(Path(sys.executable).with_name("csql"))
    out: dict = {"seed": seed, "wall_s": {}, "eval": {}}
    for step, args in commands(seed, str(registry)).items():
        t0 = time.perf_counter()
        done = subprocess.run([csql, *args], capture_output=True, text=True, env={**os.environ, "CSQL_DEBUG": ""})
        out["wall_s"][step] = round(time.perf_counter() - t0, 1)
        if done.returncode != 0:
            raise RuntimeError(f"seed {seed}: csql {' '.join(args)} failed: {done.stderr.strip()[-2000:]}")
        if step.startswith("eval"):
            out["eval"][step] = json.loads(done.stdout)
        else:
            out.setdefault("printed", {})[step] = [ln for ln in done.stdout.splitlines() if ln.strip()][:3]
    out["cards"] = _cards(registry)
    tune.report({"result": json.dumps(out)})  # returning a value would replace this report


def _cards(registry: Path) -> dict:
    """What the defaults did, as the entries' cards say: the pre-fill source, the correction, the acting mode."""
    from composable_sql.storage.registry import Registry

    reg = Registry(registry)
    cards = {name: reg.show(name) for name in (REACH, AVOID, COMBINED)}
    corr = cards[COMBINED].get("correction") or {}
    return {
        "prefill": {t: (cards[t].get("prefill") or {}).get("ref") for t in (REACH, AVOID)},
        "train_steps": {t: cards[t].get("train_steps") for t in (REACH, AVOID)},
        "train_wall_s": {t: cards[t].get("train_wall_s") for t in (REACH, AVOID)},
        "correction_transitions": corr.get("transitions"),
        "acting": cards[COMBINED].get("acting"),
        "compose_card_metrics": cards[COMBINED].get("metrics"),
        "compose_fit_wall_s": (cards[COMBINED].get("fit") or {}).get("wall_s"),
    }


def interval(x: list[float]) -> list[float]:
    """95% percentile bootstrap interval of the mean over seeds (resampling seeds), as ``scipy.stats.bootstrap``."""
    from scipy.stats import bootstrap

    x = np.asarray(x, float)
    if len(x) < 2 or np.all(x == x[0]):
        return [float(x.mean()), float(x.mean())]
    res = bootstrap((x,), np.mean, confidence_level=0.95, method="percentile", n_resamples=10_000,
                    random_state=np.random.default_rng(0))
    return [float(res.confidence_interval.low), float(res.confidence_interval.high)]


def summarize(seeds: list[dict]) -> dict:
    """Per evaluation: mean, interquartile mean and 95% interval over seeds of each rate, the per-seed rates, the
    number of seeds below the goal, and whether the goal is met on the mean; mean wall time per command."""
    from scipy.stats import trim_mean

    out: dict = {}
    for key in ("eval", "eval sampled"):
        rows = {r: [s["eval"][key][r] for s in seeds] for r in RATES}
        out[key] = {r: {"mean": float(np.mean(v)), "iqm": float(trim_mean(v, 0.25)), "ci95": interval(v),
                        "per_seed": v} for r, v in rows.items()}
        out[key]["greedy"] = seeds[0]["eval"][key].get("greedy")
        out[key]["episodes"] = seeds[0]["eval"][key].get("episodes")
        out[key]["seeds_below_0.90"] = int(sum(v < GOAL["reached_without_collision_rate"]
                                               for v in rows["reached_without_collision_rate"]))
        out[key]["goal_met"] = bool(out[key]["reached_without_collision_rate"]["mean"] >= 0.90
                                    and out[key]["collision_rate"]["mean"] <= 0.05)
    out["wall_s_mean"] = {k: float(np.mean([s["wall_s"][k] for s in seeds])) for k in STEPS}
    out["wall_s_mean"]["four used-by commands"] = float(sum(out["wall_s_mean"][k] for k in STEPS[:4]))
    return out


def plot(seeds: list[dict], summary: dict, path: Path, title: str) -> None:
    """Per-seed rates of the default evaluation and of the sampled one, with the goal lines and the mean's interval."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(max(9.0, 0.9 * len(seeds)) * 1.6, 3.8), sharey=True)
    xs = np.arange(len(seeds))
    for ax, key in zip(axes, ("eval", "eval sampled"), strict=True):
        for i, (rate, label) in enumerate(((RATES[0], "reached without collision"), (RATES[1], "collided"),
                                           (RATES[2], "in region at the end (strict)"))):
            ax.bar(xs + (i - 1) * 0.27, [s["eval"][key][rate] for s in seeds], 0.27, label=label)
        ax.axhline(0.9, color="k", lw=0.8, ls="--", label="goal: reached w/o collision 0.90")
        ax.axhline(0.05, color="r", lw=0.8, ls=":", label="goal: collided 0.05")
        m = summary[key][RATES[0]]
        ax.set_title(f"{'csql eval (card: greedy ' + str(summary[key]['greedy']) + ')' if key == 'eval' else key}: "
                     f"reached w/o collision {m['mean']:.3f} [{m['ci95'][0]:.3f}, {m['ci95'][1]:.3f}]", fontsize=9)
        ax.set_xticks(xs, [str(s["seed"]) for s in seeds])
        ax.set_xlabel("seed")
        ax.set_ylim(0, 1.05)
    axes[0].legend(fontsize=7, loc="center left")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--seed-start", type=int, default=10, help="first seed (seeds 0-9 were used to tune the arm)")
    ap.add_argument("--jobs", type=int, default=2, help="seeds at once (CPUs of the embedded Ray)")
    ap.add_argument("--work", default="/tmp/csql_compose_arm", help="registries and Ray's experiment folder")
    ap.add_argument("--address", default=None, help="an existing Ray cluster (default: an embedded local Ray)")
    ap.add_argument("--name", default="compose_arm")
    ap.add_argument("--report", action="store_true",
                    help="write the JSON and figure from the seeds the experiment has finished so far; run nothing")
    args = ap.parse_args()
    if args.seeds <= 0 or args.jobs <= 0:
        raise SystemExit("--seeds and --jobs must be positive")
    import ray
    from ray import tune

    work = Path(args.work).resolve()
    experiment = work / args.name
    t0 = time.perf_counter()
    if args.report:
        if not tune.Tuner.can_restore(str(experiment)):
            raise SystemExit(f"--report: no experiment at {experiment}")
        trials = tune.ExperimentAnalysis(str(experiment)).trials
        seeds = sorted((json.loads(t.last_result["result"]) for t in trials if "result" in (t.last_result or {})),
                       key=lambda s: s["seed"])
        if not seeds:
            raise SystemExit(f"--report: no seed of {experiment} has finished")
        return write_report(seeds, args, None, planned=len(trials))
    work.mkdir(parents=True, exist_ok=True)
    if args.address:
        ray.init(address=args.address)
    else:
        ray.init(num_cpus=args.jobs, include_dashboard=False, object_store_memory=200 * 2**20,
                 _temp_dir=str(work / "ray"), log_to_driver=False)
    trainable = tune.with_resources(run_seed, {"cpu": 1})
    if tune.Tuner.can_restore(str(experiment)):
        tuner = tune.Tuner.restore(str(experiment), trainable, resume_errored=True)
    else:
        space = {"seed": tune.grid_search(list(range(args.seed_start, args.seed_start + args.seeds))),
                 "work": str(work)}
        tuner = tune.Tuner(trainable, param_space=space,
                           run_config=tune.RunConfig(name=args.name, storage_path=str(work), verbose=1))
    results = tuner.fit()
    errors = [str(r.error).splitlines()[0] for r in results if r.error]
    if errors:
        raise SystemExit(f"{len(errors)} seed(s) failed (run the same command again to retry them): {errors[0]}")
    seeds = sorted((json.loads(r.metrics["result"]) for r in results), key=lambda s: s["seed"])
    write_report(seeds, args, t0, planned=len(seeds))


def write_report(seeds: list[dict], args, t0: float | None, planned: int) -> None:
    """bench/results/<name>.json (every per-seed number, the summary, command, machine) and its figure; ``t0``: when
    the run started (None for ``--report``, which runs nothing)."""
    summary = summarize(seeds)
    payload = {"benchmark": "compose_arm", "command": command(), "machine": machine(), "config": vars(args),
               "seeds_finished": len(seeds), "seeds_planned": planned,
               "commands": {k: "csql " + " ".join(v) for k, v in commands(seeds[0]["seed"], "REG").items()},
               "wall_s": None if t0 is None else round(time.perf_counter() - t0, 1), "summary": summary,
               "seeds": seeds}
    print(f"wrote {write_json(args.name, payload)}")
    plot(seeds, summary, RESULTS / f"{args.name}.png",
         f"{args.name}: the used-by commands at their defaults, seeds {seeds[0]['seed']}-{seeds[-1]['seed']}, "
         f"{summary['eval']['episodes']} episodes each, on {COMBINED}")
    print(f"wrote {RESULTS / f'{args.name}.png'}")
    print(json.dumps({k: summary[k] for k in ("eval", "eval sampled")}, indent=1)[:3000])


if __name__ == "__main__":
    main()
