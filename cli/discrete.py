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

import typer

from composable_sql.errors import CsqlError


def _maze_env(task: str):
    from composable_sql.tasks import get_task, make_env
    from composable_sql.tasks.maze import MazeEnv

    spec = get_task(task)
    env = make_env(task)
    if not isinstance(env.unwrapped, MazeEnv):
        raise CsqlError(f"task {spec.name!r} is not a maze; solve and the maze plot need a maze-* or maze:FILE task")
    return spec, env


def solve(
    task: Annotated[
        str | None, typer.Option(help="Maze task (maze-* or maze:FILE; default: maze-two-routes).")
    ] = None,
    maze: Annotated[Path | None, typer.Option(help="A maze file (the same as --task maze:FILE).")] = None,
    alpha: Annotated[float | None, typer.Option(help="Temperature (default: the task's; 0 = hard optimum).")] = None,
    gamma: Annotated[float, typer.Option(help="Discount factor.")] = 0.99,
    output: Annotated[
        Path | None, typer.Option("-o", "--output", help="Save: .json (Q, V, pi), .png (plot) or a policy folder.")
    ] = None,
    tol: Annotated[float, typer.Option(help="Stop when max |TQ - Q| <= tol.")] = 1e-10,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing -o file or policy folder.")] = False,
):
    """Exact soft value iteration on a maze: print (or save) the soft-optimal policy."""
    from composable_sql.cli.common import task_name
    from composable_sql.figures.maze import arrow_grid, plot_maze_values
    from composable_sql.maxent.soft_vi import soft_value_iteration

    task = task_name(task, maze, default="maze-two-routes")
    spec, env = _maze_env(task)
    alpha = spec.default_alpha if alpha is None else alpha
    if not 0 <= alpha < float("inf"):
        raise CsqlError(f"--alpha must be finite and >= 0 (got {alpha})")
    if not 0 <= gamma < 1:
        raise CsqlError(f"--gamma must be in [0, 1) (got {gamma})")
    if output is not None and output.suffix.lower() not in (".json", ".png", ""):
        raise CsqlError(f"-o must name a .json file, a .png file or a policy folder (got {output})")
    if output is not None and output.suffix == "":
        from composable_sql.storage.policy_folder import check_policy_out

        check_policy_out(output, overwrite, "-o")
    if output is not None:
        from composable_sql.storage.paths import check_new_file, check_writable

        if output.suffix:
            check_new_file(output, "-o", overwrite)
        else:
            check_writable(output, "-o", folder=True)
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
    from composable_sql.models.discrete_policies import TabularPolicy
    from composable_sql.storage.policy_folder import save_policy
    from composable_sql.storage.spaces import space_to_json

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
    from composable_sql.cli.common import cli_errors

    app.command("solve")(cli_errors(solve))
