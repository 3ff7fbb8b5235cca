"""bench/multigoal: SQL vs DDPG on the multi-goal task over seeds, as a sweep plus a report (issue 2).

The sweep (``bench/sweep_bench.py`` on ``csql sweep``) trains SQL and DDPG at every seed with the
`csql train --task multigoal` defaults (10k env steps), evaluating 100 rollouts every 500 steps; each trained policy
goes into the sweep's registry. The report reads each run's evaluation curve: the distinct goals reached and the
goal counts at the end, and the first env step (and training wall time) at which all four goals were reached; over
seeds, per algo, the mean, IQM and 95% bootstrap interval (resampling seeds) of the final goals reached and success
rate, and of the first step with all four over the seeds that reached them. It loads the first seed's trained entry
of each algo for the paper-style figure (trajectories and Q landscapes). Writes bench/results/NAME.json, NAME.png
(goals reached and success over training, one line per seed) and NAME_<algo>_seed<S>.png.

    python bench/multigoal.py --seeds 0-4
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import RESULTS  # noqa: E402
from bench.sweep_bench import add_sweep_args, run_bench_sweep, write_bench  # noqa: E402
from composable_sql.sweep.plan import SweepOptions  # noqa: E402

TASK = "multigoal"
ALGOS = ("sql", "ddpg")
LOOP = ["eval_every=500", "eval_episodes=100"]
"""100 evaluation rollouts every 500 env steps."""


def analyse_run(run: dict) -> dict:
    """A run's final goals and the first evaluation at which it reached all four goals (from its curve)."""
    curve = run["curve"]
    first = next((row for row in curve if row["goals_reached"] == 4), None)
    final = curve[-1]
    return {
        "key": run["key"], "algo": run["algo"], "seed": run["seed"], "entry": run["entry"],
        "goals_reached": final["goals_reached"], "goal_counts": final["goal_counts"],
        "success_rate": final["success_rate"], "mean_return": final["mean_return"],
        "first_step_all_four": first["step"] if first else None,
        "first_train_wall_s_all_four": round(first["train_wall_s"], 1) if first else None,
    }


def summarize(rows: list[dict]) -> dict:
    """Per algo, over seeds: ``sweep.stats.describe`` (n, mean, IQM, 95% bootstrap interval) of the final goals
    reached and success rate, and of the first step with all four goals over the seeds that reached them (``n``
    says how many; None if none did); the per-seed values (None: never)."""
    from composable_sql.sweep.stats import describe

    out = {}
    for algo in dict.fromkeys(r["algo"] for r in rows):
        rs = [r for r in rows if r["algo"] == algo]
        firsts = [r["first_step_all_four"] for r in rs]
        reached = [f for f in firsts if f is not None]
        out[algo] = {
            "seeds": [r["seed"] for r in rs],
            "goals_reached": describe([[r["goals_reached"] for r in rs]]),
            "success_rate": describe([[r["success_rate"] for r in rs]]),
            "seeds_all_four_goals": sum(r["goals_reached"] == 4 for r in rs),
            "first_step_all_four_reached_seeds": describe([reached]) if reached else None,
            "goals_reached_per_seed": [r["goals_reached"] for r in rs],
            "first_step_all_four_per_seed": firsts,
            "first_train_wall_s_all_four_per_seed": [r["first_train_wall_s_all_four"] for r in rs],
        }
    return out


def plot(runs: list[dict], path: Path) -> None:
    """Distinct goals reached (left) and success rate (right) over training: each run's curve, one line per seed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    colors = {"sql": "tab:blue", "ddpg": "tab:orange"}
    seeds = sorted({r["seed"] for r in runs})
    labelled: set[str] = set()
    for r in runs:
        steps = [c["step"] for c in r["curve"]]
        jitter = (seeds.index(r["seed"]) - (len(seeds) - 1) / 2) * 0.03  # lines of equal values stay apart
        label = None if r["algo"] in labelled else r["algo"]
        labelled.add(r["algo"])
        color = colors.get(r["algo"], "gray")
        axes[0].plot(steps, [c["goals_reached"] + jitter for c in r["curve"]], color=color, alpha=0.7, label=label)
        axes[1].plot(steps, [c["success_rate"] for c in r["curve"]], color=color, alpha=0.7, label=label)
    axes[0].set_ylabel("distinct goals reached (100 rollouts)")
    axes[1].set_ylabel("success rate (100 rollouts)")
    for ax in axes:
        ax.set_xlabel("env steps")
        ax.legend()
        ax.grid(alpha=0.3)
    fig.suptitle("multigoal: SQL vs DDPG, one line per seed")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def paper_figures(results: dict, name: str) -> list[Path]:
    """The paper-style figure (``figures.multigoal.plot_multigoal``) of each algo's first seed, from its registry
    entry."""
    from composable_sql.figures.multigoal import plot_multigoal
    from composable_sql.storage.registry import Registry
    from composable_sql.tasks import make_env

    reg = Registry(results["sweep"]["registry"])
    out = []
    for algo in dict.fromkeys(r["algo"] for r in results["runs"]):
        run = min((r for r in results["runs"] if r["algo"] == algo), key=lambda r: r["seed"])
        policy, _ = reg.load(run["entry"])
        out.append(plot_multigoal(policy, make_env(TASK), RESULTS / f"{name}_{algo}_seed{run['seed']}.png", seed=0))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="0-4", help="seeds: a range 0-4, a list 0,3,5, or both (default 0-4)")
    ap.add_argument("--steps", type=int, default=None, help="env steps per run (default: the task's, 10000)")
    add_sweep_args(ap, "multigoal")
    args = ap.parse_args()
    opts = SweepOptions(task=TASK, seeds=args.seeds, algo=",".join(ALGOS), steps=args.steps, set=list(LOOP))
    results = run_bench_sweep(opts, args)
    if results is None:
        return
    rows = [analyse_run(run) for run in results["runs"]]
    summary = summarize(rows)
    config = {"task": TASK, "steps": args.steps or results["runs"][0]["steps"], "loop": LOOP,
              "learners": "csql train --task multigoal defaults (alpha 10, K 32, M 16, 2x128, batch 128)"}
    path = write_bench(args.name, results, {"benchmark": "multigoal", "config": config, "summary": summary,
                                            "per_run": rows}, baseline="ddpg")
    plot(results["runs"], RESULTS / f"{args.name}.png")
    paper_figures(results, args.name)
    for algo, s in summary.items():
        print(f"{algo}: goals per seed {s['goals_reached_per_seed']}, first step with all four "
              f"{s['first_step_all_four_per_seed']}, final success {s['success_rate']['mean']:.2f} "
              f"[{s['success_rate']['ci_low']:.2f}, {s['success_rate']['ci_high']:.2f}]")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
