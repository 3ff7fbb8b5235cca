"""The CLI's own flag checks (--threads; --seed's is the library's ``seeding.check_seed``); path checks are the
library's (``storage.paths``)."""

from __future__ import annotations

from composable_sql.errors import CsqlError
from composable_sql.runtime import max_threads
from composable_sql.seeding import check_seed

__all__ = ["check_seed", "check_threads"]  # check_seed: the library's (field ``seed``; cli_errors names --seed)


def check_threads(n: int) -> None:
    """--threads N: 0 (torch's default) up to ``max_threads()``; sets torch's intra-op threads."""
    if not 0 <= n <= max_threads():
        raise CsqlError(f"--threads must be between 0 (torch's default) and {max_threads()} (got {n})")
    if n:
        import torch

        torch.set_num_threads(n)
