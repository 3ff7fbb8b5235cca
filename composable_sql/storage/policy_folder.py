"""A policy as a folder: ``card.json`` + ``weights.safetensors`` (+ replay-state sample).

The card (JSON) says what the policy is: schema version, kind, algo, task and reward
terms, alpha, gamma, spaces, network spec, config, command, code version, seed,
metrics and curve, parents, and the sha256 of each payload file. Loading never
unpickles anything: safetensors and JSON only, and every hash is checked.
Writes are atomic: a temp folder renamed into place.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import math
import os
import platform
import shutil
import subprocess
import time
import uuid
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from composable_sql import __version__
from composable_sql.config_fields import check_removed_fields
from composable_sql.errors import CsqlError, one_line
from composable_sql.models.discrete_policies import CoordQPolicy, TabularPolicy
from composable_sql.models.energy_policy import EnergyPolicy

SCHEMA_VERSION = 1
CARD_FILE = "card.json"
WEIGHTS_FILE = "weights.safetensors"
STATES_FILE = "replay_states.safetensors"
TRANSITIONS_FILE = "replay_transitions.safetensors"
TRANSITION_KEYS = ("obs", "act", "next_obs", "terminated")
"""The optional bounded transition sample (s, a, s', terminated), for fitted bound iteration."""

# class name on the card -> builder(spec dict) -> module with .spec() and state_dict()
POLICY_CLASSES: dict[str, Callable[[dict], torch.nn.Module]] = {
    "EnergyPolicy": lambda spec: EnergyPolicy(**spec),
    "TabularPolicy": lambda spec: TabularPolicy(**spec),
    "CoordQPolicy": lambda spec: CoordQPolicy(**spec),
}


# class name -> the module (a layer above this one) that registers it on import, so that loading needs no prior
# import; by class name, not the card's ``policy_module``, so entries saved under older module paths still load
POLICY_MODULES: dict[str, str] = {
    "ComposedPolicy": "composable_sql.composition.qsum",
    "ComposedTabularPolicy": "composable_sql.composition.qsum",
}


def register_policy_class(name: str, builder: Callable[[dict], torch.nn.Module]) -> None:
    """Let another policy type (discrete, composed) be saved and loaded in this format."""
    POLICY_CLASSES[name] = builder


def policy_builder(name: str) -> Callable[[dict], torch.nn.Module] | None:
    """The builder of the policy class ``name`` (importing its module if it is a composed one); None: unknown."""
    if name not in POLICY_CLASSES and name in POLICY_MODULES:
        importlib.import_module(POLICY_MODULES[name])
    return POLICY_CLASSES.get(name)


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def code_version() -> dict:
    """Library and system versions for the card (SB3's lesson)."""
    commit = None
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).parent,
            capture_output=True,
            text=True,
            timeout=5,
        ).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        pass
    return {
        "composable_sql": __version__,
        "git_commit": commit,
        "torch": torch.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
    }


def save_policy(
    path: str | Path,
    policy: torch.nn.Module,
    card: dict,
    replay_states: np.ndarray | None = None,
    overwrite: bool = False,
    transitions: dict[str, np.ndarray] | None = None,
) -> Path:
    """Write the policy folder atomically; return its path.

    ``card`` gets the schema version, policy class/spec, versions and file hashes
    added. An existing folder is refused unless ``overwrite`` (then replaced whole,
    never left half-written). ``transitions``: optional arrays obs [N, S], act [N, A],
    next_obs [N, S], terminated [N], written as a second payload (``TRANSITIONS_FILE``).
    """
    path = Path(path)
    check_policy_out(path, overwrite)
    check_weights(policy, "; nothing was written (training diverged: a temperature too small for float32, or a "
                          "learning rate too high?)")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        tensors = {k: v.detach().cpu().contiguous() for k, v in policy.state_dict().items()}
        save_file(tensors, tmp / WEIGHTS_FILE)
        files = {WEIGHTS_FILE: sha256_file(tmp / WEIGHTS_FILE)}
        if replay_states is not None:
            save_file({"obs": torch.as_tensor(replay_states).contiguous()}, tmp / STATES_FILE)
            files[STATES_FILE] = sha256_file(tmp / STATES_FILE)
        if transitions is not None:
            save_file(_transition_tensors(transitions), tmp / TRANSITIONS_FILE)
            files[TRANSITIONS_FILE] = sha256_file(tmp / TRANSITIONS_FILE)
        full = {
            "schema_version": SCHEMA_VERSION,
            **card,
            "policy_class": type(policy).__name__,
            "policy_spec": policy.spec(),
            "code_version": code_version(),
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "files": files,
        }
        # Python's JSON (space bounds may be +-Infinity, which the card format keeps; see strict_json for output)
        (tmp / CARD_FILE).write_text(json.dumps(full, indent=2, sort_keys=False, default=_json))
        _fsync_dir(tmp)
        if path.exists():
            old = path.parent / f".{path.name}.old-{uuid.uuid4().hex[:8]}"
            os.rename(path, old)
            os.rename(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return path


def check_weights(policy: torch.nn.Module, then: str = "") -> None:
    """Every float weight is finite, except that the tables named in ``policy.may_hold_neg_inf`` (tabular Q
    tables: -inf marks an action that can never be worth taking) may hold -inf; raise naming the tensor."""
    neg_inf_ok = set(getattr(policy, "may_hold_neg_inf", ()))
    for name, value in policy.state_dict().items():
        if not torch.is_floating_point(value):
            continue
        if bool(torch.isnan(value).any()):
            raise CsqlError(f"the policy holds NaN weights ({name}){then}")
        bad = torch.isposinf(value) if name in neg_inf_ok else torch.isinf(value)
        if bool(bad.any()):
            raise CsqlError(f"the policy holds infinite weights ({name}){then}")


LAST_VERSION_MARK = ".last_version"
"""``storage.registry.LAST_VERSION_FILE`` (the registry imports this module): a registry name folder holds it."""


def stored_folder_around(path: str | Path, root_too: bool = True) -> str | None:
    """What stored folder writing ``path`` would put a file into, or None: a registry (an enclosing folder is an
    entry name folder, holding .last_version, or the nearest existing one is a registry root, holding name
    folders; ``root_too``: checked) or a policy folder (an enclosing folder holds card.json)."""
    parents = Path(path).absolute().parents
    for folder in parents:
        if (folder / LAST_VERSION_MARK).is_file():
            return f"inside the registry entries in {folder}"
    for folder in parents:
        if (folder / CARD_FILE).is_file():
            return f"inside the policy folder {folder}"
    nearest = next((folder for folder in parents if folder.is_dir()), None) if root_too else None
    if nearest is not None and any((child / LAST_VERSION_MARK).is_file() for child in nearest.glob("*/")):
        return f"inside the registry root {nearest}"
    return None


def already_exists(path: Path | str, name: str) -> CsqlError:
    """The refusal of an output ``path`` (argument or field ``name``; a flag the CLI passed, such as ``-o``, as it is)
    that exists, without ``overwrite``; the CLI shows its flags for the quoted names."""
    shown = f"`{name}`" if name.isidentifier() else name
    return CsqlError(f"{path} already exists; choose another {shown} or pass `overwrite`")


def check_not_inside_stored(path: str | Path, name: str, root_too: bool = True) -> None:
    """Refuse an output path inside a registry or a policy folder: they are written by the registry and the
    policy writer only, so that a typo never overwrites or adds to what is stored (``root_too`` False: a path
    directly in a registry root is allowed, as the registry's own save folders are)."""
    where = stored_folder_around(path, root_too)
    if where:
        raise CsqlError(f"{path} is {where}; stored policies are written only by the registry and "
                        "csql's policy writer (choose a path outside it)", field=name)


def check_policy_out(path: str | Path, overwrite: bool, name: str = "out") -> None:
    """A policy folder may be written at ``path``: a new path, or (``overwrite``) an existing policy folder.

    Refused, so that a typo never deletes anything else: a file; an existing folder without ``overwrite``; a folder
    that is not a policy folder (no card), the current folder or one above it; and any path directly inside a
    registry name folder (versions are written by the registry only, and never replaced).
    """
    path = Path(path)
    check_not_inside_stored(path, name, root_too=False)  # the registry saves through here, into its root
    if not path.exists():
        return
    if not path.is_dir():
        raise CsqlError(f"{path} is a file, not a policy folder", field=name)
    if not overwrite:
        raise already_exists(path, name)
    cwd = Path.cwd().resolve()
    if path.resolve() == cwd or path.resolve() in cwd.parents:
        raise CsqlError(f"{path} is the current folder or above it; choose a new folder", field=name)
    if not (path / CARD_FILE).is_file() and any(path.iterdir()):  # an empty folder risks nothing
        raise CsqlError(f"{path} is a folder but not a policy folder (no {CARD_FILE}); `overwrite` "
                        "replaces policy folders only", field=name)


def _finite_or_none(o):
    """NaN and infinities as null (JSON has no such numbers); containers recursively."""
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, dict):
        return {k: _finite_or_none(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite_or_none(v) for v in o]
    return o


def strict_json(obj, **kwargs) -> str:
    """``json.dumps`` that writes valid JSON only (for ``--json`` output read by other tools): NaN / inf become
    null, numpy values plain numbers."""
    return json.dumps(_finite_or_none(json.loads(json.dumps(obj, default=_json))), allow_nan=False, **kwargs)


def _json(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, tuple):
        return list(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _fsync_dir(folder: Path) -> None:
    for p in folder.iterdir():
        with open(p, "rb") as f:
            os.fsync(f.fileno())


def read_card(path: str | Path) -> dict:
    """The card of a policy folder, with a clear error when it is missing or malformed."""
    path = Path(path)
    if not path.is_dir():
        raise CsqlError(f"no policy folder at {path}")
    card_path = path / CARD_FILE
    if not card_path.is_file():
        raise CsqlError(f"{path} is not a policy folder: it has no {CARD_FILE}")
    try:
        card = json.loads(card_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:  # RecursionError: absurdly nested
        raise CsqlError(f"{card_path} is not valid JSON ({e.msg if hasattr(e, 'msg') else e})") from None
    if not isinstance(card, dict) or card.get("schema_version") != SCHEMA_VERSION:
        got = card.get("schema_version") if isinstance(card, dict) else None
        raise CsqlError(f"{card_path}: schema_version {got!r}, expected {SCHEMA_VERSION}")
    return card


def verify_policy(path: str | Path) -> dict:
    """Check every payload hash on the card; return the card or raise naming the bad file."""
    path = Path(path)
    card = read_card(path)
    files = card.get("files")
    if not isinstance(files, dict) or WEIGHTS_FILE not in files:
        raise CsqlError(f"{path / CARD_FILE} lists no {WEIGHTS_FILE}")
    for name, digest in files.items():
        f = path / name
        if not f.is_file():
            raise CsqlError(f"{path}: payload {name} is missing")
        if sha256_file(f) != digest:
            raise CsqlError(f"{path}: payload {name} is corrupt (sha256 does not match the card)")
    load_replay_states(path)  # the replay payloads must also be readable and of the policy's shapes
    load_replay_transitions(path)
    return card


def load_policy(path: str | Path, device: str = "cpu") -> tuple[torch.nn.Module, dict]:
    """Rebuild the policy from its card and weights, after verifying hashes."""
    path = Path(path)
    card = verify_policy(path)
    builder = policy_builder(str(card.get("policy_class", "")))
    if builder is None:
        raise CsqlError(f"{path}: unknown policy class {card.get('policy_class')!r}")
    try:
        policy = builder(dict(card["policy_spec"]))
    except (ValueError, TypeError, KeyError, RuntimeError) as e:
        raise CsqlError(f"{path}: the card's policy_spec does not describe a policy of class "
                        f"{card.get('policy_class')} ({e})") from None
    try:
        tensors = load_file(path / WEIGHTS_FILE)
        policy.load_state_dict(tensors, strict=True)
    except (SafetensorError, RuntimeError, KeyError, TypeError) as e:
        raise CsqlError(f"{path}: weights do not match the card ({one_line(e, 300)})") from None  # keeps key names
    check_weights(policy, f" in {path / WEIGHTS_FILE}; it cannot act")
    check_card_fits_policy(card, policy, path)
    return policy.to(device).eval(), card


def _box_size(space: dict) -> int | None:
    """prod(shape) of a card's Box space, None if its shape is unreadable."""
    shape = space.get("shape")
    if isinstance(shape, list) and all(isinstance(d, int) for d in shape):
        return int(np.prod(shape)) if shape else 1
    return None


CARD_KINDS = ("trained", "finetuned", "composed", "solved")
"""What made a policy (``storage.cards.trained_card``'s kind, composition_entry, csql solve)."""


def check_card_fits_policy(card: dict, policy: torch.nn.Module, path: str | Path) -> None:
    """The card's descriptive fields agree with the policy its spec built (an edited card is caught).

    The card is not hashed (it holds the hashes), so what commands read from it is checked: alpha
    a number >= 0 (a composed card's alpha is its parents', not always its policy's, so only the
    range is checked), a Box observation/action space of the networks' sizes, the policy spec's own alpha,
    the action kind and the card's kind; and that its learner config names no removed option at a value other
    than the one runs now behave as (``config_fields.check_removed_fields``: such a policy was trained by code that
    is gone).
    """
    alpha = card.get("alpha")
    if alpha is not None and (isinstance(alpha, bool) or not isinstance(alpha, (int, float))
                              or not math.isfinite(alpha) or alpha < 0):
        raise CsqlError(f"{path}: the card's alpha {alpha!r} is not a temperature (a number >= 0)")
    for key, attr in (("observation_space", "obs_dim"), ("action_space", "act_dim")):
        space = card.get(key)
        if space is not None and not isinstance(space, dict):
            raise CsqlError(f"{path}: the card's {key.replace('_', ' ')} {space!r} is not a space description")
        if space is None or space.get("type") != "Box":
            continue
        want, size = getattr(policy, attr, None), _box_size(space)
        if isinstance(want, int) and size is not None and size != want:
            raise CsqlError(f"{path}: the card's {key.replace('_', ' ')} has {size} dimensions but the "
                            f"networks take {want}")
    spec_alpha = getattr(policy, "alpha", None)  # the temperature the policy acts with (from its spec)
    if isinstance(spec_alpha, float) and not (math.isfinite(spec_alpha) and spec_alpha >= 0):
        raise CsqlError(f"{path}: the card's policy_spec alpha {spec_alpha!r} is not a temperature (a number >= 0)")
    action = card.get("action")
    acts = "discrete" if hasattr(policy, "n_actions") else "continuous"  # discrete_policy.DiscreteEnergyPolicy
    if action is not None and action != acts:
        raise CsqlError(f"{path}: the card says {action!r} actions but its policy acts on {acts} ones")
    if card.get("kind") is not None and card["kind"] not in CARD_KINDS:
        raise CsqlError(f"{path}: the card's kind {card['kind']!r} is not one of {', '.join(CARD_KINDS)}")
    config = card.get("config")
    if isinstance(config, dict) and isinstance(config.get("learner"), dict):
        try:
            check_removed_fields(str(card.get("algo")), config["learner"], "card")
        except CsqlError as e:
            raise CsqlError(f"{path}: {e}") from None


def load_replay_states(path: str | Path) -> np.ndarray | None:
    """The bounded replay-state sample stored with a policy, or None."""
    path = Path(path)
    if not (path / STATES_FILE).is_file():
        return None
    obs = _read_payload(path, STATES_FILE, ("obs",))["obs"]
    check_replay_arrays(path, read_card(path).get("policy_spec"), states=obs)
    return obs


def _read_payload(path: Path, name: str, keys: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The arrays of a safetensors payload with exactly ``keys``, or one clear error."""
    try:
        arrays = {k: v.numpy() for k, v in load_file(path / name).items()}
    except (SafetensorError, OSError, RuntimeError, TypeError) as e:
        raise CsqlError(f"{path}: {name} is not a readable tensor file ({one_line(e, 120)})") from None
    if sorted(arrays) != sorted(keys):
        raise CsqlError(f"{path}: {name} holds {sorted(arrays)}, expected {list(keys)}")
    return arrays


def check_replay_arrays(where, spec, states=None, transitions=None) -> None:
    """Stored replay samples must be arrays of the policy's shapes: states [N, obs_dim]; transitions obs and
    next_obs [N, obs_dim], act [N, act_dim] (or [N] for discrete actions), terminated [N]. ``spec``: the card's
    policy_spec (dims are checked where it names them); ``where``: the folder or file, for the message."""
    spec = spec if isinstance(spec, dict) else {}
    obs_dim, act_dim = (spec.get(k) if isinstance(spec.get(k), int) else None for k in ("obs_dim", "act_dim"))
    if states is not None:
        obs = np.asarray(states)
        if obs.ndim != 2 or (obs_dim is not None and obs.shape[1] != obs_dim):
            raise CsqlError(f"{where}: {STATES_FILE} holds states of shape {list(obs.shape)}, "
                            f"not [N, {obs_dim or 'S'}]")
    if transitions is not None:
        t = {k: np.asarray(v) for k, v in transitions.items()}
        if sorted(t) != sorted(TRANSITION_KEYS):
            raise CsqlError(f"{where}: {TRANSITIONS_FILE} holds {sorted(t)}, expected {list(TRANSITION_KEYS)}")
        n = len(t["obs"]) if t["obs"].ndim else -1
        ok = (t["obs"].ndim == 2 and t["next_obs"].shape == t["obs"].shape and t["terminated"].shape == (n,)
              and t["act"].ndim in (1, 2) and len(t["act"]) == n
              and (obs_dim is None or t["obs"].shape[1] == obs_dim)
              and (act_dim is None or t["act"].ndim == 1 or t["act"].shape[1] == act_dim))
        if not ok:
            shapes = {k: list(v.shape) for k, v in t.items()}
            raise CsqlError(f"{where}: {TRANSITIONS_FILE} has inconsistent shapes {shapes}")


def _transition_tensors(transitions: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    missing = [k for k in TRANSITION_KEYS if k not in transitions]
    if missing:
        raise CsqlError(f"transition sample lacks {', '.join(missing)} (needs {', '.join(TRANSITION_KEYS)})")
    out = {k: torch.as_tensor(np.asarray(transitions[k])).contiguous() for k in TRANSITION_KEYS}
    n = {k: v.shape[0] for k, v in out.items()}
    if len(set(n.values())) != 1:
        raise CsqlError(f"transition sample arrays differ in length: {n}")
    return out


def load_replay_transitions(path: str | Path) -> dict[str, np.ndarray] | None:
    """The bounded transition sample (obs, act, next_obs, terminated) stored with a policy, or None."""
    path = Path(path)
    if not (path / TRANSITIONS_FILE).is_file():
        return None
    t = _read_payload(path, TRANSITIONS_FILE, TRANSITION_KEYS)
    check_replay_arrays(path, read_card(path).get("policy_spec"), transitions=t)
    return t
