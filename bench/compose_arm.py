"""bench/compose_arm: "reach while avoiding an obstacle" on the robot arm (issue 5; paper §6.2 avoid + stack).

Per seed:
  1. train ``reach-left`` and ``avoid-obstacle`` with soft Q-learning, each with its task's
     default budget N env steps;
  2. compose them (mean of the two Q-functions, ``csql compose``'s library path) and fit the
     composed sampler on the union of their stored replay states: zero env steps after composing;
  3. train from scratch on ``reach-left+avoid-obstacle`` with the same total budget, 2N;
  4. evaluate each policy for ``--episodes`` episodes on the combined task, sampled and greedy
     (``--greedy N``: best of N per sampler by Q): success (entered the left region, never touched
     the column), ended in region (the combined task's own flag: in the region at the last step,
     never touched), reached (the region was entered at all), collision (the column was touched);
  5. the bound report of the composition (``bounds_continuous.bound_report``, reward units)
     and, for seed 0, a Rerun recording of one episode of each policy (``--record``).
With ``--prefill explore`` an ``explore`` policy is trained first (15 000 env steps, this seed) and its whole
replay, relabelled with each run's reward, pre-fills the replays of reach-left, avoid-obstacle and the scratch
run (``csql train --prefill``): shared exploration data that shows every Q-function the column's neighbourhood
from all sides (docs/manipulation.md).
The paper saw: avoid-only never finished, task-only collided every time, the composition avoided
and succeeded in all trials. Goal: composition >= 90% success with <= 5% of episodes colliding.

    python bench/compose_arm.py --seeds 3 --jobs 2 --greedy 64
    python bench/compose_arm.py --seeds 2 --jobs 2 --greedy 64 --prefill explore --name compose_arm_prefill01
    python bench/compose_arm.py --merge compose_arm_prefill01,compose_arm_prefill23 --name compose_arm_prefill4
    python bench/compose_arm.py --seeds 2 --prefill explore --cache /tmp/arm_runs   # a rerun loads the trained runs
(one process per core: a seed with the pre-fill and only the corrected composition takes ~20-30 minutes on this
2-core machine at the default budgets (reach-left 16 000, avoid-obstacle 10 000), with every policy longer)
Writes bench/results/compose_arm.json, compose_arm.png and bench/results/compose_arm_*.rrd.
"""

from __future__ import annotations

import argparse
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from types import SimpleNamespace

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import RESULTS, command, machine, write_json  # noqa: E402

REACH, AVOID = "reach-left", "avoid-obstacle"
COMBINED = f"{REACH}+{AVOID}"
POLICIES = ("reach-left alone", "avoid-obstacle alone", "composed", "composed (sum)", "composed + correction",
            "scratch on combined")
"""composed: Q_Sigma = (Q_reach + Q_avoid) / 2, the mean (DESIGN §2, the combined task's reward is the mean);
composed (sum): weights (1, 1), the reference code's plain sum = the same policy as the mean at alpha / 2;
composed + correction: energy Q_Sigma - C with the divergence correction C fitted on the constituents'
stored transitions (``composable_sql.correction``), sampler refitted to it; still zero env steps."""
GRID = np.array([[x, y, z] for x in (-1, 0, 1) for y in (-1, 0, 1) for z in (-1, 0, 1)], np.float32)
"""The 27 corner/centre actions on which each constituent's action preference is measured."""


def q_action_range(q_parts, states: np.ndarray, chunk: int = 256) -> list[float]:
    """Mean over states of max_a Q_i(s, a) - min_a Q_i(s, a) over the 27 ``GRID`` actions, per constituent.

    How strongly each Q-function prefers one action over another (reward units): in an additive
    composition the constituent with the larger range dominates the argmax.
    q_parts: obs [B, S], act [B, K, A] -> [n, B, K]; states [N, S].
    """
    import torch

    out = []
    with torch.no_grad():
        for o in torch.as_tensor(np.asarray(states, np.float32)).split(chunk):
            q = q_parts(o, torch.as_tensor(GRID).expand(o.shape[0], -1, -1))  # [n, B, 27]
            out.append((q.max(-1).values - q.min(-1).values).sum(-1))  # [n] summed over the chunk
    return [float(x) / len(states) for x in torch.stack(out).sum(0)]


def evaluate(policy, episodes: int, seed: int, greedy: int = 0) -> dict:
    """Rates and mean return on the combined task, sampled (greedy=0) or best-of-N (``act(greedy=N)``).

    success: the left region was entered at some step and the column was never touched (the
    goal's "reach while avoiding"); ended_in_region: the combined task's own flag, in the region
    at the horizon step and never touched (stricter: it also asks the arm to stay); reached: the
    region was entered at all; collision: the column was touched at some step.
    """
    import torch

    from composable_sql.tasks import make_env

    env = make_env(COMBINED)
    gen = torch.Generator().manual_seed(20_000 + seed)
    succ, ended, reached, coll, rets, paths = [], [], [], [], [], []
    for i in range(episodes):
        obs, info = env.reset(seed=50_000 + 1000 * seed + i)
        e = r = c = False
        ret, path = 0.0, [np.asarray(info.get("eef_pos", obs[:3]), float)]
        while True:
            obs, rew, term, trunc, info = env.step(policy.act(obs, gen, greedy=greedy))
            ret += float(rew)
            e = e or bool(info["success"])
            r = r or bool(info["parts"][REACH]["success"])
            c = c or bool(info["collision"])
            path.append(np.asarray(info["eef_pos"], float))
            if term or trunc:
                break
        succ.append(r and not c)
        ended.append(e)
        reached.append(r)
        coll.append(c)
        rets.append(ret)
        paths.append(np.asarray(path))
    return {"success_rate": float(np.mean(succ)), "ended_in_region_rate": float(np.mean(ended)),
            "reached_rate": float(np.mean(reached)), "collision_rate": float(np.mean(coll)),
            "mean_return": float(np.mean(rets)), "paths": paths}


def built_policies(parts: list, composed, summed, corrected, trained: dict) -> dict:
    """The evaluated policies by label (POLICIES order); ``trained``: task -> ``algos.TrainOutput`` (the scratch
    policy is None when it was not trained)."""
    scratch = trained[COMBINED].policy if COMBINED in trained else None
    return dict(zip(POLICIES, (parts[0], parts[1], composed, summed, corrected, scratch), strict=True))


def run_seed(seed: int, fit_steps: int, episodes: int, threads: int, record: bool, steps: int | None,
             greedy: int, avoid_sets: tuple[str, ...] = (), policies: tuple[str, ...] = POLICIES,
             name: str = "compose_arm", prefill: str | None = None, cache: str | None = None,
             steps_scale: float = 1.0) -> dict:
    """One seed: train, compose, evaluate the ``policies`` (scratch is trained only when it is among them);
    ``avoid_sets``: learner settings (``--set`` strings) for the avoid-obstacle constituent; ``prefill``: a task
    trained first (its default budget or ``steps``, this seed), whose whole replay, relabelled with each run's
    reward, pre-fills the replay of reach-left, avoid-obstacle and the scratch run alike (``csql train
    --prefill``), so the scratch run still has the constituents' total env steps plus the same shared data;
    ``cache``: a folder where each trained run is stored (``seed<N>/<task>-<steps>-<hash>``) and from where a later
    run with the same settings loads it instead of training (training is deterministic per seed; ``cached_from``
    names the commit that trained it: clear the folder after changing the training code)."""
    import torch

    torch.set_num_threads(threads)
    from composable_sql.algos import train_on_task
    from composable_sql.bounds_continuous import bound_report
    from composable_sql.compose import add_correction, clone_policy, compose, fit_composed_sampler
    from composable_sql.prefill import relabelled
    from composable_sql.tasks import get_task, make_env

    n = steps or round(steps_scale * get_task(REACH).default_steps)  # --steps-scale: the constituents only
    n_avoid = steps or round(steps_scale * get_task(AVOID).default_steps)
    trained, wall = {}, {}
    runs = ([(prefill, steps or get_task(prefill).default_steps)] if prefill else []) + [(REACH, n), (AVOID, n_avoid)]
    runs += [(COMBINED, n + n_avoid)] if "scratch on combined" in policies else []
    cached_from = {}
    for task, budget in runs:
        t0 = time.perf_counter()
        sets = list(avoid_sets) if task == AVOID else [f"state_sample={budget}"] if task == prefill else None
        key = {"task": task, "steps": budget, "seed": seed, "sets": sets or [],
               "prefill": prefill if task != prefill else None}
        folder = None if cache is None else Path(cache) / f"seed{seed}" / cache_folder_name(key)
        trained[task], cached_from[task] = _cached_run(folder, key)
        if trained[task] is None:
            pre = relabelled(trained[prefill].replay_transitions, get_task(task)) if (
                prefill and task != prefill) else None
            trained[task] = train_on_task(task, "sql", steps=budget, seed=seed, overrides=sets, prefill=pre)
            if folder is not None:
                _store_run(folder, key, trained[task])
        wall[task] = round(time.perf_counter() - t0, 1)
        how = f"loaded from {folder} (trained by {cached_from[task]})" if cached_from[task] else "trained"
        print(f"  seed {seed}: {how} {task} ({budget} steps) in {wall[task]:.0f} s", flush=True)
    parts = [trained[REACH].policy, trained[AVOID].policy]
    states = np.concatenate([trained[REACH].replay_states, trained[AVOID].replay_states])
    composed = compose(parts, seed=seed)
    t0 = time.perf_counter()
    fit = fit_composed_sampler(composed, states, fit_steps, seed=seed)
    fit_wall = time.perf_counter() - t0
    summed = compose(parts, [1.0, 1.0], seed=seed)
    fit_composed_sampler(summed, states, fit_steps, seed=seed)
    trans = {k: np.concatenate([trained[REACH].replay_transitions[k], trained[AVOID].replay_transitions[k]])
             for k in ("obs", "act", "next_obs", "terminated")}
    env = make_env(COMBINED)
    s0 = np.stack([env.reset(seed=60_000 + i)[0] for i in range(32)]).astype(np.float32)
    t0 = time.perf_counter()
    bounds = bound_report(composed, trans, states, s0, seed=seed)
    bounds_wall = time.perf_counter() - t0
    t0 = time.perf_counter()
    corrected = clone_policy(composed)
    correction = add_correction(corrected, trans, seed=seed)
    fit_composed_sampler(corrected, states, fit_steps, seed=seed)
    correction["wall_s"] = round(time.perf_counter() - t0, 1)
    q_range = dict(zip((REACH, AVOID), q_action_range(composed.q_parts, states[::4]), strict=True))
    print(f"  seed {seed}: Q action range {q_range}, correction target mean {correction['final_target_mean']:.2f}",
          flush=True)
    built = built_policies(parts, composed, summed, corrected, trained)
    evals, recordings = {}, {}
    for label, pol in ((k, v) for k, v in built.items() if k in policies):
        for mode, g in (("sampled", 0), ("greedy", greedy)):
            if mode == "greedy" and (g <= 0 or label == "composed (sum)"):  # same Q_Sigma argmax as the mean
                continue
            key = label if mode == "sampled" else f"{label} [greedy]"
            evals[key] = evaluate(pol, episodes, seed, g)
            if record and seed == 0:
                recordings[key] = _record(pol, key, g, name)
            e = evals[key]
            print(f"  seed {seed} {key:31s}: success {e['success_rate']:.2f} reached {e['reached_rate']:.2f} "
                  f"collision {e['collision_rate']:.2f} ended in region {e['ended_in_region_rate']:.2f}", flush=True)
    return {
        "seed": seed,
        "steps": dict(runs),
        "avoid_sets": list(avoid_sets),
        "prefill": prefill,
        "train_wall_s": wall,
        "cached_from": {k: v for k, v in cached_from.items() if v},
        "fit": {"steps": fit_steps, "wall_s": round(fit_wall, 1), "last": fit.curve[-1] if fit.curve else None},
        "bounds": bounds,
        "bounds_wall_s": round(bounds_wall, 1),
        "correction": correction,
        "q_action_range": q_range,
        "eval": {k: {a: b for a, b in v.items() if a != "paths"} for k, v in evals.items()},
        "recordings": recordings,
        "_paths": {k: v["paths"][:10] for k, v in evals.items()},
    }


def cache_folder_name(key: dict) -> str:
    """``<task>-<steps>-<8 hex of the settings' hash>``: runs of one task with other settings sit side by side."""
    import hashlib
    import json

    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:8]
    return f"{key['task']}-{key['steps']}-{digest}"


def _cached_run(folder: Path | None, key: dict) -> tuple[SimpleNamespace | None, str | None]:
    """A run stored by an earlier ``--cache`` bench run with the same settings ``key``: (run, the git commit
    that trained it); (None, None) when there is none. A folder holding another run's settings is refused."""
    if folder is None or not (folder / "card.json").is_file():
        return None, None
    from composable_sql.errors import CsqlError
    from composable_sql.policy_io import load_policy, load_replay_states, load_replay_transitions

    try:
        policy, card = load_policy(folder)
        states, transitions = load_replay_states(folder), load_replay_transitions(folder)
    except CsqlError as e:  # a damaged or hand-edited cache folder: one line, not a worker's traceback
        raise SystemExit(f"--cache: {e}") from None
    if card.get("bench_cache_key") != key:
        raise SystemExit(f"--cache: {folder} holds another run ({card.get('bench_cache_key')}, not {key}); "
                         "use another --cache folder")
    run = SimpleNamespace(policy=policy, replay_states=states, replay_transitions=transitions)
    return run, str(card.get("code_version", {}).get("git_commit") or "an unknown commit")


def _store_run(folder: Path, key: dict, out) -> None:
    from composable_sql.policy_io import save_policy

    save_policy(folder, out.policy, {"task": key["task"], "bench_cache_key": key}, out.replay_states,
                transitions=out.replay_transitions)


def _record(policy, label: str, greedy: int, name: str = "compose_arm") -> str:
    from composable_sql.recording import record_rollouts
    from composable_sql.tasks import make_env

    slug = "".join(ch for ch in label if ch not in "()[]").replace(" ", "_").replace("-", "_")
    path = RESULTS / f"{name}_{slug}.rrd"
    record_rollouts(policy, lambda: make_env(COMBINED), episodes=1, seed=0, path=path, greedy=greedy)
    return str(path.relative_to(RESULTS.parent.parent))


def summarize(seeds: list[dict]) -> dict:
    """Means over seeds of each evaluation that every seed has (merged runs may have evaluated different
    ``--policies``: only the shared ones are summarized), per-seed rates and the goal check."""
    out = {}
    for label in (k for k in seeds[0]["eval"] if all(k in s["eval"] for s in seeds)):
        rows = [s["eval"][label] for s in seeds]
        out[label] = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
        out[label]["per_seed_success"] = [r["success_rate"] for r in rows]
        out[label]["per_seed_collision"] = [r["collision_rate"] for r in rows]
    out["goal_met"] = {k: bool(out[k]["success_rate"] >= 0.9 and out[k]["collision_rate"] <= 0.05)
                       for k in ("composed", "composed [greedy]", "composed + correction",
                                 "composed + correction [greedy]") if k in out}
    return out


def plot(seeds: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from composable_sql.tasks import make_env

    markers = getattr(make_env(COMBINED).unwrapped.envs[0], "markers", lambda: {})()
    policies = [k for k in POLICIES if k in seeds[0]["_paths"]]  # the evaluated ones (--policies)
    fig, axes = plt.subplots(1, len(policies) + 1, figsize=(4 * (len(policies) + 1), 4))
    def shown(label: str) -> str:  # the greedy evaluation where there is one
        return f"{label} [greedy]" if f"{label} [greedy]" in seeds[0]["_paths"] else label

    for ax, label in zip(axes, policies, strict=False):
        for p in seeds[0]["_paths"][shown(label)]:
            ax.plot(p[:, 1], p[:, 0], lw=0.8, alpha=0.7)
        ob = markers.get("obstacle")
        if ob is not None:
            ax.add_patch(plt.Circle((ob["pos"][1], ob["pos"][0]), ob.get("radius", 0.05), color="r", alpha=0.4))
        ax.set_title(shown(label), fontsize=9)
        ax.set_xlabel("y (left is +y) [m]")
        ax.set_ylabel("x (forward) [m]")
        ax.set_aspect("equal")
        ax.invert_xaxis()
    ax = axes[-1]
    rates = summarize(seeds)
    xs = np.arange(len(policies))
    ax.bar(xs - 0.2, [rates[shown(k)]["success_rate"] for k in policies], 0.4, label="success")
    ax.bar(xs + 0.2, [rates[shown(k)]["collision_rate"] for k in policies], 0.4, label="collision")
    ax.set_xticks(xs, [k.replace(" on combined", "").replace(" alone", "") for k in policies], rotation=25, fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.legend(fontsize=8)
    ax.set_title(f"rates over {len(seeds)} seeds (greedy where evaluated)", fontsize=9)
    fig.suptitle(f"end-effector paths seen from above (seed {seeds[0]['seed']}, 10 episodes each; greedy acting where "
                 "evaluated) on reach-left+avoid-obstacle")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def merge(names: list[str], name: str) -> None:
    """One JSON from several runs of the same setting on disjoint seeds (e.g. --seed-start 3 after seeds 0-2); runs
    that evaluated different ``--policies`` merge into a summary of the policies they all evaluated."""
    import json

    missing = [n for n in names if not (RESULTS / f"{n}.json").is_file()]
    if missing:
        raise SystemExit(f"--merge: no {', '.join(f'bench/results/{n}.json' for n in missing)}")
    runs = [json.loads((RESULTS / f"{n}.json").read_text()) for n in names]
    seeds = [s for r in runs for s in r["seeds"]]
    ids = [s["seed"] for s in seeds]
    if len(set(ids)) != len(ids):
        raise SystemExit(f"--merge: seeds repeat across {names}: {ids}")
    keep = ("avoid_set", "prefill", "fit_steps", "episodes", "greedy", "steps", "steps_scale")  # --policies may differ
    # runs from before --avoid-set / --policies / --prefill existed ran with what are now their defaults
    before = {"avoid_set": [], "policies": ",".join(POLICIES), "prefill": None, "steps_scale": 1.0}

    def setting(run: dict, key: str):
        return run["config"].get(key, before.get(key))

    for r in runs[1:]:
        diff = [k for k in keep if setting(r, k) != setting(runs[0], k)]
        if diff:
            raise SystemExit(f"--merge: the runs differ in {diff}")
    shared = [p for p in POLICIES if all(p in [x.strip() for x in setting(r, "policies").split(",")] for r in runs)]
    if not shared:
        raise SystemExit(f"--merge: the runs evaluated no policy in common ({[setting(r, 'policies') for r in runs]})")
    config = {**runs[0]["config"], "policies": ",".join(shared)}
    payload = {"benchmark": "compose_arm", "command": command(), "merged": {n: r["command"] for n, r in zip(
        names, runs, strict=True)}, "machine": [r["machine"] for r in runs], "config": config,
        "wall_s": sum(r["wall_s"] for r in runs), "summary": summarize(seeds), "seeds": seeds}
    print(f"wrote {write_json(name, payload)}")
    plot_per_seed(seeds, RESULTS / f"{name}.png", f"{name} ({config.get('episodes', '?')} episodes per seed)")
    print(f"wrote {RESULTS / f'{name}.png'}")


def plot_per_seed(seeds: list[dict], path: Path, title: str) -> None:
    """A merged run's figure (its JSON keeps no paths): success and collision rate per seed, each evaluation."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [k for k in seeds[0]["eval"] if all(k in s["eval"] for s in seeds)]
    fig, axes = plt.subplots(1, len(keys), figsize=(max(4.5, 0.45 * len(seeds)) * len(keys), 3.6), squeeze=False)
    xs = np.arange(len(seeds))
    for ax, key in zip(axes[0], keys, strict=True):
        ax.bar(xs - 0.2, [s["eval"][key]["success_rate"] for s in seeds], 0.4, label="success")
        ax.bar(xs + 0.2, [s["eval"][key]["collision_rate"] for s in seeds], 0.4, label="collided")
        ax.axhline(0.9, color="k", lw=0.8, ls="--", label="goal: success 0.9")
        ax.axhline(0.05, color="r", lw=0.8, ls=":", label="goal: collided 0.05")
        ax.set_xticks(xs, [str(s["seed"]) for s in seeds])
        ax.set_xlabel("seed")
        ax.set_ylim(0, 1.05)
        ax.set_title(key, fontsize=9)
    axes[0][0].legend(fontsize=7, loc="center left")
    fig.suptitle(f"{title}: per-seed rates on reach-left+avoid-obstacle")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--seed-start", type=int, default=0, help="first seed (seed-start ... seed-start + seeds - 1)")
    ap.add_argument("--steps", type=int, default=None, help="env steps per constituent (default: task default)")
    ap.add_argument("--steps-scale", type=float, default=1.0,
                    help="each constituent's task-default budget times this (the --prefill task keeps its default; "
                         "the scratch run gets the constituents' sum); ignored with --steps")
    ap.add_argument("--fit-steps", type=int, default=500, help="composed-sampler fit steps (csql compose's default)")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--greedy", type=int, default=64,
                    help="also evaluate each policy acting best-of-N by its Q (N per sampler; 0: sampled only)")
    ap.add_argument("--no-record", dest="record", action="store_false")
    ap.add_argument("--name", default="compose_arm")
    ap.add_argument("--avoid-set", action="append", default=[], metavar="KEY=VALUE",
                    help="a learner setting for the avoid-obstacle constituent (repeatable), e.g. flat_weight=1")
    ap.add_argument("--prefill", default=None, metavar="TASK",
                    help="train TASK first (e.g. explore) and pre-fill the replay of each constituent (and of the "
                         "scratch run) with all of its transitions relabelled with that run's reward (csql train "
                         "--prefill)")
    ap.add_argument("--policies", default=",".join(POLICIES),
                    help="comma-separated subset of the policies to evaluate (default: all); the scratch policy "
                         "is trained only when 'scratch on combined' is among them")
    ap.add_argument("--cache", default=None, metavar="DIR",
                    help="store each trained run in DIR/seed<N>/<task>-<steps>-<hash> and load it from there when a "
                         "later run has the same settings (deterministic per seed: the same policies, without the "
                         "training time)")
    ap.add_argument("--merge", default=None, metavar="A,B",
                    help="merge earlier runs' JSONs (bench/results/A.json, ...) into --name: seeds concatenated, "
                         "summary recomputed over all of them (the JSON only; each run keeps its own figure)")
    args = ap.parse_args()
    if args.merge:
        return merge([x.strip() for x in args.merge.split(",")], args.name)
    if args.cache and Path(args.cache).exists() and not Path(args.cache).is_dir():
        raise SystemExit(f"--cache: {args.cache} is a file, not a folder")
    if not args.steps_scale > 0:
        raise SystemExit(f"--steps-scale must be > 0 (got {args.steps_scale})")
    chosen = tuple(p.strip() for p in args.policies.split(","))
    unknown = [p for p in chosen if p not in POLICIES]
    if unknown:
        raise SystemExit(f"--policies: unknown {unknown}; known: {', '.join(POLICIES)}")
    from composable_sql.algos import prepare
    from composable_sql.errors import CsqlError

    try:  # a bad --avoid-set fails here in one line, not in a worker after the reach-left run
        prepare(AVOID, "sql", steps=args.steps, overrides=list(args.avoid_set))
    except CsqlError as e:
        raise SystemExit(f"--avoid-set: {e}") from None
    if args.prefill:
        from composable_sql.tasks.robosuite_tasks import FAMILY

        if args.prefill not in FAMILY:  # the same scene and spaces as the constituents
            raise SystemExit(f"--prefill: {args.prefill!r} is not an arm family task ({', '.join(FAMILY)})")
    t0 = time.perf_counter()
    jobs = [(s, args.fit_steps, args.episodes, args.threads, args.record, args.steps, args.greedy,
             tuple(args.avoid_set), chosen, args.name, args.prefill, args.cache, args.steps_scale)
            for s in range(args.seed_start, args.seed_start + args.seeds)]
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        seeds = list(pool.map(run_seed, *zip(*jobs, strict=True)))
    plot(seeds, RESULTS / f"{args.name}.png")
    for s in seeds:
        s.pop("_paths")
    payload = {"benchmark": "compose_arm", "command": command(), "machine": machine(), "config": vars(args),
               "wall_s": round(time.perf_counter() - t0, 1), "summary": summarize(seeds), "seeds": seeds}
    path = write_json(args.name, payload)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
