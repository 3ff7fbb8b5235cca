"""Checks of output paths before any work starts: a registry root, a new file, a writable place; each fails with one
line that names what was given (``name``: the argument or field, as the CsqlError's ``field``; the CLI shows its flag
for it)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from composable_sql.errors import CsqlError


def check_registry_root(registry: Path | None, write: bool = False):
    """The Registry of ``registry`` (else $CSQL_REGISTRY, else the default store), refused now if it
    is a file, or (``write``) if a new entry could not be written there."""
    # deferred: loads torch; this module imports without it
    from composable_sql.storage.registry import ENV_VAR, Registry

    reg = Registry(registry)
    name = "registry" if registry is not None else (f"${ENV_VAR}" if os.environ.get(ENV_VAR) else "registry root")
    if reg.root.exists() and not reg.root.is_dir():
        raise CsqlError(f"{reg.root} is a file, not a registry folder", field=name)
    if write:
        check_writable(reg.root, name, folder=True)
    return reg


def check_new_file(path: Path, name: str, overwrite: bool) -> None:
    """An output file that exists is replaced only with ``overwrite`` (nothing stored is lost by a typo)."""
    path = Path(path)
    if path.is_dir():
        raise CsqlError(f"{path} is a folder; give a file name", field=name)
    if path.exists() and not overwrite:
        # deferred: loads torch; this module imports without it
        from composable_sql.storage.policy_folder import already_exists

        raise already_exists(path, name)
    check_writable(path, name)


def check_writable(path: Path, name: str, folder: bool = False) -> None:
    """The output ``path`` can be created now (checked before a run, not after it).

    Missing parent folders are fine (the writers create them); the nearest existing ancestor
    must be a folder we can write to, nothing in the way may be a file, and no enclosing folder may be a
    registry or a policy folder (``storage.policy_folder.check_not_inside_stored``).
    ``folder``: ``path`` itself is a folder to create or fill (a registry root, a policy folder).
    """
    path = Path(path)  # as the writers will open it (they do not expand ~)
    # deferred: loads torch; this module imports without it
    from composable_sql.storage.policy_folder import check_not_inside_stored

    check_not_inside_stored(path, name)
    if folder and path.exists() and not path.is_dir():
        raise CsqlError(f"{path} is a file, not a folder", field=name)
    parent = path.absolute() if folder and path.is_dir() else path.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise CsqlError(f"{path}: {parent} is a file, not a folder", field=name)
    try:
        with tempfile.NamedTemporaryFile(dir=parent, prefix=".write-test-"):
            pass
    except OSError as e:
        raise CsqlError(f"{path}: cannot write to {parent}/ ({e.strerror or e})", field=name) from None
