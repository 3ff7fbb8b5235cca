"""One sweep trial inside Ray Tune: an ordinary training or fine-tuning run, reported and checkpointed as it goes.

The trainable (``run_trial``) sets torch's threads and ``MUJOCO_GL``, then calls ``training.algos.train_on_task``
exactly as ``csql train`` does (a fine-tuning trial, ``--init REF``: ``training.finetune.plan_finetune`` and
``run_finetune`` exactly as ``csql finetune --init REF`` does), with the project's own exact checkpoint file. Its
``progress`` hook sees each checkpoint the loop writes (every ``eval_every`` steps unless ``--set checkpoint_every``
says otherwise): the evaluation rows the checkpoint holds are sent with ``tune.report``, the last one with the
checkpoint as a ``tune.Checkpoint``, so a trial that dies resumes from there (``tune.get_checkpoint``) and, the loop's
resume being exact, ends with the same parameters. The trained policy is saved into the registry under the trial's own
entry name; a trial whose entry this sweep already saved (its driver died just after) is not trained again.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from composable_sql.config_fields import set_key
from composable_sql.errors import CsqlError
from composable_sql.storage.cards import trained_card
from composable_sql.sweep.grid import PEER_ALGOS, Trial
from composable_sql.sweep.peers import run_peer
from composable_sql.sweep.plan import check_finetune, check_trial, is_finetune, learner_overrides
from composable_sql.tasks import get_task, make_env

CHECKPOINT_FILE = "checkpoint.pt"
ROW_KEYS = ("step", "wall_s", "train_wall_s", "mean_return", "success_rate")


def apply_trial_env(threads: int, mujoco_gl: str) -> None:
    """Per trial, before anything imports torch's kernels or MuJoCo: the CPU threads and the GL backend."""
    os.environ["MUJOCO_GL"] = mujoco_gl
    os.environ["OMP_NUM_THREADS"] = str(threads)
    import torch  # deferred: torch (this module is imported without it)

    torch.set_num_threads(threads)


def log_event(path: str | None, trial: Trial, event: str, **fields) -> None:
    """One line in the sweep's ``attempts.jsonl`` (local sweep folders only): what each attempt of a trial did."""
    if not path:
        return
    line = json.dumps({"trial": trial.key, "event": event, "pid": os.getpid(), "time": time.time(), **fields})
    with open(path, "a") as f:  # O_APPEND: short lines from several trials do not interleave
        f.write(line + "\n")


def scalars(row: dict) -> dict:
    """The numbers of an evaluation row (Tune metrics): nested fields (goal counts) are left to the run record."""
    return {k: v for k, v in row.items() if isinstance(v, (int, float))}


def read_loop(path: Path) -> dict:
    """The loop state of a checkpoint (step, curve, ...), memory-mapped: its replay is not read."""
    import torch  # deferred: torch (this module is imported without it)

    state = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    return json.loads(state["loop"])


class TuneReporter:
    """``progress(t, stats)`` for ``train_on_task``: after each checkpoint the loop writes, report the evaluation
    rows it holds (``tune.report``), the last one with the checkpoint."""

    def __init__(self, path: Path, tcfg, trial: Trial, log: str | None, start_step: int = 0):
        self.path, self.every, self.steps = path, tcfg.checkpoint_every, tcfg.steps
        self.trial, self.log = trial, log
        self.last_ck = self.last_row = start_step  # rows up to here were reported by an earlier attempt
        self.staging = path.parent / "report"

    def due(self, t: int) -> int:
        """The last step <= t at which the loop wrote a checkpoint."""
        if t >= self.steps:
            return self.steps
        return t - t % self.every if self.every else 0

    def __call__(self, t: int, stats: dict | None = None) -> None:
        if self.due(t) <= self.last_ck or not self.path.is_file():
            return
        loop = read_loop(self.path)
        self.last_ck = int(loop["t"])
        rows = [r for r in loop["curve"] if r["step"] > self.last_row] or [{"step": self.last_ck}]
        for i, row in enumerate(rows):
            self.report(row, with_checkpoint=i == len(rows) - 1)
        self.last_row = max(self.last_row, int(rows[-1]["step"]))
        log_event(self.log, self.trial, "checkpoint", step=self.last_ck)

    def report(self, row: dict, with_checkpoint: bool) -> None:
        from ray import tune  # optional: Ray Tune (the sweep extra)

        metrics = {**scalars(row), "trial": self.trial.key}
        if not with_checkpoint:
            tune.report(metrics)
            return
        shutil.rmtree(self.staging, ignore_errors=True)
        self.staging.mkdir()
        try:
            os.link(self.path, self.staging / CHECKPOINT_FILE)  # no copy: the loop replaces, never rewrites, the file
        except OSError:
            shutil.copy2(self.path, self.staging / CHECKPOINT_FILE)
        try:
            tune.report(metrics, checkpoint=tune.Checkpoint.from_directory(str(self.staging)))
        finally:  # the report has persisted the checkpoint to the sweep's storage
            shutil.rmtree(self.staging, ignore_errors=True)


def restore_checkpoint(target: Path) -> int:
    """Copy the trial's latest ``tune.Checkpoint`` (if any) to ``target``; returns its step (0: none)."""
    from ray import tune  # optional: Ray Tune (the sweep extra)

    ck = tune.get_checkpoint()
    if ck is None:
        return 0
    with ck.as_directory() as d:
        shutil.copy2(Path(d) / CHECKPOINT_FILE, target)
    return int(read_loop(target)["t"])


def finished_entry(registry: str, trial: Trial, sweep_id: str):
    """(ref, card) of the entry this sweep saved for ``trial``, or None."""
    from composable_sql.storage.registry import Registry  # deferred: loads torch; this module imports without it

    reg = Registry(registry)
    for version in reversed(reg.versions(trial.entry)):
        try:
            card = reg.show(f"{trial.entry}@{version}")
        except CsqlError:
            continue
        mark = card.get("sweep") or {}
        if mark.get("id") == sweep_id and mark.get("trial") == trial.key:
            return f"{trial.entry}@{version}", card
    return None


def save_trial_entry(registry: str, trial: Trial, out, sweep: dict, prefill: dict | None = None,
                     card: dict | None = None):
    """Save a trained ``TrainOutput`` as the trial's registry entry (the card says which sweep and trial, and, as
    ``csql train``'s does, where a pre-fill came from). ``card``: the card to mark (a fine-tuning trial's
    ``finetuned`` card); None: ``csql train``'s card of ``out``."""
    from composable_sql.storage.registry import Registry  # deferred: loads torch; this module imports without it

    if card is None:
        card = trained_card(get_task(trial.task), make_env(trial.task), out, trial.algo, sweep.get("command", ""))
    if prefill is not None:
        card["prefill"] = prefill
    card["sweep"] = {"id": sweep["id"], "trial": trial.key, "setting": trial.label, "grid": dict(trial.setting)}
    return Registry(registry).save(trial.entry, out.policy, card, out.replay_states, out.replay_transitions)


def run_record(trial: Trial, curve: list, entry: str | None, wall_s: float, start_step: int, steps: int,
               loop_wall_s: float | None = None) -> dict:
    """What the sweep's results keep of a trial. ``wall_s``: this attempt, start to report (Ray's start of the
    trial excluded); ``loop_wall_s``: the training loop's own clock over all attempts; ``resumed_from_step``:
    0 for a fresh run, the checkpoint's step for a resumed one, -1 when the entry was found already saved."""
    return {"key": trial.key, "task": trial.task, "algo": trial.algo, "seed": trial.seed, "setting": trial.label,
            "grid": dict(trial.setting), "entry": entry, "steps": steps, "curve": curve,
            "final": curve[-1] if curve else {}, "wall_s": round(wall_s, 3),
            "loop_wall_s": None if loop_wall_s is None else round(loop_wall_s, 3), "resumed_from_step": start_step}


def _rows_at_end(trial: Trial, curve: list[dict]) -> None:
    """Report a run's evaluation rows after it (peers, tabular learners: no checkpoint hook); the last one comes
    with the final report."""
    from ray import tune  # optional: Ray Tune (the sweep extra)

    for row in curve[:-1]:
        tune.report({**scalars(row), "trial": trial.key})


def _final(record: dict) -> None:
    from ray import tune  # optional: Ray Tune (the sweep extra)

    tune.report({**scalars(record["final"]), "trial": record["key"], "done_run": True,
                 "run_json": json.dumps(record, default=float)})


def run_trial(config: dict) -> None:
    """The Ray Tune function trainable of a sweep: ``config = {"trial": Trial dict, "sweep": shared settings}``."""
    trial, sweep = Trial.from_dict(config["trial"]), config["sweep"]
    apply_trial_env(sweep["threads"], sweep["mujoco_gl"])

    t0 = time.perf_counter()
    log = sweep.get("log")
    if is_finetune(trial):
        plan = check_finetune(trial, sweep["registry"])
        if not _found_saved(trial, sweep, log, plan.tcfg.steps):
            _finetune(trial, sweep, plan, log, t0)
        return
    _, algo_obj, cfg, tcfg = check_trial(trial)
    if trial.algo in PEER_ALGOS:
        log_event(log, trial, "start", step=0)
        run = run_peer(trial, tcfg, sweep["threads"])
        _rows_at_end(trial, run["curve"])
        _final(run_record(trial, run["curve"], None, time.perf_counter() - t0, 0, tcfg.steps))
        log_event(log, trial, "end", step=tcfg.steps)
        return
    if not _found_saved(trial, sweep, log, tcfg.steps):
        _train(trial, sweep, algo_obj, cfg, tcfg, log, t0)


def _found_saved(trial: Trial, sweep: dict, log: str | None, steps: int) -> bool:
    """Whether an attempt whose end the driver did not see has saved the trial's entry already; if so, its final
    report is sent from the entry's card (``resumed_from_step`` -1)."""
    done = finished_entry(sweep["registry"], trial, sweep["id"])
    if done is None:
        return False
    ref, card = done
    log_event(log, trial, "skip", step=card.get("train_steps"), entry=ref)
    _final(run_record(trial, card.get("curve") or [], ref, card.get("train_wall_s") or 0.0, -1, steps))
    return True


def packaged_prefill(trial: Trial, algo_obj, cfg) -> tuple[dict | None, dict | None]:
    """(rows, record) of the task's packaged pre-fill, as ``csql train`` uses by default (continuous learners);
    (None, None) if none."""
    if algo_obj.action != "continuous" or not algo_obj.replay:
        return None, None
    # deferred: loads torch; this module imports without it
    from composable_sql.training.prefill import packaged_prefill as load

    got = load(get_task(trial.task), make_env(trial.task), cfg.replay_size)
    return got if got is not None else (None, None)


def _checkpoint_at_evaluations(trial: Trial) -> bool:
    """A checkpoint at every evaluation (each reported row comes with one), unless the sweep sets checkpoint_every."""
    return "checkpoint_every" not in {set_key(s) for s in learner_overrides(trial)}


def _finetune(trial: Trial, sweep: dict, plan, log: str | None, t0: float) -> None:
    """``run_finetune(plan)`` as ``csql finetune`` runs it, checkpointed and reported; saves its ``finetuned`` entry."""
    # deferred: loads torch; this module imports without it
    from composable_sql.training.finetune import finetuned_card, run_finetune

    if _checkpoint_at_evaluations(trial):
        plan.tcfg = replace(plan.tcfg, checkpoint_every=plan.tcfg.eval_every)
    with tempfile.TemporaryDirectory(prefix="csql-trial-") as work:
        ck = Path(work) / CHECKPOINT_FILE
        start = restore_checkpoint(ck)
        log_event(log, trial, "start", step=start)
        reporter = TuneReporter(ck, plan.tcfg, trial, log, start)
        out = run_finetune(plan, reporter, ck, ck if start else None)
        reporter(out.result.steps)  # any rows after the last checkpoint the hook saw
        card = finetuned_card(plan, out, sweep.get("command", ""))
        entry = save_trial_entry(sweep["registry"], trial, out, sweep, card=card)
        log_event(log, trial, "end", step=out.result.steps, entry=entry.ref)
        _final(run_record(trial, out.result.curve, entry.ref, time.perf_counter() - t0, start, out.result.steps,
                          out.result.wall_s))


def _train(trial: Trial, sweep: dict, algo_obj, cfg, tcfg, log: str | None, t0: float) -> None:
    from composable_sql.training.algos import train_on_task  # deferred: loads torch; this module imports without it

    extra = {"checkpoint_every": tcfg.eval_every} if _checkpoint_at_evaluations(trial) else {}
    with tempfile.TemporaryDirectory(prefix="csql-trial-") as work:
        ck = Path(work) / CHECKPOINT_FILE
        start = restore_checkpoint(ck) if algo_obj.replay else 0
        log_event(log, trial, "start", step=start)
        reporter = None
        kwargs: dict = {}
        if algo_obj.replay:  # tabular learners take no checkpoint (a run takes seconds): rows come at the end

            reporter = TuneReporter(ck, replace(tcfg, **extra), trial, log, start)
            kwargs = {"progress": reporter, "checkpoint": ck, "resume": ck if start else None}
        rows, record = None, None
        if sweep.get("prefill", True):
            rows, record = packaged_prefill(trial, algo_obj, cfg)
        if record is not None:  # a resumed run's replay holds the rows; its checkpoint names their source
            kwargs.update(prefill=None if start else rows, prefill_record=record)
        out = train_on_task(trial.task, trial.algo, trial.steps, trial.seed, None, learner_overrides(trial),
                            extra or None, "cpu", **kwargs)
        if reporter is not None:
            reporter(out.result.steps)  # any rows after the last checkpoint the hook saw
        else:
            _rows_at_end(trial, out.result.curve)
        entry = save_trial_entry(sweep["registry"], trial, out, sweep, record)
        log_event(log, trial, "end", step=out.result.steps, entry=entry.ref)
        _final(run_record(trial, out.result.curve, entry.ref, time.perf_counter() - t0, start, out.result.steps,
                          out.result.wall_s))
