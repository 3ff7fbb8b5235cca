"""Run a checked ``SweepPlan`` on Ray Tune: a local Ray by default, an existing cluster with an address.

Local: ``ray.init`` limited to this machine (``--cpus``), no dashboard, a capped object store, its temp files under
the sweep folder (or, where that path is too long for Ray's Unix sockets, a short folder in the temp dir named
after it). ``--address`` / ``$RAY_ADDRESS``: connect to that cluster instead (nothing is started). Either way the
experiment is stored under ``<out>/tune``; when it exists the same command resumes it (``Tuner.restore`` with
``resume_errored``): finished trials are kept, unfinished and failed ones go on from their last checkpoint.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import socket
import tempfile
import time
import uuid
from collections.abc import Callable
from pathlib import Path

from composable_sql.errors import CsqlError, one_line
from composable_sql.sweep.grid import Trial
from composable_sql.sweep.peers import source_module
from composable_sql.sweep.plan import SweepPlan
from composable_sql.sweep.store import (
    EXPERIMENT,
    RESULTS_FILE,
    SWEEP_FILE,
    attempts_path,
    is_uri,
    join,
    read_text,
    write_text,
)
from composable_sql.sweep.trial import run_trial

MAX_TEMP_DIR = 40
"""Ray's session folder adds ~60 characters to its temp dir for socket paths, which Unix limits to ~107."""
OBJECT_STORE_CAP = 1 << 30
"""The local Ray's object store: at most 1 GiB (trials pass checkpoints through files, not objects)."""


def import_ray():
    try:
        import ray  # optional: Ray Tune (the sweep extra)
        from ray import tune  # optional: Ray Tune (the sweep extra)
    except ImportError:
        raise CsqlError("csql sweep needs Ray Tune: pip install 'composable-sql[sweep]'") from None
    return ray, tune


# --------------------------------------------------------------------------- Ray: local or a cluster
def temp_dir(out: str) -> str:
    """The local Ray's temp folder: ``<out>/.ray`` when short enough, else ``<tmp>/csql-ray-<hash of out>``."""
    if not is_uri(out) and len(str(Path(out) / ".ray")) <= MAX_TEMP_DIR:
        return str(Path(out) / ".ray")
    return str(Path(tempfile.gettempdir()) / f"csql-ray-{hashlib.sha1(out.encode()).hexdigest()[:10]}")


def object_store_bytes() -> int:
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError):
        return 200 << 20
    return int(max(100 << 20, min(OBJECT_STORE_CAP, total // 10)))


def check_address(address: str) -> None:
    """A ``host:port`` (or ``ray://host:port``) that nothing answers at fails now, not after Ray's long retries."""
    if address in ("auto", "local"):
        return
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not port.isdigit() or not host:
        raise CsqlError(f"{address}: expected HOST:PORT (the head's GCS address, e.g. 10.0.0.5:6379), "
                        "ray://HOST:PORT or auto", field="address")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=5).close()
    except OSError as e:
        raise CsqlError(f"{address}: no Ray cluster answers there ({e.strerror or e}); start one with "
                        "`ray start --head` or leave `address` out for a local Ray", field="address") from None


def start_local_ray(cpus: int, temp: str) -> None:
    """The embedded Ray: this machine only, ``cpus`` CPUs, no dashboard, a capped object store, temp files in
    ``temp`` (keep it short: Ray's socket paths are under it)."""
    ray, _ = import_ray()
    for attempt in range(2):  # on a loaded machine the raylet can miss Ray's 30 s start-up limit: try once more
        try:
            ray.init(num_cpus=cpus, include_dashboard=False, object_store_memory=object_store_bytes(),
                     _temp_dir=temp, log_to_driver=False, logging_level=logging.WARNING)
            return
        except Exception as e:  # noqa: BLE001 - Ray raises a bare Exception for this
            ray.shutdown()
            if attempt or "timed out during startup" not in str(e):
                raise CsqlError(f"cannot start a local Ray ({type(e).__name__}: {one_line(e)})") from None


def connect(plan: SweepPlan) -> tuple[bool, str]:
    """Start or join Ray; returns (whether we started it, where it runs). A session this process holds already
    (a notebook, the tests) is used as it is."""
    ray, _ = import_ray()
    address = plan.address or os.environ.get("RAY_ADDRESS") or None
    if address:
        check_address(address)
    if ray.is_initialized():
        return False, "the Ray session of this process"
    quiet = {"log_to_driver": False, "logging_level": logging.WARNING}
    try:
        if address:
            ray.init(address=address, **quiet)
            return True, f"cluster {address}"
        cpus = plan.cpus or os.cpu_count() or 1
        start_local_ray(cpus, temp_dir(plan.out))
        return True, f"local Ray, {cpus} CPUs"
    except (ConnectionError, RuntimeError, ValueError, TimeoutError) as e:
        raise CsqlError(f"cannot {'connect to' if address else 'start'} Ray ({type(e).__name__}: {one_line(e)})") \
            from None


# --------------------------------------------------------------------------- the plan on disk
def stored_id(plan: SweepPlan) -> str | None:
    """The id of the sweep stored in ``plan.out`` (None: there is none yet); a stored sweep with other trials is
    refused, naming the first difference."""
    text = read_text(plan.out, SWEEP_FILE)
    if text is None:
        return None
    try:
        stored = json.loads(text)
        sid = stored["id"]
    except (ValueError, KeyError, TypeError):
        raise CsqlError(f"{join(plan.out, SWEEP_FILE)} is damaged; give another `out`") from None
    from composable_sql.training.loop import first_difference  # deferred: loads torch; this module imports without it

    want = plan.fingerprint()
    diff = first_difference({k: stored.get(k) for k in want}, want)
    if diff is not None:
        old = stored.get("command") or "another command"
        raise CsqlError(f"{plan.out} holds a sweep with other settings ({diff[0]} differs; it was made by: "
                        f"{old}); rerun that command to resume it, or give another `out`", field="out")
    return sid


def new_id(plan: SweepPlan, command: str) -> str:
    """Write ``sweep.json`` for a new sweep; returns its id."""
    sid = uuid.uuid4().hex[:12]
    write_text(plan.out, SWEEP_FILE, json.dumps({"format": "csql-sweep-1", "id": sid, "command": command,
                                                 "created": time.time(), **plan.fingerprint()}, indent=1))
    return sid


# --------------------------------------------------------------------------- Tune
def trial_name(trial) -> str:
    return trial.config["trial"]["entry"]


def trial_dirname(trial) -> str:
    return f"t-{trial.trial_id}"


def _callback_cls():
    from ray import tune  # optional: Ray Tune (the sweep extra)

    class SweepLines(tune.Callback):
        """One line per trial start, end and error (Tune's own tables are off)."""

        def on_trial_start(self, iteration, trials, trial, **info):
            print(f"started  {trial.config['trial']['entry']}", flush=True)

        def on_trial_complete(self, iteration, trials, trial, **info):
            m = trial.last_result or {}
            score = f"success {m['success_rate']:.2f}, return {m['mean_return']:.4g}" if "success_rate" in m and \
                "mean_return" in m else "finished"
            print(f"finished {trial.config['trial']['entry']}: {score}", flush=True)

        def on_trial_error(self, iteration, trials, trial, **info):
            where = getattr(trial, "path", None)
            print(f"failed   {trial.config['trial']['entry']}" + (f" (traceback: {where}/error.txt)" if where else ""),
                  flush=True)

    return SweepLines


def make_tuner(plan: SweepPlan, sid: str, command: str):
    """A new Tuner for the plan, or the stored experiment restored (the same command resumes)."""
    _, tune = import_ray()

    os.environ.setdefault("TUNE_GLOBAL_CHECKPOINT_S", "1")  # experiment state at most 1 s old when killed
    os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")  # with verbose=0: no tables (SweepLines prints one line a trial)
    trainable = tune.with_resources(run_trial, {"cpu": plan.threads})
    exp = join(plan.out, EXPERIMENT)
    if tune.Tuner.can_restore(exp):
        return tune.Tuner.restore(exp, trainable, resume_unfinished=True, resume_errored=True), True
    shared = {"id": sid, "registry": plan.registry, "threads": plan.threads, "mujoco_gl": plan.mujoco_gl,
              "command": command, "log": attempts_path(plan.out), "prefill": plan.prefill}
    space = {"trial": tune.grid_search([t.to_dict() for t in plan.trials]), "sweep": shared}
    run_config = tune.RunConfig(
        name=EXPERIMENT, storage_path=plan.out, verbose=0, callbacks=[_callback_cls()()],
        failure_config=tune.FailureConfig(max_failures=plan.max_failures),
        # every checkpoint is kept while its trial runs: with num_to_keep, Tune deletes old ones as new ones come,
        # and a driver killed between two experiment-state saves leaves a state naming a deleted checkpoint
        # ("does not exist on storage anymore"); a finished trial's older checkpoints go at the end (prune)
        checkpoint_config=tune.CheckpointConfig(num_to_keep=None),
    )
    # reuse_actors: a trial starts in a worker that has already imported torch and the tasks (seconds saved a trial;
    # every run seeds its own generators, so a reused process trains exactly as a fresh one)
    tune_config = tune.TuneConfig(trial_name_creator=trial_name, trial_dirname_creator=trial_dirname,
                                  reuse_actors=True)
    return tune.Tuner(trainable, param_space=space, tune_config=tune_config, run_config=run_config), False


def _error_line(err) -> str:
    lines = [ln.strip() for ln in str(err).splitlines() if ln.strip()]
    last = next((ln for ln in reversed(lines) if "Error" in ln.split(":", 1)[0]), lines[-1] if lines else "")
    return one_line(last or type(err).__name__)


def collect(grid, plan: SweepPlan) -> tuple[list[dict], list[dict]]:
    """Run records of the finished trials (in plan order) and the errors of the others."""
    by_key: dict[str, dict] = {}
    errors = []
    for result in grid:
        key = result.config["trial"]

        trial = Trial.from_dict(key)
        text = (result.metrics or {}).get("run_json")
        if text:
            by_key[trial.key] = json.loads(text)
        else:
            errors.append({"key": trial.key, "error": _error_line(result.error) if result.error else "did not end"})
    runs = [by_key[t.key] for t in plan.trials if t.key in by_key]
    return runs, errors


def prune_checkpoints(grid, out: str) -> int:
    """Delete all but the last checkpoint of each finished trial (local storage; called after ``fit``, when the
    experiment state is final: a finished trial is never restored). Returns how many were deleted."""
    gone = 0
    for result in grid if not is_uri(out) else ():
        if not (result.metrics or {}).get("run_json"):
            continue
        old = sorted(Path(result.path).glob("checkpoint_*"))[:-1]
        for folder in old:
            shutil.rmtree(folder, ignore_errors=True)
            gone += 1
    return gone


def provenance() -> dict:
    """Machine (bench/common.py's ``machine()`` in a source checkout) and the package's git commit."""
    # deferred: loads torch; this module imports without it
    from composable_sql.storage.policy_folder import code_version

    info: dict = {}
    try:
        common = source_module("bench.common")
        info = common.machine() if common is not None else {}
    except Exception:  # noqa: BLE001 - provenance is best effort
        info = {}
    return {**info, **code_version()}  # the package's own commit (machine() asks git in the current folder)


def run_sweep(plan: SweepPlan, command: str, echo: Callable[[str], None] = print) -> dict:
    """Run (or resume) the sweep; returns what it wrote to ``<out>/results.json``."""
    ray, _ = import_ray()
    sid = stored_id(plan)  # a mismatch is refused before Ray starts
    started, where = connect(plan)
    t0 = time.perf_counter()
    try:
        sid = sid or new_id(plan, command)
        tuner, resumed = make_tuner(plan, sid, command)
        echo(f"{'resuming' if resumed else 'running'} {len(plan.trials)} trials on {where} "
             f"({plan.threads} CPU(s) each); results in {plan.out}")

        logging.getLogger("ray.tune").setLevel(logging.CRITICAL)  # a trial's traceback: SweepLines names its file
        grid = tuner.fit()
        cluster = {"ray": ray.__version__, "where": where, "nodes": len(ray.nodes()),
                   "cpus": ray.cluster_resources().get("CPU")}
    finally:
        if started:
            ray.shutdown()
    runs, errors = collect(grid, plan)
    prune_checkpoints(grid, plan.out)
    results = {"format": "csql-sweep-results-1", "command": command, "machine": provenance(),
               "sweep": {"id": sid, "out": plan.out, "registry": plan.registry, "trials": len(plan.trials),
                         "threads_per_trial": plan.threads, "mujoco_gl": plan.mujoco_gl, **cluster},
               "wall_s": round(time.perf_counter() - t0, 1), "complete": not errors, "runs": runs, "errors": errors}
    write_text(plan.out, RESULTS_FILE, json.dumps(results, indent=1, default=float))
    return results
