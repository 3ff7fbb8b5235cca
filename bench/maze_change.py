"""Benchmark: adapting when the maze changes, tabular soft Q-learning vs hard Q-learning.

For each maze (``maze-two-routes``, ``maze-large``), learner and seed:
  1. train from scratch until the success rate of the last W training episodes is >= 90%
     (the *price*: episodes and env steps to get there);
  2. apply the maze's change (a wall closes the shortest route) at the next reset;
  3. keep training and count the episodes and env steps until the success rate of the last
     W post-change episodes is back >= 90% (the *recovery*); then train on to a fixed
     number of post-change episodes, for the curves.
Success rate = fraction of training episodes (the learner's own acting rule: softmax(Q/alpha)
for soft Q, epsilon-greedy for hard Q) that reach G within the task's horizon. Runs that do
not get there within the caps are counted as not reached (censored), never dropped.

Writes ``bench/results/maze_change.json`` and ``bench/results/maze_change.png``.
  python bench/maze_change.py                # the full run (20 seeds)
  python bench/maze_change.py --seeds 3 --out /tmp/mc   # a quick look
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import command, machine  # noqa: E402
from composable_sql.learners.tabular import TabularLearner
from composable_sql.maxent.soft_vi import soft_value_iteration
from composable_sql.tasks import get_task, make_env
from composable_sql.tasks.maze import shortest_path_length, transition_table
from composable_sql.training.loop import TrainConfig
from composable_sql.training.tabular_loop import train_tabular

ROOT = Path(__file__).resolve().parent


@dataclass(frozen=True)
class Learner:
    name: str
    alpha: float = 0.0
    epsilon: float = 0.0


@dataclass(frozen=True)
class Setting:
    task: str
    max_before: int
    """Cap on pre-change episodes."""
    max_after: int
    """Cap on post-change episodes (recovery after this counts as not recovered)."""
    after_curve: int
    """Post-change episodes always run (for the curves), unless recovery takes longer."""


SETTINGS = (
    Setting("maze-two-routes", max_before=3000, max_after=3000, after_curve=300),
    Setting("maze-large", max_before=3000, max_after=3000, after_curve=600),
)
LEARNERS = (
    Learner("soft-q a=0.005", alpha=0.005),
    Learner("soft-q a=0.01", alpha=0.01),
    Learner("soft-q a=0.02", alpha=0.02),
    Learner("q-learning e=0.1", epsilon=0.1),
)
GAMMA, LR, WINDOW, THRESHOLD = 0.99, 0.5, 10, 0.9


def first_window_at(success: list[bool], start: int, window: int, threshold: float) -> int | None:
    """Smallest n >= window such that episodes start+n-window .. start+n-1 reach the threshold.

    Returns n (episodes counted from ``start``, the window included) or None.
    """
    s = np.asarray(success[start:], dtype=float)
    if len(s) < window:
        return None
    rate = np.convolve(s, np.ones(window) / window, mode="valid")  # rate[k]: episodes k .. k+window-1
    hit = np.flatnonzero(rate >= threshold - 1e-12)
    return int(hit[0]) + window if hit.size else None


def _bfs(nxt: np.ndarray, source: int) -> np.ndarray:
    """Moves from ``source`` to every cell (inf where unreachable); moves are symmetric."""
    dist = np.full(nxt.shape[0], np.inf)
    dist[source], frontier = 0, [source]
    while frontier:
        new = []
        for s in frontier:
            for s2 in nxt[s]:
                if dist[s2] == np.inf:
                    dist[s2] = dist[s] + 1
                    new.append(int(s2))
        frontier = new
    return dist


def shortest_route_cells(base, layout: str) -> np.ndarray:
    """[S] bool: cells on some shortest S-G path of the layout (d(S, x) + d(x, G) = d(S, G))."""
    lay = base.maze.layout if layout == "initial" else base.maze.change
    nxt = transition_table(lay.walls, base.n_moves)
    d_s, d_g = _bfs(nxt, base.cell(*lay.start)), _bfs(nxt, base.cell(*lay.goal))
    return d_s + d_g == d_s[base.cell(*lay.goal)]


def exact_reference(task: str, alphas: list[float]) -> dict:
    """Exact soft-optimal policies (soft value iteration) of the initial layout, per alpha:
    the probability that pi*_alpha uses the route the change closes (passes the new wall
    cell before G) and its success within the horizon, before and after the change."""
    env = make_env(task)
    base, horizon = env.unwrapped, get_task(task).horizon
    blocked = np.flatnonzero(base.maze.change.walls.reshape(-1) & ~base.maze.layout.walls.reshape(-1))
    out = {}
    for alpha in alphas:
        row = {}
        for layout in ("initial", "change"):
            P, R = base.mdp(alpha, layout=layout)
            pi = soft_value_iteration(P, R, alpha, GAMMA).pi
            chain = np.einsum("sa,sat->st", pi, P)  # [S, S] under pi*
            lay = base.maze.layout if layout == "initial" else base.maze.change
            goal, d = base.cell(*lay.goal), np.zeros(len(chain))
            d[base.cell(*lay.start)] = 1.0
            marked = chain.copy()
            marked[blocked] = 0.0
            marked[blocked, blocked] = 1.0  # absorb at the wall-to-be: mass there used the short route
            dm = d.copy()
            for _ in range(horizon):
                d, dm = d @ chain, dm @ marked
            row[f"success_within_horizon_{layout}"] = float(d[goal])
            if layout == "initial":
                row["p_closed_route"] = float(dm[blocked].sum())
        out[str(alpha)] = row
    return out


def run_one(setting: Setting, learner: Learner, seed: int) -> dict:
    """One seed: train to 90%, change, train until recovered (and to the curve length)."""
    spec = get_task(setting.task)
    env = make_env(setting.task)
    base = env.unwrapped
    agent = TabularLearner(
        base.observation_space.n, base.action_space.n, GAMMA, alpha=learner.alpha, epsilon=learner.epsilon,
        lr=LR, seed=seed,
    )
    state = {"phase": "before", "change_at": None, "episodes": [], "visits": None}

    def on_episode(row: dict, env) -> bool:
        eps = state["episodes"]
        eps.append(row)
        succ = [e["success"] for e in eps]
        if state["phase"] == "before":
            if first_window_at(succ, max(0, len(eps) - WINDOW), WINDOW, THRESHOLD) is not None:
                state["phase"], state["change_at"] = "after", len(eps)
                state["visits"] = agent.visits.sum(1).copy()  # [S] state visits before the change
                env.unwrapped.apply_change()  # takes effect at the next reset
                return True
            return len(eps) < setting.max_before
        n_after = len(eps) - state["change_at"]
        recovered = first_window_at(succ, state["change_at"], WINDOW, THRESHOLD) is not None
        return n_after < (setting.after_curve if recovered else setting.max_after)

    tcfg = replace(TrainConfig(), steps=10**9, warmup_steps=0, eval_every=0, seed=seed)
    t0 = time.perf_counter()
    train_tabular(agent, env, tcfg, on_episode=on_episode)
    wall = time.perf_counter() - t0
    eps = state["episodes"]
    succ = [e["success"] for e in eps]
    steps = np.cumsum([e["length"] for e in eps])
    out = {"seed": seed, "wall_s": round(wall, 3), "episodes_total": len(eps), "horizon": spec.horizon}
    ca = state["change_at"]
    out["before_episodes"] = ca
    out["before_steps"] = int(steps[ca - 1]) if ca else None
    rec = first_window_at(succ, ca, WINDOW, THRESHOLD) if ca else None
    if rec is not None and rec > setting.max_after:
        rec = None
    out["recover_episodes"] = rec
    out["recover_steps"] = int(steps[ca + rec - 1] - steps[ca - 1]) if rec else None
    if state["visits"] is not None:  # did the learner keep the other route? (the soft learner's supposed edge)
        alt = shortest_route_cells(base, "change") & ~shortest_route_cells(base, "initial")
        out["alt_route_visit_fraction"] = float(state["visits"][alt].sum() / state["visits"].sum())
        out["alt_route_cells_visited"] = float((state["visits"][alt] > 0).mean())
    else:
        out["alt_route_visit_fraction"] = out["alt_route_cells_visited"] = None
    out["steps_total"] = int(steps[-1])
    out["success"] = "".join("1" if s else "0" for s in succ)  # per training episode, in order
    return out


def _stats(values: list, n: int) -> dict:
    got = [v for v in values if v is not None]
    if not got:
        return {"n": 0, "of": n}
    a = np.asarray(got, float)
    return {
        "n": len(got), "of": n, "mean": float(a.mean()), "median": float(np.median(a)),
        "q25": float(np.quantile(a, 0.25)), "q75": float(np.quantile(a, 0.75)),
        "min": float(a.min()), "max": float(a.max()),
    }


def _bootstrap_ratio(soft: list, hard: list, rng: np.random.Generator, n_boot: int = 4000) -> dict | None:
    """Ratio of mean recovery episodes soft / hard with a 95% bootstrap interval (over seeds)."""
    s = np.asarray([v for v in soft if v is not None], float)
    h = np.asarray([v for v in hard if v is not None], float)
    if len(s) < 2 or len(h) < 2 or len(s) < len(soft) or len(h) < len(hard):
        return None  # censored runs: a ratio of means would be biased
    boots = [rng.choice(s, len(s)).mean() / rng.choice(h, len(h)).mean() for _ in range(n_boot)]
    return {"ratio": float(s.mean() / h.mean()), "ci95": [float(np.quantile(boots, 0.025)),
                                                         float(np.quantile(boots, 0.975))]}


def summarize(runs: dict) -> dict:
    rng = np.random.default_rng(0)
    out = {}
    for task, by_learner in runs.items():
        rows = {}
        hard = by_learner.get("q-learning e=0.1", [])
        for name, rs in by_learner.items():
            n = len(rs)
            row = {k: _stats([r[k] for r in rs], n)
                   for k in ("before_episodes", "before_steps", "recover_episodes", "recover_steps",
                             "alt_route_visit_fraction", "alt_route_cells_visited")}
            if name != "q-learning e=0.1" and hard:
                row["recover_episodes_vs_hard"] = _bootstrap_ratio(
                    [r["recover_episodes"] for r in rs], [r["recover_episodes"] for r in hard], rng)
                row["recover_steps_vs_hard"] = _bootstrap_ratio(
                    [r["recover_steps"] for r in rs], [r["recover_steps"] for r in hard], rng)
            rows[name] = row
        out[task] = rows
    return out


def _moving(x: np.ndarray, w: int) -> np.ndarray:
    """Trailing moving average over up to ``w`` episodes, [N] -> [N]."""
    c = np.cumsum(np.insert(np.asarray(x, float), 0, 0.0))
    i = np.arange(1, len(x) + 1)
    lo = np.maximum(0, i - w)
    return (c[i] - c[lo]) / (i - lo)


def plot(runs: dict, path: Path) -> None:
    """Rows: mazes. Left: fraction of seeds that reached 90% by episode n (the price before
    the change). Right: success rate (last W episodes) since the change, mean and 25-75% band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(runs)
    fig, axes = plt.subplots(len(tasks), 2, figsize=(13, 4.2 * len(tasks)), squeeze=False)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, task in enumerate(tasks):
        left, right = axes[i]
        for j, (name, rs) in enumerate(runs[task].items()):
            col = colors[j % len(colors)]
            reached = np.asarray([r["before_episodes"] or np.inf for r in rs])
            n_max = int(max(x for x in [*reached[np.isfinite(reached)], 1])) + 1
            x = np.arange(1, n_max + 1)
            left.step(x, (reached[None, :] <= x[:, None]).mean(1), where="post", color=col, label=name)
            curves = [_moving(np.frombuffer(r["success"][r["before_episodes"]:].encode(), np.uint8) - ord("0"), WINDOW)
                      for r in rs if r["before_episodes"]]
            if not curves:
                continue
            length = min(len(c) for c in curves)
            mat = np.stack([c[:length] for c in curves])
            x = np.arange(1, length + 1)
            right.plot(x, mat.mean(0), color=col, label=f"{name} ({len(curves)} seeds)")
            right.fill_between(x, np.quantile(mat, 0.25, 0), np.quantile(mat, 0.75, 0), color=col, alpha=0.2)
        left.set_ylabel("fraction of seeds at 90% success")
        left.set_xlabel("training episodes from scratch")
        left.set_title(f"{task}: before the change (episodes to reach 90%)")
        right.axhline(THRESHOLD, color="grey", ls=":", lw=1)
        right.set_ylabel(f"success rate, last {WINDOW} episodes")
        right.set_xlabel("episodes since the change")
        right.set_title(f"{task}: after the change (mean, band 25-75% over seeds)")
        for ax in (left, right):
            ax.set_ylim(-0.02, 1.02)
            ax.legend(fontsize=8, loc="lower right")
    n_seeds = len(next(iter(runs[tasks[0]].values())))
    fig.suptitle(f"maze change benchmark, {n_seeds} seeds per learner (bench/maze_change.py)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--tasks", nargs="*", default=[s.task for s in SETTINGS])
    ap.add_argument("--out", type=Path, default=ROOT / "results")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    runs: dict = {}
    for setting in SETTINGS:
        if setting.task not in args.tasks:
            continue
        runs[setting.task] = {}
        for learner in LEARNERS:
            t1 = time.perf_counter()
            rs = [run_one(setting, learner, seed) for seed in range(args.seeds)]
            runs[setting.task][learner.name] = rs
            rec = [r["recover_episodes"] for r in rs]
            bef = [r["before_episodes"] for r in rs]
            print(f"{setting.task:16s} {learner.name:18s} before {np.median([b for b in bef if b] or [np.nan]):7.1f} "
                  f"recover {np.median([x for x in rec if x] or [np.nan]):7.1f} "
                  f"(recovered {sum(x is not None for x in rec)}/{len(rs)})  {time.perf_counter() - t1:.1f}s",
                  flush=True)
    envs = {}
    for s in SETTINGS:
        if s.task in runs:
            base = make_env(s.task).unwrapped
            envs[s.task] = {
                "horizon": get_task(s.task).horizon, "shape": [base.height, base.width],
                "shortest_path": shortest_path_length(base.maze.layout),
                "shortest_path_after_change": shortest_path_length(base.maze.change),
                "step_cost": base.step_cost, "goal_reward": base.goal_reward, "slip": base.slip,
                **{k: v for k, v in asdict(s).items() if k != "task"},
                "exact": exact_reference(s.task, [0.0] + [x.alpha for x in LEARNERS if x.alpha > 0] + [0.05]),
            }
    result = {
        "benchmark": "maze_change",
        "command": command(),
        "machine": machine(),
        "wall_s": round(time.perf_counter() - t0, 1),
        "protocol": {
            "seeds": args.seeds, "gamma": GAMMA, "lr": LR, "q_init": 0.0, "window": WINDOW,
            "threshold": THRESHOLD, "success": "fraction of the last `window` training episodes reaching G "
            "within the horizon, with the learner's own acting rule",
            "recover_episodes": "post-change episodes until the window (post-change episodes only) is >= threshold, "
            "the window included (so >= window)",
            "learners": [asdict(x) for x in LEARNERS],
        },
        "tasks": envs,
        "summary": summarize(runs),
        "runs": runs,
    }
    runs_text = json.dumps(result.pop("runs"), separators=(",", ":"))  # compact: one long line of raw runs
    text = json.dumps(result, indent=1)
    (args.out / "maze_change.json").write_text(text[:-2] + ',\n "runs": ' + runs_text + "\n}\n")
    plot(runs, args.out / "maze_change.png")
    print(f"wrote {args.out / 'maze_change.json'} and maze_change.png in {result['wall_s']} s")


if __name__ == "__main__":
    main()
