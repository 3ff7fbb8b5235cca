"""``csql finetune --init REF --task T``: fine-tune a pretrained policy on a new task into a ``finetuned`` entry.

Thin: parse, call ``composable_sql.training.finetune`` (plan, run, card), save, print.
"""

from __future__ import annotations

import shlex
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.markup import escape

from composable_sql.cli import RegistryOpt
from composable_sql.errors import CsqlError

out_console = Console()
err_console = Console(stderr=True)


def finetune(
    init: Annotated[str, typer.Option(help="Pretrained policy: registry entry (name or name@v), folder or .pt.")],
    task: Annotated[str, typer.Option(help="Task to fine-tune on (see `csql tasks`; a+b combined tasks too).")],
    steps: Annotated[int | None, typer.Option(help="Env steps (default: the task's suggestion).")] = None,
    alpha_start: Annotated[
        float | None, typer.Option(help="Temperature at the start (default: the init's alpha).")
    ] = None,
    alpha_final: Annotated[float, typer.Option(help="Temperature after the anneal (paper: 0.001).")] = 1e-3,
    anneal_steps: Annotated[
        int | None, typer.Option(help="Gradient steps of the log-linear anneal (default: half the run's updates).")
    ] = None,
    noise_samples: Annotated[
        int | None, typer.Option(help="Draw xi from a fixed bank of M noise vectors (default: off, xi ~ N(0, I)).")
    ] = None,
    noise_samples_final: Annotated[
        int | None, typer.Option(help="Shrink the bank log-linearly to this size over the anneal (default: M).")
    ] = None,
    seed: Annotated[int, typer.Option(help="Random seed.")] = 0,
    entry_name: Annotated[
        str | None, typer.Option("--name", help="Registry entry name (default: <task>-finetuned).")
    ] = None,
    registry: RegistryOpt = None,
    set_: Annotated[
        list[str] | None, typer.Option("--set", help="Config override key=value (see `csql config`); repeatable.")
    ] = None,
    eval_every: Annotated[int | None, typer.Option(help="Env steps between evaluations.")] = None,
    eval_episodes: Annotated[int | None, typer.Option(help="Episodes per evaluation.")] = None,
    device: Annotated[str, typer.Option(help="cpu or cuda[:N].")] = "cpu",
    threads: Annotated[int, typer.Option(help="torch CPU threads (0: torch's default).")] = 0,
    quiet: Annotated[bool, typer.Option(help="No progress bar.")] = False,
    checkpoint: Annotated[Path | None, typer.Option(help="Write a resumable checkpoint here.")] = None,
    checkpoint_every: Annotated[int, typer.Option(help="Env steps between checkpoints (0: at the end).")] = 0,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing --checkpoint file.")] = False,
    resume: Annotated[Path | None, typer.Option(
        help="Resume from this checkpoint (same init, task and flags; to --steps in total).")] = None,
    record_every: Annotated[int, typer.Option(
        help="Write a Rerun recording of one evaluation episode every K env steps (0: off).")] = 0,
):
    """Fine-tune a pretrained policy (soft, DDPG or composed) on a task, annealing alpha; save a `finetuned` entry."""
    from composable_sql.cli.common import check_checkpoint, print_metrics, recorder, set_threads
    from composable_sql.config_fields import validate_values
    from composable_sql.seeding import check_seed
    from composable_sql.storage.paths import check_registry_root
    from composable_sql.storage.registry import validate_name
    from composable_sql.training.finetune import default_entry_name, finetuned_card, plan_finetune, run_finetune
    from composable_sql.training.progress import training_progress

    set_threads(threads)
    loop = {k: v for k, v in (("eval_every", eval_every), ("eval_episodes", eval_episodes),
                              ("checkpoint_every", checkpoint_every)) if v is not None}
    validate_values(loop)  # the numbers before the paths (plan_finetune checks them and the seed again, below)
    check_seed(seed)
    if resume is not None:
        from composable_sql.training.loop import check_checkpoint_file

        check_checkpoint_file(resume)  # garbage is one line now, before any warning or note
    check_checkpoint(checkpoint, checkpoint_every, resume, overwrite)
    if entry_name is not None and not entry_name.strip():
        raise CsqlError("--name must not be empty")
    reg = check_registry_root(registry, write=True)
    name = validate_name(entry_name) if entry_name else default_entry_name(task)
    reg.check_can_save(name)
    plan = plan_finetune(init, task, steps, seed, alpha_start, alpha_final, anneal_steps, noise_samples,
                         noise_samples_final, set_, loop, device, reg)
    tcfg, sch = plan.tcfg, plan.schedule
    if tcfg.steps <= tcfg.learning_starts:
        err_console.print(
            f"[yellow]warning:[/yellow] --steps {tcfg.steps} <= learning_starts {tcfg.learning_starts}: no gradient "
            "update will happen (lower it with --set learning_starts=N)", highlight=False, soft_wrap=True,
        )
    for note in plan.init.notes:
        err_console.print(f"note: {note}", markup=False, highlight=False, soft_wrap=True)
    on_eval = recorder(record_every, task, plan.spec, name, tcfg)
    run = {"checkpoint": checkpoint, "resume": resume, "on_eval": on_eval}
    try:
        if quiet:
            out = run_finetune(plan, **run)
        else:
            with training_progress(tcfg.steps, f"finetune {task}") as bar:
                out = run_finetune(plan, bar, **run)
    except CsqlError as e:
        if resume is not None and anneal_steps is None and "schedule.alpha.anneal_steps=" in str(e):
            raise CsqlError(f"{e.message} (the default anneal is half of this run's updates, so it follows "
                            "--steps; give the checkpoint's value with --anneal-steps)", field=e.field) from None
        raise
    command = "csql " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    card = finetuned_card(plan, out, command)
    entry = reg.save(name, out.policy, card, out.replay_states, out.replay_transitions)
    shown_init = plan.init.parent.get("ref") or plan.init.ref
    print_metrics(out.result.final, f"fine-tuned {shown_init} on {task} after {out.result.steps} steps")
    bank = "" if sch.noise_samples is None else \
        f", noise bank {sch.noise_samples} -> {sch.noise_samples_final or sch.noise_samples}"
    out_console.print(f"schedule: alpha {sch.alpha_start:g} -> {sch.alpha_final:g} over {sch.anneal_steps} "
                      f"gradient steps{bank}", highlight=False)
    out_console.print(f"saved [bold]{escape(entry.ref)}[/bold] ({escape(str(entry.path))})", highlight=False)
    shown = entry.ref if registry is None else entry.path
    out_console.print(f"evaluate: csql eval {shown} --task {task}", markup=False, highlight=False)


def register(app: typer.Typer) -> None:
    """Add ``finetune`` to the ``csql`` app."""
    from composable_sql.cli.common import cli_errors

    app.command("finetune")(cli_errors(finetune))
