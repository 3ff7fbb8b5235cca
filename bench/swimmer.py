"""bench/swimmer: SQL vs DDPG on swimmer-finish over seeds, as a sweep plus a report (issue 6; paper section 5.2).

The swimmer earns its centre of mass's speed away from x = 0 in either direction, plus a one-off bonus for
crossing the finish line at x = +1.5 m (composable_sql.tasks.locomotion). The sweep (``bench/sweep_bench.py`` on
``csql sweep``) trains SQL (the task's alpha 0.03) and DDPG at every seed with the task's defaults for ``--steps``
env steps, evaluating 3 episodes every ``--eval-every`` steps; each trained policy goes into the sweep's registry.

The report loads each trained entry and rolls it out 5 times (sampled actions; reset seeds fixed by the run seed):
per run the final x displacement of each episode, the direction it swims (forward: mean displacement > 0),
whether it crosses (at least half of the episodes crossed), the episode step at which each episode first reached
the line, and x over time (every 10th step). From the run's evaluation curve: the first training step whose
evaluation had a crossing episode. Over seeds, per algo: mean, IQM and 95% bootstrap interval (resampling seeds)
of the forward and crossing indicators and of the displacement. The paper reports all SQL runs forward and ~80%
of DDPG runs. Writes bench/results/NAME.json and NAME.png; the same command resumes a stopped sweep.

    python bench/swimmer.py --seeds 0-5 --steps 50000 --eval-every 10000
    python bench/swimmer.py --seeds 0-2 --steps 100000 --eval-every 20000 --name swimmer_100k
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import RESULTS  # noqa: E402
from bench.sweep_bench import add_sweep_args, run_bench_sweep, write_bench  # noqa: E402
from composable_sql.sweep.plan import SweepOptions  # noqa: E402

TASK = "swimmer-finish"
ALGOS = ("sql", "ddpg")
EVAL_EPISODES = 3
"""Evaluation episodes of the learning curve (the task's default is 5; the stored results used 3)."""
FINAL_EPISODES = 5
"""Rollouts of each trained policy in the report."""
FINAL_SEED_OFFSET = 104_729
"""The report's rollouts use reset seeds from run seed + this (apart from the training evaluations' seed + 7919)."""
PATH_EVERY = 10
"""x over time is kept every this many episode steps."""


def first_crossing_step(xs: np.ndarray, finish_x: float) -> int | None:
    """The first episode step t >= 1 with x_t >= ``finish_x`` (``xs[0]`` is the reset); None if it never does."""
    hit = np.flatnonzero(np.asarray(xs, float)[1:] >= finish_x)
    return int(hit[0]) + 1 if hit.size else None


def first_crossed_eval_step(curve: list[dict]) -> int | None:
    """The env step of the first evaluation in which an episode crossed the line (``crossed_fraction`` > 0)."""
    return next((int(r["step"]) for r in curve if r.get("crossed_fraction", 0) > 0), None)


def analyse_run(run: dict, registry: str, finish_x: float) -> dict:
    """Roll the run's trained entry out ``FINAL_EPISODES`` times; its direction, crossing and x over time."""
    from composable_sql.evaluation import rollout
    from composable_sql.storage.registry import Registry
    from composable_sql.tasks import make_env

    policy, _ = Registry(registry).load(run["entry"])
    final = rollout(policy, make_env(TASK), FINAL_EPISODES, int(run["seed"]) + FINAL_SEED_OFFSET, keep_paths=True)
    disp = [float(i["x_displacement"]) for i in final.final_infos]
    crossed = [bool(i["crossed"]) for i in final.final_infos]
    xs = [np.asarray(p, float)[:, 0] for p in final.paths]  # obs[0]: x of the centre of mass
    mean_disp = float(np.mean(disp))
    return {
        "key": run["key"], "algo": run["algo"], "seed": run["seed"], "entry": run["entry"],
        "final_x_displacement": disp, "mean_final_x_displacement": mean_disp,
        "direction": "forward" if mean_disp > 0 else "backward",
        "final_crossed": crossed, "crossed": sum(crossed) * 2 >= len(crossed),
        "final_crossing_step": [first_crossing_step(x, finish_x) for x in xs],
        "first_crossed_eval_step": first_crossed_eval_step(run["curve"]),
        "final_mean_return": float(np.mean(final.returns)),
        "x_paths": [[round(float(v), 4) for v in x[::PATH_EVERY]] for x in xs],
    }


def summarize(rows: list[dict]) -> dict:
    """Per algo, over seeds (one value per run): forward, crossing, both (0/1) and the mean final displacement,
    each as ``sweep.stats.describe`` (n, mean, IQM, 95% bootstrap interval over seeds)."""
    from composable_sql.sweep.stats import describe

    out = {}
    for algo in dict.fromkeys(r["algo"] for r in rows):
        rs = [r for r in rows if r["algo"] == algo]
        forward = [float(r["direction"] == "forward") for r in rs]
        crossed = [float(r["crossed"]) for r in rs]
        out[algo] = {
            "seeds": [r["seed"] for r in rs],
            "forward": describe([forward]),
            "crossed": describe([crossed]),
            "forward_and_crossed": describe([[f * c for f, c in zip(forward, crossed, strict=True)]]),
            "mean_final_x_displacement": describe([[r["mean_final_x_displacement"] for r in rs]]),
            "mean_final_x_displacement_per_seed": [round(r["mean_final_x_displacement"], 3) for r in rs],
            "first_crossed_eval_step_per_seed": [r["first_crossed_eval_step"] for r in rs],
        }
    return out


def plot(rows: list[dict], runs: list[dict], path: Path, finish_x: float) -> None:
    """Left: x over time of every run's report episodes; right: every run's evaluation return."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    colors = {"sql": "tab:blue", "ddpg": "tab:orange"}
    labelled: set[str] = set()
    for r in rows:
        for xs in r["x_paths"]:
            axes[0].plot([PATH_EVERY * i for i in range(len(xs))], xs, color=colors.get(r["algo"], "gray"),
                         alpha=0.5, lw=1, label=None if r["algo"] in labelled else r["algo"])
            labelled.add(r["algo"])
    labelled.clear()
    for run in runs:
        axes[1].plot([c["step"] for c in run["curve"]], [c["mean_return"] for c in run["curve"]],
                     color=colors.get(run["algo"], "gray"), alpha=0.7,
                     label=None if run["algo"] in labelled else run["algo"])
        labelled.add(run["algo"])
    axes[0].axhline(finish_x, color="k", ls="--", lw=1, label="finish line")
    axes[0].set_xlabel("episode step (trained policy)")
    axes[0].set_ylabel("x of the centre of mass (m)")
    axes[1].set_xlabel("env steps")
    axes[1].set_ylabel(f"eval return ({EVAL_EPISODES} episodes)")
    for ax in axes:
        ax.legend()
        ax.grid(alpha=0.3)
    fig.suptitle("swimmer-finish: SQL vs DDPG, every run's report episodes / learning curves")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="0-5", help="seeds: a range 0-5, a list 0,3,5, or both (default 0-5)")
    ap.add_argument("--steps", type=int, default=50_000, help="env steps per run (default 50000)")
    ap.add_argument("--eval-every", type=int, default=10_000, help="env steps between evaluations (default 10000)")
    add_sweep_args(ap, "swimmer")
    args = ap.parse_args()
    if args.eval_every <= 0:
        ap.error(f"--eval-every must be a positive number of env steps (got {args.eval_every})")
    opts = SweepOptions(task=TASK, seeds=args.seeds, algo=",".join(ALGOS), steps=args.steps,
                        set=[f"eval_every={args.eval_every}", f"eval_episodes={EVAL_EPISODES}"])
    results = run_bench_sweep(opts, args)
    if results is None:
        return
    from composable_sql.tasks.locomotion import FINISH_BONUS, FINISH_X

    rows = [analyse_run(run, results["sweep"]["registry"], FINISH_X) for run in results["runs"]]
    summary = summarize(rows)
    config = {"task": TASK, "steps": args.steps, "eval_every": args.eval_every, "eval_episodes": EVAL_EPISODES,
              "final_episodes": FINAL_EPISODES, "final_seed_offset": FINAL_SEED_OFFSET, "finish_x": FINISH_X,
              "finish_bonus": FINISH_BONUS,
              "learners": "task defaults (SQL alpha 0.03, 2x128, batch 128, M 16, K 16; DDPG OU sigma 0.3)",
              "report_rollouts": "sampled actions of each trained registry entry"}
    path = write_bench(args.name, results, {"benchmark": "swimmer", "config": config, "summary": summary,
                                            "per_run": rows}, baseline="ddpg")
    plot(rows, results["runs"], RESULTS / f"{args.name}.png", FINISH_X)
    for algo, s in summary.items():
        print(f"{algo}: forward {s['forward']['mean']:.2f} [{s['forward']['ci_low']:.2f}, "
              f"{s['forward']['ci_high']:.2f}], crossed {s['crossed']['mean']:.2f}, displacement per seed "
              f"{s['mean_final_x_displacement_per_seed']}, first crossing evaluation per seed "
              f"{s['first_crossed_eval_step_per_seed']}")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
