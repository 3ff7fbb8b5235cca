"""bench/swimmer: SQL vs DDPG on swimmer-finish, several seeds (issue 6; paper section 5.2).

The swimmer earns its centre of mass's speed away from x = 0 in either direction, plus a one-off bonus
for crossing the finish line at x = +1.5 m (composable_sql.tasks.locomotion). For each
seed and algo: train with the task's defaults at ``--steps`` env steps (SQL at ``--alpha``),
evaluating every ``--eval-every`` steps; then roll the final policy out ``--final-episodes``
times (reset seeds fixed by the run seed) and record per episode the final x displacement
and whether it crossed. A run "swims forward" when its mean final displacement is > 0 and
"crosses" when at least half of its final episodes crossed. The paper reports all SQL runs
forward and ~80% of DDPG runs. Writes bench/results/swimmer.json and swimmer.png.

    python bench/swimmer.py --seeds 3 --steps 50000 --eval-every 10000 --jobs 2 --threads 1
    python bench/swimmer.py --seeds 3 --seed-start 3 --jobs 2 --name swimmer_seeds35   # more seeds, then:
    python bench/swimmer.py --merge swimmer_seeds02,swimmer_seeds35 --name swimmer
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import RESULTS, command, machine, write_json  # noqa: E402

TASK = "swimmer-finish"
CURVE_KEYS = ("step", "train_wall_s", "mean_return", "forward_fraction", "crossed_fraction", "mean_x_displacement")


def run_one(algo: str, seed: int, steps: int, threads: int, eval_every: int, alpha: float,
            final_episodes: int) -> dict:
    import numpy as np
    import torch

    torch.set_num_threads(threads)
    from composable_sql.algos import train_on_task
    from composable_sql.evaluation import rollout
    from composable_sql.tasks import make_env

    t0 = time.perf_counter()
    out = train_on_task(
        TASK, algo, steps=steps, seed=seed, alpha=alpha if algo == "sql" else None,
        train_overrides={"eval_every": eval_every, "eval_episodes": 3},
    )
    wall = time.perf_counter() - t0
    final = rollout(out.policy, make_env(TASK), final_episodes, seed + 104_729, keep_paths=True)
    disp = [float(i["x_displacement"]) for i in final.final_infos]
    crossed = [bool(i["crossed"]) for i in final.final_infos]
    mean_disp = float(np.mean(disp))
    return {
        "algo": algo,
        "seed": seed,
        "alpha": alpha if algo == "sql" else None,
        "final_x_displacement": disp,
        "mean_final_x_displacement": mean_disp,
        "direction": "forward" if mean_disp > 0 else "backward",
        "final_crossed": crossed,
        "crossed": sum(crossed) * 2 >= len(crossed),
        "final_mean_return": float(np.mean(final.returns)),
        "train_episodes": len(out.result.episodes),
        "train_episodes_crossed": sum(bool(e["success"]) for e in out.result.episodes),
        "wall_s": round(wall, 1),
        "curve": [{k: r[k] for k in CURVE_KEYS} for r in out.result.curve],
        # x of the centre of mass along each final episode (obs[0]), every 10th step, for the figure
        "x_paths": [[round(float(x), 4) for x in p[::10, 0]] for p in final.paths],
    }


def plot(runs: list[dict], path: Path, finish_x: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    colors = {"sql": "tab:blue", "ddpg": "tab:orange"}
    labelled: set[str] = set()
    curves_labelled: set[str] = set()
    for r in runs:
        c = colors.get(r["algo"], "gray")
        for k, xs in enumerate(r["x_paths"]):
            label = r["algo"] if (k == 0 and r["algo"] not in labelled) else None
            labelled.add(r["algo"])
            axes[0].plot([10 * i for i in range(len(xs))], xs, color=c, alpha=0.5, lw=1, label=label)
        steps = [row["step"] for row in r["curve"]]
        axes[1].plot(steps, [row["mean_return"] for row in r["curve"]], color=c, alpha=0.7,
                     label=r["algo"] if r["algo"] not in curves_labelled else None)
        curves_labelled.add(r["algo"])
    axes[0].axhline(finish_x, color="k", ls="--", lw=1, label="finish line")
    axes[0].set_xlabel("episode step (final policy)")
    axes[0].set_ylabel("x of the centre of mass (m)")
    axes[1].set_xlabel("env steps")
    axes[1].set_ylabel("eval return (3 episodes)")
    for ax in axes:
        ax.legend()
        ax.grid(alpha=0.3)
    fig.suptitle("swimmer-finish: SQL vs DDPG, every run's final episodes / learning curves")
    fig.tight_layout()
    fig.savefig(path, dpi=90)


def merged_runs(names: list[str]) -> tuple[list[dict], list[dict]]:
    """The runs of several result files (bench/results/NAME.json), refusing a repeated (algo, seed) and
    files run with other settings (``keys``)."""
    keys = ("task", "steps", "eval_every", "eval_episodes", "sql_alpha", "final_episodes", "reward", "finish_x",
            "finish_bonus", "learners")
    sources, runs, seen = [], [], set()
    for name in names:
        path = RESULTS / f"{name}.json"
        if not path.is_file():
            raise ValueError(f"--merge: no {path}")
        data = json.loads(path.read_text())
        for k in keys if sources else ():
            ours, first = data["config"].get(k), sources[0]["config"].get(k)
            if ours != first:
                raise ValueError(f"--merge: {name} has {k}={ours!r}, {names[0]} {first!r}")
        for r in data["runs"]:
            if (r["algo"], r["seed"]) in seen:
                raise ValueError(f"--merge: {r['algo']} seed {r['seed']} is in more than one of {', '.join(names)}")
            seen.add((r["algo"], r["seed"]))
            runs.append(r)
        sources.append(data)
    runs.sort(key=lambda r: (r["seed"], r["algo"]))
    return runs, sources


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--seed-start", type=int, default=0, help="first seed (seeds seed-start .. seed-start + seeds - 1)")
    ap.add_argument("--steps", type=int, default=50_000)
    ap.add_argument("--eval-every", type=int, default=10_000)
    ap.add_argument("--alpha", type=float, default=0.03, help="SQL temperature (the task's default)")
    ap.add_argument("--final-episodes", type=int, default=5)
    ap.add_argument("--jobs", type=int, default=1, help="parallel processes (each gets threads)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads per process")
    ap.add_argument("--algos", default="sql,ddpg")
    ap.add_argument("--name", default="swimmer", help="result name: bench/results/NAME.json and NAME.png")
    ap.add_argument("--from-partial", action="store_true",
                    help="no training: write NAME.json / .png from the runs in NAME.partial.jsonl (a stopped run)")
    ap.add_argument("--merge", default="", help="comma-separated result names: no training, write NAME.json / .png "
                    "from their runs (each (algo, seed) once, all at the same --steps and final episodes)")
    args = ap.parse_args()
    if args.seeds < 1 or args.seed_start < 0:
        ap.error("--seeds must be >= 1 and --seed-start >= 0")
    if args.merge and (args.from_partial or args.seed_start):
        ap.error("--merge trains nothing: it takes neither --from-partial nor --seed-start")
    if args.seed_start and args.name == ap.get_default("name"):
        ap.error("--seed-start: give the run its own --name (the default would overwrite swimmer.json)")
    from composable_sql.tasks.locomotion import FINISH_BONUS, FINISH_X

    algos = args.algos.split(",")
    partial = RESULTS / f"{args.name}.partial.jsonl"  # one line per finished run, written as runs finish
    t0 = time.perf_counter()
    if args.merge:
        try:
            runs, sources = merged_runs(args.merge.split(","))
        except ValueError as e:
            ap.error(str(e))
        present = {r["algo"] for r in runs}
        algos = [a for a in ("sql", "ddpg") if a in present] + sorted(present - {"sql", "ddpg"})
        args.steps, args.eval_every, args.alpha, args.final_episodes = (sources[0]["config"][k] for k in (
            "steps", "eval_every", "sql_alpha", "final_episodes"))
    elif args.from_partial:
        runs = [json.loads(line) for line in partial.read_text().splitlines() if line]
        algos = list(dict.fromkeys(r["algo"] for r in runs))
        args.steps = max(c["step"] for r in runs for c in r["curve"])  # the stopped run's budget
    else:
        jobs = [(a, s) for s in range(args.seed_start, args.seed_start + args.seeds) for a in algos]
        partial.write_text("")
        runs = []
        with ProcessPoolExecutor(args.jobs) as pool:
            futs = [pool.submit(run_one, a, s, args.steps, args.threads, args.eval_every, args.alpha,
                                args.final_episodes) for a, s in jobs]
            for f in as_completed(futs):
                runs.append(f.result())
                with partial.open("a") as out:
                    out.write(json.dumps(runs[-1]) + "\n")
                r = runs[-1]
                print(f"{r['algo']} seed {r['seed']}: {r['direction']}, displacement "
                      f"{r['mean_final_x_displacement']:+.2f} m, crossed {r['crossed']} ({r['wall_s']:.0f} s)",
                      flush=True)
        runs.sort(key=lambda r: (r["seed"], algos.index(r["algo"])))
    summary = {}
    for algo in algos:
        rs = [r for r in runs if r["algo"] == algo]
        summary[algo] = {
            "runs": len(rs),
            "forward_fraction": sum(r["direction"] == "forward" for r in rs) / len(rs),
            "crossed_fraction": sum(r["crossed"] for r in rs) / len(rs),
            "forward_and_crossed_fraction": sum(r["direction"] == "forward" and r["crossed"] for r in rs) / len(rs),
            "mean_final_x_displacement_per_seed": [round(r["mean_final_x_displacement"], 3) for r in rs],
            "train_episodes_crossed_per_seed": [r["train_episodes_crossed"] for r in rs],
        }
    payload = {
        "benchmark": "swimmer",
        "command": command(),
        "machine": machine(),
        "config": {"task": TASK, "steps": args.steps, "eval_every": args.eval_every, "eval_episodes": 3,
                   "final_episodes": args.final_episodes, "sql_alpha": args.alpha, "jobs": args.jobs,
                   "reward": "speed away from x = 0, (|x_t| - |x_{t-1}|) / dt (before: |v_x|, the 15k / 22k runs)",
                   "threads_per_job": args.threads, "finish_x": FINISH_X, "finish_bonus": FINISH_BONUS,
                   "learners": "task defaults (2x128, batch 128, M 16, K 16; DDPG OU sigma 0.3)",
                   "from_partial": args.from_partial},
        "summary": summary,
        "runs": runs,
        # a merge: each part's own command, machine, settings and wall (this file's jobs / threads / wall are None)
        **({"merged_from": [{"name": n, "command": p["command"], "machine": p["machine"], "config": p["config"],
                             "total_wall_s": p["total_wall_s"]} for n, p in zip(args.merge.split(","), sources,
                                                                                 strict=True)]}
           if args.merge else {}),
        "total_wall_s": None if args.merge else round(time.perf_counter() - t0, 1),
    }
    if args.merge:
        payload["config"] |= {"jobs": None, "threads_per_job": None}
    path = write_json(args.name, payload)
    plot(runs, RESULTS / f"{args.name}.png", FINISH_X)
    for algo, s in summary.items():
        print(f"{algo}: forward {s['forward_fraction']:.2f}, crossed {s['crossed_fraction']:.2f}, "
              f"displacement per seed {s['mean_final_x_displacement_per_seed']}")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
