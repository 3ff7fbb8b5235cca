"""What the ``csql`` commands share: one-line errors, console output, loading a policy, thread and greedy-acting
flags, the recorder of ``--record-every``."""

from __future__ import annotations

import functools
import os
import re
from collections.abc import Callable, Iterable
from pathlib import Path

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from composable_sql.errors import CsqlError

out_console = Console()
err_console = Console(stderr=True)

MAX_GREEDY = 4096
"""Best-of-N candidates per step: more is memory (N x batch rows through the Q-network), not a better choice."""


FLAG_NAMES = {"overrides": "--set", "entry_name": "--name", "init_ref": "--init", "output": "-o", "file": "-o"}
"""The library's argument names whose flag is not ``--`` + the name with ``-`` for ``_`` (``threads_per_trial``:
``--threads-per-trial``)."""
_FIELD_REF = re.compile(r"`([a-z][a-z0-9_]*)`")


@functools.cache
def command_flags(fn) -> frozenset[str]:
    """The flags of a command function's options, as its ``typer.Option`` declarations (or typer's default,
    ``--`` + the parameter's name with ``-`` for ``_``) spell them."""
    import inspect
    import typing

    from typer.models import ArgumentInfo, OptionInfo

    hints = typing.get_type_hints(fn, include_extras=True)
    flags: set[str] = set()
    for name, param in inspect.signature(fn).parameters.items():
        infos = [*getattr(hints.get(name), "__metadata__", ()), param.default]
        if any(isinstance(i, ArgumentInfo) for i in infos):
            continue
        # in Annotated[..., typer.Option("--set")] the first declaration is held as the OptionInfo's default
        decls = [d for i in infos if isinstance(i, OptionInfo)
                 for d in (i.default, *(i.param_decls or ())) if isinstance(d, str) and d.startswith("-")]
        flags |= set(decls) or {"--" + name.replace("_", "-")}
    return frozenset(flags)


def flag_for(field: str, flags: frozenset[str] | set[str]) -> str | None:
    """The flag (of ``flags``, a command's) for a library argument or field (``steps``: ``--steps``), else None."""
    flag = FLAG_NAMES.get(field, "--" + field.replace("_", "-"))
    return flag if flag in flags else None


def cli_message(err: CsqlError, command: Callable | Iterable[str] = ()) -> str:
    """A CsqlError in the terms of ``command`` (a command function, or the flags a script takes): its ``field`` and
    the fields its message quotes (`` `name` ``) as the command's flags where it has them (``--steps must be ...``),
    else as the library names them."""
    flags = command_flags(command) if callable(command) else frozenset(command)
    text = _FIELD_REF.sub(lambda m: flag_for(m[1], flags) or m[0], err.message)
    return CsqlError(text, field=err.field).worded(flag_for(err.field, flags) if err.field else None)


def cli_errors(fn):
    """Turn CsqlError (and any unexpected error) into `error: ...` and exit code 1."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except (typer.Exit, typer.Abort, KeyboardInterrupt):
            raise
        except CsqlError as e:
            err_console.print(f"[red]error:[/red] {escape(cli_message(e, fn))}", highlight=False, soft_wrap=True)
            raise typer.Exit(1) from None
        except Exception as e:  # noqa: BLE001 - the last line of defence: one line, not a trace
            if os.environ.get("CSQL_DEBUG"):
                raise
            msg = str(e).splitlines()[0] if str(e) else ""
            err_console.print(
                f"[red]error:[/red] {type(e).__name__}: {escape(msg)} (set CSQL_DEBUG=1 for a traceback)",
                highlight=False,
                soft_wrap=True,
            )
            raise typer.Exit(1) from None

    return wrapper


def task_name(task: str | None, maze: Path | None, default: str | None = "multigoal") -> str | None:
    """--maze FILE stands for --task maze:FILE (so the two are not given together)."""
    from composable_sql.tasks.maze import task_with_maze

    if task is not None and not task.strip():
        raise CsqlError("--task must not be empty (see `csql tasks`)")
    if maze is not None and task is not None:  # the commands' --task defaults are None, so this is a given --task
        raise CsqlError(f"give --task or --maze, not both (--task {task}, --maze {maze})")
    return task_with_maze(task or default, maze) if maze is not None else (task or default)


def set_threads(n: int) -> None:
    """--threads N (0: torch's default): checked and applied."""
    from composable_sql.cli.checks import check_threads

    check_threads(n)


def card_task(card: dict, path) -> str:
    """The task a policy's card names (the default of --task for eval and plot)."""
    task = card.get("task")
    if not isinstance(task, str) or not task:
        raise CsqlError(f"{path}: its card names no task; give --task")
    from composable_sql.tasks.maze import MAZE_PREFIX

    if task.startswith(MAZE_PREFIX) and not Path(task[len(MAZE_PREFIX):]).is_file():
        raise CsqlError(f"{path}: its card's task {task} names a maze file that is not at that path from here; "
                        "give --task or --maze")
    return task


def load(path: Path, device: str = "cpu", registry: Path | None = None):
    """A policy folder, a .pt export, or a registry ref (name or name@v, in ``registry`` or the default one)."""
    from composable_sql.storage.registry import load_any
    from composable_sql.training.algos import resolve_device

    if registry is not None and not registry.is_dir():
        raise CsqlError(f"--registry {registry} is not a folder")
    return load_any(path, registry, resolve_device(device))


def check_checkpoint(checkpoint: Path | None, every: int | None, resume: Path | None = None,
                      overwrite: bool = False) -> None:
    """--checkpoint FILE must be writable now (not at the first save, after part of the run), and an existing file
    is replaced only when it is the --resume file or with --overwrite (a typo never replaces another file)."""
    if checkpoint is None:
        if every:
            raise CsqlError("--checkpoint-every needs --checkpoint FILE")
        return
    if checkpoint.is_dir():
        raise CsqlError(f"--checkpoint {checkpoint} is a folder; give a file name")
    same_as_resume = resume is not None and checkpoint.exists() and checkpoint.resolve() == resume.resolve()
    if checkpoint.exists() and not (same_as_resume or overwrite):
        raise CsqlError(f"--checkpoint {checkpoint} already exists; --resume it (with the same --checkpoint), "
                        "choose another file, or pass --overwrite")
    from composable_sql.storage.paths import check_writable

    check_writable(checkpoint, "--checkpoint")  # the save creates missing folders: the nearest existing one counts


def recorder(every: int, task: str, spec, name: str, tcfg):
    """--record-every K: a ``recording.recorder.PeriodicRecorder`` writing to recordings/ (None for K = 0)."""
    if every < 0:
        raise CsqlError(f"--record-every must be >= 0 env steps (got {every})")
    if every == 0:
        return None
    if spec.action != "continuous":
        raise CsqlError(f"--record-every records continuous tasks; {task!r} has {spec.action} actions")
    import tempfile

    from composable_sql.recording.recorder import PeriodicRecorder
    from composable_sql.tasks import make_env

    folder = Path("recordings")
    try:  # before any training: a folder we cannot write to is a one-line error now, not a lost run later
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".write-test-"):
            pass
    except OSError as e:
        raise CsqlError(f"--record-every: cannot write recordings to {folder}/ ({e.strerror or e})") from None

    def report(t, summary):
        out_console.print(f"step {t}: recorded {summary.path} (open it with: rerun {summary.path})",
                          markup=False, highlight=False, soft_wrap=True)

    def on_error(t, e):
        msg = str(e).splitlines()[0] if str(e) else ""
        err_console.print(f"warning: step {t}: recording failed ({type(e).__name__}: {msg}); training goes on",
                          markup=False, highlight=False, soft_wrap=True)

    return PeriodicRecorder(every, lambda: make_env(task), folder, f"{name}-seed{tcfg.seed}",
                            tcfg.seed + 7919, final_step=tcfg.steps, report=report, on_error=on_error,
                            eval_every=tcfg.eval_every)


def print_metrics(metrics: dict, title: str) -> None:
    table = Table(title=escape(title), show_header=True)
    table.add_column("metric")
    table.add_column("value", justify="right")
    for k, v in metrics.items():
        if isinstance(v, float):
            v = f"{v:.4g}"
        elif isinstance(v, dict):
            v = ", ".join(f"{a}: {b}" for a, b in v.items())
        table.add_row(escape(str(k)), escape(str(v)))
    out_console.print(table)


def check_greedy_flag(greedy: int, deterministic: bool) -> None:
    """--greedy N: N >= 0, and not together with --deterministic (each picks the action its own way)."""
    if not 0 <= greedy <= MAX_GREEDY:
        raise CsqlError(f"--greedy must be between 0 and {MAX_GREEDY} candidate actions (got {greedy})")
    if greedy and deterministic:
        raise CsqlError("choose one of --greedy and --deterministic")


def acting_greedy(greedy: int | None, card: dict, deterministic: bool = False, quiet: bool = False) -> int:
    """--greedy N as given, else the card's acting mode (``acting.greedy``: a composed continuous entry's 64), said
    in one line unless ``quiet``; --deterministic means sampled with xi = 0, never the card's greedy."""
    if greedy is not None or deterministic:
        return greedy or 0
    card_greedy = (card.get("acting") or {}).get("greedy", 0)
    if not isinstance(card_greedy, int) or isinstance(card_greedy, bool) or not 0 <= card_greedy <= MAX_GREEDY:
        raise CsqlError(f"the card's acting.greedy is {card_greedy!r}, not a number of candidates in 0..{MAX_GREEDY}")
    if card_greedy and not quiet:
        out_console.print(f"acting greedily: best of {card_greedy} per sampler by energy (the card's acting mode; "
                          "--greedy 0 samples)", markup=False, highlight=False, soft_wrap=True)
    return card_greedy


def check_greedy(policy, greedy: int) -> None:
    """--greedy N needs a continuous energy policy (one with a Q over actions and a sampler)."""
    from composable_sql.models.energy_policy import EnergyPolicy

    if greedy and not isinstance(policy, EnergyPolicy):
        raise CsqlError(f"--greedy is for continuous policies; this is a {type(policy).__name__} "
                        "(use --deterministic for argmax of a discrete Q)")
