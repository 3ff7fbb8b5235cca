"""``csql rollout NAME --task T``: roll a policy out and write a Rerun recording (``.rrd``).

Thin: parse, check, call ``composable_sql.recording.recorder.record_rollouts``, print. Nothing is spawned:
the file is written and its path printed with the commands that open it (native and web viewer).
"""

from __future__ import annotations

import os
import shlex
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from composable_sql.cli import RegistryLookupOpt
from composable_sql.errors import CsqlError

out_console = Console()


def part_names(card: dict) -> list[str] | None:
    """Constituent labels of a composed entry: its parents' refs (None when they are not one per Q part)."""
    parents = card.get("parents") or []
    refs = [str(p.get("ref", "")) if isinstance(p, dict) else str(p) for p in parents]
    return refs if refs and all(refs) else None


def rollout(
    name: Annotated[str, typer.Argument(help="Registry entry (name or name@v), policy folder or .pt file.")],
    task: Annotated[str, typer.Option(help="Task to roll out on (see `csql tasks`).")],
    episodes: Annotated[int, typer.Option(help="Number of episodes.")] = 1,
    rrd: Annotated[
        Path | None, typer.Option(help="Recording to write (default: recordings/<name>-<task>-seed<S>.rrd).")
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed: episode resets and action noise, as `csql eval --seed`.")] = 0,
    video: Annotated[bool, typer.Option(help="Add camera frames (MuJoCo tasks, MUJOCO_GL=egl; slow).")] = False,
    video_every: Annotated[int, typer.Option(help="With --video: one frame every K steps.")] = 1,
    deterministic: Annotated[bool, typer.Option(help="Act with xi = 0 instead of sampling.")] = False,
    greedy: Annotated[int | None, typer.Option(
        help="Act best-of-N by Q: N particles per sampler (composed: also its parts' samplers); 0: sample "
             "(default: the card's acting mode).")] = None,
    divergence_every: Annotated[int, typer.Option(
        help="Composed policies: per-state divergence every K steps (0: at most 50 states per episode).")] = 0,
    value_samples: Annotated[int, typer.Option(help="Uniform actions per state for the recorded V(s).")] = 64,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing recording file.")] = False,
    device: Annotated[str, typer.Option(help="cpu or cuda[:N].")] = "cpu",
    threads: Annotated[int, typer.Option(help="torch CPU threads (0: torch's default).")] = 0,
    registry: RegistryLookupOpt = None,
):
    """Roll a policy out and write a Rerun recording: scene, poses, rewards, actions, Q and V, events."""
    from composable_sql.cli.checks import check_seed
    from composable_sql.cli.common import acting_greedy, check_greedy, check_greedy_flag, load, set_threads
    from composable_sql.recording.recorder import (
        check_recordable,
        check_recording_args,
        default_recording_path,
        record_rollouts,
    )
    from composable_sql.storage.paths import check_writable
    from composable_sql.storage.spaces import check_spaces
    from composable_sql.tasks import get_task, make_env

    if video:  # before anything imports mujoco, which picks its GL backend on import
        os.environ.setdefault("MUJOCO_GL", "egl")
    set_threads(threads)
    check_seed(seed)
    if divergence_every < 0:  # 0: off here (the library's None)
        raise CsqlError(f"--divergence-every must be >= 0 (got {divergence_every})")
    check_recording_args(episodes, video_every, value_samples, divergence_every or None)
    check_greedy_flag(greedy or 0, deterministic)
    if rrd is not None and rrd.suffix != ".rrd":
        raise CsqlError(f"--rrd must name a .rrd file (got {rrd})")
    if rrd is not None and rrd.is_dir():
        raise CsqlError(f"--rrd {rrd} is a folder; give a file name ending in .rrd")
    if rrd is not None:
        check_writable(rrd, "--rrd")
    get_task(task)
    policy, card = load(Path(name), device, registry)
    check_recordable(policy)
    greedy = acting_greedy(greedy, card, deterministic)
    check_greedy(policy, greedy)
    env = make_env(task)  # one env for the check and the rollouts (a Meta-World env takes ~2 s to build)
    check_spaces(card, env)
    label = f"{card['name']}@{card['version']}" if card.get("name") and card.get("version") else name
    path = rrd if rrd is not None else default_recording_path(label, task, seed)
    if path.exists() and not overwrite:
        raise CsqlError(f"{path} already exists; choose another --rrd or pass --overwrite")
    if rrd is None:
        check_writable(path, "default recording")  # e.g. a file named recordings/ in the way
    summary = record_rollouts(
        policy, lambda: env, episodes, seed, path, deterministic=deterministic, greedy=greedy, video=video,
        video_every=video_every,
        divergence_every=divergence_every or None, part_names=part_names(card), value_samples=value_samples,
    )
    table = Table("episode", "seed", "return", "length", "success", title=escape(f"{name} on {task}"))
    with_collisions = any("collisions" in e for e in summary.episodes)
    if with_collisions:
        table.add_column("collisions", justify="right")
    for e in summary.episodes:
        cells = [str(e["episode"]), str(e["seed"]), f"{e['return']:.4g}", str(e["length"]), str(e["success"])]
        table.add_row(*cells, *([str(e.get("collisions", "-"))] if with_collisions else []))
    out_console.print(table)
    out_console.print(
        f"recording overhead {summary.overhead_per_episode_s * 1000:.0f} ms per episode "
        f"(rollout itself {summary.rollout_s / len(summary.episodes) * 1000:.0f} ms per episode)"
    )
    if summary.divergence_every is not None:
        out_console.print(f"per-state divergence every {summary.divergence_every} step(s)")
    out_console.print(f"wrote [bold]{escape(str(summary.path))}[/bold]", highlight=False, soft_wrap=True)
    for line in opening_lines(summary.path):
        out_console.print(line, markup=False, highlight=False, soft_wrap=True)


def opening_lines(path: Path) -> list[str]:
    """How to open a recording: Rerun's native viewer, and its web viewer (served on localhost, in a browser)."""
    quoted = shlex.quote(str(path))
    return [f"open it with: rerun {quoted}",
            f"or in a browser: rerun --web-viewer {quoted}"]


def register(app: typer.Typer) -> None:
    """Add ``rollout`` to the ``csql`` app."""
    from composable_sql.cli.common import cli_errors

    app.command("rollout")(cli_errors(rollout))
