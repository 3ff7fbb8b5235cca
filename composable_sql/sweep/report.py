"""``csql sweep-report``'s numbers: per task and setting, success and return over seeds at the end and at every
evaluation budget (mean, IQM, 95% bootstrap interval), the paired difference to a baseline setting, and the
success over all tasks (stratified by task). Reads ``<out>/results.json`` (``sweep.runner``); no Ray needed.
"""

from __future__ import annotations

import json

from composable_sql.errors import CsqlError
from composable_sql.sweep.grid import setting_slug
from composable_sql.sweep.stats import describe, paired_difference
from composable_sql.sweep.store import RESULTS_FILE, join, read_text

METRICS = {"success": "success_rate", "return": "mean_return"}
"""Report name -> evaluation row field."""


def load_results(folder: str) -> dict:
    try:
        text = read_text(folder, RESULTS_FILE)
    except OSError as e:
        raise CsqlError(f"cannot read {join(folder, RESULTS_FILE)} ({e.strerror or e})") from None
    if text is None:
        raise CsqlError(f"no {RESULTS_FILE} in {folder}: not a sweep folder, or its sweep has not ended (run the "
                        "same csql sweep command again to finish it)")
    try:
        results = json.loads(text)
        if results.get("format") != "csql-sweep-results-1" or not isinstance(results.get("runs"), list):
            raise ValueError("not a csql sweep result")
    except (ValueError, AttributeError) as e:
        raise CsqlError(f"{join(folder, RESULTS_FILE)} is not a csql sweep result ({e})") from None
    return results


def grouped(runs: list[dict]) -> dict[str, dict[str, dict[int, dict]]]:
    """task -> setting -> seed -> run, in the order the runs came (the plan's)."""
    out: dict[str, dict[str, dict[int, dict]]] = {}
    for r in runs:
        out.setdefault(r["task"], {}).setdefault(r["setting"], {})[int(r["seed"])] = r
    return out


def resolve_baseline(name: str | None, runs: list[dict]) -> str | None:
    """A setting as ``baseline`` names it: its label (``sql alpha=0.1``) or its entry-name slug (``sql-alpha0.1``)."""
    if name is None:
        return None

    labels = list(dict.fromkeys(r["setting"] for r in runs))
    for r in runs:
        if name in (r["setting"], setting_slug(r["algo"], list(r.get("grid", {}).items()))):
            return r["setting"]
    raise CsqlError(f"{name!r}: no such setting; settings: {', '.join(repr(x) for x in labels)}", field="baseline")


def _values(by_seed: dict[int, dict], metric: str, step: int | None) -> dict[int, float]:
    """seed -> the metric at ``step`` (None: the run's final evaluation)."""
    out = {}
    for seed, run in by_seed.items():
        row = run["final"] if step is None else next((c for c in run["curve"] if c["step"] == step), None)
        if row is not None and row.get(metric) is not None:
            out[seed] = float(row[metric])
    return out


def budgets(by_seed: dict[int, dict]) -> list[int]:
    """The evaluation steps every seed of a setting has."""
    steps = [{c["step"] for c in r["curve"]} for r in by_seed.values()]
    return sorted(set.intersection(*steps)) if steps else []


def _point(by_seed, step, base_seeds, opts) -> dict:
    row: dict = {"step": step if step is not None else "final"}
    if step is None:  # where each seed's run ended
        row["final_steps"] = sorted({int(r["final"].get("step", -1)) for r in by_seed.values()})
    for name, field in METRICS.items():
        vals = _values(by_seed, field, step)
        if not vals:
            continue
        row[name] = describe([list(vals.values())], **opts)
        if base_seeds is not None:
            base = _values(base_seeds, field, step)
            if set(vals) & set(base):
                row[f"{name}_vs_baseline"] = paired_difference([vals], [base], **opts)
    return row


def build_report(results: dict, baseline: str | None = None, n_resamples: int = 10_000) -> dict:
    """Everything ``csql sweep-report`` shows (and prints with ``--json``)."""
    runs = results["runs"]
    if not runs:
        raise CsqlError("the sweep has no finished trials to report")
    base = resolve_baseline(baseline, runs)
    opts = {"n_resamples": n_resamples}
    tasks: dict = {}
    for task, settings in grouped(runs).items():
        base_seeds = settings.get(base) if base is not None else None
        tasks[task] = {}
        for setting, by_seed in settings.items():
            ref = base_seeds if setting != base else None
            tasks[task][setting] = {
                "seeds": sorted(by_seed),
                "final": _point(by_seed, None, ref, opts),
                "budgets": [_point(by_seed, s, ref, opts) for s in budgets(by_seed)],
            }
    return {"command": results.get("command"), "machine": results.get("machine"), "sweep": results.get("sweep"),
            "complete": results.get("complete", True), "errors": results.get("errors", []), "baseline": base,
            "tasks": tasks, "all_tasks": _all_tasks(grouped(runs), base, opts)}


def _all_tasks(by_task: dict, base: str | None, opts: dict) -> dict:
    """Final success of each setting that ran on every task, pooled over tasks (bootstrap stratified by task)."""
    if len(by_task) < 2:
        return {}
    common = set.intersection(*(set(s) for s in by_task.values()))
    out = {}
    for setting in dict.fromkeys(s for settings in by_task.values() for s in settings):
        if setting not in common:
            continue
        vals = [_values(by_task[t][setting], METRICS["success"], None) for t in by_task]
        row = {"success": describe([list(v.values()) for v in vals], **opts)}
        if base in common and setting != base:
            ref = [_values(by_task[t][base], METRICS["success"], None) for t in by_task]
            row["success_vs_baseline"] = paired_difference(vals, ref, **opts)
        out[setting] = row
    return out
