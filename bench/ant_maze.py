"""bench/ant_maze: a MaxEnt-pretrained ant fine-tuned on mazes, against a DDPG pretraining and scratch (issue 40;
Soft Q-Learning paper, section 5.3).

The paper's claim: a soft Q-learning policy pretrained to run in any direction learns a maze faster when fine-tuned
than a deterministic (DDPG) pretraining or a random start. Here, as a sweep definition plus a report
(``bench/sweep_bench.py`` on ``csql sweep``; the stages are bench/finetune's, family ``ant``):

  1. pretraining (``ant-any``: reward = torso speed in any direction): soft Q-learning and DDPG, seed 0,
     ``--pretrain-steps`` env steps, checkpointed every fifth of the run (a stopped sweep resumes there);
  2. fine-tuning on ``ant-hallway`` and ``ant-umaze`` from the SQL entry, the DDPG entry and scratch, seeds
     0..``--seeds``-1, equal budgets (``--steps``), an evaluation of ``--eval-episodes`` every ``--eval-every``
     env steps (``csql finetune``'s library call for an init: alpha anneals log-linearly to 0.001 over half the
     run; ``csql train``'s for scratch);
  3. the report, from every run's evaluation curve: success and final distance of the torso to the goal at each
     evaluation, the env steps to the first evaluation with a success (censored at the budget when there is none),
     the area under the success curve; each over seeds with mean, IQM and a 95% bootstrap interval
     (``sweep.stats.describe``), the SQL init paired seed by seed with DDPG and scratch; and the torso paths of
     every final policy (``--path-episodes`` rollouts, sampled actions) drawn over the maze.
  The claim is stated as met on a maze when the SQL init's mean steps to first success is below both others' and
  the paired differences' intervals lie below zero; "ahead, not separated" when only the means are.

``--cost`` measures what an ant env step costs first (no sweep): the env step alone and one SQL update at the ant's
shapes (29-d observation, 8-d action, the task's networks) for each batch size and thread count, to choose the
cheapest settings the runs can afford.

    python bench/ant_maze.py --cost
    python bench/ant_maze.py --seeds 3 --pretrain-steps 100000 --steps 60000 --eval-every 10000
Writes bench/results/NAME.json, NAME.png (success and distance against env steps, one line per init, the
interval over seeds shaded) and NAME_paths.png; work files under --work (default /tmp/csql_bench/NAME). The same
command resumes a stopped run.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench import finetune as ft  # noqa: E402
from bench.common import RESULTS, command, machine, write_json  # noqa: E402
from bench.sweep_bench import add_sweep_args, work_dir, write_bench  # noqa: E402
from composable_sql.sweep.plan import SCRATCH  # noqa: E402

FAMILY = "ant"
TASKS = ft.FAMILIES[FAMILY]["tasks"]
INITS = ("maxent", "ddpg", "scratch")
RESAMPLES = 10_000
PATH_SEED_OFFSET = 104_729
"""The report's rollouts reset from run seed + this (apart from the training evaluations' seeds)."""
PATH_EVERY = 5
"""Torso positions kept every this many steps of a report rollout."""
COST_REPEATS = 5
"""``--cost``: interleaved repeats of every timing (this machine's run-to-run spread is about +-15%)."""


# --------------------------------------------------------------------------- the cost of a step
def time_env_step(task: str, steps: int) -> float:
    """Milliseconds per env step of ``task`` under uniform-random actions (resets included)."""
    from composable_sql.tasks import make_env

    env = make_env(task)
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, env.action_space.shape))
        if term or trunc:
            env.reset()
    out = 1000 * (time.perf_counter() - t0) / steps
    env.close()
    return out


def time_update(task: str, batch: int, threads: int, updates: int) -> float:
    """Milliseconds per soft Q-learning update at ``task``'s shapes and alpha, batch ``batch``, ``threads`` torch
    threads (bench/throughput's timing on a random replay)."""
    import torch

    from bench.throughput import time_sql_updates
    from composable_sql.learners.sql import SoftQLearner, SQLConfig
    from composable_sql.tasks import get_task, make_env

    torch.set_num_threads(threads)
    env = make_env(task)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    env.close()
    cfg = SQLConfig(alpha=get_task(task).default_alpha, batch_size=batch)
    return 1000 / time_sql_updates(SoftQLearner(obs_dim, act_dim, cfg, "cpu", 0), cfg, updates)


def cost(args: argparse.Namespace) -> None:
    """``--cost``: env step and update times, each the median over ``COST_REPEATS`` interleaved repeats (the range in
    the JSON); bench/results/NAME_cost.json."""
    combos = [(threads, batch) for threads in (1, 2) for batch in (64, 128, 256)]
    env_runs: dict[str, list[float]] = {t: [] for t in ("ant-any", *TASKS)}
    upd_runs: dict[tuple[int, int], list[float]] = {c: [] for c in combos}
    for _ in range(COST_REPEATS):
        for t in env_runs:
            env_runs[t].append(time_env_step(t, 3000))
        for threads, batch in combos:
            upd_runs[threads, batch].append(time_update("ant-hallway", batch, threads, 300))
    env_ms = {t: {"median": round(float(np.median(v)), 3), "min": round(min(v), 3), "max": round(max(v), 3)}
              for t, v in env_runs.items()}
    rows = [{"threads": c[0], "batch": c[1], "update_ms": round(float(np.median(v)), 2),
             "min": round(min(v), 2), "max": round(max(v), 2)} for c, v in upd_runs.items()]
    for r in rows:
        print(f"update: {r['threads']} thread(s), batch {r['batch']}: {r['update_ms']:.2f} ms "
              f"[{r['min']:.2f}, {r['max']:.2f}]")
    for t, m in env_ms.items():
        print(f"env step {t}: {m['median']:.3f} ms [{m['min']:.3f}, {m['max']:.3f}]")
    path = write_json(f"{args.name}_cost", {"benchmark": "ant_maze --cost", "command": command(),
                                            "machine": machine(), "repeats": COST_REPEATS,
                                            "statistic": "median over interleaved repeats",
                                            "env_step_ms": env_ms, "updates": rows})
    print(f"wrote {path}")


# --------------------------------------------------------------------------- the report
def first_success_step(curve: list[dict]) -> int | None:
    """The env step of the first evaluation with a success (``success_rate`` > 0); None if there is none."""
    return next((int(r["step"]) for r in curve if float(r.get("success_rate") or 0.0) > 0), None)


def curve_points(curve: list[dict]) -> dict:
    """Per evaluation: step, success rate and mean final distance to the goal (m)."""
    return {"step": [int(r["step"]) for r in curve],
            "success": [float(r.get("success_rate") or 0.0) for r in curve],
            "goal_distance": [float(r["final_goal_distance"]) for r in curve]}


def measures(runs: list[dict], names: dict[str, str]) -> dict:
    """Per maze and init: per-seed curves, steps to first success, AUC, final success and distance, each over
    seeds; the SQL init paired with the others; the paper's comparison as met / ahead / not met."""
    from composable_sql.sweep.stats import describe, paired_difference

    out: dict = {}
    for task in dict.fromkeys(r["task"] for r in runs):
        per: dict = {}
        firsts: dict[str, dict[int, float]] = {}
        for init in INITS:
            rs = sorted((r for r in runs if r["task"] == task and names[r["grid"]["init"]] == init),
                        key=lambda r: r["seed"])
            if not rs:
                continue
            budget = int(rs[0]["steps"])
            pts = [curve_points(r["curve"]) for r in rs]
            hits = [first_success_step(r["curve"]) for r in rs]
            firsts[init] = {int(r["seed"]): float(h if h is not None else budget) for r, h in zip(rs, hits,
                                                                                                   strict=True)}
            per[init] = {
                "setting": rs[0]["setting"], "seeds": [r["seed"] for r in rs], "budget": budget,
                "curves": pts, "first_success_step": hits, "reached": sum(h is not None for h in hits),
                "first_success_censored": describe([list(firsts[init].values())], n_resamples=RESAMPLES),
                "auc": describe([[float(np.mean(p["success"])) if p["success"] else 0.0 for p in pts]],
                                n_resamples=RESAMPLES),
                "final_success": describe([[p["success"][-1] if p["success"] else 0.0 for p in pts]],
                                          n_resamples=RESAMPLES),
                "final_goal_distance": describe([[p["goal_distance"][-1] for p in pts if p["goal_distance"]]],
                                                n_resamples=RESAMPLES),
            }
        verdict = "not run"
        if "maxent" in firsts and {"ddpg", "scratch"} <= firsts.keys():
            diffs = {o: paired_difference([firsts["maxent"]], [firsts[o]], n_resamples=RESAMPLES)
                     for o in ("ddpg", "scratch")}
            per["maxent_minus"] = diffs
            ahead = all(d["mean"] < 0 for d in diffs.values())
            separated = all(d["ci_high"] < 0 for d in diffs.values())
            verdict = "met" if separated else "ahead, not separated" if ahead else "not met"
        per["claim"] = verdict
        out[task] = per
    return out


def torso_paths(run: dict, registry: str, episodes: int) -> list[list[list[float]]]:
    """``episodes`` rollouts of the run's final entry (sampled actions): torso xy every PATH_EVERY steps."""
    from composable_sql.evaluation import rollout
    from composable_sql.storage.registry import Registry
    from composable_sql.tasks import make_env

    policy, _ = Registry(registry).load(run["entry"])
    env = make_env(run["task"])
    res = rollout(policy, env, episodes, int(run["seed"]) + PATH_SEED_OFFSET, keep_paths=True)
    env.close()
    return [np.round(np.asarray(p, float)[::PATH_EVERY, :2], 3).tolist() for p in res.paths]  # obs[:2]: torso xy


def plot_curves(table: dict, path: Path) -> None:
    """Success and final goal distance against env steps per maze: per init the mean over seeds and the range."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(table)
    fig, axes = plt.subplots(2, len(tasks), figsize=(5.5 * len(tasks), 7), squeeze=False)
    colors = {"maxent": "tab:blue", "ddpg": "tab:orange", "scratch": "tab:gray"}
    for j, task in enumerate(tasks):
        for init in INITS:
            m = table[task].get(init)
            if not m:
                continue
            steps = m["curves"][0]["step"]
            for i, key in enumerate(("success", "goal_distance")):
                vals = np.array([c[key] for c in m["curves"]], float)  # [seeds, points]
                ax = axes[i, j]
                ax.plot(steps, vals.mean(0), color=colors[init], label=f"{init} ({len(vals)} seeds)")
                ax.fill_between(steps, vals.min(0), vals.max(0), color=colors[init], alpha=0.15)
        axes[0, j].set_title(f"{task}: {table[task]['claim']}")
        axes[0, j].set_ylabel("success rate")
        axes[1, j].set_ylabel("final distance to the goal (m)")
        for ax in axes[:, j]:
            ax.set_xlabel("env steps of fine-tuning")
            ax.grid(alpha=0.3)
            ax.legend()
    fig.suptitle("ant mazes: SQL-pretrained vs DDPG-pretrained vs scratch (mean over seeds, range shaded)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_paths(paths: dict, path: Path) -> None:
    """The torso paths of every final policy over its maze: a row per maze, a column per init."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Rectangle

    from composable_sql.tasks import make_env
    from composable_sql.tasks.locomotion import CELL, GOAL_RADIUS

    tasks = list(paths)
    fig, axes = plt.subplots(len(tasks), len(INITS), figsize=(4.2 * len(INITS), 4 * len(tasks)), squeeze=False)
    for i, task in enumerate(tasks):
        env = make_env(task)
        walls, goal, start = env.unwrapped.walls, env.unwrapped.goal, (0.0, 0.0)  # the start cell is the origin
        env.close()
        for j, init in enumerate(INITS):
            ax = axes[i, j]
            for x, y in walls:
                ax.add_patch(Rectangle((x - CELL / 2, y - CELL / 2), CELL, CELL, color="0.75"))
            ax.add_patch(Circle(tuple(goal), GOAL_RADIUS, color="tab:green", alpha=0.4))
            ax.plot(*start, "k^")
            for seed, eps in sorted(paths[task].get(init, {}).items()):
                for k, ep in enumerate(eps):
                    xy = np.asarray(ep)
                    ax.plot(xy[:, 0], xy[:, 1], lw=1, alpha=0.7, color=f"C{seed % 10}",
                            label=f"seed {seed}" if k == 0 else None)
            ax.set_aspect("equal")
            lo, hi = walls.min(0) - CELL / 2, walls.max(0) + CELL / 2
            ax.set_xlim(lo[0], hi[0])
            ax.set_ylim(lo[1], hi[1])
            ax.set_title(f"{task}, {init}")
            if paths[task].get(init):
                ax.legend(fontsize=7, loc="lower right")
    fig.suptitle("torso paths of the final policies (sampled actions)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def print_table(table: dict) -> None:
    for task, per in table.items():
        print(f"{task}: the paper's comparison: {per['claim']}")
        for init in INITS:
            m = per.get(init)
            if not m:
                continue
            f, a, d = m["first_success_censored"], m["auc"], m["final_goal_distance"]
            hits = ", ".join("-" if h is None else str(h) for h in m["first_success_step"])
            print(f"  {init:8s} first success [{hits}] mean {f['mean']:.0f} [{f['ci_low']:.0f}, {f['ci_high']:.0f}]; "
                  f"AUC {a['mean']:.2f} [{a['ci_low']:.2f}, {a['ci_high']:.2f}]; final distance {d['mean']:.2f} m "
                  f"[{d['ci_low']:.2f}, {d['ci_high']:.2f}]")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cost", action="store_true", help="measure env step and update costs only (no sweep)")
    ap.add_argument("--seeds", type=int, default=3, help="fine-tuning seeds 0..N-1 per maze and init (default 3)")
    ap.add_argument("--pretrain-steps", type=int, default=100_000, help="ant-any env steps per pretraining")
    ap.add_argument("--steps", type=int, default=60_000, help="fine-tuning env steps per run")
    ap.add_argument("--eval-every", type=int, default=10_000)
    ap.add_argument("--eval-episodes", type=int, default=5)
    ap.add_argument("--path-episodes", type=int, default=2, help="report rollouts of each final policy")
    ap.add_argument("--threads-per-trial", type=int, default=1)
    add_sweep_args(ap, "ant_maze")
    args = ap.parse_args()
    if args.cost:
        cost(args)
        return
    for flag in ("seeds", "pretrain_steps", "steps", "eval_every", "eval_episodes", "path_episodes"):
        if getattr(args, flag) < 1:
            ap.error(f"--{flag.replace('_', '-')} must be >= 1 (got {getattr(args, flag)})")
    # bench/finetune's stages take per-family settings
    args.pretrain_steps = {FAMILY: args.pretrain_steps}
    args.steps, args.eval_every = {FAMILY: args.steps}, {FAMILY: args.eval_every}
    args.targets, args.sets = {FAMILY: TASKS}, []
    registry = str(Path(work_dir(args)) / "registry")
    ft.precheck(FAMILY, args, registry)
    pre, inits = ft.pretrain(FAMILY, args, registry)
    if pre is None:
        print(f"then the fine-tuning sweep: {len(TASKS)} mazes x {len(INITS)} inits x {args.seeds} seeds")
        return
    results = ft.finetune(FAMILY, args, registry, inits)
    if results is None:
        return
    names = {SCRATCH: "scratch"} | {ref: name for name, ref in inits.items()}
    table = measures(results["runs"], names)
    paths: dict = {t: {} for t in TASKS}
    for run in results["runs"]:
        eps = torso_paths(run, registry, args.path_episodes)
        paths[run["task"]].setdefault(names[run["grid"]["init"]], {})[int(run["seed"])] = eps
    print_table(table)
    config = {k: v for k, v in vars(args).items() if k not in ("dry_run", "cost", "targets", "sets")}
    extra = {"benchmark": "ant_maze", "config": config, "inits": names,
             "pretrained": ft.pretrained_rows(FAMILY, pre), "measures": table, "torso_paths": paths}
    out = write_bench(args.name, results, extra, ft.BASELINE)
    plot_curves(table, RESULTS / f"{args.name}.png")
    plot_paths(paths, RESULTS / f"{args.name}_paths.png")
    print(f"wrote {out}, {args.name}.png and {args.name}_paths.png")


if __name__ == "__main__":
    main()
