"""Maze figures and text: V as a heat map with the policy's action probabilities as arrows."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from composable_sql.errors import CsqlError
from composable_sql.evaluation import rollout, summarize
from composable_sql.figures.multigoal import save_figure
from composable_sql.tasks.maze import MOVES, MazeEnv

ARROWS = ("↑", "→", "↓", "←", "↗", "↘", "↙", "↖")  # the most probable move, in move order


def arrow_grid(env, pi: np.ndarray) -> str:
    """The maze as text with the most probable move of each live cell as an arrow."""
    base = env.unwrapped
    rows = [list(r) for r in base.layout.text().splitlines()]
    live = base.live_cells()
    for s in np.flatnonzero(live):
        r, c = base.coords(s)
        if rows[r][c] == ".":
            rows[r][c] = ARROWS[int(np.argmax(pi[s]))]
    return "\n".join("".join(r) for r in rows)


def plot_maze_values(env, v: np.ndarray, pi: np.ndarray, output: str | Path, title: str = "") -> Path:
    """Draw the maze: V(s) as a heat map over live cells, pi(a|s) as arrows, S and G marked.

    v: [S] reward units; pi: [S, A] (rows sum to 1). Each arrow points along its move,
    with length proportional to its probability (moves below 2% are not drawn).
    """
    import matplotlib  # deferred: matplotlib, only when plotting

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # deferred: matplotlib, only when plotting


    base = env.unwrapped
    h, w = base.height, base.width
    live = base.live_cells()
    grid = np.where(live, v, np.nan).reshape(h, w)
    fig, ax = plt.subplots(figsize=(max(4.0, 0.45 * w + 1.5), max(3.0, 0.45 * h + 0.8)))
    ax.imshow(base.layout.walls, cmap="Greys", vmin=0, vmax=1.6, interpolation="nearest")
    im = ax.imshow(grid, cmap="viridis", interpolation="nearest")
    fig.colorbar(im, ax=ax, fraction=0.046, label="V(s)")
    xs, ys, us, vs = [], [], [], []
    for s in np.flatnonzero(live):
        r, c = base.coords(s)
        for a, p in enumerate(pi[s]):
            if p >= 0.02:
                dr, dc = MOVES[a]
                xs.append(c)
                ys.append(r)
                us.append(0.45 * p * dc)
                vs.append(0.45 * p * dr)
    ax.quiver(xs, ys, us, vs, angles="xy", scale_units="xy", scale=1, color="white", width=0.004, headwidth=4)
    for (r, c), label in ((base.layout.start, "S"), (base.layout.goal, "G")):
        ax.text(c, r, label, ha="center", va="center", color="red", fontsize=11, fontweight="bold")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title, fontsize=9)
    return save_figure(fig, output, dpi=100)


def plot_discrete(policy, env, output: str | Path, episodes: int = 100, seed: int = 0) -> Path:
    """``csql plot`` for a maze: V and pi of the policy, titled with its rollout success rate."""
    import torch  # deferred: torch (this module is imported without it)


    if not isinstance(env.unwrapped, MazeEnv):
        raise CsqlError("the discrete plot draws mazes only")
    with torch.no_grad():
        cells = torch.arange(env.observation_space.n)
        v = policy.soft_value(cells).double().cpu().numpy()
        pi = policy.probs(cells).double().cpu().numpy()
    ev = summarize(rollout(policy, env, episodes, seed))
    title = (
        f"V (colour) and pi (arrows), alpha={policy.alpha:g}; "
        f"{episodes} rollouts: success {ev['success_rate']:.0%}, mean length {ev['mean_length']:.1f}"
    )
    return plot_maze_values(env, v, pi, output, title)
