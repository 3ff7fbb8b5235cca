"""Fine-tuning a pretrained policy on a new task (docs/finetune.md; SQL paper §5.3).

A pretrained soft Q-function and its sampler (a registry entry, a policy folder or a ``.pt``
export) become the starting networks of a :class:`composable_sql.learners.sql.SoftQLearner` that then
trains on the new task with the ordinary replay loop (``training.algos.train_replay_learner``), while

- alpha anneals log-linearly, alpha(t) = exp(log a0 + min(t / K, 1) (log a1 - log a0)) after t
  gradient steps (``maxent.temperature.LogLinearAlpha``, the learner's ``alpha_schedule``), so the TD
  target's soft value, the SVGD step and hence the sampler all follow alpha(t);
- optionally, xi is drawn from a fixed bank of M noise vectors whose active prefix shrinks
  log-linearly to M_final over the same K steps (:func:`bank_size_schedule`).

Inits that are not plain soft policies are converted first (:func:`as_energy_policy`): a DDPG
actor (noise_scale 0) gets noise_scale 1; a composed policy's weighted Q sum is merged exactly
into one wider Q-network (:func:`merge_weighted_q`). Discrete/tabular policies are refused.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import gymnasium as gym
import torch
from torch import Tensor, nn

from composable_sql.composition.qsum import ComposedPolicy
from composable_sql.config_fields import set_key, validate_values
from composable_sql.errors import CsqlError
from composable_sql.learners.sql import SoftQLearner, SQLConfig
from composable_sql.maxent.temperature import LogLinearAlpha
from composable_sql.models.energy_policy import EnergyPolicy
from composable_sql.models.networks import QNetwork
from composable_sql.seeding import check_seed
from composable_sql.storage.cards import trained_card
from composable_sql.storage.policy_folder import WEIGHTS_FILE, sha256_file
from composable_sql.storage.registry import Registry, entry_name_for_task, load_any
from composable_sql.storage.spaces import check_spaces
from composable_sql.tasks import get_task, make_env
from composable_sql.training.algos import build_configs, get_algo, resolve_device, train_replay_learner
from composable_sql.training.loop import loop_meta

DEFAULT_ALPHA_FINAL = 1e-3
"""The paper's final temperature of fine-tuning (alpha annealed to 0.001)."""
FINETUNE_LEARNING_STARTS = 256
"""Replay size at which fine-tuning updates begin (the replay starts empty; no random warm-up)."""
NOISE_BANK_SEED_OFFSET = 4
"""The bank is drawn from torch.Generator(seed + 4) (the learner uses seed + 1 and seed + 2)."""


# --------------------------------------------------------------------------- schedules (plain functions)
def default_anneal_steps(steps: int, learning_starts: int, updates_per_step: int = 1) -> int:
    """Half of the gradient steps a run of ``steps`` env steps makes: updates happen at every env step t
    (1-based) with replay size t >= learning_starts, so there are (steps - max(ls, 1) + 1) * ups of them."""
    n_updates = max(0, steps - max(learning_starts, 1) + 1) * updates_per_step
    return max(1, n_updates // 2)


def bank_size_schedule(m_start: int, m_final: int, steps: int) -> Callable[[int], int]:
    """M(t) = round(exp(log M0 + min(t / K, 1) (log M1 - log M0))): the noise-bank size, log-linear like alpha."""
    curve = LogLinearAlpha(float(m_start), float(m_final), steps)
    lo, hi = min(m_start, m_final), max(m_start, m_final)

    def size(t: int) -> int:
        return int(min(max(round(curve(t)), lo), hi))

    return size


def make_noise_bank(m: int, act_dim: int, seed: int) -> Tensor:
    """[m, act_dim] fixed noise vectors xi_1..xi_m ~ N(0, I), from a generator seeded by ``seed``."""
    gen = torch.Generator().manual_seed(seed + NOISE_BANK_SEED_OFFSET)
    return torch.randn(m, act_dim, generator=gen)


MAX_NOISE_SAMPLES = 1_000_000
"""More noise vectors than this is a typo, not a setting (the bank is allocated at once: N x act_dim floats)."""

@dataclass(frozen=True)
class Schedule:
    """The fine-tuning schedules: alpha a0 -> a1 and noise-bank size M0 -> M1 over K gradient steps."""

    alpha_start: float
    alpha_final: float
    anneal_steps: int
    noise_samples: int | None = None
    """M0: size of the fixed noise bank (None: xi ~ N(0, I) as in training)."""
    noise_samples_final: int | None = None
    """M1: the bank's active size after K steps (<= M0; = M0: a fixed bank)."""

    def alpha(self) -> LogLinearAlpha:
        return LogLinearAlpha(self.alpha_start, self.alpha_final, self.anneal_steps)

    def bank_size(self) -> Callable[[int], int] | None:
        if self.noise_samples is None:
            return None
        return bank_size_schedule(self.noise_samples, self.noise_samples_final or self.noise_samples,
                                  self.anneal_steps)

    def card(self) -> dict:
        return {
            "alpha": {"start": self.alpha_start, "final": self.alpha_final, "anneal_steps": self.anneal_steps,
                      "formula": "alpha(t) = exp(log start + min(t / anneal_steps, 1) (log final - log start)), "
                                 "t = gradient steps"},
            "noise_samples": None if self.noise_samples is None else {
                "start": self.noise_samples, "final": self.noise_samples_final or self.noise_samples,
                "anneal_steps": self.anneal_steps,
                "formula": "M(t) = round(exp(log start + min(t / anneal_steps, 1) (log final - log start))); "
                           "xi uniform over the first M(t) rows of a fixed N(0, I) bank"},
        }


def validate_schedule(s: Schedule) -> None:
    """One-line errors for impossible schedules."""
    for name, v in (("alpha_start", s.alpha_start), ("alpha_final", s.alpha_final)):
        if not (math.isfinite(v) and v > 0):
            raise CsqlError(f"must be a finite number > 0 (got {v})", field=name)
    if s.anneal_steps < 0:
        raise CsqlError(f"must be >= 0 (got {s.anneal_steps})", field="anneal_steps")
    if s.noise_samples is None:
        if s.noise_samples_final is not None:
            raise CsqlError("needs `noise_samples`", field="noise_samples_final")
        return
    if not 1 <= s.noise_samples <= MAX_NOISE_SAMPLES:
        raise CsqlError(f"must be between 1 and {MAX_NOISE_SAMPLES} (got {s.noise_samples})", field="noise_samples")
    final = s.noise_samples_final
    if final is not None and not 1 <= final <= s.noise_samples:
        raise CsqlError(f"must be in [1, `noise_samples`={s.noise_samples}] (got {final})",
                        field="noise_samples_final")


# --------------------------------------------------------------------------- composed inits: an exact merge
def _linears(q: QNetwork) -> list[nn.Linear]:
    return [m for m in q.net.body if isinstance(m, nn.Linear)]


def merge_weighted_q(qs: Sequence[QNetwork], weights: Sequence[float]) -> QNetwork:
    """One QNetwork computing Q_Sigma(s, a) = sum_i w_i Q_i(s, a) exactly (same depth, widths added).

    Each Q_i is u_i^T h_i(s, a) + b_i with h_i an MLP; stacking the first layers' rows,
    making the hidden layers block-diagonal (ReLU acts unit by unit, so the blocks never mix)
    and taking head [w_1 u_1, ..., w_n u_n], bias sum_i w_i b_i, gives sum_i w_i Q_i.
    """
    depths = {len(_linears(q)) for q in qs}
    if len(depths) != 1:
        raise CsqlError("cannot merge a composed Q whose constituents have different numbers of hidden layers")
    first = qs[0].net
    sizes = [sum(q.net.state_in.out_features for q in qs)]
    sizes += [sum(_linears(q)[i].out_features for q in qs) for i in range(depths.pop())]
    out = QNetwork(first.state_in.in_features, first.other_in.in_features, sizes).to(first.head.weight.device)
    with torch.no_grad():
        out.net.state_in.weight.copy_(torch.cat([q.net.state_in.weight for q in qs], 0))
        out.net.state_in.bias.copy_(torch.cat([q.net.state_in.bias for q in qs], 0))
        out.net.other_in.weight.copy_(torch.cat([q.net.other_in.weight for q in qs], 0))
        for i, layer in enumerate(_linears(out)):
            layer.weight.copy_(torch.block_diag(*[_linears(q)[i].weight for q in qs]))
            layer.bias.copy_(torch.cat([_linears(q)[i].bias for q in qs], 0))
        out.net.head.weight.copy_(torch.cat([w * q.net.head.weight for q, w in zip(qs, weights, strict=True)], 1))
        out.net.head.bias.copy_(sum(w * q.net.head.bias for q, w in zip(qs, weights, strict=True)))
    return out


def as_energy_policy(policy: nn.Module, card: dict, where: str) -> tuple[EnergyPolicy, list[str]]:
    """A fresh, trainable plain EnergyPolicy with the init's function, and notes on what was converted.

    - soft (sql) policy: copied as is;
    - DDPG (noise_scale 0, the actor is the sampler at xi = 0): critic and actor copied, noise_scale
      set back to 1 so the soft learner's SVGD and acting see xi ~ N(0, I);
    - composed policy: Q_Sigma merged exactly by :func:`merge_weighted_q`, the fitted sampler copied;
    - a noise bank carried by the init is dropped (xi ~ N(0, I) unless ``noise_samples``).
    """
    if card.get("action") == "discrete" or not isinstance(policy, EnergyPolicy):
        raise CsqlError(
            f"cannot fine-tune {where}: it is a discrete policy ({type(policy).__name__}); csql finetune takes "
            "continuous soft Q, DDPG or composed policies"
        )
    notes: list[str] = []
    if isinstance(policy, ComposedPolicy) and policy.correction is not None:
        raise CsqlError(f"cannot fine-tune {where}: it carries a divergence correction C, "
                        "which one merged Q-network cannot hold; compose it again without the correction")
    if isinstance(policy, ComposedPolicy):
        q = merge_weighted_q(list(policy.q.parts_q), policy.weights)
        notes.append(f"composed init: Q_Sigma = sum_i w_i Q_i (weights {policy.weights}) merged exactly into one "
                     f"Q-network of hidden sizes {_sizes(q)} (block-diagonal); its fitted sampler is the init sampler")
        hidden = _sizes(q)
    else:
        q, hidden = policy.q, list(policy.hidden)
    if policy.noise_scale != 1.0:
        notes.append(f"noise_scale {policy.noise_scale:g} -> 1 (a deterministic actor is fine-tuned as a soft "
                     "sampler, xi ~ N(0, I))")
    if policy.noise_bank is not None:
        notes.append(f"the init's noise bank ({policy.noise_bank_size} rows) is not kept")
    out = EnergyPolicy(policy.obs_dim, policy.act_dim, hidden, policy.alpha, policy.gamma, 1.0,
                       policy.sampler_hidden).to(policy.device)
    out.q.load_state_dict(q.state_dict())
    out.sampler.load_state_dict(policy.sampler.state_dict())
    return out.train(), notes


def _sizes(q: QNetwork) -> list[int]:
    return [q.net.state_in.out_features] + [m.out_features for m in _linears(q)]


# --------------------------------------------------------------------------- loading the init
@dataclass
class Init:
    """A loaded init: the converted trainable policy, the init's card and what the card's ``parents`` records."""

    ref: str
    policy: EnergyPolicy
    card: dict
    parent: dict
    notes: list[str] = field(default_factory=list)


def load_init(ref: str | Path, registry=None, device: str = "cpu") -> Init:
    """Load ``ref`` (policy folder, ``.pt`` export, or registry ``name[@v]``) and convert it for fine-tuning.

    Everything is read through ``storage.registry.load_any`` (hash-checked; ``.pt`` with weights_only=True).
    """
    text = str(ref)
    reg = registry if isinstance(registry, Registry) else Registry(registry)
    policy, card = load_any(text, reg, device)
    p = Path(text).expanduser()
    parent = {
        "ref": f"{card['name']}@{card['version']}" if card.get("name") and card.get("version") else None,
        "task": card.get("task"), "kind": card.get("kind"), "algo": card.get("algo"), "alpha": card.get("alpha"),
        "weights_sha256": (card.get("files") or {}).get(WEIGHTS_FILE),
    }
    if p.is_dir():
        parent.update(source="folder", path=str(p.resolve()))
    elif p.is_file():
        parent.update(source="pt", path=str(p.resolve()), file_sha256=sha256_file(p))
    else:
        folder = reg.resolve(text)
        parent.update(source="registry", path=str(folder), registry=str(reg.root))
        parent["ref"] = f"{card.get('name') or text.split('@')[0]}@{card.get('version') or folder.name}"
    if parent["ref"] is None:  # a plain policy folder (or an unnamed .pt): its path names it
        parent["ref"] = parent["path"]
    converted, notes = as_energy_policy(policy, card, text)
    return Init(text, converted, card, parent, notes)


def check_init_fits(init: Init, env: gym.Env, task: str) -> None:
    """The init's observation and action spaces must be the task's (mismatch named), with continuous actions."""
    if not isinstance(env.action_space, gym.spaces.Box):
        raise CsqlError(f"task {task!r} has discrete actions; csql finetune is for continuous tasks")
    try:
        check_spaces(init.card, env, what="init")
    except CsqlError as e:
        raise CsqlError(f"cannot fine-tune {init.ref} on {task}: {e}") from None


# --------------------------------------------------------------------------- the learner
class FinetuneLearner(SoftQLearner):
    """A SoftQLearner started from ``policy`` whose alpha (and noise-bank size) follow the fine-tuning schedule.

    After t updates policy.alpha = alpha(t) (``SoftQLearner.update`` reads ``alpha_schedule``)
    and the bank's active size is M(t).
    """

    def __init__(self, policy: EnergyPolicy, cfg: SQLConfig, device: str, seed: int, schedule: Schedule):
        super().__init__(policy.obs_dim, policy.act_dim, cfg, device, seed, policy=policy)
        self.schedule = schedule
        self.alpha_schedule = schedule.alpha()
        self.bank_size = schedule.bank_size()
        if self.bank_size is not None:
            bank = make_noise_bank(int(schedule.noise_samples), policy.act_dim, seed)
            self.policy.set_noise_bank(bank, self.bank_size(0))
        self._follow()

    def _follow(self) -> None:
        self.policy.alpha = self.alpha_schedule(self.updates)
        if self.bank_size is not None:
            self.policy.noise_bank_size = self.bank_size(self.updates)

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self._follow()  # a resumed run: alpha(t) and M(t) at the checkpoint's update count

    def update(self, batch: dict[str, Tensor]) -> dict[str, float]:
        self._follow()  # M(t) for this update's SVGD particles
        out = super().update(batch)
        self._follow()  # alpha(t + 1), M(t + 1): what acting and the saved policy use
        return out


# --------------------------------------------------------------------------- a whole run
@dataclass
class FinetunePlan:
    """Everything a fine-tuning run needs, validated before anything runs or is written."""

    task: str
    spec: object
    init: Init
    cfg: SQLConfig
    tcfg: object
    schedule: Schedule
    device: str


def plan_finetune(
    init_ref: str | Path,
    task: str,
    steps: int | None = None,
    seed: int = 0,
    alpha_start: float | None = None,
    alpha_final: float = DEFAULT_ALPHA_FINAL,
    anneal_steps: int | None = None,
    noise_samples: int | None = None,
    noise_samples_final: int | None = None,
    overrides: list[str] | None = None,
    train_overrides: dict | None = None,
    device: str = "cpu",
    registry=None,
) -> FinetunePlan:
    """Load and check the init against the task and build the configs and schedule (no side effects).

    Config: the task's soft-Q defaults < the init's networks and gamma < ``overrides`` (gamma may be
    set, hidden may not); loop: warmup_steps 0 (the init acts from step 0), learning_starts
    ``FINETUNE_LEARNING_STARTS``, then ``train_overrides``, then ``overrides``.
    """
    spec = get_task(task)
    if spec.action != "continuous":
        raise CsqlError(f"task {task!r} has {spec.action} actions; csql finetune is for continuous tasks")
    device = resolve_device(device)
    keys = {set_key(o) for o in overrides or []}
    if "hidden" in keys:
        raise CsqlError("hidden: the networks come from the init and cannot be resized when fine-tuning", field="set")
    if "alpha" in keys:  # fine-tuning owns the alpha schedule
        raise CsqlError("alpha: use `alpha_start` / `alpha_final` / `anneal_steps` when fine-tuning", field="set")
    if steps is not None and steps <= 0:
        raise CsqlError(f"must be a positive number of env steps (got {steps})", field="steps")
    check_seed(seed)
    validate_values(train_overrides or {})
    # the numbers first (cheap), then the init: nothing is loaded for a bad alpha_final
    validate_schedule(Schedule(1.0 if alpha_start is None else alpha_start, alpha_final, anneal_steps or 0,
                               noise_samples, noise_samples_final))
    init = load_init(init_ref, registry, device)
    check_init_fits(init, make_env(task), task)
    a0 = float(init.policy.alpha if alpha_start is None else alpha_start)
    if alpha_start is None and not a0 > 0:
        raise CsqlError(f"the init {init.ref} has alpha {a0:g}; give `alpha_start` (> 0)")
    loop = {"warmup_steps": 0, "learning_starts": FINETUNE_LEARNING_STARTS, **(train_overrides or {})}
    cfg, tcfg = build_configs(spec, get_algo("sql"), steps, seed, a0 if a0 > 0 else None, overrides, loop)
    cfg = replace(cfg, hidden=tuple(init.policy.hidden), alpha=a0)  # alpha(0); the schedule below anneals it
    if "gamma" not in keys:  # the init's Q is in its own discount's units
        cfg = replace(cfg, gamma=init.policy.gamma)
    init.policy.gamma = cfg.gamma
    k = default_anneal_steps(tcfg.steps, tcfg.learning_starts, tcfg.updates_per_step) if anneal_steps is None \
        else anneal_steps
    schedule = Schedule(a0, float(alpha_final), int(k), noise_samples, noise_samples_final)
    validate_schedule(schedule)
    return FinetunePlan(task, spec, init, cfg, tcfg, schedule, device)


def build_learner(plan: FinetunePlan) -> FinetuneLearner:
    """The soft Q learner over the init's networks (its target Q a copy of the init's Q)."""
    return FinetuneLearner(plan.init.policy, plan.cfg, plan.device, plan.tcfg.seed, plan.schedule)


def run_finetune(plan: FinetunePlan, progress=None, checkpoint: str | Path | None = None,
                 resume: str | Path | None = None, on_eval=None):
    """Train with the shared replay loop (same progress, evaluation, curve and checkpoints as ``csql train``).

    Returns ``training.algos.TrainOutput``; the replay starts empty (a resumed run: the checkpoint's).
    A checkpoint records the init's weights hash and the schedule, so resuming with another init
    or schedule is refused (``training.loop._load_checkpoint`` compares the metadata).
    """
    learner = build_learner(plan)
    meta = {"task": plan.task, "algo": "sql-finetune", "seed": plan.tcfg.seed, "config": asdict(plan.cfg),
            "loop": loop_meta(plan.tcfg), "init": plan.init.parent.get("weights_sha256") or plan.init.ref,
            "schedule": plan.schedule.card()}
    task = plan.task
    return train_replay_learner(learner, plan.spec, plan.cfg, plan.tcfg, lambda: make_env(task), progress,
                                checkpoint, resume, meta, on_eval)


def finetuned_card(plan: FinetunePlan, out, command: str) -> dict:
    """The ``finetuned`` card: a trained card plus ``parents`` (the init, with hashes) and ``finetune``."""
    card = trained_card(plan.spec, make_env(plan.task), out, "sql", command, kind="finetuned")
    card["parents"] = [plan.init.parent]
    card["finetune"] = {
        **plan.schedule.card(),
        "init": plan.init.parent,
        "conversion": plan.init.notes,
        "loop": {"warmup_steps": plan.tcfg.warmup_steps, "learning_starts": plan.tcfg.learning_starts,
                 "replay": "starts empty"},
        "noise_scale": out.policy.noise_scale,
    }
    return card


def default_entry_name(task: str) -> str:
    """``<task>-finetuned`` (made a valid entry name)."""
    return entry_name_for_task(f"{task}-finetuned")


def init_arrays_equal(a: nn.Module, b: nn.Module) -> bool:
    """Whether two modules hold identical tensors (used to show a run started from the init)."""
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k].cpu(), sb[k].cpu()) for k in sa)

