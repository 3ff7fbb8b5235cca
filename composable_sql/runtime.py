"""Where a run executes: how many CPU threads torch may be given."""

from __future__ import annotations

import os


def max_threads() -> int:
    """More torch threads than this is a typo, not a setting (torch crashes on very large counts)."""
    return max(64, 4 * (os.cpu_count() or 1))
