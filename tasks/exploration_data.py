"""Exploration data that ships with the package: transitions a task family pre-fills its replays with.

A dataset is a pair of files in ``tasks/data/``: ``<name>.safetensors`` (obs [N, S], act [N, A], next_obs [N, S],
terminated [N], float32) and ``<name>.json`` (how it was made: task, algo, seed, env steps, command, machine, and
the sha256 of the transitions file). ``TaskSpec.default_prefill`` names the dataset a task pre-fills from by default
(``csql train``; ``--no-prefill`` turns it off). Loading reads tensors only (safetensors), never code.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from composable_sql.errors import CsqlError

DATA = Path(__file__).resolve().parent / "data"
ARM_EXPLORE = "arm-explore"
"""The arm family's dataset: every transition of 15 000 env steps of ``explore`` (``bench/arm_explore_data.py``)."""
PACKAGED_PREFIX = "packaged:"
"""How a card's ``prefill.ref`` names a packaged dataset (``packaged:arm-explore``)."""


def _paths(name: str) -> tuple[Path, Path]:
    stem = name.replace("-", "_")
    return DATA / f"{stem}.safetensors", DATA / f"{stem}.json"


def write_exploration_data(name: str, transitions: dict[str, np.ndarray], record: dict) -> Path:
    """Write dataset ``name`` (the transitions and their record, with the file's sha256); returns the tensor file."""
    from safetensors.numpy import save_file  # deferred: safetensors loads torch (this module is imported without it)

    from composable_sql.storage.policy_folder import (  # torch: imported when data are written
        TRANSITION_KEYS,
        sha256_file,
    )  # deferred: loads torch; this module imports without it

    tensors, meta = _paths(name)
    DATA.mkdir(parents=True, exist_ok=True)
    save_file({k: np.ascontiguousarray(np.asarray(transitions[k], np.float32)) for k in TRANSITION_KEYS}, tensors)
    meta.write_text(json.dumps({"name": name, "transitions": int(len(transitions["obs"])), **record,
                                "sha256": sha256_file(tensors)}, indent=1) + "\n")
    return tensors


def load_exploration_data(name: str) -> tuple[dict[str, np.ndarray], dict]:
    """(transitions, record) of packaged dataset ``name``; a missing or altered file is a CsqlError."""
    from safetensors import SafetensorError  # deferred: safetensors loads torch (this module is imported without it)
    from safetensors.numpy import load_file  # deferred: safetensors loads torch (this module is imported without it)

    from composable_sql.storage.policy_folder import TRANSITION_KEYS, sha256_file  # torch: imported when data are read

    tensors, meta = _paths(name)
    if not tensors.is_file() or not meta.is_file():
        raise CsqlError(f"the packaged exploration data {name!r} is missing ({tensors}); "
                        "reinstall csql, or make it with python bench/arm_explore_data.py")
    record = json.loads(meta.read_text())
    if sha256_file(tensors) != record.get("sha256"):
        raise CsqlError(f"the packaged exploration data {name!r} does not match its record's sha256 ({tensors})")
    try:
        data = load_file(str(tensors))
    except (SafetensorError, OSError) as e:
        raise CsqlError(f"the packaged exploration data {name!r} cannot be read ({e})") from None
    missing = [k for k in TRANSITION_KEYS if k not in data]
    if missing:
        raise CsqlError(f"the packaged exploration data {name!r} lacks {', '.join(missing)}")
    return data, record
