"""``csql sweep`` (seeds x tasks x settings x inits on Ray Tune) and ``csql sweep-report`` (tables, a figure).

Thin: parse, call ``composable_sql.sweep.plan`` / ``runner`` / ``report``, print.
"""

from __future__ import annotations

import shlex
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from composable_sql.errors import CsqlError

out_console = Console()
err_console = Console(stderr=True)


def sweep(
    task: Annotated[str | None, typer.Option(help="Tasks, comma-separated (default: multigoal).")] = None,
    seeds: Annotated[str | None, typer.Option(help="Seeds: 0-9, 0,3,5 or both (default: 0).")] = None,
    algo: Annotated[str | None, typer.Option(
        help="Learners, comma-separated: sql, ddpg, ... (as `csql train`), sb3-sac, sb3-ddpg (bench extra; "
             "default: sql).")]
    = None,
    grid: Annotated[list[str] | None, typer.Option(
        "--grid", help="An axis KEY=V1,V2 (list-valued fields: hidden=64,64;128,128); repeatable.")] = None,
    set_: Annotated[list[str] | None, typer.Option(
        "--set", help="Config override key=value for every trial (see `csql config`); repeatable.")] = None,
    steps: Annotated[int | None, typer.Option(help="Env steps per trial (default: each task's suggestion).")] = None,
    init: Annotated[str | None, typer.Option(
        help="Fine-tune from these, comma-separated, as `csql finetune --init` (entries of --registry, policy folders, "
             ".pt files; scratch: fresh networks): a grid axis.")] = None,
    out: Annotated[str | None, typer.Option(
        help="The sweep's folder (or a URI Ray's storage accepts); the same --out resumes it. Required.")] = None,
    registry: Annotated[str | None, typer.Option(help="Registry for the trained entries (default: OUT/registry).")]
    = None,
    cpus: Annotated[int | None, typer.Option(help="CPUs of the local Ray (default: all of this machine's).")] = None,
    threads_per_trial: Annotated[int | None, typer.Option(
        help="torch threads (and CPUs reserved) per trial (default: 1).")] = None,
    address: Annotated[str | None, typer.Option(
        help="Run on this Ray cluster (HOST:PORT of its head; default: $RAY_ADDRESS, else a local Ray).")] = None,
    max_failures: Annotated[int | None, typer.Option(
        help="Retries of a trial that dies, from its last checkpoint (default: 2).")] = None,
    mujoco_gl: Annotated[str | None, typer.Option(
        help="MUJOCO_GL of every trial (default: $MUJOCO_GL, else egl).")] = None,
    no_prefill: Annotated[bool, typer.Option(
        "--no-prefill", help="Start every replay empty (default: the task's packaged pre-fill, as csql train).")]
    = False,
    config: Annotated[Path | None, typer.Option(
        "--config", help="A TOML file with the same keys (task, seeds, algo, grid, set, steps, out, ...).")] = None,
    dry_run: Annotated[bool, typer.Option(help="Print every trial and the count; start nothing.")] = False,
):
    """Train (or, with --init, fine-tune) every task x seed x algo x --grid setting as a Ray Tune trial (local Ray,
    or a cluster)."""
    from composable_sql.sweep.grid import PEER_ALGOS
    from composable_sql.sweep.plan import build_plan, merge_options, options_from_toml

    flags = {"task": task, "seeds": seeds, "algo": algo, "grid": grid or [], "set": set_ or [], "steps": steps,
             "out": out, "registry": registry, "cpus": cpus, "threads_per_trial": threads_per_trial,
             "address": address, "max_failures": max_failures, "mujoco_gl": mujoco_gl,
             "prefill": False if no_prefill else None, "init": init}
    plan = build_plan(merge_options(flags, options_from_toml(config) if config is not None else None))
    for note in plan.notes:
        err_console.print(note, markup=False, highlight=False, soft_wrap=True)
    if dry_run:
        for i, t in enumerate(plan.trials, 1):
            where = "(a peer: no registry entry)" if t.algo in PEER_ALGOS else f"-> {t.entry}"
            out_console.print(f"{i:4d}  {t.key}  {where}", markup=False, highlight=False, soft_wrap=True)
        out_console.print(f"{len(plan.trials)} trials; results in {plan.out}, entries in {plan.registry}",
                          markup=False, highlight=False, soft_wrap=True)
        return
    from composable_sql.sweep.runner import import_ray, run_sweep

    import_ray()  # a missing extra is one line, before anything is written
    command = "csql " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    results = run_sweep(plan, command, lambda s: out_console.print(s, markup=False, highlight=False, soft_wrap=True))
    done, errors = len(results["runs"]), results["errors"]
    out_console.print(f"{done} of {len(plan.trials)} trials finished in {results['wall_s']:.0f} s; "
                      f"report: csql sweep-report {plan.out}", markup=False, highlight=False, soft_wrap=True)
    if errors:
        raise CsqlError(f"{len(errors)} trial(s) failed (first: {errors[0]['key']}: {errors[0]['error']}); run the "
                        "same command again to retry them from their last checkpoints")


def _num(v: float, name: str) -> str:
    if name == "success":
        return f"{v:.2f}"
    return f"{v:.0f}" if abs(v) >= 100 else f"{v:.1f}" if abs(v) >= 1 else f"{v:.2g}"


def _fmt(d: dict | None, name: str) -> tuple[str, str, str]:
    if not d:
        return "", "", ""
    return _num(d["mean"], name), _num(d["iqm"], name), f"[{_num(d['ci_low'], name)}, {_num(d['ci_high'], name)}]"


def _points(data: dict) -> list[tuple[str, dict]]:
    """(label, point) per budget; the last budget is the final evaluation when every seed ended there."""
    pts = [(str(p["step"]), p) for p in data["budgets"]]
    final = data["final"]
    if pts and final.get("final_steps") == [data["budgets"][-1]["step"]]:
        return [*pts[:-1], (f"{pts[-1][0]}*", pts[-1][1])]
    return [*pts, ("final", final)]


def _diff(d: dict | None, name: str) -> str:
    if not d:
        return ""
    mean, _, ci = _fmt(d, name)
    return f"{'+' if d['mean'] >= 0 else ''}{mean} {ci}"


def _print_tables(report: dict) -> None:
    """Per task and metric: one row per setting and budget (* marks the final evaluation), then the paired
    differences to the baseline."""
    base = report["baseline"]
    for task, settings in report["tasks"].items():
        for name in ("success", "return"):
            for delta in (False, True) if base else (False,):
                _metric_table(task, settings, name, base if delta else None)
    if report["all_tasks"]:
        table = Table(title="final success over all tasks (bootstrap stratified by task)")
        for col in ("setting", "runs", "mean", "IQM", "95% CI", *([f"Δ vs {base}"] if base else [])):
            table.add_column(col)
        for setting, row in report["all_tasks"].items():
            cells = [setting, str(row["success"]["n"]), *_fmt(row["success"], "success")]
            if base:
                cells.append(_diff(row.get("success_vs_baseline"), "success"))
            table.add_row(*(escape(x) for x in cells))
        out_console.print(table)
    if not report["complete"]:
        out_console.print(f"note: {len(report['errors'])} trial(s) failed and are not in these tables",
                          markup=False, highlight=False)


def _metric_table(task: str, settings: dict, name: str, base: str | None) -> None:
    """``base`` None: mean, IQM and interval over seeds; else the paired difference to ``base``'s seeds."""
    title = f"{task}: {name} minus {base}'s on the same seed" if base else f"{task}: {name} over seeds"
    table = Table(title=escape(title), caption="*: the final evaluation")
    wide = min(max(len(x) for x in settings), 24)
    cols = ("setting", "n", "step", "mean Δ", "IQM Δ", "95% CI") if base else \
        ("setting", "n", "step", "mean", "IQM", "95% CI")
    for col in cols:
        table.add_column(col, justify="left" if col == "setting" else "right", no_wrap=col != "setting",
                         min_width=wide if col == "setting" else None)
    for setting, data in settings.items():
        if setting == base:
            continue
        points = _points(data)
        for i, (label, point) in enumerate(points):
            d = point.get(f"{name}_vs_baseline" if base else name)
            row = [setting if i == 0 else "", str(d["n"]) if d and i == 0 else "", label, *_fmt(d, name)]
            table.add_row(*(escape(x) for x in row), end_section=i == len(points) - 1)
    out_console.print(table)


def sweep_report(
    folder: Annotated[str, typer.Argument(help="The sweep's --out folder (or URI).")],
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object on stdout.")] = False,
    baseline: Annotated[str | None, typer.Option(
        help="A setting (e.g. 'sql alpha=0.1' or sql-alpha0.1) to compare every other to, seed by seed.")] = None,
    output: Annotated[Path | None, typer.Option("-o", "--output", help="Write the learning curves to this PNG.")]
    = None,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing -o file.")] = False,
    resamples: Annotated[int, typer.Option(help="Bootstrap resamples.")] = 10_000,
):
    """Per task: each setting's final and per-budget success and return over seeds (mean, IQM, 95% CI)."""
    from composable_sql.sweep.report import build_report, load_results

    if resamples < 100:
        raise CsqlError(f"--resamples must be >= 100 (got {resamples})")
    if output is not None:
        from composable_sql.storage.paths import check_new_file

        if output.suffix.lower() != ".png":
            raise CsqlError(f"-o must name a .png file (got {output})")
        check_new_file(output, "-o", overwrite)
    report = build_report(load_results(folder), baseline, resamples)
    if output is not None:
        from composable_sql.sweep.plot import plot_report

        plot_report(report, output)
    if as_json:
        from composable_sql.storage.policy_folder import strict_json

        typer.echo(strict_json(report))
        return
    _print_tables(report)
    if output is not None:
        out_console.print(f"wrote {output}", markup=False, highlight=False, soft_wrap=True)


def register(app: typer.Typer) -> None:
    """Add ``sweep`` and ``sweep-report`` to the ``csql`` app."""
    from composable_sql.cli.common import cli_errors

    app.command("sweep")(cli_errors(sweep))
    app.command("sweep-report")(cli_errors(sweep_report))
