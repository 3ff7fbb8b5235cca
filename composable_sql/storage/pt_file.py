"""A policy as one ``.pt`` file of plain tensors and strings (export / import).

The file is ``torch.save`` of a dict, readable with ``torch.load(path, weights_only=True)``::

    {
        "csql_export": 1,                       # format version (int)
        "card": "<card.json as a JSON string>",  # the entry's full card
        "weights": {"q.net.0.weight": Tensor, ...},  # the policy's state_dict
        "replay_states": Tensor [N, obs_dim],   # optional: the bounded replay-state sample
        "replay_transitions": {"obs": Tensor, "act": ..., "next_obs": ..., "terminated": ...},  # optional
    }

Reading uses ``weights_only=True`` only, so a file carrying a pickled object is refused
before any of it runs; every key and type is checked, and the weights (and states) must
hash to the sha256 the card records for their safetensors files (the serialisation is
deterministic), so an altered file is caught too.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import uuid
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file
from safetensors.torch import save as safetensors_bytes

from composable_sql.errors import CsqlError
from composable_sql.storage.policy_folder import (
    SCHEMA_VERSION,
    STATES_FILE,
    TRANSITIONS_FILE,
    WEIGHTS_FILE,
    already_exists,
    check_card_fits_policy,
    check_replay_arrays,
    policy_builder,
    verify_policy,
)

PT_FORMAT = 1
REQUIRED_KEYS = ("csql_export", "card", "weights")
OPTIONAL_KEYS = ("replay_states", "replay_transitions")
# card fields that policy_io / the registry write again on import
DERIVED_FIELDS = (
    "schema_version", "policy_class", "policy_spec", "code_version", "created", "files",
    "name", "version", "registry_schema", "policy_module", "imported_from",
)


def export_pt(folder: str | Path, file: str | Path, overwrite: bool = False) -> Path:
    """Write the policy folder ``folder`` (hash-checked first) as one ``.pt`` file; atomic."""
    folder, file = Path(folder), Path(file)
    if file.suffix != ".pt":
        raise CsqlError(f"an export file must end in .pt (got {file})")
    if file.exists() and not overwrite:
        raise already_exists(file, "file")
    card = verify_policy(folder)
    blob: dict = {"csql_export": PT_FORMAT, "card": json.dumps(card), "weights": load_file(folder / WEIGHTS_FILE)}
    if (folder / STATES_FILE).is_file():
        blob["replay_states"] = load_file(folder / STATES_FILE)["obs"]
    if (folder / TRANSITIONS_FILE).is_file():
        blob["replay_transitions"] = load_file(folder / TRANSITIONS_FILE)
    file.parent.mkdir(parents=True, exist_ok=True)
    tmp = file.with_name(f".{file.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    try:
        torch.save(blob, tmp)
        os.replace(tmp, file)
    finally:
        if tmp.exists():
            tmp.unlink()
    return file


def read_pt(file: str | Path) -> tuple[dict, dict[str, torch.Tensor], torch.Tensor | None, dict | None]:
    """(card, weights, replay_states, replay_transitions) of an export (None where absent), or a CsqlError.

    Only ``torch.load(weights_only=True)``: anything that needs unpickling an object is
    refused without running it.
    """
    file = Path(file)
    if not file.is_file():
        raise CsqlError(f"no .pt file at {file}")
    try:
        obj = torch.load(file, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any failure here means: not a plain-tensor file
        text = re.sub(r"\x1b\[[0-9;]*m", "", str(e)).strip()  # torch colours its advice
        first = (text.splitlines() or [type(e).__name__])[0].split(". ")[0].rstrip(".")
        why = re.search(r"WeightsUnpickler error:\s*([^\n]+)", text)  # torch's reason, after its advice
        if why:
            first += ": " + why.group(1).strip().split(". ")[0].rstrip(".")
        first = first[:200] if len(first) > 8 else f"{type(e).__name__} {first}".strip()  # KeyError '105' for text
        raise CsqlError(
            f"{file} refused: torch.load(weights_only=True) cannot read it, so it is not a plain-tensor "
            f"csql export (csql never unpickles objects): {first}"
        ) from None
    what = f"{file} is not a csql policy export"
    if not isinstance(obj, dict):
        raise CsqlError(f"{what}: it holds a {type(obj).__name__}, not a dict")
    missing = [k for k in REQUIRED_KEYS if k not in obj]
    if missing:
        raise CsqlError(f"{what}: missing key(s) {', '.join(missing)} (expected {', '.join(REQUIRED_KEYS)})")
    extra = sorted(str(k) for k in obj if k not in REQUIRED_KEYS + OPTIONAL_KEYS)
    if extra:
        raise CsqlError(f"{what}: unexpected key(s) {', '.join(extra)}")
    if type(obj["csql_export"]) is not int or obj["csql_export"] != PT_FORMAT:
        raise CsqlError(f"{what}: format {obj['csql_export']!r}, expected {PT_FORMAT}")
    if not isinstance(obj["card"], str):
        raise CsqlError(f"{what}: 'card' must be a JSON string")
    weights, transitions = obj["weights"], obj.get("replay_transitions")
    for key, value in (("weights", weights), ("replay_transitions", transitions)):
        if key in obj and not _tensor_dict(value):
            raise CsqlError(f"{what}: {key!r} must be a non-empty dict of name -> tensor")
    states = obj.get("replay_states")
    if states is not None and not isinstance(states, torch.Tensor):
        raise CsqlError(f"{what}: 'replay_states' must be a tensor")
    try:
        card = json.loads(obj["card"])
    except json.JSONDecodeError as e:
        raise CsqlError(f"{what}: its card is not valid JSON ({e.msg})") from None
    if not isinstance(card, dict) or card.get("schema_version") != SCHEMA_VERSION:
        got = card.get("schema_version") if isinstance(card, dict) else None
        raise CsqlError(f"{file}: card schema_version {got!r}, expected {SCHEMA_VERSION}")
    files = card.get("files") or {}
    _check_hash(file, WEIGHTS_FILE, weights, files.get(WEIGHTS_FILE))
    if states is not None:
        _check_hash(file, STATES_FILE, {"obs": states}, files.get(STATES_FILE))
    if transitions is not None:
        _check_hash(file, TRANSITIONS_FILE, transitions, files.get(TRANSITIONS_FILE))
    check_replay_arrays(file, card.get("policy_spec"), states=states, transitions=transitions)
    return card, weights, states, transitions


def _tensor_dict(value) -> bool:
    return isinstance(value, dict) and bool(value) and all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in value.items()
    )


def _check_hash(file: Path, payload: str, tensors: dict, digest: str | None) -> None:
    if digest is None:
        raise CsqlError(f"{file}: the card records no sha256 for {payload}")
    got = hashlib.sha256(safetensors_bytes({k: v.contiguous() for k, v in tensors.items()})).hexdigest()
    if got != digest:
        raise CsqlError(f"{file}: {payload} is corrupt (its sha256 does not match the card)")


def build_policy(card: dict, weights: dict[str, torch.Tensor], where: str | Path) -> torch.nn.Module:
    """Rebuild the policy class named on the card and load ``weights`` strictly."""
    builder = policy_builder(str(card.get("policy_class", "")))
    if builder is None:
        raise CsqlError(f"{where}: unknown policy class {card.get('policy_class')!r}")
    try:
        policy = builder(dict(card["policy_spec"]))
        policy.load_state_dict(weights, strict=True)
    except (RuntimeError, KeyError, TypeError, ValueError) as e:
        raise CsqlError(f"{where}: weights do not match the card ({str(e).splitlines()[0]})") from None

    check_card_fits_policy(card, policy, where)
    return policy.eval()


def policy_from_pt(file: str | Path) -> tuple[torch.nn.Module, dict, np.ndarray | None, dict | None]:
    """(policy on cpu, card, replay states, replay transitions) from an export, fully checked.

    The samples are numpy (states [N, S]; transitions a dict of arrays), None where absent.
    """
    card, weights, states, transitions = read_pt(file)
    policy = build_policy(card, weights, file)
    trans = None if transitions is None else {k: v.numpy() for k, v in transitions.items()}
    return policy, card, (None if states is None else states.numpy()), trans


def import_card(card: dict, file: Path) -> dict:
    """The card to save for an imported export: its fields, plus where it came from."""
    base = {k: v for k, v in card.items() if k not in DERIVED_FIELDS}
    base["imported_from"] = {
        "file": file.name,
        "ref": f"{card.get('name')}@{card.get('version')}" if card.get("name") else None,
        "created": card.get("created"),
        "code_version": card.get("code_version"),
        "previous": card.get("imported_from"),
    }
    return base
