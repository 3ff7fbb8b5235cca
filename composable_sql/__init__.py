"""composable-sql: maximum-entropy RL skills that can be stored, composed and transferred.

The names a script needs, importable from here (each is loaded on first use, so ``import composable_sql`` and the
CLI's start stay cheap)::

    from composable_sql import train_on_task, Registry, load_any, compose_entry, load_parent, make_env

Everything else is importable from its subpackage (``composable_sql.maxent``, ``models``, ``storage``, ``learners``,
``composition``, ``training``, ``recording``, ``figures``, ``sweep``; the tasks are ``composable_sql.tasks``).
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_EXPORTS: dict[str, str] = {
    # train a policy on a named task (what `csql train` runs), and the card `csql train` writes for it
    "train_on_task": "composable_sql.training.algos",
    "trained_card": "composable_sql.storage.cards",
    # store and load: the versioned registry; any of a policy folder, a .pt export or a registry ref
    "Registry": "composable_sql.storage.registry",
    "load_any": "composable_sql.storage.registry",
    # compose stored skills (what `csql compose` runs)
    "load_parent": "composable_sql.composition.entry",
    "compose_entry": "composable_sql.composition.entry",
    # fine-tune a stored policy on a new task (what `csql finetune` runs)
    "plan_finetune": "composable_sql.training.finetune",
    "run_finetune": "composable_sql.training.finetune",
    # tasks and evaluation
    "make_env": "composable_sql.tasks",
    "get_task": "composable_sql.tasks",
    "task_names": "composable_sql.tasks",
    "rollout": "composable_sql.evaluation",
    "summarize": "composable_sql.evaluation",
    # the one error type
    "CsqlError": "composable_sql.errors",
}
"""Curated name -> the module that defines it."""

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str) -> Any:
    """``composable_sql.<name>`` for a curated name: import its module on first use (PEP 562)."""
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'composable_sql' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later lookups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
