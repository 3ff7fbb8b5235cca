"""The policy registry: versioned policy folders under one root (docs/design.md, docs/registry.md).

Layout::

    <root>/
      .lock                       filelock; held only to pick a version and rename
      .tmp-<pid>-<hex>-<host>/    a save in progress: never visible as an entry
      <folder>/                   the entry name, '/' stored as '__' (mw/reach-v3 -> mw__reach-v3)
        .last_version             highest version ever given (versions are never reused)
        1/                        a policy folder (``policy_io``): card.json, weights.safetensors,
        2/                        [replay_states.safetensors]

An entry is addressed as ``name`` (its highest version) or ``name@VERSION``. The root
is, in order: an explicit ``root`` (the CLI's ``--registry DIR``), ``$CSQL_REGISTRY``,
then :func:`default_root`. A save writes the whole policy folder into a temp folder
inside the root, then, under the lock, picks the next version and renames the folder
into place, so a reader sees a complete entry or none, and two writers never share a
version. Loading verifies the schema version and every payload hash (``policy_io``).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import time
import uuid
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from filelock import FileLock, Timeout
from safetensors import SafetensorError

import composable_sql.policies as pkg
from composable_sql.errors import CsqlError, one_line
from composable_sql.seeding import random_rows
from composable_sql.storage.atomic import fsync_folder, is_leftover, temp_suffix
from composable_sql.storage.policy_folder import CARD_FILE, load_policy, read_card, save_policy
from composable_sql.storage.pt_file import export_pt, import_card, policy_from_pt

REGISTRY_SCHEMA = 1
ENV_VAR = "CSQL_REGISTRY"
LOCK_FILE = ".lock"
LAST_VERSION_FILE = ".last_version"
MAX_ENTRY_BYTES = 5_000_000
"""Default size limit of a saved entry; the replay-state sample is cut to stay under it."""
CARD_ALLOWANCE_BYTES = 200_000
"""Room kept for card.json (curves, config) when sizing the replay-state sample."""
TRANSITION_SHARE = 0.7
"""The most of an entry's sample budget its transition sample may take (the replay states get the rest)."""
TEMP_PREFIX = ".tmp-"
"""A save in progress writes the folder ``<root>/.tmp-<pid>-<hex>-<host>`` (``storage.atomic.temp_suffix``)."""
STALE_TEMP_S = 24 * 3600
"""Temp folders older than this (left by killed saves) are swept on the next save."""

_PART = r"[A-Za-z0-9](?:[A-Za-z0-9._+-]*[A-Za-z0-9.+-])?"
_NAME_RE = re.compile(rf"{_PART}(/{_PART})*")
MAX_NAME_LEN = 120


# --------------------------------------------------------------------------- names and refs
def _is_count(text: str) -> bool:
    """ASCII digits only: str.isdigit() also holds for '²' or '①', which int() refuses."""
    return text.isascii() and text.isdigit()


def validate_name(name: str) -> str:
    """Return ``name`` if it is a valid entry name, else raise a CsqlError saying why.

    Parts of letters, digits and ``. _ + -`` (starting with a letter or digit, not
    ending with ``_``) joined by ``/``; ``__`` is reserved (it stands for ``/`` on
    disk, which keeps the mapping reversible) and ``@`` separates the version.
    """
    if not isinstance(name, str) or not _NAME_RE.fullmatch(name) or "__" in name or len(name) > MAX_NAME_LEN:
        raise CsqlError(
            f"invalid entry name {name!r}: use letters, digits and . _ + - (parts joined by /, "
            f"e.g. mw/reach-v3 or reach-left+avoid-obstacle; no '__', no '@', at most {MAX_NAME_LEN} characters)"
        )
    return name


def name_to_folder(name: str) -> str:
    """The folder of an entry name: ``mw/reach-v3`` -> ``mw__reach-v3``."""
    return validate_name(name).replace("/", "__")


def folder_to_name(folder: str) -> str:
    """The entry name of a folder: ``mw__reach-v3`` -> ``mw/reach-v3``."""
    return folder.replace("__", "/")


def parse_ref(ref: str) -> tuple[str, int | None]:
    """``"name"`` -> (name, None) (the latest version); ``"name@3"`` -> (name, 3)."""
    name, sep, ver = str(ref).partition("@")
    validate_name(name)
    if not sep or ver == "latest":
        return name, None
    if not _is_count(ver) or int(ver) < 1 or str(int(ver)) != ver:
        raise CsqlError(f"invalid version in {ref!r}: write name@N with N = 1, 2, ... (or name for the latest)")
    return name, int(ver)


def is_ref(text: str) -> bool:
    """Whether ``text`` is a syntactically valid ``name`` or ``name@version``."""
    try:
        parse_ref(text)
    except CsqlError:
        return False
    return True


def entry_name_for_task(task: str) -> str:
    """The default entry name of a policy trained on ``task``: the task name itself.

    Task names that are not valid entry names (``maze:path/to/file.txt``) become one:
    ``maze-file``.
    """
    if is_ref(task) and "@" not in task:
        return task
    if task.startswith("maze:"):
        task = "maze-" + Path(task[len("maze:"):]).stem
    cleaned = re.sub(r"[^A-Za-z0-9._+/-]+", "-", task).replace("__", "_").strip("/")
    cleaned = "/".join(p.strip("._+-") for p in cleaned.split("/") if p.strip("._+-"))
    return validate_name(cleaned[:MAX_NAME_LEN] or "policy")


# --------------------------------------------------------------------------- the root
def default_root() -> Path:
    """The default store: ``policies/`` of the source checkout, else a per-user folder.

    When the ``composable_sql.policies`` package is a folder of a source checkout (a
    ``pyproject.toml`` beside it, e.g. an editable install) and writable, that folder
    is the store; otherwise ``$XDG_DATA_HOME/csql/policies`` (default
    ``~/.local/share/csql/policies``).
    """
    folder = Path(pkg.__file__).resolve().parent
    if (folder.parent / "pyproject.toml").is_file() and os.access(folder, os.W_OK):
        return folder
    data = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(data) / "csql" / "policies"


def resolve_root(root: str | Path | None = None) -> Path:
    """The registry root: ``root`` if given, else ``$CSQL_REGISTRY``, else :func:`default_root`."""
    if root is not None and str(root) != "":
        return Path(root).expanduser()
    env = os.environ.get(ENV_VAR)
    if env:
        return Path(env).expanduser()
    return default_root()


# --------------------------------------------------------------------------- the registry
class Entry(NamedTuple):
    """A saved entry; unpacks as ``name, version, path``."""

    name: str
    version: int
    path: Path

    @property
    def ref(self) -> str:
        return f"{self.name}@{self.version}"


class Registry:
    """Versioned policy folders under ``root`` (see the module docstring for the layout).

    Reading never creates or locks anything, so a read-only registry (a committed
    golden one) can be listed, verified and loaded.
    """

    def __init__(
        self, root: str | Path | None = None, max_entry_bytes: int | None = MAX_ENTRY_BYTES, lock_timeout: float = 60.0
    ):
        self.root = resolve_root(root)
        self.max_entry_bytes = max_entry_bytes
        self.lock_timeout = lock_timeout

    def __repr__(self) -> str:
        return f"Registry({str(self.root)!r})"

    # ---- paths
    def _name_dir(self, name: str) -> Path:
        return self.root / name_to_folder(name)

    def path(self, name: str, version: int) -> Path:
        """The folder of ``name@version`` (whether or not it exists)."""
        return self._name_dir(name) / str(version)

    def names(self) -> list[str]:
        """Entry names with at least one version, sorted."""
        if not self.root.is_dir():
            return []
        out = []
        for d in self.root.iterdir():
            if d.name.startswith(".") or not d.is_dir() or not is_ref(folder_to_name(d.name)):
                continue
            if self._versions_in(d):
                out.append(folder_to_name(d.name))
        return sorted(out)

    def versions(self, name: str) -> list[int]:
        """The versions of ``name``, ascending ([] when there are none)."""
        return self._versions_in(self._name_dir(name))

    @staticmethod
    def _versions_in(d: Path) -> list[int]:
        if not d.is_dir():
            return []
        return sorted(int(v.name) for v in d.iterdir() if _is_count(v.name) and v.name[0] != "0" and v.is_dir())

    def entries(self) -> list[Entry]:
        """Every entry, by name then version."""
        return [Entry(n, v, self.path(n, v)) for n in self.names() for v in self.versions(n)]

    # ---- writing
    def check_can_save(self, name: str) -> None:
        """Raise (before any work) if a new version of ``name`` could not be saved: its folder, or the
        folder's ``.last_version`` marker, is something other than what the registry writes there."""
        d = self._name_dir(validate_name(name))
        if d.exists() and not d.is_dir():
            raise CsqlError(f"{d} is a file, so no entry {name!r} can be saved there; choose another name")
        marker = d / LAST_VERSION_FILE
        if marker.exists() and not marker.is_file():
            raise CsqlError(f"{marker} is not a file (the registry keeps the last version number there); "
                            f"move it away to save {name!r}")

    def _lock(self) -> FileLock:
        return FileLock(str(self.root / LOCK_FILE), timeout=self.lock_timeout)

    def save(
        self,
        name: str,
        policy: torch.nn.Module,
        card: dict,
        replay_states: np.ndarray | None = None,
        transitions: dict[str, np.ndarray] | None = None,
    ) -> Entry:
        """Save ``policy`` as the next version of ``name``; returns (name, version, path).

        The card gains ``name``, ``version`` and ``registry_schema`` (``policy_io`` adds
        the schema version, policy class/spec, code version and payload hashes). The
        replay-state sample is cut (keeping its first rows, already a random sample)
        so that the entry stays under ``max_entry_bytes``; the card's
        ``replay_state_sample`` then says how many rows were kept. ``transitions`` (optional
        obs/act/next_obs/terminated arrays, for the composition bounds) is stored as a second
        payload (``storage.policy_folder.TRANSITIONS_FILE``); its size counts against the limit first, and it
        is itself cut to a random ``TRANSITION_SHARE`` of what the limit leaves (a composed entry's
        union of its parents' samples can be larger than either), recorded as ``replay_transition_sample``.
        """
        self.check_can_save(name)
        transitions, transition_note = self._bounded_transitions(policy, transitions)
        states, sample_note = self._bounded_states(policy, replay_states, _nbytes(transitions))
        meta = ("name", "version", "registry_schema", "policy_module", "replay_state_sample",
                "replay_transition_sample")
        full = {"name": name, "version": None, **{k: v for k, v in card.items() if k not in meta}}
        full["registry_schema"] = REGISTRY_SCHEMA
        full["policy_module"] = type(policy).__module__
        if sample_note:
            full["replay_state_sample"] = sample_note
        if transition_note:
            full["replay_transition_sample"] = transition_note
        tmp = self.root / f"{TEMP_PREFIX}{temp_suffix()}"
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            save_policy(tmp, policy, full, states, transitions=transitions)
            try:
                with self._lock():
                    version = self._next_version(name)
                    _set_card_version(tmp, version)
                    target = self.path(name, version)
                    target.parent.mkdir(exist_ok=True)
                    os.rename(tmp, target)
                    try:
                        _write_marker(target.parent / LAST_VERSION_FILE, version)
                    except OSError:
                        os.rename(target, tmp)  # no entry without its marker (a later save would reuse the version)
                        raise
                    fsync_folder(target.parent)  # the rename and the marker survive a power cut
                    self._sweep_stale()
            except Timeout:
                raise CsqlError(
                    f"registry {self.root} is locked by another process (waited {self.lock_timeout:g} s "
                    f"for {self.root / LOCK_FILE})"
                ) from None
        except (OSError, SafetensorError) as e:  # a full disk, a read-only root: nothing is stored, the temp goes
            raise CsqlError(f"could not save {name!r} in the registry {self.root} ({_io_reason(e)}); "
                            "nothing was stored") from None
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
        return Entry(name, version, target)

    def _next_version(self, name: str) -> int:
        d = self._name_dir(name)
        last = 0
        marker = d / LAST_VERSION_FILE
        if marker.is_file():
            text = marker.read_text().strip()
            last = int(text) if _is_count(text) else 0
        return max([last, *self._versions_in(d)]) + 1

    def _payload_budget(self, policy: torch.nn.Module) -> int:
        """Bytes an entry may spend on its samples: the limit less the card allowance and the weights."""
        weight_bytes = sum(t.numel() * t.element_size() for t in policy.state_dict().values())
        return self.max_entry_bytes - CARD_ALLOWANCE_BYTES - weight_bytes

    def _bounded_transitions(
        self, policy: torch.nn.Module, transitions: dict[str, np.ndarray] | None
    ) -> tuple[dict[str, np.ndarray] | None, dict]:
        """At most ``TRANSITION_SHARE`` of the payload budget: a random subset of rows (order kept), else as is."""
        if transitions is None or self.max_entry_bytes is None or not len(transitions["obs"]):
            return transitions, {}
        rows = len(transitions["obs"])
        keep = max(0, int(self._payload_budget(policy) * TRANSITION_SHARE) // max(_nbytes(transitions) // rows, 1))
        if keep >= rows:
            return transitions, {}
        note = {"kept": int(keep), "offered": int(rows), "max_entry_bytes": int(self.max_entry_bytes)}
        return (random_rows(transitions, keep, seed=0) if keep else None), note

    def _bounded_states(
        self, policy: torch.nn.Module, states: np.ndarray | None, other_bytes: int = 0
    ) -> tuple[np.ndarray | None, dict]:
        if states is None or self.max_entry_bytes is None:
            return states, {}
        states = np.asarray(states)
        if len(states) == 0:
            return states, {}
        row_bytes = max(states[0].nbytes, 1)
        keep = max(0, (self._payload_budget(policy) - other_bytes) // row_bytes)
        if keep >= len(states):
            return states, {}
        note = {"kept": int(keep), "offered": int(len(states)), "max_entry_bytes": int(self.max_entry_bytes)}
        return (states[:keep] if keep else None), note

    def _sweep_stale(self) -> None:
        """Remove temp folders left by killed saves (called under the lock): at once when the save's process, on
        this machine, is gone (``composable_sql.storage.atomic``); after STALE_TEMP_S otherwise."""
        now = time.time()
        for d in self.root.iterdir():
            if d.name.startswith(".") and (".tmp-" in d.name or d.name.startswith(".rm-")) and d.is_dir():
                try:
                    # ..tmp-<suffix>.tmp-...: policy_io's own temp of a save killed inside save_policy
                    dead = is_leftover(d, TEMP_PREFIX, now) or is_leftover(d, "." + TEMP_PREFIX, now)
                    if dead or now - d.stat().st_mtime > STALE_TEMP_S:
                        shutil.rmtree(d, ignore_errors=True)
                except OSError:
                    pass

    def remove(self, ref: str) -> Entry:
        """Delete ``name@version`` (a bare name is refused: it would be every version)."""
        name, version = parse_ref(ref)
        if version is None:
            have = ", ".join(map(str, self.versions(name))) or "none"
            raise CsqlError(f"refusing to remove {name!r} without a version: write {name}@VERSION (versions: {have})")
        path = self.resolve(f"{name}@{version}")
        try:
            with self._lock():
                trash = self.root / f".rm-{uuid.uuid4().hex[:12]}"
                os.rename(path, trash)
        except Timeout:
            raise CsqlError(f"registry {self.root} is locked by another process; try again") from None
        shutil.rmtree(trash, ignore_errors=True)
        return Entry(name, version, path)

    # ---- reading
    def resolve(self, ref: str) -> Path:
        """The folder of ``name`` (its highest version) or ``name@version``."""
        name, version = parse_ref(ref)
        versions = self.versions(name)
        if not versions:
            raise CsqlError(f"no entry named {name!r} in the registry {self.root}{self._known_hint()}")
        if version is None:
            version = versions[-1]
        elif version not in versions:
            have = ", ".join(map(str, versions))
            raise CsqlError(f"{name} has no version {version} in the registry {self.root} (versions: {have})")
        return self.path(name, version)

    def _known_hint(self) -> str:
        names = self.names()
        if not names:
            return " (the registry is empty)"
        shown = ", ".join(names[:8]) + (", ..." if len(names) > 8 else "")
        return f" (entries: {shown})"

    def load(self, ref: str, device: str = "cpu") -> tuple[torch.nn.Module, dict]:
        """The policy and card of ``ref``, after checking the schema and every payload hash."""
        path = self.resolve(ref)
        return load_policy(path, device)

    def show(self, ref: str) -> dict:
        """The card of ``ref`` (not hash-checked; see :meth:`verify`)."""
        path = self.resolve(ref)
        card = read_card(path)
        name, _ = parse_ref(ref)
        card.setdefault("name", name)
        if card.get("version") is None:
            card["version"] = int(path.name)
        return card

    def list(self) -> list[dict]:
        """One row per entry: ref, name, version, kind, task, algo, alpha, created, size_bytes, path.

        An entry whose card cannot be read is listed with an ``error`` field, never skipped.
        """
        rows = []
        for e in self.entries():
            row: dict = {"ref": e.ref, "name": e.name, "version": e.version}
            try:
                card = read_card(e.path)
                row.update({k: card.get(k) for k in ("kind", "task", "algo", "alpha", "created")})
                if row["alpha"] is None:
                    row["alpha"] = (card.get("policy_spec") or {}).get("alpha")
                row["parents"] = card.get("parents") or []
            except CsqlError as err:
                row["error"] = str(err)
            row["size_bytes"] = folder_size(e.path)
            row["path"] = str(e.path)
            rows.append(row)
        return rows

    def verify(self, ref: str | None = None) -> list[tuple[str, bool, str]]:
        """Check entries: schema, payload hashes, weights against the card, name/version.

        ``ref`` None: every entry; a bare name: all its versions; ``name@v``: that one.
        Returns one ``(ref, ok, message)`` per entry checked.
        """
        if ref is None:
            targets = self.entries()
        else:
            name, version = parse_ref(ref)
            if version is None:
                self.resolve(name)  # a clear error for an unknown name
                targets = [Entry(name, v, self.path(name, v)) for v in self.versions(name)]
            else:
                targets = [Entry(name, version, self.resolve(ref))]
        out = []
        for e in targets:
            try:
                _, card = load_policy(e.path)
                if card.get("name", e.name) != e.name or card.get("version", e.version) not in (e.version, None):
                    raise CsqlError(
                        f"{e.path}: the card says {card.get('name')}@{card.get('version')} but the folder is {e.ref}"
                    )
                out.append((e.ref, True, "ok"))
            except CsqlError as err:
                out.append((e.ref, False, str(err)))
            except Exception as err:  # noqa: BLE001 - one broken entry must not stop the report on the others
                out.append((e.ref, False, f"{type(err).__name__}: {one_line(err)}"))
        return out

    # ---- single-file exchange
    def export(self, ref: str, file: str | Path, overwrite: bool = False) -> Path:
        """Write ``ref`` as one ``.pt`` file of plain tensors and strings (see ``policy_pt``)."""
        return export_pt(self.resolve(ref), file, overwrite=overwrite)

    def import_(self, file: str | Path, name: str | None = None) -> Entry:
        """Add a ``.pt`` export as a new entry (named ``name``, else as it was exported).

        The file is read with ``torch.load(weights_only=True)`` only and checked in full
        (keys, types, card, weight hashes, weights against the card) before anything is
        written; a refusal leaves the registry untouched.
        """
        policy, card, states, transitions = policy_from_pt(file)
        target = validate_name(name) if name else (card.get("name") or entry_name_for_task(str(card.get("task", ""))))
        return self.save(validate_name(target), policy, import_card(card, Path(file)), states, transitions)


def load_any(
    ref_or_file: str | Path, registry: Registry | str | Path | None = None, device: str = "cpu"
) -> tuple[torch.nn.Module, dict]:
    """Load a policy from a policy folder, a ``.pt`` export, or a registry ref (in that order).

    An existing folder is a policy folder; an existing ``*.pt`` file is an export (read
    with ``weights_only=True``); anything else is looked up as ``name`` or ``name@v`` in
    ``registry`` (a Registry, a root, or None for the default root).
    """
    text = str(ref_or_file)
    p = Path(text).expanduser()
    if p.is_dir():
        if not (p / CARD_FILE).is_file() and is_ref(text):
            reg = registry if isinstance(registry, Registry) else Registry(registry)
            versions = reg.versions(parse_ref(text)[0])
            if versions:  # a stray folder of the entry's name here would otherwise hide the entry
                raise CsqlError(f"{p} is a folder here but not a policy folder (no {CARD_FILE}); for the registry "
                                f"entry write {parse_ref(text)[0]}@{versions[-1]} (its latest version)")
        return load_policy(p, device)
    if p.is_file():
        if p.suffix != ".pt":
            raise CsqlError(f"{p} is a file but not a .pt export; give a policy folder, a .pt file or a registry entry")
        policy, card, _, _ = policy_from_pt(p)
        return policy.to(device).eval(), card
    if not is_ref(text):
        if p.suffix == ".pt":
            raise CsqlError(f"no .pt file at {p}")
        if "@" in text and "/" not in text and "." not in text.rpartition("@")[2]:
            parse_ref(text)  # raises its own message: a malformed name@version
        raise CsqlError(f"no policy folder at {p}")
    reg = registry if isinstance(registry, Registry) else Registry(registry)
    name, _ = parse_ref(text)
    if not reg.versions(name):
        raise CsqlError(f"no policy folder at {p}, and no entry named {name!r} in the registry {reg.root}")
    return reg.load(text, device)


# --------------------------------------------------------------------------- helpers
def _nbytes(arrays: dict[str, np.ndarray] | None) -> int:
    return 0 if arrays is None else int(sum(np.asarray(a).nbytes for a in arrays.values()))


def folder_size(path: Path) -> int:
    """Bytes of the regular files directly in ``path``."""
    return sum(f.stat().st_size for f in path.iterdir() if f.is_file())


def _io_reason(err: BaseException) -> str:
    """An I/O error in a few words: 'No space left on device', 'Read-only file system: /path', ..."""
    if isinstance(err, OSError) and err.strerror:
        return f"{err.strerror}: {err.filename}" if err.filename else err.strerror
    return f"{type(err).__name__}: {one_line(err)}"


def _write_marker(marker: Path, version: int) -> None:
    """``.last_version`` replaced atomically (a full disk leaves the old number, never an empty file)."""
    tmp = marker.with_name(f"{marker.name}.tmp-{uuid.uuid4().hex[:12]}")
    try:
        with open(tmp, "w") as f:
            f.write(f"{version}\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, marker)
    finally:
        tmp.unlink(missing_ok=True)


def _set_card_version(folder: Path, version: int) -> None:
    """Write the chosen version into a not-yet-visible entry's card (card.json is not hashed)."""
    card_path = folder / CARD_FILE
    card = json.loads(card_path.read_text())
    card["version"] = version
    tmp = folder / f".{CARD_FILE}.tmp"
    with open(tmp, "w") as f:
        f.write(json.dumps(card, indent=2))
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, card_path)
