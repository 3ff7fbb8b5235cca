"""bench/explore_paths: end-effector paths of policies pretrained on a broad task, for several alphas (issue 6).

The manipulation analog of the SQL paper's figure of quadruped centre-of-mass traces after pretraining on "run in
any direction" (§5.3). Two sweeps (``bench/sweep_bench.py`` on ``csql sweep``) train on the broad task (``explore``
on the robosuite arm, ``mw-explore`` on the Meta-World Sawyer), all with the same budget and seeds: soft
Q-learning at each ``--alphas`` value (``--grid alpha=...``) and DDPG as the deterministic peer. Each run is an
ordinary training run whose policy goes into the sweep's registry (one final evaluation episode, no curve).

The report loads each trained entry and rolls it out 20 times (sampled actions; DDPG acts without its exploration
noise), keeping the end-effector path. Per run:
  * R = || mean_i u_i ||, u_i the unit vector of episode i's final eef displacement from its start: 1 = every
    episode goes the same way, ~0 = directions spread over the sphere;
  * the mean final distance from the start (did it move at all) and the mean return.
Per setting, over seeds: mean, IQM and 95% bootstrap interval (resampling seeds) of each. A MaxEnt learner should
keep many directions alive (small R) and a deterministic one should not (R near 1).

    python bench/explore_paths.py --family robosuite --alphas 0.01,0.1,1.0 --steps 10000
Writes bench/results/NAME.json and NAME.png (the first seed's paths seen from above and from the side).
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

TASKS = {"robosuite": "explore", "metaworld": "mw-explore"}
EPISODES = 20
"""Rollouts of each trained policy in the report."""
ROLLOUT_SEED_OFFSET = 7_919
"""The report's rollouts use reset seeds from run seed + this (as the stored results did)."""
LOOP = ["eval_every=0", "eval_episodes=1"]
"""No evaluations during training but the final one (one episode): the report rolls the policy out itself."""


def direction_concentration(starts: np.ndarray, ends: np.ndarray) -> float:
    """R = || mean_i (e_i - s_i) / ||e_i - s_i|| ||: 1 = one direction for every episode, 0 = balanced spread."""
    d = np.asarray(ends, float) - np.asarray(starts, float)
    n = np.linalg.norm(d, axis=1, keepdims=True)
    u = d / np.maximum(n, 1e-9)
    return float(np.linalg.norm(u.mean(axis=0)))


def policy_label(run: dict) -> str:
    """``SQL alpha=0.1`` or ``DDPG``."""
    alpha = (run.get("grid") or {}).get("alpha")
    return f"SQL alpha={float(alpha):g}" if run["algo"] == "sql" and alpha is not None else run["algo"].upper()


def analyse_run(run: dict, registry: str) -> dict:
    """Roll the run's trained entry out ``EPISODES`` times: its eef paths, R, distance and return."""
    from composable_sql.evaluation import rollout
    from composable_sql.storage.registry import Registry
    from composable_sql.tasks import make_env

    policy, _ = Registry(registry).load(run["entry"])
    ro = rollout(policy, make_env(run["task"]), EPISODES, int(run["seed"]) + ROLLOUT_SEED_OFFSET, keep_paths=True)
    paths = [np.asarray(p, float)[:, :3] for p in ro.paths]  # obs[:3] is the eef / hand position on both arms
    starts, ends = np.stack([p[0] for p in paths]), np.stack([p[-1] for p in paths])
    return {"key": run["key"], "task": run["task"], "algo": run["algo"], "setting": run["setting"],
            "label": policy_label(run), "seed": run["seed"], "entry": run["entry"], "steps": run["steps"],
            "concentration_R": direction_concentration(starts, ends),
            "mean_final_distance": float(np.mean(np.linalg.norm(ends - starts, axis=1))),
            "mean_return": float(np.mean(ro.returns)), "paths": [p[::2].round(4).tolist() for p in paths]}


def summarize(rows: list[dict]) -> dict:
    """Per policy label, over seeds: ``sweep.stats.describe`` (n, mean, IQM, 95% bootstrap interval) of R, the mean
    final distance and the mean return, and the per-seed values."""
    from composable_sql.sweep.stats import describe

    out = {}
    for label in dict.fromkeys(r["label"] for r in rows):
        rs = [r for r in rows if r["label"] == label]
        out[label] = {"seeds": [r["seed"] for r in rs]}
        for k in ("concentration_R", "mean_final_distance", "mean_return"):
            out[label][k] = describe([[r[k] for r in rs]])
            out[label][f"{k}_per_seed"] = [round(r[k], 4) for r in rs]
    return out


def plot(rows: list[dict], summary: dict, path: Path) -> None:
    """One column per policy: the first seed's paths from above (x-y) and from the front (y-z)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    first = [next(r for r in rows if r["label"] == label) for label in summary]
    fig, axes = plt.subplots(2, len(first), figsize=(3.3 * len(first), 6.4), squeeze=False)
    for col, r in enumerate(first):
        for p in map(np.asarray, r["paths"]):
            axes[0, col].plot(p[:, 1], p[:, 0], lw=0.8, alpha=0.7)
            axes[1, col].plot(p[:, 1], p[:, 2], lw=0.8, alpha=0.7)
            for ax, (i, j) in ((axes[0, col], (1, 0)), (axes[1, col], (1, 2))):
                ax.plot(p[0, i], p[0, j], "k.", ms=3)
        s = summary[r["label"]]["concentration_R"]
        axes[0, col].set_title(f"{r['label']}, seed {r['seed']}: R = {r['concentration_R']:.2f}\n"
                               f"mean R over {s['n']} seed(s) {s['mean']:.2f}", fontsize=9)
        axes[0, col].set_xlabel("y [m]")
        axes[0, col].set_ylabel("x [m] (from above)")
        axes[1, col].set_xlabel("y [m]")
        axes[1, col].set_ylabel("z [m] (from the front)")
        for ax in axes[:, col]:
            ax.set_aspect("equal", adjustable="datalim")
    fig.suptitle(f"end-effector paths on {first[0]['task']} after pretraining ({first[0]['steps']} steps); "
                 "R = concentration of final directions (1 = all alike)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--family", choices=sorted(TASKS), default="robosuite")
    ap.add_argument("--alphas", default="0.01,0.1,1.0", help="SQL temperatures (default 0.01,0.1,1.0)")
    ap.add_argument("--steps", type=int, default=8000, help="env steps per run (default 8000)")
    ap.add_argument("--seeds", default="0", help="seeds: a range 0-4, a list 0,3,5, or both (default 0)")
    add_sweep_args(ap, "explore_paths")
    args = ap.parse_args()
    task = TASKS[args.family]
    common = {"task": task, "seeds": args.seeds, "steps": args.steps, "set": list(LOOP)}
    parts = [run_bench_sweep(SweepOptions(algo="sql", grid=[f"alpha={args.alphas}"], **common), args, "sql"),
             run_bench_sweep(SweepOptions(algo="ddpg", **common), args, "ddpg")]
    done = [p for p in parts if p is not None]
    if args.dry_run or not done:
        return
    rows = [analyse_run(run, part["sweep"]["registry"]) for part in done for run in part["runs"]]
    summary = summarize(rows)
    for label, s in summary.items():
        r, d, g = s["concentration_R"], s["mean_final_distance"], s["mean_return"]
        print(f"{label:16s} R {r['mean']:.2f} [{r['ci_low']:.2f}, {r['ci_high']:.2f}] distance {d['mean']:.2f} m "
              f"return {g['mean']:.1f} ({r['n']} seed(s))")
    config = {"family": args.family, "task": task, "alphas": args.alphas, "steps": args.steps, "seeds": args.seeds,
              "episodes": EPISODES, "rollout_seed_offset": ROLLOUT_SEED_OFFSET, "loop": LOOP,
              "report_rollouts": "sampled actions of each trained registry entry (DDPG: no exploration noise)"}
    plot(rows, summary, RESULTS / f"{args.name}.png")
    path = write_bench(args.name, done,
                       {"benchmark": "explore_paths", "config": config, "summary": summary, "per_run": rows})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
