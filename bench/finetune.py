"""bench/finetune: MaxEnt-pretrained init vs DDPG-pretrained init vs scratch on new tasks (issue 6; SQL paper §5.3).

A sweep definition plus a report (``bench/sweep_bench.py``). Per family (robosuite arm, Meta-World Sawyer):
  1. a pretraining sweep (``pretrain-<family>``): soft Q-learning and DDPG on the family's broad task (``explore`` /
     ``mw-explore``: reward = end-effector speed in any direction inside the workspace), seed 0,
     ``--pretrain-steps``; each trial is an ordinary ``csql train`` run saved into the benchmark's registry;
  2. a fine-tuning sweep (``finetune-<family>``) on each new task of the family, every seed, equal budgets, with
     ``--init <sql entry>,<ddpg entry>,scratch``: each init trial is ``csql finetune``'s library call (alpha anneals
     log-linearly from the init's alpha to 0.001 over half the run; the DDPG actor becomes a sampler with noise
     scale 1), each scratch trial ``csql train``'s (soft Q-learning with the task's defaults);
  3. the report: ``csql sweep-report``'s tables (mean, IQM, 95% bootstrap CI over seeds; paired differences to
     scratch), and per seed, from the runs' evaluation curves (every ``--eval-every`` env steps, ``--eval-episodes``
     episodes, sampled actions): env steps to 80% success (a run that never gets there counts as the full budget,
     a lower bound), final success, area under the success curve (mean success over the evaluation points), each
     summarized over seeds with ``composable_sql.sweep.stats.describe``.
Goal: the MaxEnt init reaches 80% success in at most half the env steps of scratch on every task.
Family ``compose``: composition as initialization: reach-left and avoid-obstacle trained with their defaults
(pretraining sweep), composed by the library (``composition.entry.compose_entry``: mean weights, sampler fitted 500
steps, no correction, zero env steps), the composed entry fine-tuned on ``reach-left+avoid-obstacle`` against
scratch, same budget. Every replay starts empty (``--no-prefill``: the fine-tuning trials have no pre-fill, so
scratch has none either).

    python bench/finetune.py --families robosuite --seeds 3 --cpus 2
Writes bench/results/NAME.json and NAME.png (per task: success and return against env steps, mean over seeds with
its 95% interval, one line per init); work files under --work (default /tmp/csql_bench/NAME). The same command
resumes a stopped run.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import RESULTS, command  # noqa: E402
from bench.sweep_bench import add_sweep_args, bench_error, run_bench_sweep, work_dir, write_bench  # noqa: E402
from composable_sql.sweep.plan import SCRATCH, SweepOptions  # noqa: E402

FAMILIES = {
    "robosuite": {"pretrain": ("explore",), "tasks": ("reach-right", "reach-forward"),
                  "inits": {"maxent": "sql", "ddpg": "ddpg"}},
    "metaworld": {"pretrain": ("mw-explore",), "tasks": ("mw/reach-v3", "mw-reach-left"),
                  "inits": {"maxent": "sql", "ddpg": "ddpg"}},
    "compose": {"pretrain": ("reach-left", "avoid-obstacle"), "tasks": ("reach-left+avoid-obstacle",),
                "inits": {"composed": "composed"}},
    "ant": {"pretrain": ("ant-any",), "tasks": ("ant-hallway", "ant-umaze"),
            "inits": {"maxent": "sql", "ddpg": "ddpg"}},  # bench/ant_maze's stages
}
THRESHOLD = 0.8
RESAMPLES = 10_000
"""Bootstrap resamples of the bench's own measures (as ``csql sweep-report``'s default)."""
BASELINE = f"sql init={SCRATCH}"
"""The setting every init is compared to, seed by seed."""


def per_family(text: str, flag: str, families: list[str], required: bool = True) -> dict[str, int]:
    """``robosuite=10000,metaworld=20000`` -> {family: int} (``required``: a value for each of ``families``); one
    line and exit on anything else."""
    out: dict[str, int] = {}
    for item in text.split(","):
        family, sep, value = item.partition("=")
        if not sep or not value.strip().isdigit():
            sys.exit(f"error: {flag} takes FAMILY=N,FAMILY=N (got {item!r})")
        if family.strip() not in FAMILIES:
            sys.exit(f"error: {flag} {family}: unknown family; known: {', '.join(FAMILIES)}")
        out[family.strip()] = int(value)
    missing = [f for f in families if f not in out] if required else []
    if missing:
        sys.exit(f"error: {flag} has no value for family {missing[0]}")
    return out


def parse_tasks(items: list[str], families: list[str]) -> dict[str, tuple[str, ...]]:
    """``--tasks FAMILY=T1,T2`` (repeatable) -> {family: tasks}; one line and exit on a bad family or task."""
    from composable_sql.errors import CsqlError
    from composable_sql.tasks import get_task

    out: dict[str, tuple[str, ...]] = {}
    for item in items:
        family, sep, names = item.partition("=")
        tasks = tuple(dict.fromkeys(t.strip() for t in names.split(",") if t.strip()))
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
        pre = [t for t in tasks if t in FAMILIES[family]["pretrain"]]
        if pre:
            sys.exit(f"error: --tasks {family}: {pre[0]} is the pretraining task; fine-tune on new tasks")
        out[family] = tasks
    return out


def part_name(stage: str, family: str, opts: SweepOptions) -> str:
    """The sweep folder under ``--work`` of one stage: ``<stage>-<family>-<hash of its trials' options>``, so runs
    that share ``--work`` share their pretraining (and resume it) while other fine-tuning settings get a sweep of
    their own."""
    import hashlib
    import json
    from dataclasses import asdict

    what = {k: v for k, v in asdict(opts).items() if k not in ("out", "cpus", "address", "max_failures")}
    return f"{stage}-{family}-{hashlib.sha1(json.dumps(what, sort_keys=True).encode()).hexdigest()[:8]}"


# --------------------------------------------------------------------------- stage 1: the inits
def pretrain(family: str, args: argparse.Namespace, registry: str) -> tuple[dict | None, dict[str, str]]:
    """The family's pretraining sweep; returns (its results, {init name: registry ref}); (None, {}) with --dry-run."""
    spec = FAMILIES[family]
    steps = args.pretrain_steps.get(family) or None  # 0 / absent: each task's default
    algos = sorted({a for a in spec["inits"].values() if a != "composed"} | ({"sql"} if family == "compose" else set()))
    every = max((steps or 0) // 5, 0)
    opts = SweepOptions(task=",".join(spec["pretrain"]), seeds="0", algo=",".join(algos), steps=steps,
                        registry=registry, prefill=False, threads_per_trial=args.threads_per_trial,
                        set=["eval_every=0", "eval_episodes=5", *([f"checkpoint_every={every}"] if every else [])])
    results = run_bench_sweep(opts, args, part_name("pretrain", family, opts))
    if results is None:
        return None, {}
    refs = {run["algo"]: run["entry"] for run in results["runs"]}
    if family == "compose":
        return results, {"composed": compose(registry, [run["entry"] for run in results["runs"]])}
    return results, {name: refs[algo] for name, algo in spec["inits"].items()}


def compose(registry: str, parents: list[str]) -> str:
    """Compose the parents as ``csql compose --no-correct --no-bounds`` does (mean weights, sampler fitted 500
    steps); the entry is made once (a rerun finds it: the same parents give the same ref)."""
    from composable_sql.composition.entry import compose_entry, load_parent
    from composable_sql.storage.registry import Registry

    reg, name = Registry(registry), "reach-left+avoid-obstacle-composed"
    for version in reversed(reg.versions(name)):
        card = reg.show(f"{name}@{version}")
        if [p.get("ref") for p in card.get("parents") or []] == parents:
            return f"{name}@{version}"
    res = compose_entry([load_parent(p, reg) for p in parents], bounds=False, eval_episodes=0, correct=False,
                        command=command())
    return reg.save(name, res.policy, res.card, res.states, res.transitions).ref


# --------------------------------------------------------------------------- stage 2: fine-tuning vs scratch
def finetune_options(family: str, args: argparse.Namespace, registry: str, inits: dict[str, str]) -> SweepOptions:
    return SweepOptions(task=",".join(args.targets[family]), seeds=f"0-{args.seeds - 1}", algo="sql",
                        init=",".join([*inits.values(), SCRATCH]), steps=args.steps[family], registry=registry,
                        prefill=False, threads_per_trial=args.threads_per_trial,
                        set=[f"eval_every={args.eval_every[family]}", f"eval_episodes={args.eval_episodes}",
                             *args.sets])


def precheck(family: str, args: argparse.Namespace, registry: str) -> None:
    """The fine-tuning sweep's options checked before any pretraining (its inits do not exist yet: with scratch
    only, so a bad ``--set`` or task is one line now, not after hours of pretraining)."""
    from composable_sql.errors import CsqlError
    from composable_sql.sweep.plan import build_plan

    opts = finetune_options(family, args, registry, {})
    opts.out = work_dir(args, part_name("finetune", family, opts))
    try:
        build_plan(opts)
    except CsqlError as e:
        sys.exit(bench_error(e))


def finetune(family: str, args: argparse.Namespace, registry: str, inits: dict[str, str]) -> dict | None:
    """The family's fine-tuning sweep from ``inits`` plus scratch; its results (None with --dry-run)."""
    opts = finetune_options(family, args, registry, inits)
    return run_bench_sweep(opts, args, part_name("finetune", family, opts))


# --------------------------------------------------------------------------- the bench's own measures
def curve_stats(curve: list[dict]) -> dict:
    """First env step with success >= THRESHOLD (None if never), final success, AUC = mean success over points."""
    success = [float(r.get("success_rate") or 0.0) for r in curve]
    hit = next((r["step"] for r, s in zip(curve, success, strict=True) if s >= THRESHOLD), None)
    return {"steps_to_threshold": hit, "final_success": success[-1] if success else 0.0,
            "auc": sum(success) / len(success) if success else 0.0}


def measures(runs: list[dict], names: dict[str, str], resamples: int) -> dict:
    """Per task and init: the per-seed measures and their mean, IQM and 95% bootstrap CI over seeds
    (``sweep.stats.describe``); whether the MaxEnt (or composed) init met the goal against scratch."""
    from composable_sql.sweep.stats import describe

    out: dict = {}
    for task in dict.fromkeys(r["task"] for r in runs):
        out[task] = {}
        for init in dict.fromkeys(names[r["grid"]["init"]] for r in runs if r["task"] == task):
            rs = sorted((r for r in runs if r["task"] == task and names[r["grid"]["init"]] == init),
                        key=lambda r: r["seed"])
            stats = [curve_stats(r["curve"]) for r in rs]
            budget = rs[0]["steps"]
            hits = [s["steps_to_threshold"] for s in stats]
            out[task][init] = {
                "setting": rs[0]["setting"], "seeds": [r["seed"] for r in rs], "steps_to_threshold": hits,
                "reached_threshold": sum(h is not None for h in hits),
                "steps_to_threshold_censored": describe([[h if h is not None else budget for h in hits]],
                                                        n_resamples=resamples),
                "final_success": describe([[s["final_success"] for s in stats]], n_resamples=resamples),
                "auc": describe([[s["auc"] for s in stats]], n_resamples=resamples)}
        s = out[task].get("scratch")
        for init in ("maxent", "composed"):
            m = out[task].get(init)
            if m and s:
                out[task][f"{init}_at_most_half_of_scratch"] = bool(
                    m["reached_threshold"] == len(m["seeds"]) and m["steps_to_threshold_censored"]["mean"]
                    <= 0.5 * s["steps_to_threshold_censored"]["mean"])
    return out


def print_measures(table: dict) -> None:
    for task, inits in table.items():
        for init, m in inits.items():
            if not isinstance(m, dict):
                print(f"{task}: {init}: {m}")
                continue
            steps, fin, auc = m["steps_to_threshold_censored"], m["final_success"], m["auc"]
            hits = ", ".join("-" if h is None else str(h) for h in m["steps_to_threshold"])
            print(f"{task:26s} {init:8s} to-80% [{hits}] mean {steps['mean']:.0f} "
                  f"[{steps['ci_low']:.0f}, {steps['ci_high']:.0f}]; final {fin['mean']:.2f} "
                  f"[{fin['ci_low']:.2f}, {fin['ci_high']:.2f}]; AUC {auc['mean']:.2f} "
                  f"[{auc['ci_low']:.2f}, {auc['ci_high']:.2f}]")


def pretrained_rows(family: str, results: dict) -> list[dict]:
    return [{"family": family, "task": r["task"], "algo": r["algo"], "entry": r["entry"], "steps": r["steps"],
             "loop_wall_s": r["loop_wall_s"], "final": r["final"]} for r in results["runs"]]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--families", default="robosuite,metaworld,compose")
    ap.add_argument("--seeds", type=int, default=3, help="seeds 0..N-1 of every fine-tuning and scratch trial")
    ap.add_argument("--pretrain-steps", default="robosuite=10000,metaworld=20000",
                    help="pretraining env steps per family (a family not named: its tasks' defaults)")
    ap.add_argument("--steps", default="robosuite=6000,metaworld=15000,compose=5000",
                    help="fine-tuning budget per family")
    ap.add_argument("--eval-every", default="robosuite=1000,metaworld=2500,compose=1000")
    ap.add_argument("--eval-episodes", type=int, default=10)
    ap.add_argument("--tasks", action="append", default=[], metavar="FAMILY=T1,T2",
                    help="fine-tune on these tasks instead of the family's defaults (repeat per family), e.g. "
                         "metaworld=mw/drawer-close-v3,mw/button-press-topdown-v3")
    ap.add_argument("--set", action="append", default=[], dest="sets", metavar="KEY=VALUE",
                    help="a learner setting for every fine-tuning and scratch trial (not the pretraining), as csql's "
                         "--set, e.g. reward_center=0.001")
    ap.add_argument("--threads-per-trial", type=int, default=1)
    add_sweep_args(ap, "finetune")
    args = ap.parse_args()
    families = [f.strip() for f in args.families.split(",")]
    unknown = [f for f in families if f not in FAMILIES]
    if unknown:
        sys.exit(f"error: unknown family {unknown[0]!r}; known: {', '.join(FAMILIES)}")
    if args.seeds < 1:
        sys.exit(f"error: --seeds must be >= 1 (got {args.seeds})")
    args.pretrain_steps = per_family(args.pretrain_steps, "--pretrain-steps", families, required=False)
    args.steps = per_family(args.steps, "--steps", families)
    args.eval_every = per_family(args.eval_every, "--eval-every", families)
    args.targets = {f: FAMILIES[f]["tasks"] for f in families} | parse_tasks(args.tasks, families)
    registry = str(Path(work_dir(args)) / "registry")  # both stages: the inits are the pretraining sweeps' entries
    for family in families:
        precheck(family, args, registry)
    pretrained, finetuned, names = [], [], {SCRATCH: "scratch"}
    for family in families:
        pre, inits = pretrain(family, args, registry)
        if pre is None:
            print(f"finetune-{family}: the fine-tuning sweep comes after its pretraining ({len(args.targets[family])} "
                  f"task(s) x {len(FAMILIES[family]['inits']) + 1} inits x {args.seeds} seeds)")
            continue
        pretrained += pretrained_rows(family, pre)
        names |= {ref: name for name, ref in inits.items()}
        finetuned.append(finetune(family, args, registry, inits))
    if args.dry_run:
        return
    runs = [run for r in finetuned for run in r["runs"]]
    table = measures(runs, names, RESAMPLES)
    print_measures(table)
    extra = {"benchmark": "finetune", "config": {k: v for k, v in vars(args).items() if k != "dry_run"},
             "threshold": THRESHOLD, "inits": names, "pretrained": pretrained,
             "measures": table}
    path = write_bench(args.name, finetuned if len(finetuned) > 1 else finetuned[0], extra, BASELINE)
    from composable_sql.sweep.plot import plot_report
    from composable_sql.sweep.report import build_report

    figure = RESULTS / f"{args.name}.png"
    plot_report(build_report({"runs": runs}, BASELINE, RESAMPLES), figure)
    print(f"wrote {path} and {figure}")


if __name__ == "__main__":
    main()
