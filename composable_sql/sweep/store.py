"""Files of a sweep folder (``--out``): a local folder or any URI pyarrow's filesystems take (what Ray's storage uses).

Layout::

    <out>/sweep.json       the plan (every trial) and the sweep's id: a rerun must match it to resume
    <out>/tune/            Ray Tune's experiment (trial results, tune.Checkpoints, experiment state)
    <out>/results.json     every finished trial's curve, with machine, git commit and command (``csql sweep-report``)
    <out>/attempts.jsonl   each attempt of each trial: start (step), checkpoint (step), end, skip (local folders)
    <out>/registry/        the trained entries (default of --registry)
"""

from __future__ import annotations

import os
from pathlib import Path

SWEEP_FILE = "sweep.json"
RESULTS_FILE = "results.json"
ATTEMPTS_FILE = "attempts.jsonl"
EXPERIMENT = "tune"


def is_uri(out: str) -> bool:
    return "://" in out and not out.startswith("file://")


def join(out: str, name: str) -> str:
    return f"{out.rstrip('/')}/{name}" if is_uri(out) else str(Path(out) / name)


def _fs(out: str):
    import pyarrow.fs  # deferred: pyarrow's filesystems, for URI folders only

    return pyarrow.fs.FileSystem.from_uri(out)


def read_text(out: str, name: str) -> str | None:
    """The file's text, or None when there is none."""
    if not is_uri(out):
        path = Path(out) / name
        return path.read_text() if path.is_file() else None
    import pyarrow.fs  # deferred: pyarrow's filesystems, for URI folders only

    fs, base = _fs(out)
    if fs.get_file_info(f"{base}/{name}").type != pyarrow.fs.FileType.File:
        return None
    with fs.open_input_stream(f"{base}/{name}") as f:
        return f.read().decode()


def write_text(out: str, name: str, text: str) -> None:
    """Write atomically (local: a temp file renamed into place)."""
    if not is_uri(out):
        path = Path(out) / name
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(text)
        tmp.replace(path)
        return
    fs, base = _fs(out)
    fs.create_dir(base, recursive=True)
    with fs.open_output_stream(f"{base}/{name}") as f:
        f.write(text.encode())


def attempts_path(out: str) -> str | None:
    """Where trials log their attempts (local sweep folders only; on a cluster, a folder every node shares)."""
    return None if is_uri(out) else str(Path(out) / ATTEMPTS_FILE)
