"""A rich progress bar for training runs (steps, return, success, steps/s)."""

from __future__ import annotations

from contextlib import contextmanager

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn


@contextmanager
def training_progress(total: int, description: str, console: Console | None = None):
    """Yield a callback ``(step, stats)`` that advances a bar; a no-op when disabled."""
    columns = [
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[stats]}"),
        TimeRemainingColumn(),
    ]
    with Progress(*columns, console=console or Console(stderr=True), transient=False) as bar:
        task = bar.add_task(escape(description), total=total, stats="")

        def update(step: int, stats: dict) -> None:
            parts = [f"{stats['steps_per_s']:.0f} steps/s"]
            if "return" in stats:
                parts.append(f"return {stats['return']:.1f}")
            if "success" in stats:
                parts.append(f"success {stats['success']:.0%}")
            if "eval_return" in stats:
                parts.append(f"eval {stats['eval_return']:.1f}")
            bar.update(task, completed=step, stats="  ".join(parts))

        yield update
