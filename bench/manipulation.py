"""bench/manipulation: soft Q-learning vs SB3 SAC on the arm tasks, several seeds (issue 5).

For each task, seed and learner: train from scratch and evaluate ``--eval-episodes``
episodes (new reset seeds, the same for both learners) at every budget point; record
success rate, mean return and the training wall time (evaluation excluded) at each point.
Ours is `csql train`'s learner with the task's defaults, or a named variant of it (``SQL_VARIANTS``, or
one defined with ``--variant NAME:KEY=VAL;...``, picked by ``--learners``); its stochastic policy is what
is evaluated. The peer is Stable-Baselines3 SAC with its defaults (2x256, batch 256, automatic entropy,
learning_starts 100), evaluated deterministically as SB3's `evaluate_policy` does.
Both count an episode a success if ``info['success']`` was true at any step. ``--both-modes`` also evaluates
each in its other action mode (ours with xi = 0, SAC sampled), on the same episode seeds, as ``other_*`` fields;
``--greedy N`` also evaluates ours acting best-of-N by Q (``greedy_*`` fields: the argmax of Q over N sampler
particles, the energy policy's deterministic action, as SAC's mean action is SAC's).

    python bench/manipulation.py --seeds 3 --jobs 2
    python bench/manipulation.py --tasks mw/reach-v3 --budgets 10000,20000,30000
    python bench/manipulation.py --tasks mw/reach-v3 --learners sql,sql-h256,sb3_sac --name manipulation_mw_h256
    python bench/manipulation.py --tasks mw/reach-v3 --learners sql,sb3_sac --both-modes --name manipulation_mw_modes
    python bench/manipulation.py --tasks mw/reach-v3 --variant 'sql-a03:alpha=0.3' \\
        --variant 'sql-a03-utd2:alpha=0.3;updates_per_step=2' --learners sql-a03,sql-a03-utd2,sb3_sac
    python bench/manipulation.py --tasks mw/reach-v3 --learners sql --seeds 3 --seed-start 6 --greedy 64 \\
        --mw-budgets 10000,20000,30000,40000,50000 --name manipulation_mw_greedy68

Writes bench/results/manipulation.json (config, machine, command, every run's curve) and
manipulation.png (success and return vs env steps and vs wall time, one column per task).
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import RESULTS, command, machine, write_json  # noqa: E402

DEFAULT_TASKS = ("reach-left", "avoid-obstacle", "reach-left+avoid-obstacle", "mw/reach-v3")
SQL_VARIANTS = {
    "sql": [],
    "sql-h256": ["hidden=256,256", "batch_size=256"],
}
"""Our learners: ``csql train``'s defaults, or with these ``--set`` overrides (sql-h256: SAC's 2x256, batch 256).
The sql-sp / sql-twin / sql-twin-sp variants of earlier runs used options removed since (issue 36); their stored
results still merge and plot by name."""
LEARNERS = (*SQL_VARIANTS, "sb3_sac")
EVAL_SEED = 7919  # the training loop's evaluation seed offset (seed + 7919), used for SB3 too


class SB3Policy:
    """What ``composable_sql.evaluation.rollout`` needs from a policy: ``device`` and ``act``."""

    def __init__(self, model, deterministic: bool = True):
        import torch

        self.model, self.device, self.deterministic = model, torch.device("cpu"), deterministic

    def act(self, obs, generator=None, deterministic: bool = False):
        action, _ = self.model.predict(obs, deterministic=self.deterministic)
        return action


def budget_points(task: str, budgets: list[int] | None) -> list[int]:
    from composable_sql.tasks import get_task

    if budgets:
        return sorted(budgets)
    steps = get_task(task).default_steps
    return [steps // 4, steps // 2, 3 * steps // 4, steps]


def run_ours(task: str, seed: int, points: list[int], episodes: int, threads: int, learner: str = "sql",
             both_modes: bool = False, overrides: list[str] | None = None, greedy: int = 0) -> dict:
    """``both_modes``: also evaluate with xi = 0 (the sampler's deterministic action) at every point;
    ``greedy`` > 0: also evaluate acting best-of-``greedy`` by Q. ``overrides``: the learner's ``--set`` list
    (default: ``SQL_VARIANTS[learner]``)."""
    import torch

    torch.set_num_threads(threads)
    # evaluate at every budget point: eval_every = gcd of the points
    from math import gcd

    from composable_sql.algos import train_on_task
    from composable_sql.evaluation import rollout, summarize
    from composable_sql.tasks import get_task, make_env

    every = 0
    for p in points:
        every = gcd(every, p)
    other: dict[int, dict] = {}
    best: dict[int, dict] = {}
    on_eval = None
    if both_modes or greedy > 0:  # the training loop excludes this evaluation's time from train_wall_s
        spec, extra_env = get_task(task), make_env(task)

        def on_eval(t: int, policy) -> None:
            if t not in points:
                return
            if both_modes:
                other[t] = summarize(rollout(policy, extra_env, episodes, seed + EVAL_SEED, deterministic=True),
                                     spec.metrics)
            if greedy > 0:
                best[t] = summarize(rollout(policy, extra_env, episodes, seed + EVAL_SEED, greedy=greedy),
                                    spec.metrics)

    if overrides is None:
        overrides = SQL_VARIANTS[learner]
    t0 = time.perf_counter()
    out = train_on_task(task, "sql", steps=points[-1], seed=seed, overrides=overrides,
                        train_overrides={"eval_every": every, "eval_episodes": episodes}, on_eval=on_eval)
    keep = set(points)
    curve = [_with_greedy(_with_other(_row(r), other.get(r["step"]), "deterministic"), best.get(r["step"]), greedy)
             for r in out.result.curve if r["step"] in keep]
    return {"learner": learner, "overrides": overrides, "task": task, "seed": seed, "curve": curve,
            "wall_s": round(time.perf_counter() - t0, 1)}


def _with_other(row: dict, ev: dict | None, mode: str) -> dict:
    """Add the other action mode's success and return to a curve row (``--both-modes``)."""
    if ev is not None:
        row.update(other_mode=mode, other_success_rate=ev["success_rate"], other_mean_return=ev["mean_return"])
    return row


def _with_greedy(row: dict, ev: dict | None, n: int) -> dict:
    """Add the best-of-n-by-Q evaluation's success and return to a curve row (``--greedy N``)."""
    if ev is not None:
        row.update(greedy_n=n, greedy_success_rate=ev["success_rate"], greedy_mean_return=ev["mean_return"])
    return row


def _row(r: dict) -> dict:
    row = {k: r[k] for k in ("step", "train_wall_s", "success_rate", "mean_return") if k in r}
    for k in ("collision_rate", "final_distance", "alpha"):
        if k in r:
            row[k] = r[k]
    return row


def run_sac(task: str, seed: int, points: list[int], episodes: int, threads: int, both_modes: bool = False) -> dict:
    """``both_modes``: also evaluate SAC's stochastic policy (sampled actions) at every point."""
    import torch

    torch.set_num_threads(threads)
    from stable_baselines3 import SAC

    from composable_sql.evaluation import rollout, summarize
    from composable_sql.tasks import get_task, make_env

    spec = get_task(task)
    env, eval_env = make_env(task), make_env(task)
    env.reset(seed=seed)
    model = SAC("MlpPolicy", env, seed=seed, verbose=0, device="cpu")
    curve, t_train, done, t0 = [], 0.0, 0, time.perf_counter()
    for p in points:
        s0 = time.perf_counter()
        model.learn(total_timesteps=p - done, reset_num_timesteps=done == 0, progress_bar=False)
        t_train += time.perf_counter() - s0
        done = p
        ev = summarize(rollout(SB3Policy(model), eval_env, episodes, seed + EVAL_SEED), spec.metrics)
        sampled = None
        if both_modes:  # SB3 samples from torch's global RNG, which its training uses too: restore it after
            with torch.random.fork_rng(devices=[]):
                sampled = summarize(rollout(SB3Policy(model, deterministic=False), eval_env, episodes,
                                            seed + EVAL_SEED), spec.metrics)
        curve.append(_with_other(_row({"step": p, "train_wall_s": t_train, **ev}), sampled, "stochastic"))
    wall = round(time.perf_counter() - t0, 1)
    return {"learner": "sb3_sac", "task": task, "seed": seed, "curve": curve, "wall_s": wall}


def parse_variants(specs: list[str]) -> dict[str, list[str]]:
    """``NAME:key=val;key=val`` -> {NAME: ["key=val", ...]} (``--variant``); names must be new and overrides given."""
    out: dict[str, list[str]] = {}
    for spec in specs:
        name, sep, body = spec.partition(":")
        sets = [x.strip() for x in body.split(";") if x.strip()]
        if not sep or not name or not sets or any("=" not in x for x in sets):
            raise ValueError(f"--variant {spec!r}: expected NAME:KEY=VAL;KEY=VAL")
        if name in LEARNERS or name in out or "," in name:
            raise ValueError(f"--variant {spec!r}: name {name!r} is taken or has a comma")
        out[name] = sets
    return out


def _job(args) -> dict:
    learner, task, seed, points, episodes, threads, both_modes, overrides, greedy = args
    if overrides is not None:
        row = run_ours(task, seed, points, episodes, threads, learner, both_modes, overrides, greedy)
    else:
        row = run_sac(task, seed, points, episodes, threads, both_modes)
    last = row["curve"][-1]
    print(f"{learner:8s} {task:28s} seed {seed}: success {last['success_rate']:.2f} return {last['mean_return']:.1f} "
          f"at {last['step']} steps, {last['train_wall_s']:.0f} s train", flush=True)
    return row


def summary(runs: list[dict]) -> dict:
    """Per task and learner: mean success and train wall time at each budget point over seeds."""
    import numpy as np

    out: dict = {}
    for r in runs:
        out.setdefault(r["task"], {}).setdefault(r["learner"], []).append(r)
    table: dict = {}
    for task, by in out.items():
        table[task] = {}
        for learner, rs in by.items():
            steps = [row["step"] for row in rs[0]["curve"]]

            def mean(key: str, rs=rs, steps=steps) -> list[float]:
                return [float(np.mean([x["curve"][i][key] for x in rs])) for i in range(len(steps))]

            table[task][learner] = {
                "seeds": len(rs), "steps": steps, "success_mean": mean("success_rate"),
                "return_mean": mean("mean_return"), "train_wall_s_mean": mean("train_wall_s"),
            }
            if all("other_success_rate" in c for x in rs for c in x["curve"]):  # --both-modes
                table[task][learner].update(other_mode=rs[0]["curve"][0]["other_mode"],
                                            other_success_mean=mean("other_success_rate"),
                                            other_return_mean=mean("other_mean_return"))
            if all("greedy_success_rate" in c for x in rs for c in x["curve"]):  # --greedy N
                table[task][learner].update(greedy_n=rs[0]["curve"][0]["greedy_n"],
                                            greedy_success_mean=mean("greedy_success_rate"),
                                            greedy_return_mean=mean("greedy_mean_return"))
    return table


def plot(runs: list[dict], path: Path) -> None:
    import matplotlib
    import numpy as np

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(dict.fromkeys(r["task"] for r in runs))
    fig, axes = plt.subplots(3, len(tasks), figsize=(4.2 * len(tasks), 10), squeeze=False)
    colors = {"sql": "tab:blue", "sql-h256": "tab:green", "sql-sp": "tab:brown", "sql-twin": "tab:red",
              "sql-twin-sp": "tab:purple", "sb3_sac": "tab:orange"}
    spare = itertools.cycle(["tab:cyan", "tab:olive", "tab:pink", "tab:gray", "k", "gold", "navy", "lime"])
    for learner in dict.fromkeys(r["learner"] for r in runs):  # --variant learners: the next spare colour
        colors.setdefault(learner, next(spare))
    both = any("other_success_rate" in c for r in runs for c in r["curve"])
    greedy = any("greedy_success_rate" in c for r in runs for c in r["curve"])
    for j, task in enumerate(tasks):
        labelled: dict[str, None] = {}  # learners in order of appearance
        for r in (r for r in runs if r["task"] == task):
            steps = [c["step"] for c in r["curve"]]
            wall = [c["train_wall_s"] for c in r["curve"]]
            succ = [c["success_rate"] for c in r["curve"]]
            ret = [c["mean_return"] for c in r["curve"]]
            label = None if r["learner"] in labelled else r["learner"]  # one legend entry per learner
            labelled[r["learner"]] = None
            kw = dict(color=colors[r["learner"]], marker="o", ms=3, alpha=0.8, label=label)
            axes[0, j].plot(steps, succ, **kw)
            if both:  # the other action mode, dashed (ours xi = 0, SAC sampled)
                other = [c.get("other_success_rate", float("nan")) for c in r["curve"]]
                axes[0, j].plot(steps, other, **{**kw, "ls": "--", "alpha": 0.5, "label": None})
            if any("greedy_success_rate" in c for c in r["curve"]):  # ours acting best-of-N by Q, dotted
                best = [c.get("greedy_success_rate", float("nan")) for c in r["curve"]]
                axes[0, j].plot(steps, best, **{**kw, "ls": ":", "marker": "x", "alpha": 0.5, "label": None})
            axes[1, j].plot(wall, succ, **kw)
            axes[2, j].plot(steps, ret, **kw)
        for learner in labelled:  # the mean over seeds, thick (a learner's seeds share their points)
            rs = [r for r in runs if r["task"] == task and r["learner"] == learner]
            if len(rs) > 1 and len({tuple(c["step"] for c in r["curve"]) for r in rs}) == 1:
                steps = [c["step"] for c in rs[0]["curve"]]
                for i, key in ((0, "success_rate"), (2, "mean_return")):
                    mean = np.mean([[c[key] for c in r["curve"]] for r in rs], axis=0)
                    axes[i, j].plot(steps, mean, color=colors[learner], lw=3, alpha=0.9,
                                    label=f"{learner} mean of {len(rs)}" if i == 0 else None)
        axes[0, j].set_title(task, fontsize=10)
        axes[0, j].set_xlabel("env steps")
        axes[1, j].set_xlabel("training wall time [s]")
        axes[2, j].set_xlabel("env steps")
        axes[0, j].set_ylabel("success rate")
        axes[1, j].set_ylabel("success rate")
        axes[2, j].set_ylabel("mean return")
        for i in range(2):
            axes[i, j].set_ylim(-0.05, 1.05)
        axes[0, j].legend(fontsize=8)
    title = "ours (SQL, stochastic policy) vs SB3 SAC\n(deterministic eval), one line per seed"
    if both:
        title += "\ndashed: the other mode (ours xi = 0, SAC sampled)"
    if greedy:
        title += "\ndotted (x): ours acting best-of-N by Q (--greedy)"
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def parse_part(text: str) -> tuple[str, dict[str, str] | None]:
    """``NAME`` (every row) or ``NAME:a+b=c`` (only learners a and b, b's rows relabelled c)."""
    name, _, spec = text.partition(":")
    if not spec:
        return name, None
    keep = {}
    for item in spec.split("+"):
        old, _, new = item.partition("=")
        keep[old] = new or old
    return name, keep


def merge(names: list[str], name: str) -> None:
    """One result file from several runs (e.g. the arm tasks and Meta-World run apart, or more seeds).

    A part ``NAME:a+b=c`` keeps only learners a and b of that run and relabels b as c (a learner's
    name changes when its settings become the default). A (task, learner, seed) given twice is an error.
    """
    parts, rows_of = [], []
    for text in names:
        n, keep = parse_part(text)
        src = RESULTS / (f"{n}.jsonl" if n.endswith(".partial") else f"{n}.json")
        if not src.is_file():
            raise SystemExit(f"error: --merge {text}: no {src} (name a result without .json; NAME.partial for a "
                             "stopped run's NAME.partial.jsonl)")
        if n.endswith(".partial"):  # runs that finished before the benchmark was stopped
            rows = [json.loads(line) for line in src.read_text().splitlines() if line]
            part = {"command": "(interrupted run; finished runs only)", "machine": None, "wall_s": None,
                    "config": {"partial": True}, "runs": rows}
        else:
            part = json.loads(src.read_text())
        rows = part["runs"]
        if keep is not None:
            missing = sorted(set(keep) - {r["learner"] for r in rows})
            if missing:
                raise SystemExit(f"error: --merge {text}: {n} has no runs of {', '.join(missing)}")
            rows = [{**r, "learner": keep[r["learner"]], "learner_in_source": r["learner"]}
                    for r in rows if r["learner"] in keep]
        parts.append(part)
        rows_of.append(rows)
    runs = [r for rows in rows_of for r in rows]
    seen: set[tuple] = set()
    points: dict[tuple, tuple] = {}
    for r in runs:
        key = (r["task"], r["learner"], r["seed"])
        if key in seen:
            raise SystemExit(f"error: --merge has {key[1]} on {key[0]} seed {key[2]} twice")
        seen.add(key)
        # the summary averages seed by seed at each point: every seed must have the same points
        at = tuple((c["step"], "other_success_rate" in c, c.get("greedy_n")) for c in r["curve"])
        if points.setdefault(key[:2], at) != at:
            raise SystemExit(f"error: --merge: {key[1]} on {key[0]} has other evaluation points (or modes) "
                             f"in seed {key[2]} than in its other seeds")
    payload = {"benchmark": "manipulation", "command": command(), "merged_from": [
        {"name": n, "command": p["command"], "machine": p.get("machine"), "wall_s": p.get("wall_s"),
         "config": p.get("config"), **({"merged_from": p["merged_from"]} if "merged_from" in p else {})}
        for n, p in zip(names, parts, strict=True)], "summary": summary(runs), "runs": runs}
    # (a merged part keeps where its own parts came from)
    path = write_json(name, payload)
    plot(runs, RESULTS / f"{name}.png")
    print(f"wrote {path} and {RESULTS / (name + '.png')}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", default=",".join(DEFAULT_TASKS), help="comma-separated task names")
    ap.add_argument("--learners", default="sql,sb3_sac", help=f"comma-separated, of {', '.join(LEARNERS)}")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--seed-start", type=int, default=0,
                    help="first seed (seeds seed-start .. seed-start + seeds - 1; merge with an earlier run's seeds)")
    ap.add_argument("--budgets", default="", help="comma-separated env-step budget points (default: per task)")
    ap.add_argument("--mw-budgets", default="10000,20000,30000", help="budget points for mw/ tasks")
    ap.add_argument("--eval-episodes", type=int, default=20)
    ap.add_argument("--both-modes", action="store_true",
                    help="also evaluate each learner in its other action mode (ours xi = 0, SAC sampled)")
    ap.add_argument("--greedy", type=int, default=0, metavar="N",
                    help="also evaluate ours acting best-of-N by Q over N sampler particles (0: off)")
    ap.add_argument("--variant", action="append", default=[], metavar="NAME:KEY=VAL;KEY=VAL",
                    help="define another of our learners by its --set overrides (repeatable), then name it in "
                    "--learners; e.g. --variant 'sql-a1:alpha=1.0' --variant 'sql-utd2:updates_per_step=2'")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--name", default="manipulation")
    ap.add_argument("--merge", default="", help="comma-separated result names to merge into --name (no "
                    "training); NAME:a+b=c keeps learners a, b of that run and relabels b as c; "
                    "NAME.partial (a stopped run's NAME.partial.jsonl: the runs that finished) is accepted too")
    args = ap.parse_args()
    if args.seeds < 1 or args.seed_start < 0:
        ap.error("--seeds must be >= 1 and --seed-start >= 0")
    if args.greedy < 0:
        ap.error(f"--greedy must be >= 0 (got {args.greedy})")
    if args.seed_start and args.name == ap.get_default("name"):
        ap.error("--seed-start: give the run its own --name (the default would overwrite manipulation.json)")
    if args.merge:
        merge(args.merge.split(","), args.name)
        return

    try:
        extra = parse_variants(args.variant)
    except ValueError as e:
        ap.error(str(e))
    known = (*LEARNERS, *extra)
    unknown = [x for x in args.learners.split(",") if x not in known]
    if unknown:
        ap.error(f"unknown learner(s) {', '.join(unknown)}; known: {', '.join(known)}")
    from composable_sql.algos import prepare
    from composable_sql.errors import CsqlError

    for name, sets in extra.items():  # a bad --set fails here, not in a worker after other runs started
        for task in args.tasks.split(","):
            try:
                prepare(task, "sql", overrides=sets)
            except CsqlError as e:
                ap.error(f"--variant {name}: {e}")
    budgets = [int(b) for b in args.budgets.split(",") if b]
    mw_budgets = [int(b) for b in args.mw_budgets.split(",") if b]
    jobs = []
    for task in args.tasks.split(","):
        points = budget_points(task, mw_budgets if task.startswith("mw/") and not budgets else budgets)
        for learner in args.learners.split(","):
            for seed in range(args.seed_start, args.seed_start + args.seeds):
                overrides = extra.get(learner, SQL_VARIANTS.get(learner))
                jobs.append((learner, task, seed, points, args.eval_episodes, args.threads, args.both_modes,
                             overrides, args.greedy))
    # task by task, seed by seed, both learners side by side: an interrupted run still has pairs
    jobs.sort(key=lambda j: (args.tasks.split(",").index(j[1]), j[2]))
    t0 = time.perf_counter()
    partial = RESULTS / f"{args.name}.partial.jsonl"  # one line per finished run, written as runs finish
    partial.write_text("")
    runs = []
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        for row in pool.map(_job, jobs):
            runs.append(row)
            with partial.open("a") as f:
                f.write(json.dumps(row, default=float) + "\n")
    payload = {
        "benchmark": "manipulation",
        "command": command(),
        "machine": machine(),
        "config": vars(args),
        "wall_s": round(time.perf_counter() - t0, 1),
        "summary": summary(runs),
        "runs": runs,
    }
    path = write_json(args.name, payload)
    plot(runs, RESULTS / f"{args.name}.png")
    print(f"wrote {path} and {RESULTS / (args.name + '.png')}")


if __name__ == "__main__":
    main()
