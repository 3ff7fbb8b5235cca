"""Building a ``composed`` registry entry: load parents, check, compose, fit, bound, evaluate, card.

The library half of ``csql compose`` (the CLI only parses and prints). Continuous parents get
a composed sampler fitted on the union of their stored replay states and a bound report from
their stored transitions (``bounds_continuous``); discrete parents compose exactly, and when
their task exposes its exact model (``env.mdp()``) the bounds are the exact tabular fixed points
(``bounds``) for the learned tables.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from composable_sql.composition.bounds import bound_report
from composable_sql.composition.qsum import (
    ComposedPolicy,
    ComposedTabularPolicy,
    add_correction,
    check_compatible,
    compose,
    fit_composed_sampler,
    resolve_weights,
)
from composable_sql.errors import CsqlError
from composable_sql.evaluation import rollout, summarize
from composable_sql.maxent.divergence import (
    composition_gap,
    divergence_fixed_point,
    global_bound,
    lemma1_step,
    policy_divergence_fixed_point,
)
from composable_sql.storage.policy_folder import WEIGHTS_FILE, load_replay_states, load_replay_transitions
from composable_sql.storage.pt_file import policy_from_pt
from composable_sql.storage.registry import load_any
from composable_sql.tasks import get_task, make_env


@dataclass
class Parent:
    """A loaded constituent: its reference, policy, card and stored payloads (may be None)."""

    ref: str
    policy: torch.nn.Module
    card: dict
    states: np.ndarray | None = None
    transitions: dict | None = None


@dataclass
class ComposeResult:
    policy: torch.nn.Module
    card: dict
    states: np.ndarray | None
    parents: list[Parent] = field(default_factory=list)
    transitions: dict[str, np.ndarray] | None = None
    """The union of the parents' transition samples (continuous, every parent storing one; else None),
    stored with the entry so that composing *it* again can fit C/D and the correction."""


def load_parent(ref: str, registry, device: str = "cpu") -> Parent:
    """Load ``ref`` (policy folder, ``.pt`` export or registry ``name[@v]``) with its stored samples."""
    p = Path(ref).expanduser()
    if p.is_file() and p.suffix == ".pt":  # an export carries its samples too

        policy, card, states, transitions = policy_from_pt(p)
        return Parent(ref, policy.to(device), card, _rows_or_none(states), _rows_or_none(transitions))
    policy, card = load_any(ref, registry, device)
    folder = p if p.is_dir() else None
    if folder is None and not p.is_file():
        folder = registry.resolve(ref)
        ref = f"{card.get('name', ref.split('@')[0])}@{card.get('version', folder.name)}"
    states = load_replay_states(folder) if folder is not None else None
    transitions = load_replay_transitions(folder) if folder is not None else None
    return Parent(ref, policy, card, _rows_or_none(states), _rows_or_none(transitions))


def _rows_or_none(sample):
    """A stored sample with no rows (trained with ``--set state_sample=0``) is no sample: None."""
    if sample is None:
        return None
    rows = len(sample["obs"]) if isinstance(sample, dict) else len(sample)
    return sample if rows else None


def leaf_tasks(cards: list[dict], weights: list[float]) -> list[tuple[str, float]] | None:
    """The tasks a composition adds up, with their effective weights (r_C = sum_j w_j r_j).

    A trained parent contributes (its task, w_i); a composed parent its own leaves (its card's
    ``leaf_tasks``, else its ``parents`` rows) scaled by w_i, so composing ``a+b`` with ``a`` at
    weights 1/2 gives a: 3/4, b: 1/4. A task that appears twice is one term with the summed weight.
    None if a task is unknown or is itself a combined name of unknown weights.
    """
    out: dict[str, float] = {}
    for card, w in zip(cards, weights, strict=True):
        if card.get("kind") == "composed":
            rows = card.get("leaf_tasks") or card.get("parents") or []
        else:
            rows = [{"task": card.get("task"), "weight": 1.0}]
        if not rows:
            return None
        for row in rows:
            t, wj = row.get("task"), row.get("weight")
            if not isinstance(t, str) or not t or "+" in t or isinstance(wj, bool) or not isinstance(wj, (int, float)):
                return None
            out[t] = out.get(t, 0.0) + float(w) * float(wj)
    return list(out.items())


def combined_task_name(tasks: list[str] | None) -> str | None:
    """``a+b`` from the composition's leaf tasks if that combined task resolves, else None."""
    if not tasks:
        return None
    name = "+".join(tasks)
    try:
        get_task(name)
    except CsqlError:
        return None
    return name


def start_states(task: str, n: int = 32, seed: int = 0) -> np.ndarray:
    """[n, S] reset observations of ``task`` (seeds seed..seed+n-1)."""
    env = make_env(task)
    return np.stack([np.asarray(env.reset(seed=seed + i)[0], np.float32).reshape(-1) for i in range(n)])


COMPOSED_GREEDY = 64
"""A continuous composition acts best of 64 candidates per sampler by its energy (``EnergyPolicy.act(greedy=64)``):
the acting mode its card records and ``csql eval`` / ``csql rollout`` use unless ``--greedy`` is given."""

CORRECTED_FIT_LR = 3e-4
"""Sampler-fit learning rate with ``--correct``: the one bench/compose_arm's corrected compositions were measured
with (``fit_composed_sampler``'s default), so ``csql compose --correct`` builds the policy the benchmark scored."""


def compose_entry(
    parents: list[Parent],
    weights: list[float] | None = None,
    fit_steps: int = 500,
    warm_start: int | None = None,
    seed: int = 0,
    batch: int = 128,
    kernel_particles: int = 16,
    lr: float | None = None,
    bounds: bool = True,
    eval_episodes: int = 20,
    command: str = "",
    bound_iterations: int = 30,
    correct: bool | None = None,
    correction_iterations: int = 40,
    greedy: int | None = None,
) -> ComposeResult:
    """Check, compose, fit (continuous), bound and evaluate; returns the policy and its card.

    warm_start: index of the parent whose sampler initialises the composed sampler (None: fresh).
    The card is kind ``composed`` with ``parents`` (ref, task, weight, the sha256 of its weights file; None for a
    ``.pt`` parent), ``weights``, ``fit``, ``bounds`` (reward units) and ``metrics`` (evaluation on the combined
    task, when it resolves).
    lr: the sampler fit's learning rate (None: 1e-3, or ``CORRECTED_FIT_LR`` with ``correct``).
    correct: fit the divergence correction C on the parents' stored transitions (``qsum.add_correction``; the
    energy becomes Q_Sigma - C; its diagnostics go to ``correction``): ``fit_steps`` sampler steps on Q_Sigma, then
    C, then ``fit_steps`` more on Q_Sigma - C. None: whenever the composition is continuous and every parent stores
    transitions (else a note on the card says why not); True: required (an error if a parent stores none).
    greedy: the acting mode recorded on the card (``acting``) and used by the evaluation: best of N candidates by
    energy (``EnergyPolicy.act(greedy=N)``); None: ``COMPOSED_GREEDY`` for continuous compositions; 0: sampled.
    """
    if fit_steps < 0:
        raise CsqlError(f"must be >= 0 (got {fit_steps})", field="fit_steps")
    cards = [p.card for p in parents]
    check_compatible(cards, [p.ref for p in parents])
    w = resolve_weights(len(parents), weights)
    policies = [p.policy for p in parents]
    discrete = cards[0]["action"] == "discrete"
    leaves = leaf_tasks(cards, w)
    task = combined_task_name([t for t, _ in leaves] if leaves else None)
    task_weights = [wj for _, wj in leaves] if leaves else w
    states = _union([p.states for p in parents])
    fit_info: dict = {}
    correction, notes = None, []
    if correct is None:  # the correction's C is that of the combined reward sum_i w_i r_i with sum_i w_i = 1
        missing = [p.ref for p in parents if p.transitions is None]
        summed = math.isclose(sum(w), 1.0, rel_tol=1e-6)
        correct = not discrete and not missing and summed
        if not discrete and missing:
            notes.append(f"no divergence correction: {', '.join(missing)} stores no transition sample")
        elif not discrete and not summed:
            notes.append(f"no divergence correction: the weights sum to {sum(w):g}, not 1")
    greedy = (0 if discrete else COMPOSED_GREEDY) if greedy is None else int(greedy)
    if discrete and greedy:
        raise CsqlError("greedy acting (best of N by energy) is for continuous compositions")
    if discrete:
        if correct:
            raise CsqlError("is for continuous compositions (a discrete composition's Q is a table; "
                            "its exact bounds are on the card)", field="correct")
        policy = compose(policies, w)
        bound = discrete_bound_report(policy, task) if bounds else None
    else:
        if fit_steps > 0 and states is None:
            raise CsqlError("the parents store no replay states, so the composed sampler cannot be fitted "
                            "(retrain them with a state sample, or pass `fit_steps` 0)")
        anew = "a C is fitted for this composition" if correct else "--correct fits a C for this composition"
        notes += [f"{p.ref}'s divergence correction C is not carried over: this composition adds its Q_i only "
                  f"({anew})" for p in parents if getattr(p.policy, "correction", None) is not None]
        policy = compose(policies, w, warm_start=warm_start, seed=seed)
        lr = (CORRECTED_FIT_LR if correct else 1e-3) if lr is None else lr
        fit_states = states if states is not None else np.zeros((0, 1))
        pre_steps, pre_wall = 0, 0.0
        if correct:  # bench/compose_arm's order: the sampler on Q_Sigma, C, then the sampler on Q_Sigma - C
            _check_transitions(parents)  # before any fit
            pre = fit_composed_sampler(policy, fit_states, fit_steps, batch, kernel_particles, lr=lr, seed=seed)
            pre_steps, pre_wall = pre.steps, pre.wall_s
            correction = _correct(policy, parents, seed, correction_iterations)
        fit = fit_composed_sampler(policy, fit_states, fit_steps, batch, kernel_particles, lr=lr, seed=seed)
        fit_info = {"steps": fit.steps, "steps_before_correction": pre_steps, "batch": batch,
                    "wall_s": round(fit.wall_s + pre_wall, 3),
                    "kernel_particles": kernel_particles, "lr": lr, "states": 0 if states is None else len(states),
                    "warm_start": None if warm_start is None else parents[warm_start].ref, "curve": fit.curve}
        bound = continuous_bound_report(policy, parents, states, task, seed, bound_iterations) if bounds else None
    transitions = None
    if not discrete and all(p.transitions is not None for p in parents):
        transitions = _union_transitions(parents)
        fit_info["transitions"] = int(len(transitions["obs"]))
    metrics = evaluate_on(policy, task, eval_episodes, seed, task_weights, greedy) if (
        task and eval_episodes > 0) else {}
    card = {
        "kind": "composed",
        "action": cards[0]["action"],
        "algo": "compose",
        "task": task,
        "reward_terms": _reward_terms(cards),
        "alpha": cards[0]["alpha"],
        "gamma": cards[0]["gamma"],
        "observation_space": cards[0]["observation_space"],
        "action_space": cards[0]["action_space"],
        "networks": {k: v for k, v in policy.spec().items() if "hidden" in k or k.endswith("_dim")},
        "command": command,
        "config": {"weights": w, "fit_steps": fit_steps, "seed": seed},
        "seed": seed,
        "weights": w,
        "parents": [{"ref": p.ref, "task": p.card.get("task"), "weight": wi,
                     "weights_sha256": (p.card.get("files") or {}).get(WEIGHTS_FILE)}  # the parent's weights file
                    for p, wi in zip(parents, w, strict=True)],
        "leaf_tasks": None if leaves is None else [{"task": t, "weight": wj} for t, wj in leaves],
        "fit": fit_info,
        "bounds": bound,
        "correction": correction,
        "notes": notes,
        "metrics": metrics,
        "acting": {"greedy": greedy},
        "curve": [],
        "train_steps": 0,
    }
    return ComposeResult(policy, card, states, parents, transitions)


def _union(arrays: list[np.ndarray | None]) -> np.ndarray | None:
    have = [np.asarray(a, np.float32) for a in arrays if a is not None and len(a)]
    return np.concatenate(have) if have else None


def _reward_terms(cards: list[dict]) -> list[str]:
    return [f"{c.get('task')}/{t}" for c in cards for t in (c.get("reward_terms") or [])]


def _union_transitions(parents: list[Parent]) -> dict[str, np.ndarray]:
    """The union of the transition samples of the parents that store one (obs, act, next_obs, terminated)."""
    have = [p.transitions for p in parents if p.transitions is not None]
    return {k: np.concatenate([np.asarray(t[k]) for t in have]) for k in ("obs", "act", "next_obs", "terminated")}


def _check_transitions(parents: list[Parent]) -> None:
    missing = [p.ref for p in parents if p.transitions is None]
    if missing:
        raise CsqlError(f"needs every parent's transition sample; {', '.join(missing)} stores none "
                        "(train it with csql train to get one)", field="correct")


def _correct(policy: ComposedPolicy, parents: list[Parent], seed: int, iterations: int) -> dict:
    """Fit and attach the divergence correction on the union of the parents' transitions; its card record."""
    _check_transitions(parents)
    diag = add_correction(policy, _union_transitions(parents), seed=seed, iterations=iterations)
    return {**diag, "method": "divergence correction (composable_sql.composition.correction): energy Q_Sigma - C, "
                              "C fitted on the parents' stored transitions, 0 env steps"}


def continuous_bound_report(
    policy: ComposedPolicy,
    parents: list[Parent],
    states: np.ndarray | None,
    task: str | None,
    seed: int,
    iterations: int = 30,
) -> dict:
    """:func:`composable_sql.composition.bounds.bound_report` on the parents' transitions (if they stored any)."""
    if all(p.transitions is None for p in parents):
        return {"units": "reward units", "available": False,
                "reason": "the parents store no transition sample (train them with csql train to get one)"}
    missing = [p.ref for p in parents if p.transitions is None]
    trans = _union_transitions(parents)
    s0 = start_states(task, seed=seed) if task else None
    report = bound_report(policy, trans, states if states is not None else trans["obs"], s0, iterations=iterations,
                          seed=seed)
    if missing:
        report.setdefault("notes", []).append(
            f"fitted C/D use only the transitions of the parents that store them; none from {', '.join(missing)}"
        )
    if getattr(policy, "correction", None) is not None:
        report.setdefault("notes", []).append(
            "the policy carries a divergence correction: the per-step terms and C use Q_Sigma, but D's "
            "expectations use its sampler, fitted to Q_Sigma - C, not pi_Sigma"
        )
    report["available"] = True
    report["start_states_from"] = f"resets of {task}" if task else "stored transitions"
    return report


def discrete_bound_report(policy: ComposedTabularPolicy, task: str | None) -> dict:
    """Per-state gap and, with the task's exact model, the exact C and D fixed points (reward units).

    With the learned tables standing in for Q*_i: g = sum_i w_i V_i - V_Sigma, the Lemma-1 term,
    C = gamma P (step + max C), D = gamma P E_{pi_Sigma}[C + D] (``composable_sql.maxent.divergence``), reported
    at the task's start cell (mean over pi_Sigma, and max over actions) and as global bounds.
    """
    parts = [q.cpu().numpy() for q in policy.q_parts]
    w, alpha, gamma = policy.weights, policy.alpha, policy.gamma
    gap, l1 = composition_gap(parts, w, alpha), lemma1_step(parts, w, alpha)
    report: dict = {"units": "reward units", "available": True, "alpha": alpha, "gamma": gamma, "weights": w,
                    "step_gap": _stats(gap), "step_lemma1": _stats(l1),
                    "global": {"c_gap": global_bound(gap, gamma), "c_lemma1": global_bound(l1, gamma)},
                    "notes": ["reward units; the learned tables stand in for Q*_i"]}
    model = _exact_model(task, alpha)
    if model is None:
        report["notes"].append("no exact model (env.mdp()) for the combined task: C and D not computed")
        return report
    P, start = model
    pi = policy.probs(torch.arange(policy.n_states)).double().numpy()
    fitted = {}
    for key, step in (("gap", gap), ("lemma1", l1)):
        c = divergence_fixed_point(P, step, gamma)
        d = policy_divergence_fixed_point(P, c, pi, gamma)
        for label, x in ((f"c_{key}", c), (f"d_{key}", d)):
            fitted[label] = {"start_mean_over_pi": float(pi[start] @ x[start]),
                             "start_max_over_a": float(x[start].max())}
    report["exact"] = fitted
    return report


def _exact_model(task: str | None, alpha: float):
    """(P [S, A, S], start cell) of the task's first constituent if it has ``mdp()``, else None."""
    if not task:
        return None

    env = make_env(task).unwrapped
    base = env.envs[0] if hasattr(env, "envs") else env
    if not hasattr(base, "mdp"):
        return None
    P, _ = base.mdp(alpha)
    obs, _ = env.reset(seed=0)
    return P, int(obs)


def evaluate_on(policy, task: str, episodes: int, seed: int, weights=None, greedy: int = 0) -> dict:
    """Roll ``policy`` out on ``task`` (its metrics, plus the task name and the acting mode).

    weights: the composition's weights, so a combined task ``a+b`` is evaluated on the reward
    that was composed, sum_i w_i r_i (the task's own default is the mean); greedy: best of N by energy (0: sampled).
    """
    spec = get_task(task)
    env = make_env(task, weights=list(weights)) if weights is not None and "+" in task else make_env(task)
    m = summarize(rollout(policy, env, episodes, seed, greedy=greedy), spec.metrics)
    return {"task": task, "reward_weights": None if weights is None else list(map(float, weights)),
            "greedy": greedy, **m}


def _stats(x: np.ndarray) -> dict:
    x = np.asarray(x, np.float64)
    finite = x[np.isfinite(x)]
    if not len(finite):
        return {"mean": math.nan, "max": math.nan, "min": math.nan}
    return {"mean": float(finite.mean()), "max": float(finite.max()), "min": float(finite.min())}
