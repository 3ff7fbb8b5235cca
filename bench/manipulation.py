"""bench/manipulation: soft Q-learning against Stable-Baselines3 SAC on the arm tasks and Meta-World (issue 5).

A sweep definition plus a report. The sweep (``csql sweep`` on Ray Tune, through ``bench/sweep_bench.py``) is
tasks x seeds x {ours at its defaults (``sql``), SB3 SAC at its own defaults (``sb3-sac``,
``composable_sql.sweep.peers``)}, each trial at the task's default steps (``--steps`` to cut them). Both are evaluated
on ``--eval-episodes`` episodes with the same reset seeds every ``eval_every`` env steps (the task's own interval,
``csql config --task T``, unless ``--eval-every``) and at the end: ours with its stochastic policy, as the training
loop evaluates it, SAC deterministically, as SB3's ``evaluate_policy`` does. An episode is a success if
``info['success']`` was true at any step.

The report, ``bench/results/NAME.json``: every run's curve and ``csql sweep-report``'s tables (success and return at
each evaluation budget: mean, interquartile mean and 95% bootstrap interval over seeds, and the paired difference
to sb3-sac), the training wall time at each budget (evaluation excluded; ours over SAC's, the mean over the same
seeds) and, with ``--greedy N``, ours' trained entries evaluated at the end acting best-of-N by Q on the same
episodes. ``NAME.png``: the learning curves with their intervals. The same command resumes a stopped run.

    python bench/manipulation.py                                          # all four tasks, seeds 0-2
    python bench/manipulation.py --tasks mw/reach-v3 --seeds 0-11 --greedy 64 --name manipulation_mw
    python bench/manipulation.py --tasks mw/reach-v3 --seeds 0-3 --steps 10000 --cpus 2 \\
        --name manipulation_mw_sweep_repro --work /tmp/csql_bench/manipulation_mw_repro
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import RESULTS  # noqa: E402
from bench.sweep_bench import add_sweep_args, run_bench_sweep, write_bench  # noqa: E402
from composable_sql.sweep.plan import SweepOptions  # noqa: E402

DEFAULT_TASKS = ("reach-left", "avoid-obstacle", "reach-left+avoid-obstacle", "mw/reach-v3")
ALGOS = ("sql", "sb3-sac")
BASELINE = "sb3-sac"


def sweep_options(args: argparse.Namespace) -> SweepOptions:
    """The benchmark's trials as ``csql sweep`` options."""
    sets = [f"eval_episodes={args.eval_episodes}"]
    if args.eval_every is not None:
        sets.append(f"eval_every={args.eval_every}")
    return SweepOptions(task=args.tasks, seeds=args.seeds, algo=",".join(ALGOS), set=sets, steps=args.steps)


def wall_times(results: dict, baseline: str = BASELINE) -> dict:
    """Per task and setting, at each budget every seed has: the training wall time over seeds (``describe``) and its
    mean over the mean of the baseline's on the seeds both have (``ratio_to_baseline``)."""
    from composable_sql.sweep.report import budgets, grouped
    from composable_sql.sweep.stats import describe

    def at(run: dict, step: int) -> float | None:
        row = next((c for c in run["curve"] if c["step"] == step), None)
        return None if row is None or row.get("train_wall_s") is None else float(row["train_wall_s"])

    out: dict = {}
    for task, settings in grouped(results["runs"]).items():
        base = settings.get(baseline, {})
        out[task] = {}
        for setting, by_seed in settings.items():
            rows = []
            for step in budgets(by_seed):
                vals = {s: v for s, r in by_seed.items() if (v := at(r, step)) is not None}
                if not vals:
                    continue
                row = {"step": step, "train_wall_s": describe([list(vals.values())])}
                ref = {s: v for s, r in base.items() if s in vals and (v := at(r, step)) is not None}
                if setting != baseline and ref:
                    mine = [vals[s] for s in ref]
                    row["ratio_to_baseline"] = (sum(mine) / len(mine)) / (sum(ref.values()) / len(ref))
                    row["ratio_seeds"] = sorted(ref)
                rows.append(row)
            out[task][setting] = rows
    return out


def greedy_final(results: dict, n: int, baseline: str = BASELINE) -> dict:
    """Ours' trained entries acting best-of-``n`` by Q, on the episodes of the training loop's last evaluation
    (``seed + 7919``, as many as it had), with a trial's torch threads; each run gains ``greedy`` (n, step,
    success_rate, mean_return) and the result per task and setting is the success over seeds and its paired
    difference to the baseline's final success."""
    import torch

    from composable_sql.evaluation import rollout, summarize
    from composable_sql.storage.registry import Registry
    from composable_sql.sweep.peers import EVAL_SEED
    from composable_sql.sweep.report import grouped
    from composable_sql.sweep.stats import describe, paired_difference
    from composable_sql.tasks import get_task, make_env

    torch.set_num_threads(int(results["sweep"]["threads_per_trial"]))  # the trials' arithmetic (their thread count)
    reg = Registry(results["sweep"]["registry"])
    for run in results["runs"]:
        if not run.get("entry"):
            continue
        policy, _ = reg.load(run["entry"])
        spec, final = get_task(run["task"]), run["final"]
        ev = summarize(rollout(policy, make_env(run["task"]), int(final["episodes"]), run["seed"] + EVAL_SEED,
                               greedy=n), spec.metrics)
        run["greedy"] = {"n": n, "step": final["step"], "success_rate": ev["success_rate"],
                         "mean_return": ev["mean_return"]}
        print(f"greedy {n}: {run['key']}: success {ev['success_rate']:.2f} (sampled {final['success_rate']:.2f})",
              flush=True)
    out: dict = {}
    for task, settings in grouped(results["runs"]).items():
        base = {s: float(r["final"]["success_rate"]) for s, r in settings.get(baseline, {}).items()}
        for setting, by_seed in settings.items():
            vals = {s: float(r["greedy"]["success_rate"]) for s, r in by_seed.items() if "greedy" in r}
            if not vals:
                continue
            row = {"n": n, "seeds": sorted(vals), "success": describe([list(vals.values())])}
            if base and set(vals) & set(base):
                row["success_vs_baseline_final"] = paired_difference([vals], [base])
            out.setdefault(task, {})[setting] = row
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", default=",".join(DEFAULT_TASKS), help="comma-separated task names")
    ap.add_argument("--seeds", default="0-2", help="seeds as csql sweep takes them: 0-2, 0,3,5 (default 0-2)")
    ap.add_argument("--steps", type=int, default=None, help="env steps per trial (default: each task's)")
    ap.add_argument("--eval-every", type=int, default=None,
                    help="env steps between evaluations (default: each task's own interval)")
    ap.add_argument("--eval-episodes", type=int, default=20, help="episodes per evaluation (default 20)")
    ap.add_argument("--greedy", type=int, default=0, metavar="N",
                    help="also evaluate ours' trained entries at the end acting best-of-N by Q (default 0: off)")
    add_sweep_args(ap, "manipulation")
    args = ap.parse_args()
    from composable_sql.cli.common import MAX_GREEDY

    if not 0 <= args.greedy <= MAX_GREEDY:
        raise SystemExit(f"error: --greedy must be between 0 and {MAX_GREEDY} (got {args.greedy})")
    results = run_bench_sweep(sweep_options(args), args)
    if results is None:  # --dry-run
        return
    extra = {"benchmark": "manipulation", "baseline": BASELINE, "train_wall_s": wall_times(results)}
    if args.greedy:
        extra["greedy_final"] = greedy_final(results, args.greedy)
    figure = RESULTS / f"{args.name}.png"
    path = write_bench(args.name, results, extra, BASELINE, figure)
    from composable_sql.sweep.report import grouped

    for task, settings in grouped(results["runs"]).items():
        for setting, by_seed in settings.items():
            finals = [float(r["final"]["success_rate"]) for r in by_seed.values()]
            print(f"{task:28s} {setting:8s} final success {sum(finals) / len(finals):.2f} over {len(finals)} seed(s)")
    print(f"wrote {path} and {figure}; tables: csql sweep-report {results['sweep']['out']} --baseline {BASELINE}")


if __name__ == "__main__":
    main()
