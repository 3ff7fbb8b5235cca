"""Run ``csql ARGS...`` and SIGKILL it at a chosen point (for tests/test_crash_safety.py; not a test module).

    python -m tests.crash_runner POINT N ARGS...

POINT, where the process kills itself (no cleanup, no ``finally``, exactly as ``kill -9``):

- ``checkpoint-write``: in the N-th checkpoint write, after half of the file's bytes are on disk;
- ``registry-save``: in the N-th registry save, after the weights of the entry are written, before its card;
- ``step``: at the N-th environment step stored in the replay (mid-run, between checkpoints).

Only the ``csql`` process is patched; the code under test runs unchanged otherwise.
"""

from __future__ import annotations

import io
import os
import signal
import sys


def _die() -> None:
    sys.stdout.flush()
    sys.stderr.flush()
    os.kill(os.getpid(), signal.SIGKILL)


def _nth(n: int):
    calls = {"n": 0}

    def hit() -> bool:
        calls["n"] += 1
        return calls["n"] == n

    return hit


def _patch(point: str, n: int) -> None:
    hit = _nth(n)
    if point == "checkpoint-write":
        import torch

        import composable_sql.training.loop as training

        real_save = torch.save

        def save(obj, f, *args, **kwargs):
            if not (hasattr(f, "write") and ".tmp-" in str(getattr(f, "name", ""))) or not hit():
                return real_save(obj, f, *args, **kwargs)
            buf = io.BytesIO()
            real_save(obj, buf, *args, **kwargs)
            f.write(buf.getvalue()[: len(buf.getvalue()) // 2])
            f.flush()
            os.fsync(f.fileno())
            _die()

        training.torch.save = save  # the torch module: every torch.save of this process (only checkpoints here)
    elif point == "registry-save":
        import composable_sql.storage.policy_folder as policy_folder

        real_file = policy_folder.save_file

        def save_file(tensors, path, *args, **kwargs):
            real_file(tensors, path, *args, **kwargs)
            if str(path).endswith(policy_folder.WEIGHTS_FILE) and hit():
                _die()

        policy_folder.save_file = save_file
    elif point == "step":
        from composable_sql.learners.replay import ReplayBuffer

        real_add = ReplayBuffer.add

        def add(self, *args, **kwargs):
            if hit():
                _die()
            return real_add(self, *args, **kwargs)

        ReplayBuffer.add = add
    else:
        raise SystemExit(f"unknown kill point {point!r}")


def main() -> None:
    point, n, *args = sys.argv[1:]
    _patch(point, int(n))
    from composable_sql.cli.main import main as csql

    sys.argv = ["csql", *args]
    csql()


if __name__ == "__main__":
    main()
