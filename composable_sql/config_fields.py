"""Config dataclasses <-> the CLI: field docstrings and ``key=value`` overrides."""

from __future__ import annotations

import ast
import dataclasses
import inspect
import math
import textwrap
import typing

from composable_sql.errors import CsqlError

REMOVED_FIELDS: dict[str, dict[str, object]] = {
    "sql": {
        "value_proposal": "uniform", "bandwidth_floor": 1e-3, "squash_correction": True, "grad_clip": 0.0,
        "twin_q": False, "alpha_final": 0.0, "alpha_anneal_steps": 0, "alpha_anneal_start": 0,
        "alpha_target_spread": 0.0, "alpha_lr": 3e-4, "n_step_correction": "none", "flat_weight": 0.0,
        "flat_actions": 16,
    },
    "soft-dqn": {"fourier": 4, "grad_clip": 10.0},
}
"""Learner config fields that were removed (issue 36: no task default and no documented recipe used them; git keeps
them), per algo, with the value every run now behaves as. A stored card or checkpoint that names one at this value
loads as if the field were absent; at any other value it is refused (``check_removed_fields``)."""
REMOVED_ALGOS = {"sql-finetune": "sql"}
"""Checkpoint ``algo`` names whose learner config is another algo's."""
CONFIG_ALGOS = {"SQLConfig": "sql", "SoftDQNConfig": "soft-dqn"}
"""The algo of each learner config class that lost fields (for an override of a removed field)."""
REMOVED_IN = "removed in issue 36"


def check_removed_fields(algo: str, config: dict, what: str) -> dict:
    """``config`` (a stored learner config) without those removed fields of ``algo`` that hold the value runs now
    behave as; a one-line CsqlError naming the first one that holds another value (``what``: "card", "checkpoint")."""
    removed = REMOVED_FIELDS.get(REMOVED_ALGOS.get(algo, algo), {})
    for key in sorted(set(config) & set(removed)):
        value, default = config[key], removed[key]
        # JSON may give 0 for 0.0 (equal), but true is not 1
        if value != default or isinstance(value, bool) != isinstance(default, bool):
            then = "retrain" if what == "card" else "start the run afresh"
            raise CsqlError(f"{what} config field {key}={value!r} is no longer supported ({REMOVED_IN}); {then}")
    return {k: v for k, v in config.items() if k not in removed}


def field_docs(cls: type) -> dict[str, str]:
    """The docstring written under each field of a dataclass (CleanRL style)."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs: dict[str, str] = {}
    for node, nxt in zip(body, body[1:], strict=False):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(nxt, ast.Expr)
            and isinstance(nxt.value, ast.Constant)
            and isinstance(nxt.value.value, str)
        ):
            docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def set_key(item: str) -> str:
    """The config field a ``key=value`` override names: its key, stripped, ``-`` as ``_`` (``"n-step = 3"``:
    ``n_step``); the whole item when it has no ``=``."""
    return item.split("=", 1)[0].strip().replace("-", "_")


def split_set(item: str) -> tuple[str, str]:
    """A ``key=value`` override as (``set_key``, the value as written, stripped); a CsqlError (field ``set``) for one
    that is not a printable ``key=value`` with a key."""
    if "=" not in item or not item.isprintable():  # a line break or control character: one line, quoted
        raise CsqlError(f"expects one printable key=value, got {item!r}", field="set")
    key, value = set_key(item), item.split("=", 1)[1].strip()
    if not key:
        raise CsqlError(f"expects key=value, got {item!r}", field="set")
    return key, value


def _coerce(value: str, typ, key: str):
    origin = typing.get_origin(typ)
    try:
        if typ is bool:
            low = value.lower()
            if low not in ("1", "0", "true", "false", "yes", "no"):
                raise ValueError
            return low in ("1", "true", "yes")
        if origin is tuple:
            (inner, *_) = typing.get_args(typ)
            try:
                return tuple(inner(v) for v in value.replace(" ", "").split(",") if v)
            except ValueError:
                raise CsqlError(f"{key}={value}: expected comma-separated {inner.__name__} values, "
                                f"e.g. {key}=256,256", field="set") from None
        if typ in (int, float, str):
            return typ(value)
    except ValueError:
        raise CsqlError(f"{key}={value}: expected {getattr(typ, '__name__', typ)}", field="set") from None
    raise CsqlError(f"{key}: this field cannot be set from a key=value string", field="set")


def apply_overrides(cfg, pairs: dict[str, object] | None = None, strings: list[str] | None = None,
                    other_fields: typing.Iterable[str] = ()):
    """A copy of ``cfg`` with ``pairs`` (typed) and ``strings`` ("key=value") applied (errors: field ``set``).

    ``other_fields``: names accepted elsewhere (the loop's), listed in the unknown-field message too.
    """
    hints = typing.get_type_hints(type(cfg))
    names = [f.name for f in dataclasses.fields(cfg)]
    updates = dict(pairs or {})
    for item in strings or []:
        key, value = split_set(item)
        if key not in names:
            if key in REMOVED_FIELDS.get(CONFIG_ALGOS.get(type(cfg).__name__, ""), {}):
                raise CsqlError(f"{key}: this option was {REMOVED_IN} (no default or recipe used it; git "
                                "keeps it)", field="set")
            more = sorted(other_fields)
            also = f"; loop fields: {', '.join(more)}" if more else ""
            raise CsqlError(f"{key}: unknown field; fields are {', '.join(names)}{also}", field="set")
        updates[key] = _coerce(value, hints[key], key)
    return dataclasses.replace(cfg, **updates)


POSITIVE_INTS = ("batch_size", "replay_size", "value_particles", "target_update_interval", "updates_per_step",
                 "eval_episodes", "n_step")
NONNEGATIVE_INTS = ("n_step_decay_steps", "warmup_steps", "learning_starts", "eval_every", "checkpoint_every",
                    "state_sample", "seed")
POSITIVE_FLOATS = ("qf_lr", "sampler_lr", "actor_lr", "lr")
UNIT_INTERVAL = ("target_tau", "tau")  # (0, 1]


def _violation(key: str, value) -> str | None:
    """What a learner or loop field's value must be, where ``value`` is not that; None where it is fine."""
    if isinstance(value, float) and not math.isfinite(value):
        return "finite"
    rules = {
        **dict.fromkeys(POSITIVE_INTS, (lambda v: v >= 1, ">= 1")),
        **dict.fromkeys(NONNEGATIVE_INTS, (lambda v: v >= 0, ">= 0")),
        **dict.fromkeys(POSITIVE_FLOATS, (lambda v: v > 0, "> 0")),
        **dict.fromkeys(UNIT_INTERVAL, (lambda v: 0 < v <= 1, "in (0, 1]")),
        "gamma": (lambda v: 0 <= v < 1, "in [0, 1)"),
        "kernel_particles": (lambda v: v >= 2, ">= 2 (a fixed and an updated particle)"),
        "kernel_update_ratio": (lambda v: 0 < v < 1, "in (0, 1)"),
        "hidden": (lambda v: len(v) >= 1 and all(h >= 1 for h in v), "one or more positive layer sizes"),
        "epsilon": (lambda v: 0 <= v <= 1, "in [0, 1]"),
        "reward_center": (lambda v: 0 <= v <= 1, "in [0, 1] (0: off)"),
    }
    ok, want = rules.get(key, (lambda v: True, ""))
    return None if ok(value) else want


def validate_config(cfg) -> None:
    """Refuse values a learner or loop cannot run with, naming the field (one-line CsqlError)."""
    for key, value in dataclasses.asdict(cfg).items():
        if (want := _violation(key, value)) is not None:
            raise CsqlError(f"config {key}={value!r}: must be {want}")


def validate_values(values: typing.Mapping[str, object]) -> None:
    """``validate_config``'s rules on field values given as arguments (``eval_episodes=0``): a CsqlError whose
    ``field`` is the first bad one (``eval_episodes must be >= 1 (got 0)``)."""
    for key, value in values.items():
        if (want := _violation(key, value)) is not None:
            raise CsqlError(f"must be {want} (got {value!r})", field=key)
