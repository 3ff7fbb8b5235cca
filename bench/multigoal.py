"""bench/multigoal: SQL vs DDPG on the multi-goal task, several seeds (issue 2).

For each seed and algo: train with `csql train --task multigoal` defaults (10k env
steps) and evaluate 100 rollouts every 500 steps; record distinct goals reached, the
first env step (and training wall time) at which all four goals were reached, and the
final goal counts. Writes bench/results/multigoal.json and multigoal.png, plus the
paper-style figure of seed 0 for each algo.

    python bench/multigoal.py --seeds 5 --jobs 2
"""

from __future__ import annotations

import argparse
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import RESULTS, command, machine, write_json  # noqa: E402


def run_one(algo: str, seed: int, steps: int, threads: int, eval_every: int) -> dict:
    import torch

    torch.set_num_threads(threads)
    from composable_sql.algos import train_on_task
    from composable_sql.plotting import plot_multigoal
    from composable_sql.tasks import make_env

    t0 = time.perf_counter()
    out = train_on_task(
        "multigoal", algo, steps=steps, seed=seed,
        train_overrides={"eval_every": eval_every, "eval_episodes": 100},
    )
    wall = time.perf_counter() - t0
    curve = out.result.curve
    first = next((row for row in curve if row["goals_reached"] == 4), None)
    if seed == 0:
        plot_multigoal(out.policy, make_env("multigoal"), RESULTS / f"multigoal_{algo}_seed0.png", seed=0)
    final = curve[-1]
    return {
        "algo": algo,
        "seed": seed,
        "goals_reached": final["goals_reached"],
        "goal_counts": final["goal_counts"],
        "success_rate": final["success_rate"],
        "mean_return": final["mean_return"],
        "first_step_all_four": first["step"] if first else None,
        "first_train_wall_s_all_four": round(first["train_wall_s"], 1) if first else None,
        "wall_s": round(wall, 1),
        "curve": [{k: r[k] for k in ("step", "train_wall_s", "goals_reached", "success_rate", "mean_return")}
                  for r in curve],
    }


def plot(runs: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    colors = {"sql": "tab:blue", "ddpg": "tab:orange"}
    for r in runs:
        steps = [c["step"] for c in r["curve"]]
        jitter = (r["seed"] - 2) * 0.03
        axes[0].plot(steps, [c["goals_reached"] + jitter for c in r["curve"]], color=colors[r["algo"]],
                     alpha=0.7, label=r["algo"] if r["seed"] == 0 else None)
        axes[1].plot(steps, [c["success_rate"] for c in r["curve"]], color=colors[r["algo"]], alpha=0.7,
                     label=r["algo"] if r["seed"] == 0 else None)
    axes[0].set_ylabel("distinct goals reached (100 rollouts)")
    axes[1].set_ylabel("success rate (100 rollouts)")
    for ax in axes:
        ax.set_xlabel("env steps")
        ax.legend()
        ax.grid(alpha=0.3)
    fig.suptitle("multigoal: SQL vs DDPG, one line per seed")
    fig.tight_layout()
    fig.savefig(path, dpi=90)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--steps", type=int, default=10_000)
    ap.add_argument("--eval-every", type=int, default=500)
    ap.add_argument("--jobs", type=int, default=2, help="parallel processes (each gets threads)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads per process")
    ap.add_argument("--algos", default="sql,ddpg")
    args = ap.parse_args()
    RESULTS.mkdir(parents=True, exist_ok=True)
    jobs = [(a, s) for a in args.algos.split(",") for s in range(args.seeds)]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.jobs) as pool:
        futs = [pool.submit(run_one, a, s, args.steps, args.threads, args.eval_every) for a, s in jobs]
        runs = [f.result() for f in futs]
    summary = {}
    for algo in args.algos.split(","):
        rs = [r for r in runs if r["algo"] == algo]
        firsts = [r["first_step_all_four"] for r in rs]
        summary[algo] = {
            "goals_reached_per_seed": [r["goals_reached"] for r in rs],
            "seeds_all_four_goals": sum(r["goals_reached"] == 4 for r in rs),
            "first_step_all_four_per_seed": firsts,
            "first_train_wall_s_all_four_per_seed": [r["first_train_wall_s_all_four"] for r in rs],
            "mean_success_rate": sum(r["success_rate"] for r in rs) / len(rs),
        }
    payload = {
        "benchmark": "multigoal",
        "command": command(),
        "machine": machine(),
        "settings": {"steps": args.steps, "eval_every": args.eval_every, "eval_episodes": 100,
                     "jobs": args.jobs, "threads_per_job": args.threads,
                     "config": "csql train --task multigoal defaults (alpha 10, K 32, M 16, 2x128, batch 128)"},
        "summary": summary,
        "runs": runs,
        "total_wall_s": round(time.perf_counter() - t0, 1),
    }
    path = write_json("multigoal", payload)
    plot(runs, RESULTS / "multigoal.png")
    for algo, s in summary.items():
        print(f"{algo}: goals per seed {s['goals_reached_per_seed']}, first step with all four "
              f"{s['first_step_all_four_per_seed']}")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
