"""Pre-filling a learner's replay with another entry's stored transitions, relabelled with this task's reward.

``csql train --task avoid-obstacle --prefill explore`` trains avoid-obstacle with the transitions the
``explore`` entry stored (``TrainConfig.state_sample`` of them) in its replay from the first step, their rewards
recomputed by the task (``TaskSpec.relabel``: for the arm family the reward is a function of the next
observation, so the relabelled data are exactly what the task would have paid). Off-policy soft Q-learning
evaluates its own policy on any behaviour's data, so the Q-function then knows the states and actions the other
skill visited (for an avoid skill: the column approached from every side, not only the ways its own policy
leaves it). The env-step budget (``--steps``) counts this run's own steps only; the card records the source
(``prefill``) so that a comparison can count its steps too. A task's default source is a packaged dataset
(``TaskSpec.default_prefill``, :func:`packaged_prefill`): the arm family's is ``arm-explore``.
"""

from __future__ import annotations

import numpy as np

from composable_sql.composition.entry import load_parent
from composable_sql.errors import CsqlError
from composable_sql.storage.policy_folder import TRANSITIONS_FILE
from composable_sql.storage.spaces import check_spaces
from composable_sql.tasks import get_task
from composable_sql.tasks.exploration_data import PACKAGED_PREFIX, load_exploration_data


def check_prefill_run(action: str, algo: str, resume) -> None:
    """A pre-fill needs a continuous (replay) algo and a fresh run: a resumed checkpoint's replay already holds it."""
    if resume is not None:
        raise CsqlError("with `resume`: the checkpoint's replay already holds what was pre-filled", field="prefill")
    if action != "continuous":
        raise CsqlError(f"needs a continuous algo, not {algo!r}", field="prefill")


def check_can_relabel(spec) -> None:
    if spec.relabel is None:
        raise CsqlError(f": task {spec.name!r} cannot relabel stored transitions (its reward is not "
                        "known as a function of them; the arm family tasks can)", field="prefill")


def check_same_dynamics(source_task, spec, ref: str) -> None:
    """The source's transitions must come from the task's simulator setup (``TaskSpec.dynamics``): fitting spaces
    alone do not make another env's transitions this task's."""
    if not isinstance(source_task, str) or not source_task:
        raise CsqlError(f"{ref}: its card names no task, so its transitions cannot be checked", field="prefill")
    if source_task == spec.name:
        return
    try:
        source_dynamics = get_task(source_task).dynamics
    except CsqlError:
        raise CsqlError(f"{ref}: its task {source_task!r} is not known here", field="prefill") from None
    if not spec.dynamics or source_dynamics != spec.dynamics:
        raise CsqlError(f"{ref}: its task {source_task!r} does not share {spec.name!r}'s dynamics "
                        "(only the arm family tasks and their a+b combinations pre-fill each other)", field="prefill")


def relabelled(transitions: dict[str, np.ndarray], spec) -> dict[str, np.ndarray]:
    """(obs, act, next_obs, terminated) plus ``rew`` = the task's reward of each transition, float32 rows."""
    check_can_relabel(spec)
    obs, act, nxt = (np.asarray(transitions[k], np.float32) for k in ("obs", "act", "next_obs"))
    rew = np.asarray(spec.relabel(obs, act, nxt), np.float32).reshape(-1)
    if rew.shape != (len(obs),):
        raise CsqlError(f": task {spec.name!r} gave {rew.shape[0]} rewards for {len(obs)} transitions",
                        field="prefill")
    if not np.isfinite(rew).all():
        raise CsqlError(f": task {spec.name!r} gave non-finite rewards", field="prefill")
    term = np.asarray(transitions["terminated"], np.float32).reshape(-1)
    return {"obs": obs, "act": act.reshape(len(obs), -1), "rew": rew, "next_obs": nxt, "terminated": term}


def load_prefill(ref: str, registry, spec, env, replay_size: int) -> tuple[dict, dict]:
    """The relabelled transitions of ``ref`` (registry ``name[@v]``, policy folder or ``.pt``) for ``spec``'s
    replay, and the card's ``prefill`` record (ref, task, number, sha256 of the stored file).

    Refused: a source storing no transitions, other spaces than the task's, another simulator setup (a source task
    with other ``TaskSpec.dynamics``), a task that cannot relabel, and more rows than the replay holds. (With
    n-step targets each pre-filled row is a 1-step window: ``add_rows``.)"""
    check_can_relabel(spec)  # before loading anything
    source = load_parent(ref, registry)
    check_spaces(source.card, env, what=f"`prefill` {ref}")
    check_same_dynamics(source.card.get("task"), spec, ref)
    if source.transitions is None:
        raise CsqlError(f"{ref}: it stores no transitions (train it with state_sample=N > 0)", field="prefill")
    rows = relabelled(source.transitions, spec)
    if len(rows["obs"]) > replay_size:
        raise CsqlError(f"{ref}: {len(rows['obs'])} transitions do not fit the replay "
                        f"(replay_size {replay_size})", field="prefill")
    record = {"ref": source.ref, "task": source.card.get("task"), "transitions": len(rows["obs"]),
              "env_steps": source.card.get("train_steps"),
              "transitions_sha256": (source.card.get("files") or {}).get(TRANSITIONS_FILE)}
    return rows, record


def packaged_prefill(spec, env, replay_size: int) -> tuple[dict, dict] | None:
    """The task's default pre-fill (``TaskSpec.default_prefill``, a packaged exploration dataset) relabelled with its
    reward, and the card's ``prefill`` record; None when the task has none.

    The record's ``ref`` is ``packaged:<name>``; ``env_steps``, ``seed`` and ``command`` say how the data were made
    (``composable_sql.tasks.exploration_data``)."""
    name = getattr(spec, "default_prefill", None)
    if not name:
        return None

    data, made = load_exploration_data(name)
    n_obs = int(np.prod(env.observation_space.shape))
    n_act = int(np.prod(env.action_space.shape))
    if data["obs"].shape[1:] != (n_obs,) or data["act"].reshape(len(data["act"]), -1).shape[1] != n_act:
        raise CsqlError(f"the packaged exploration data {name!r} does not fit task {spec.name!r}'s spaces")
    rows = relabelled(data, spec)
    if len(rows["obs"]) > replay_size:
        raise CsqlError(f"the packaged exploration data {name!r} ({len(rows['obs'])} transitions) does not fit the "
                        f"replay (replay_size {replay_size}); train without the pre-fill or with a larger replay_size")
    record = {"ref": f"{PACKAGED_PREFIX}{name}", "task": made.get("task"), "transitions": len(rows["obs"]),
              "env_steps": made.get("env_steps"), "seed": made.get("seed"), "transitions_sha256": made.get("sha256")}
    return rows, record
