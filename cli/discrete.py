"""Discrete tasks on the command line: ``csql solve`` and the maze plot used by ``csql plot``.

``csql solve --task maze-two-routes [--alpha A] [--gamma G] [-o FILE]`` runs exact soft
value iteration on the maze's MDP and prints the soft-optimal policy as arrows; ``-o``
saves it as JSON (``.json``: Q, V, pi), a picture (``.png``) or a policy folder (any
other name; evaluable with ``csql eval``). Registered on the app by ``register(app)``.
"""

from __future__ import annotations

import json
import shlex
import sys
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from composable_sql.errors import CsqlError

ARROWS = ("↑", "→", "↓", "←", "↗", "↘", "↙", "↖")


def _maze_env(task: str):
    from composable_sql.tasks import get_task, make_env
    from composable_sql.tasks.maze import MazeEnv

    spec = get_task(task)
    env = make_env(task)
    if not isinstance(env.unwrapped, MazeEnv):
        raise CsqlError(f"task {spec.name!r} is not a maze; solve and the maze plot need a maze-* or maze:FILE task")
    return spec, env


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
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from composable_sql.tasks.maze import MOVES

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
    fig.tight_layout()
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(output, dpi=100)
    plt.close(fig)
    return output


def plot_discrete(policy, env, output: str | Path, episodes: int = 100, seed: int = 0) -> Path:
    """``csql plot`` for a maze: V and pi of the policy, titled with its rollout success rate."""
    import torch

    from composable_sql.evaluation import rollout, summarize
    from composable_sql.tasks.maze import MazeEnv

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


def solve(
    task: Annotated[str, typer.Option(help="Maze task (maze-* or maze:FILE).")] = "maze-two-routes",
    maze: Annotated[Path | None, typer.Option(help="A maze file (the same as --task maze:FILE).")] = None,
    alpha: Annotated[float | None, typer.Option(help="Temperature (default: the task's; 0 = hard optimum).")] = None,
    gamma: Annotated[float, typer.Option(help="Discount factor.")] = 0.99,
    output: Annotated[
        Path | None, typer.Option("-o", "--output", help="Save: .json (Q, V, pi), .png (plot) or a policy folder.")
    ] = None,
    tol: Annotated[float, typer.Option(help="Stop when max |TQ - Q| <= tol.")] = 1e-10,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing policy folder.")] = False,
):
    """Exact soft value iteration on a maze: print (or save) the soft-optimal policy."""
    from composable_sql.soft_vi import soft_value_iteration
    from composable_sql.tasks.maze import task_with_maze

    task = task_with_maze(task, maze)
    spec, env = _maze_env(task)
    alpha = spec.default_alpha if alpha is None else alpha
    if not alpha >= 0:
        raise CsqlError(f"--alpha must be >= 0 (got {alpha})")
    if not 0 <= gamma < 1:
        raise CsqlError(f"--gamma must be in [0, 1) (got {gamma})")
    if output is not None and output.suffix.lower() not in (".json", ".png", ""):
        raise CsqlError(f"-o must name a .json file, a .png file or a policy folder (got {output})")
    if output is not None and output.suffix == "" and output.exists() and not overwrite:
        raise CsqlError(f"{output} already exists; choose another -o or pass --overwrite")
    base = env.unwrapped
    P, R = base.mdp(alpha)
    sol = soft_value_iteration(P, R, alpha, gamma, tol=tol)
    start = base.start_cell
    out = typer.echo
    out(arrow_grid(env, sol.pi))
    probs = ", ".join(f"{n} {p:.3f}" for n, p in zip(_move_names(base), sol.pi[start], strict=True))
    out(f"{spec.name}: alpha={alpha:g} gamma={gamma:g}; {sol.iterations} iterations, residual {sol.residual:.2g}")
    out(f"V(S) = {sol.v[start]:.4f}; pi(.|S): {probs}")
    if output is None:
        return
    if output.suffix.lower() == ".json":
        payload = {
            "task": spec.name, "alpha": alpha, "gamma": gamma, "iterations": sol.iterations,
            "residual": sol.residual, "height": base.height, "width": base.width,
            "moves": list(_move_names(base)), "layout": base.layout.text(),
            "v": sol.v.tolist(), "q": sol.q.tolist(), "pi": sol.pi.tolist(),
        }
        output.parent.mkdir(parents=True, exist_ok=True)
        output.write_text(json.dumps(payload))
    elif output.suffix.lower() == ".png":
        plot_maze_values(env, sol.v, sol.pi, output, f"{spec.name}: exact soft-optimal V and pi, alpha={alpha:g}")
    else:
        _save_solution(output, spec, env, sol, alpha, gamma, tol, overwrite)
    out(f"wrote {output}")


def _move_names(base) -> tuple[str, ...]:
    from composable_sql.tasks.maze import MOVE_NAMES

    return MOVE_NAMES[: base.n_moves]


def _save_solution(path: Path, spec, env, sol, alpha: float, gamma: float, tol: float, overwrite: bool) -> None:
    """The exact solution as a policy folder (kind 'solved'), loadable like a trained one."""
    from composable_sql.discrete_policy import TabularPolicy
    from composable_sql.policy_io import save_policy
    from composable_sql.spaces import space_to_json

    policy = TabularPolicy(sol.q.shape[0], sol.q.shape[1], alpha, gamma, sol.q)
    card = {
        "kind": "solved",
        "action": "discrete",
        "algo": "soft-vi",
        "task": spec.name,
        "reward_terms": list(spec.reward_terms),
        "alpha": alpha,
        "gamma": gamma,
        "observation_space": space_to_json(env.observation_space),
        "action_space": space_to_json(env.action_space),
        "networks": {},
        "command": "csql " + " ".join(shlex.quote(a) for a in sys.argv[1:]),
        "config": {"solver": {"alpha": alpha, "gamma": gamma, "tol": tol}},
        "seed": None,
        "metrics": {"iterations": sol.iterations, "residual": sol.residual},
        "curve": [],
        "train_steps": 0,
        "parents": [],
    }
    save_policy(path, policy, card, overwrite=overwrite)


def register(app: typer.Typer) -> None:
    """Add the discrete commands to the ``csql`` app."""
    from composable_sql.cli.main import cli_errors

    app.command("solve")(cli_errors(solve))
