"""bench/explore_paths: end-effector paths of policies pretrained on a broad task, for several alphas (issue 6).

The manipulation analog of the SQL paper's figure of quadruped centre-of-mass traces after
pretraining on "run in any direction" (§5.3): train soft Q-learning on the broad task
(``explore`` on the robosuite arm, ``mw-explore`` on the Meta-World Sawyer) at each ``--alphas``
value, and DDPG as the deterministic peer, all with the same budget; then roll each policy out
``--episodes`` times (sampled actions; DDPG acts with its own exploration noise off) and keep
the end-effector path. Per policy:
  * R = || mean_i u_i ||, u_i the unit vector of episode i's final eef displacement from its
    start: 1 = every episode goes the same way, ~0 = directions spread over the sphere;
  * the mean final distance from the start (did it move at all) and the mean return.
A MaxEnt learner should keep many directions alive (small R) and a deterministic one should
not (R near 1).

    python bench/explore_paths.py --family robosuite --alphas 0.01,0.1,1.0 --steps 8000
Writes bench/results/explore_paths.json and explore_paths.png (paths seen from above and from the side).
"""

from __future__ import annotations

import argparse
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import RESULTS, command, machine, write_json  # noqa: E402

TASKS = {"robosuite": "explore", "metaworld": "mw-explore"}


def direction_concentration(starts: np.ndarray, ends: np.ndarray) -> float:
    """R = || mean_i (e_i - s_i) / ||e_i - s_i|| ||: 1 = one direction for every episode, 0 = balanced spread."""
    d = np.asarray(ends, float) - np.asarray(starts, float)
    n = np.linalg.norm(d, axis=1, keepdims=True)
    u = d / np.maximum(n, 1e-9)
    return float(np.linalg.norm(u.mean(axis=0)))


def run_one(job) -> dict:
    task, algo, alpha, steps, seed, episodes, threads = job
    import torch

    torch.set_num_threads(threads)
    from composable_sql.algos import train_on_task
    from composable_sql.evaluation import rollout
    from composable_sql.tasks import make_env

    t0 = time.perf_counter()
    out = train_on_task(task, algo, steps=steps, seed=seed, alpha=alpha,
                        train_overrides={"eval_every": 0, "eval_episodes": 1})
    wall = time.perf_counter() - t0
    ro = rollout(out.policy, make_env(task), episodes, seed + 7_919, keep_paths=True)
    paths = [np.asarray(p, float)[:, :3] for p in ro.paths]  # obs[:3] is the eef / hand position on both arms
    starts, ends = np.stack([p[0] for p in paths]), np.stack([p[-1] for p in paths])
    label = f"SQL alpha={alpha:g}" if algo == "sql" else "DDPG"
    row = {"task": task, "algo": algo, "alpha": alpha, "label": label, "seed": seed, "steps": steps,
           "train_wall_s": round(wall, 1), "concentration_R": direction_concentration(starts, ends),
           "mean_final_distance": float(np.mean(np.linalg.norm(ends - starts, axis=1))),
           "mean_return": float(np.mean(ro.returns)), "paths": [p[::2].round(4).tolist() for p in paths]}
    print(f"{label:16s} R {row['concentration_R']:.2f} distance {row['mean_final_distance']:.2f} m "
          f"return {row['mean_return']:.1f} ({wall:.0f} s)", flush=True)
    return row


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(rows), figsize=(3.3 * len(rows), 6.4), squeeze=False)
    for col, r in enumerate(rows):
        for p in map(np.asarray, r["paths"]):
            axes[0, col].plot(p[:, 1], p[:, 0], lw=0.8, alpha=0.7)
            axes[1, col].plot(p[:, 1], p[:, 2], lw=0.8, alpha=0.7)
            for ax, (i, j) in ((axes[0, col], (1, 0)), (axes[1, col], (1, 2))):
                ax.plot(p[0, i], p[0, j], "k.", ms=3)
        axes[0, col].set_title(f"{r['label']}\nR = {r['concentration_R']:.2f}", fontsize=9)
        axes[0, col].set_xlabel("y [m]")
        axes[0, col].set_ylabel("x [m] (from above)")
        axes[1, col].set_xlabel("y [m]")
        axes[1, col].set_ylabel("z [m] (from the front)")
        for ax in axes[:, col]:
            ax.set_aspect("equal", adjustable="datalim")
    fig.suptitle(f"end-effector paths on {rows[0]['task']} after pretraining ({rows[0]['steps']} steps); "
                 "R = concentration of final directions (1 = all alike)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--family", choices=sorted(TASKS), default="robosuite")
    ap.add_argument("--alphas", default="0.01,0.1,1.0")
    ap.add_argument("--no-ddpg", dest="ddpg", action="store_false")
    ap.add_argument("--steps", type=int, default=8000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--name", default="explore_paths")
    args = ap.parse_args()
    task = TASKS[args.family]
    alphas = [float(a) for a in args.alphas.split(",")]
    jobs = [(task, "sql", a, args.steps, args.seed, args.episodes, args.threads) for a in alphas]
    if args.ddpg:
        jobs.append((task, "ddpg", None, args.steps, args.seed, args.episodes, args.threads))
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        rows = list(pool.map(run_one, jobs))
    plot(rows, RESULTS / f"{args.name}.png")
    payload = {"benchmark": "explore_paths", "command": command(), "machine": machine(), "config": vars(args),
               "wall_s": round(time.perf_counter() - t0, 1),
               "summary": {r["label"]: {k: r[k] for k in ("concentration_R", "mean_final_distance", "mean_return")}
                           for r in rows},
               "runs": rows}
    print(f"wrote {write_json(args.name, payload)}")


if __name__ == "__main__":
    main()
