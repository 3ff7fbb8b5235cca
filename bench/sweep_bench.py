"""A benchmark as a sweep definition plus a report: the shared driver of the bench scripts.

A benchmark states its trials as ``csql sweep`` options (``SweepOptions``: tasks, seeds, algos, grid, ``--set``
overrides, steps), runs them with the library's sweep on Ray Tune (an embedded local Ray, or a cluster with
``--address``), and writes ``bench/results/<name>.json``: the command, the machine and git commit, every run's
evaluation curve, and ``csql sweep-report``'s tables (mean, interquartile mean and 95% bootstrap interval over
seeds, paired differences to a baseline setting). The same command resumes a stopped run: Ray Tune restores the
experiment and finished trials are not rerun. Work files (Ray's experiment, checkpoints, the trained entries) go
under ``--work`` (default ``/tmp/csql_bench/<name>``), never into the repository.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from bench.common import command, write_json
from composable_sql.errors import CsqlError
from composable_sql.sweep.plan import SweepOptions, build_plan

BENCH_FLAGS = ("--set", "--cpus", "--address", "--threads-per-trial")
"""The sweep options the bench scripts take as flags: a library refusal naming one of them shows the flag."""


def bench_error(e: CsqlError) -> str:
    """A library refusal as the bench scripts print it (``error: --set hidden: ...``)."""
    from composable_sql.cli.common import cli_message

    return f"error: {cli_message(e, BENCH_FLAGS)}"


def add_sweep_args(ap: argparse.ArgumentParser, name: str, cpus: int | None = None) -> None:
    """The flags every sweep benchmark shares: ``--name``, ``--work``, ``--cpus``, ``--address``, ``--dry-run``."""
    ap.add_argument("--name", default=name, help=f"results name: bench/results/NAME.json (default {name})")
    ap.add_argument("--work", default=None, help="the sweep's folder (default /tmp/csql_bench/NAME)")
    ap.add_argument("--cpus", type=int, default=cpus, help="CPUs of the embedded local Ray (default: all)")
    ap.add_argument("--address", default=None, help="an existing Ray cluster (default: $RAY_ADDRESS, else local)")
    ap.add_argument("--dry-run", action="store_true", help="print the trials and their count; run nothing")


def work_dir(args: argparse.Namespace, part: str | None = None) -> str:
    """The sweep folder of this benchmark (``part``: a sub-sweep, e.g. a pretraining stage)."""
    base = args.work or os.path.join("/tmp/csql_bench", args.name)
    return os.path.abspath(base if part is None else os.path.join(base, part))


def run_bench_sweep(opts: SweepOptions, args: argparse.Namespace, part: str | None = None) -> dict | None:
    """Run (or resume) the benchmark's sweep; its ``results.json`` as a dict (None with ``--dry-run``).

    ``opts.out`` defaults to :func:`work_dir`; ``--cpus`` and ``--address`` come from ``args``."""
    from composable_sql.sweep.runner import run_sweep

    opts.out = opts.out or work_dir(args, part)
    opts.cpus = opts.cpus if opts.cpus is not None else args.cpus
    opts.address = opts.address or args.address
    try:
        plan = build_plan(opts)
    except CsqlError as e:
        raise SystemExit(bench_error(e)) from None
    for note in plan.notes:
        print(note)
    if args.dry_run:
        for i, t in enumerate(plan.trials, 1):
            print(f"{i:4d}  {t.key}")
        print(f"{len(plan.trials)} trials; sweep folder {plan.out}")
        return None
    try:
        results = run_sweep(plan, command())
    except CsqlError as e:  # e.g. a local Ray that does not start, a cluster address nothing answers at
        raise SystemExit(bench_error(e)) from None
    if results["errors"]:
        first = results["errors"][0]
        raise SystemExit(f"error: {len(results['errors'])} trial(s) failed (first: {first['key']}: {first['error']}); "
                         "run the same command again to retry them from their last checkpoints")
    return results


def report(results: dict, baseline: str | None = None) -> dict:
    """``csql sweep-report``'s numbers for these results."""
    from composable_sql.sweep.report import build_report, resolve_baseline

    return build_report(results, resolve_baseline(baseline, results["runs"]))


def write_bench(name: str, results: dict | list[dict], extra: dict | None = None,
                baseline: str | None = None, figure: Path | None = None) -> Path:
    """Write ``bench/results/<name>.json``: command, machine, the sweep(s), every run, the report, ``extra``;
    with ``figure``, also the learning-curve figure of the (first) report."""
    parts = results if isinstance(results, list) else [results]
    reports = [report(r, baseline) for r in parts]
    payload = {"command": command(), "machine": parts[0]["machine"],
               "sweeps": [r["sweep"] | {"wall_s": r["wall_s"], "command": r["command"]} for r in parts],
               "runs": [run for r in parts for run in r["runs"]],
               "report": reports[0] if len(reports) == 1 else reports, **(extra or {})}
    if figure is not None:
        from composable_sql.sweep.plot import plot_report

        plot_report(reports[0], figure)
    return write_json(name, payload)
