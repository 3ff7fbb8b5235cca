"""Crash-safe writes: temp names unique to a process, fsync, and sweeping what killed writers left.

A writer puts its bytes in a temp file or folder named ``<prefix><pid>-<hex>-<host>``, fsyncs it, renames it over
the target (atomic) and fsyncs the folder, so a kill at any moment leaves the previous target whole. The temp a
killed writer leaves behind is removed by the next writer: at once when its process (on this machine) is gone,
after ``STALE_S`` when it came from another machine (a shared folder: its pid says nothing here).
"""

from __future__ import annotations

import os
import re
import socket
import time
import uuid
from pathlib import Path

STALE_S = 24 * 3600
"""A temp of another machine's writer (or of unknown origin) is removed only after this long."""


def host_tag() -> str:
    """This machine's name, reduced to letters and digits (no '-' or '.': they end the temp name's fields)."""
    return re.sub(r"[^A-Za-z0-9]", "", socket.gethostname())[:40] or "host"


def temp_suffix() -> str:
    """``<pid>-<hex>-<host>``: unique to this process and write."""
    return f"{os.getpid()}-{uuid.uuid4().hex[:12]}-{host_tag()}"


def pid_alive(pid: int) -> bool:
    """Whether a process ``pid`` runs on this machine (one of another user counts as running)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True
    return True


_SUFFIX_RE = re.compile(r"([0-9]+)-[0-9a-f]{12}-([A-Za-z0-9]+)")


def left_by_dead_writer(suffix: str) -> bool:
    """Whether the temp named ``<prefix><suffix>`` was left by a process of this machine that is gone (``suffix``
    starts with ``<pid>-<hex>-<host>``; what follows, a nested writer's own temp suffix, is ignored)."""
    m = _SUFFIX_RE.match(suffix)
    if m is None or m.group(2) != host_tag():
        return False
    pid = int(m.group(1))
    return pid != os.getpid() and not pid_alive(pid)


def is_leftover(path: Path, prefix: str, now: float | None = None) -> bool:
    """Whether ``path`` (named ``<prefix>...``) is a temp a killed writer left: its process is gone, or it is stale."""
    if not path.name.startswith(prefix):
        return False
    if left_by_dead_writer(path.name[len(prefix):]):
        return True
    try:
        return (now if now is not None else time.time()) - path.stat().st_mtime > STALE_S
    except OSError:
        return False


def fsync_folder(folder: Path) -> None:
    """fsync a folder, so that a rename in it survives a power cut (a no-op where the platform cannot)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
