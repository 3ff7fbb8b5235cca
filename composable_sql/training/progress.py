"""Progress of training runs (steps, return, success, env steps/s, updates/s).

On a terminal: a live rich bar. Otherwise (a log file, a pipe, CI): a plain line at every tenth of the run
and at its end, which a log keeps whole (a live bar written to a file is cut to the console's width).
"""

from __future__ import annotations

from contextlib import contextmanager

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

LOG_TICKS = 10
"""Plain lines per run when the console is not a terminal."""


def stats_text(stats: dict) -> str:
    """The fields of one progress tick: '95 steps/s  95 updates/s  return -77.0  success 100%  eval -76.9'."""
    parts = [f"{stats['steps_per_s']:.0f} steps/s"]
    if "updates_per_s" in stats:
        parts.append(f"{stats['updates_per_s']:.0f} updates/s")
    if "return" in stats:
        parts.append(f"return {stats['return']:.1f}")
    if "success" in stats:
        parts.append(f"success {stats['success']:.0%}")
    if "eval_return" in stats:
        parts.append(f"eval {stats['eval_return']:.1f}")
    return "  ".join(parts)


@contextmanager
def training_progress(total: int, description: str, console: Console | None = None):
    """Yield a callback ``(step, stats)`` that advances a bar (terminal) or prints plain lines (anything else)."""
    console = console or Console(stderr=True)
    if not console.is_terminal:
        every, shown = max(1, total // LOG_TICKS), 0  # shown: the step of the last line printed

        def log(step: int, stats: dict) -> None:
            nonlocal shown
            if step >= shown + every or step >= total:
                shown = step
                console.print(f"{escape(description)}  {step}/{total}  {escape(stats_text(stats))}",
                              highlight=False, soft_wrap=True)

        yield log
        return
    columns = [
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[stats]}"),
        TimeRemainingColumn(),
    ]
    with Progress(*columns, console=console, transient=False) as bar:
        task = bar.add_task(escape(description), total=total, stats="")

        def update(step: int, stats: dict) -> None:
            bar.update(task, completed=step, stats=stats_text(stats))

        yield update
