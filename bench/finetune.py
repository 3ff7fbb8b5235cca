"""bench/finetune: MaxEnt-pretrained init vs DDPG-pretrained init vs scratch on new tasks (issue 6; SQL paper §5.3).

Per family (robosuite arm, Meta-World Sawyer):
  1. pretrain soft Q-learning and DDPG on the family's broad task (``explore`` / ``mw-explore``:
     reward = end-effector speed in any direction inside the workspace), ``--pretrain-steps``;
  2. on each new task of the family (not the pretraining task), for each seed, with equal
     budgets: fine-tune from the SQL init (``csql finetune``'s library path: alpha anneals
     log-linearly from the init's alpha to 0.001 over half the run), fine-tune from the DDPG init
     (the same schedule; its actor becomes a sampler with noise scale 1), and soft Q-learning
     from scratch with the task's defaults;
  3. evaluation every ``--eval-every`` env steps (``--eval-episodes`` episodes, sampled actions):
     env steps to 80% success, final success, area under the success curve (mean success over
     the evaluation points).
Goal: the MaxEnt init reaches 80% success in at most half the env steps of scratch on every task.
Family ``compose``: composition as initialization, the composed reach-left + avoid-obstacle policy
(constituents trained with their defaults, zero env steps after composing) fine-tuned on
``reach-left+avoid-obstacle`` against scratch on it, same budget (success: the combined task's
own flag, in the left region at the last step without ever touching the column).

    python bench/finetune.py --seeds 3 --jobs 2
Writes bench/results/finetune.json and finetune.png (one panel of curves per task).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import RESULTS, command, machine, write_json  # noqa: E402

PRETRAINED = (("maxent", "sql"), ("ddpg", "ddpg"), ("scratch", None))
FAMILIES = {
    "robosuite": {"pretrain": "explore", "tasks": ("reach-right", "reach-forward"), "inits": PRETRAINED},
    "metaworld": {"pretrain": "mw-explore", "tasks": ("mw/reach-v3", "mw-reach-left"), "inits": PRETRAINED},
    # composition as initialization: reach-left and avoid-obstacle trained with their defaults, composed
    # (mean weights, sampler fitted 500 steps, zero env steps), then fine-tuned on the combined task
    "compose": {"pretrain": ("reach-left", "avoid-obstacle"), "tasks": ("reach-left+avoid-obstacle",),
                "inits": (("composed", "composed"), ("scratch", None))},
}
INITS = ("maxent", "ddpg", "composed", "scratch")
THRESHOLD = 0.8


def pretrain(job) -> dict:
    family, algo, steps, threads, folder = job
    import torch

    torch.set_num_threads(threads)
    from composable_sql.algos import train_on_task
    from composable_sql.cards import trained_card
    from composable_sql.policy_io import save_policy
    from composable_sql.tasks import get_task, make_env

    task = FAMILIES[family]["pretrain"]
    t0 = time.perf_counter()
    if algo == "composed":
        return pretrain_composed(family, task, steps, folder, t0)
    out = train_on_task(task, algo, steps=steps, seed=0, train_overrides={"eval_every": 0, "eval_episodes": 5})
    path = Path(folder) / f"{family}-{algo}"
    card = trained_card(get_task(task), make_env(task), out, algo, command())
    save_policy(path, out.policy, card, out.replay_states, overwrite=True, transitions=out.replay_transitions)
    wall = round(time.perf_counter() - t0, 1)
    print(f"pretrained {algo} on {task} ({steps} steps) in {wall:.0f} s", flush=True)
    return {"family": family, "algo": algo, "task": task, "steps": steps, "wall_s": wall, "path": str(path),
            "final": {k: v for k, v in out.result.final.items() if isinstance(v, float | int)}}


def pretrain_composed(family: str, tasks: tuple[str, ...], steps: int, folder: str, t0: float) -> dict:
    """Train each constituent (seed 0; ``steps`` each, 0: its task default), compose as ``csql compose`` does, save."""
    from composable_sql.algos import train_on_task
    from composable_sql.cards import trained_card
    from composable_sql.composition_entry import compose_entry, load_parent
    from composable_sql.policy_io import save_policy
    from composable_sql.tasks import get_task, make_env

    parents = []
    for task in tasks:
        out = train_on_task(task, "sql", steps=steps or None, seed=0,
                            train_overrides={"eval_every": 0, "eval_episodes": 5})
        path = Path(folder) / f"{family}-{task}"
        card = trained_card(get_task(task), make_env(task), out, "sql", command())
        save_policy(path, out.policy, card, out.replay_states, overwrite=True, transitions=out.replay_transitions)
        parents.append(load_parent(str(path), None))
    res = compose_entry(parents, bounds=False, eval_episodes=0, command=command())
    path = Path(folder) / f"{family}-composed"
    save_policy(path, res.policy, res.card, res.states, overwrite=True)
    wall = round(time.perf_counter() - t0, 1)
    steps = sum(steps or get_task(t).default_steps for t in tasks)
    print(f"trained {' and '.join(tasks)} ({steps} steps) and composed them in {wall:.0f} s", flush=True)
    return {"family": family, "algo": "composed", "task": "+".join(tasks), "steps": steps, "wall_s": wall,
            "path": str(path), "final": {}}


def parse_tasks(items: list[str], families: list[str]) -> dict[str, tuple[str, ...]]:
    """``--tasks FAMILY=T1,T2`` (repeatable) -> {family: tasks}; exits with one line on a bad family or task."""
    from composable_sql.errors import CsqlError
    from composable_sql.tasks import get_task

    out: dict[str, tuple[str, ...]] = {}
    for item in items:
        family, sep, names = item.partition("=")
        tasks = tuple(dict.fromkeys(t.strip() for t in names.split(",") if t.strip()))  # each task once
        if not sep or not tasks:
            sys.exit(f"error: --tasks takes FAMILY=T1,T2 (got {item!r})")
        if family not in families or family == "compose":
            sys.exit(f"error: --tasks {family}: not a pretrained family of this run ({', '.join(families)})")
        if family in out:
            sys.exit(f"error: --tasks {family} given twice; list all its tasks in one FAMILY=T1,T2")
        for t in tasks:
            try:
                get_task(t)
            except CsqlError as e:
                sys.exit(f"error: --tasks {family}: {e}")
            if t == FAMILIES[family]["pretrain"]:
                sys.exit(f"error: --tasks {family}: {t} is the pretraining task; fine-tune on new tasks")
        out[family] = tasks
    return out


def check_sets(sets: list[str], tasks: list[str]) -> None:
    """Exit with one line if a ``--set`` value is not a valid soft-Q or loop setting on one of the tasks."""
    from composable_sql.algos import prepare
    from composable_sql.errors import CsqlError

    if any(o.split("=", 1)[0].strip().replace("-", "_") == "hidden" for o in sets):
        sys.exit("error: --set hidden: the networks come from the init and cannot be resized when fine-tuning")
    for task in tasks if sets else ():
        try:
            prepare(task, "sql", overrides=sets)
        except CsqlError as e:
            sys.exit(f"error: --set: {e}")


def finetune_run(job) -> dict:
    task, init, seed, steps, every, episodes, threads, init_path, sets = job
    import torch

    torch.set_num_threads(threads)
    from composable_sql.algos import train_on_task
    from composable_sql.finetune import plan_finetune, run_finetune

    loop = {"eval_every": every, "eval_episodes": episodes}
    t0 = time.perf_counter()
    if init == "scratch":
        out = train_on_task(task, "sql", steps=steps, seed=seed, overrides=list(sets), train_overrides=loop)
        schedule = None
    else:
        plan = plan_finetune(init_path, task, steps=steps, seed=seed, overrides=list(sets), train_overrides=loop)
        out = run_finetune(plan)
        schedule = plan.schedule.card()
    # the task's own evaluation metrics (e.g. final_goal_distance on Meta-World reaches) are kept too
    curve = [{k: v for k, v in r.items() if k in ("step", "train_wall_s", "success_rate", "mean_return")
              or (k.startswith("final_") and isinstance(v, (int, float)))} for r in out.result.curve]
    row = {"task": task, "init": init, "seed": seed, "curve": curve, "schedule": schedule,
           "wall_s": round(time.perf_counter() - t0, 1), **curve_stats(curve)}
    print(f"{init:8s} {task:16s} seed {seed}: to-80% {row['steps_to_threshold']} final {row['final_success']:.2f} "
          f"auc {row['auc']:.2f} ({row['wall_s']:.0f} s)", flush=True)
    return row


def merge(names: list[str], name: str) -> None:
    """One finetune.json (+ PNG) from several runs: NAME (a finished NAME.json) or NAME.partial (its jsonl).

    A stopped run's budget per task is taken as the last evaluation step of its curves.
    """
    parts, pretrained, runs = [], [], []
    for n in names:
        if n.endswith(".partial"):
            pre, rows = read_partial(str(RESULTS / f"{n}.jsonl"))
            parts.append({"name": n, "command": "(stopped run; finished runs only)", "partial": True})
        else:
            d = json.loads((RESULTS / f"{n}.json").read_text())
            pre, rows = d["pretrained"], d["runs"]
            parts.append({"name": n, "command": d["command"], "machine": d["machine"], "wall_s": d["wall_s"],
                          "config": d["config"]})
        pretrained += pre
        runs += rows
    budget = {r["task"]: max(c["step"] for c in r["curve"]) for r in runs}
    payload = {"benchmark": "finetune", "command": command(), "machine": machine(), "merged_from": parts,
               "pretrained": pretrained, "summary": summarize(runs, budget), "runs": runs}
    path = write_json(name, payload)
    plot(runs, RESULTS / f"{name}.png")
    print(f"wrote {path} and {RESULTS / (name + '.png')}")


def read_partial(path: str) -> tuple[list[dict], list[dict]]:
    """(pretrained rows, finished run rows) of a NAME.partial.jsonl (earlier rows lose to later ones)."""
    pre, runs = {}, {}
    for line in Path(path).read_text().splitlines():
        row = json.loads(line) if line.strip() else None
        if row and "pretrained" in row:
            pre[(row["pretrained"]["family"], row["pretrained"]["algo"])] = row["pretrained"]
        elif row:
            runs[(row["task"], row["init"], row["seed"])] = row
    return list(pre.values()), list(runs.values())


def curve_stats(curve: list[dict]) -> dict:
    """First env step with success >= THRESHOLD (None if never), final success, AUC = mean success over points."""
    hit = next((r["step"] for r in curve if r["success_rate"] >= THRESHOLD), None)
    return {"steps_to_threshold": hit, "final_success": curve[-1]["success_rate"],
            "auc": float(np.mean([r["success_rate"] for r in curve]))}


def summarize(runs: list[dict], steps: dict[str, int]) -> dict:
    out: dict = {}
    for task in dict.fromkeys(r["task"] for r in runs):
        out[task] = {}
        for init in INITS:
            rs = [r for r in runs if r["task"] == task and r["init"] == init]
            if not rs:
                continue
            hits = [r["steps_to_threshold"] for r in rs]
            # a run that never reached the threshold counts as the full budget (a lower bound on its true value)
            eff = [h if h is not None else steps[task] for h in hits]
            out[task][init] = {"seeds": len(rs), "steps_to_threshold": hits,
                               "steps_to_threshold_mean_censored": float(np.mean(eff)),
                               "reached_threshold": sum(h is not None for h in hits),
                               "final_success_mean": float(np.mean([r["final_success"] for r in rs])),
                               "auc_mean": float(np.mean([r["auc"] for r in rs]))}
        s = out[task].get("scratch")
        for init in ("maxent", "composed"):
            m = out[task].get(init)
            if m and s:
                out[task][f"{init}_at_most_half_of_scratch"] = bool(
                    m["reached_threshold"] == m["seeds"] and
                    m["steps_to_threshold_mean_censored"] <= 0.5 * s["steps_to_threshold_mean_censored"])
    return out


def plot(runs: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(dict.fromkeys(r["task"] for r in runs))
    cols = min(len(tasks), 4)  # a grid of at most 4 panels a row, so a merged file stays readable
    rows = -(-len(tasks) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.5 * cols, 3.8 * rows), squeeze=False)
    colors = {"maxent": "tab:blue", "ddpg": "tab:red", "composed": "tab:green", "scratch": "tab:gray"}
    for ax in axes.flat[len(tasks):]:
        ax.set_visible(False)
    for ax, task in zip(axes.flat, tasks, strict=False):
        for r in (r for r in runs if r["task"] == task):
            ax.plot([c["step"] for c in r["curve"]], [c["success_rate"] for c in r["curve"]], color=colors[r["init"]],
                    alpha=0.8, marker="o", ms=2, label=r["init"] + " init" if r["seed"] == 0 else None)
        ax.axhline(THRESHOLD, color="k", lw=0.5, ls=":")
        ax.set_title(task, fontsize=10)
        ax.set_xlabel("env steps")
        ax.set_ylabel("success rate")
        ax.set_ylim(-0.05, 1.05)
        ax.legend(fontsize=8)
    fig.suptitle("fine-tuning from a MaxEnt (SQL) or deterministic (DDPG) pretrained init vs scratch; a line per seed")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--families", default=",".join(FAMILIES))
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--pretrain-steps", default="robosuite=10000,metaworld=20000")
    ap.add_argument("--steps", default="robosuite=6000,metaworld=15000,compose=5000",
                    help="fine-tuning budget per family")
    ap.add_argument("--eval-every", default="robosuite=1000,metaworld=2500,compose=1000")
    ap.add_argument("--tasks", action="append", default=[], metavar="FAMILY=T1,T2",
                    help="fine-tune on these tasks instead of the family's defaults (repeat per family), e.g. "
                         "metaworld=mw/drawer-close-v3,mw/button-press-topdown-v3")
    ap.add_argument("--eval-episodes", type=int, default=10)
    ap.add_argument("--set", action="append", default=[], dest="sets", metavar="KEY=VALUE",
                    help="a learner setting for every fine-tuning and scratch run (not the pretraining), as csql's "
                         "--set, e.g. reward_center=0.001")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=None, help="folder for the pretrained policies (default: a temp folder)")
    ap.add_argument("--name", default="finetune")
    ap.add_argument("--resume", default=None, metavar="PARTIAL.jsonl",
                    help="reuse the pretrained policies and the finished runs listed in a .partial.jsonl")
    ap.add_argument("--merge", default=None, metavar="A,B.partial",
                    help="only merge earlier results (NAME.json or NAME.partial.jsonl in bench/results) into --name")
    args = ap.parse_args()
    if args.merge:
        merge(args.merge.split(","), args.name)
        return

    def per_family(text: str) -> dict[str, int]:
        return {k: int(v) for k, v in (kv.split("=") for kv in text.split(","))}

    pre, steps, every = per_family(args.pretrain_steps), per_family(args.steps), per_family(args.eval_every)
    families = args.families.split(",")
    unknown = [f for f in families if f not in FAMILIES]
    if unknown:
        sys.exit(f"error: unknown family {unknown[0]!r}; known: {', '.join(FAMILIES)}")
    targets = {f: FAMILIES[f]["tasks"] for f in families} | parse_tasks(args.tasks, families)
    check_sets(args.sets, [t for f in families for t in targets[f]])
    folder = args.out or tempfile.mkdtemp(prefix="csql-finetune-")
    done_pre, done_runs = read_partial(args.resume) if args.resume else ([], [])
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        have = {(p["family"], p["algo"]) for p in done_pre if Path(p["path"]).is_dir()}
        pre_jobs = [(f, a, pre.get(f, 0), args.threads, folder) for f in families
                    for _, a in FAMILIES[f]["inits"] if a is not None and (f, a) not in have]
        pretrained = [p for p in done_pre if (p["family"], p["algo"]) in have] + list(pool.map(pretrain, pre_jobs))
        paths = {(p["family"], p["algo"]): p["path"] for p in pretrained}
        jobs = []  # seed-major: a run stopped early still has every task at its first seeds
        for seed in range(args.seeds):
            for f in families:
                for task in targets[f]:
                    for init, algo in FAMILIES[f]["inits"]:
                        jobs.append((task, init, seed, steps[f], every[f], args.eval_episodes, args.threads,
                                     paths.get((f, algo)), tuple(args.sets)))
        finished = {(r["task"], r["init"], r["seed"]) for r in done_runs}
        wanted = {(j[0], j[1], j[2]) for j in jobs}
        runs = [r for r in done_runs if (r["task"], r["init"], r["seed"]) in wanted]
        todo = [j for j in jobs if (j[0], j[1], j[2]) not in finished]
        partial = RESULTS / f"{args.name}.partial.jsonl"  # one line per finished run, written as runs finish
        partial.write_text("".join(json.dumps(row, default=float) + "\n"
                                   for row in [{"pretrained": p} for p in pretrained] + runs))
        for fut in as_completed([pool.submit(finetune_run, j) for j in todo]):
            runs.append(fut.result())
            with partial.open("a") as f:
                f.write(json.dumps(runs[-1], default=float) + "\n")
    order = {(j[0], j[1], j[2]): i for i, j in enumerate(jobs)}
    runs.sort(key=lambda r: order[(r["task"], r["init"], r["seed"])])
    task_steps = {t: steps[f] for f in families for t in targets[f]}
    payload = {"benchmark": "finetune", "command": command(), "machine": machine(), "config": vars(args),
               "wall_s": round(time.perf_counter() - t0, 1), "pretrained": pretrained,
               "summary": summarize(runs, task_steps), "runs": runs}
    path = write_json(args.name, payload)
    plot(runs, RESULTS / f"{args.name}.png")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
