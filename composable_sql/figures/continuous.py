"""``csql plot`` for continuous tasks other than multigoal: rollout paths (robot-arm family) and the learning curve.

- arm family tasks (``reach-left``, ``avoid-obstacle``, their ``a+b`` combinations, ...; envs whose ``markers()``
  name the column): end-effector paths of ``episodes`` rollouts seen from above (y, x) and from the front (y, z),
  coloured by outcome (success, collided, neither), with the column and the target slab;
- any other continuous task (Meta-World, robosuite ``rs/*``, locomotion): the episode returns of the rollouts;
- always, when the policy's card has one: its training curve (evaluation success rate and mean return vs env steps).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from composable_sql.evaluation import rollout, summarize
from composable_sql.figures.multigoal import plt, save_figure

OUTCOME_COLOURS = {"success": "tab:green", "collided": "tab:red", "neither": "tab:gray"}


def episode_outcome(success: bool, final_info: dict) -> str:
    """success (and never touched the column), collided (touched it at some step), or neither."""
    if bool(final_info.get("collided", False)):
        return "collided"
    return "success" if success else "neither"


def curve_points(curve: list[dict] | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(env steps, success rate, mean return) of a card's training curve; empty arrays when it has none.

    Only evaluation points count (entries with ``step`` and ``mean_return``; a composed entry's
    curve holds sampler-fit losses instead, which are not drawn).
    """
    rows = [c for c in (curve or []) if isinstance(c, dict) and "step" in c and "mean_return" in c]
    steps = np.array([float(c["step"]) for c in rows])
    success = np.array([float(c.get("success_rate", np.nan)) for c in rows])
    returns = np.array([float(c["mean_return"]) for c in rows])
    return steps, success, returns


def _arm_markers(env) -> dict:
    fn = getattr(env.unwrapped, "markers", None)
    got = fn() if fn is not None else None
    return got if isinstance(got, dict) and "obstacle" in got else {}


def plot_continuous(policy, env, output: str | Path, episodes: int = 10, seed: int = 0, greedy: int = 0,
                    curve: list[dict] | None = None, title: str = "") -> Path:
    """Draw ``episodes`` rollouts of ``policy`` on ``env`` (paths for arm family tasks) and the card's ``curve``."""
    markers = _arm_markers(env)
    roll = rollout(policy, env, episodes, seed, keep_paths=bool(markers), greedy=greedy)
    ev = summarize(roll)
    steps, success, returns = curve_points(curve)
    n = (2 if markers else 1) + (1 if len(steps) else 0)
    fig, axes = plt.subplots(1, n, figsize=(5.2 * n, 4.6), squeeze=False)
    axes = list(axes[0])
    outcomes = [episode_outcome(s, i) for s, i in zip(roll.successes, roll.final_infos, strict=True)]
    if markers:
        _draw_paths(axes.pop(0), axes.pop(0), roll.paths, outcomes, markers)
    else:
        ax = axes.pop(0)
        ax.hist(roll.returns, bins=min(20, max(5, episodes)), color="tab:blue", alpha=0.8)
        ax.set_xlabel("episode return")
        ax.set_ylabel("episodes")
        ax.set_title(f"{episodes} rollouts: mean return {ev['mean_return']:.1f}", fontsize=9)
    if len(steps):
        _draw_curve(axes.pop(0), steps, success, returns)
    mode = f"greedy (best of {greedy})" if greedy else "sampled"
    counts = {k: outcomes.count(k) for k in OUTCOME_COLOURS}
    fig.suptitle(f"{title}: {episodes} rollouts, {mode}, seed {seed}: success {ev['success_rate']:.0%}"
                 + (f", collided {counts['collided']}" if markers else ""), fontsize=10)
    return save_figure(fig, output, dpi=100)


def _draw_paths(top, front, paths: list[np.ndarray], outcomes: list[str], markers: dict) -> None:
    """Top view (y across, x up) and front view (y across, z up); +y (the robot's left) drawn to the left."""
    for path, outcome in zip(paths, outcomes, strict=True):
        eef = path[:, :3]  # the family observation starts with the eef position (docs/manipulation.md)
        for ax, k in ((top, 0), (front, 2)):
            ax.plot(eef[:, 1], eef[:, k], color=OUTCOME_COLOURS[outcome], lw=0.8, alpha=0.7)
            ax.plot(eef[0, 1], eef[0, k], "k.", ms=4)
    ob = markers["obstacle"]
    r, (ox, oy, oz), half = ob.get("radius", 0.05), ob["pos"], ob.get("half_length", 0.0)
    top.add_patch(plt.Circle((oy, ox), r, color="tab:red", alpha=0.35))
    front.add_patch(plt.Rectangle((oy - r, oz - half - r), 2 * r, 2 * (half + r), color="tab:red", alpha=0.35))
    target = markers.get("target")
    if target is not None and target.get("of") == "eef":
        (tx, ty, tz), (hx, hy, hz) = target["pos"], target["half_sizes"]
        top.add_patch(plt.Rectangle((ty - hy, tx - hx), 2 * hy, 2 * hx, color="tab:green", alpha=0.12))
        front.add_patch(plt.Rectangle((ty - hy, tz - hz), 2 * hy, 2 * hz, color="tab:green", alpha=0.12))
    for ax, axis in ((top, "x (forward)"), (front, "z (up)")):
        ax.set_xlabel("y (+y is the robot's left) [m]")
        ax.set_ylabel(f"{axis} [m]")
        ax.set_aspect("equal")
        ax.invert_xaxis()
    handles = [plt.Line2D([], [], color=c, label=k) for k, c in OUTCOME_COLOURS.items()]
    top.legend(handles=handles, fontsize=7, loc="best")
    top.set_title("end effector from above; column red, target green", fontsize=9)
    front.set_title("from the front", fontsize=9)


def _draw_curve(ax, steps: np.ndarray, success: np.ndarray, returns: np.ndarray) -> None:
    ax.plot(steps, returns, "o-", color="tab:blue", ms=3)
    ax.set_xlabel("env steps")
    ax.set_ylabel("evaluation mean return", color="tab:blue")
    ax.set_title("training curve (from the card)", fontsize=9)
    if np.isfinite(success).any():
        twin = ax.twinx()
        twin.plot(steps, success, "s--", color="tab:orange", ms=3)
        twin.set_ylim(-0.05, 1.05)
        twin.set_ylabel("evaluation success rate", color="tab:orange")
