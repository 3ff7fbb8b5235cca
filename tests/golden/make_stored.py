"""Write ``stored/expected.json``: what the files in ``stored/`` (written by csql before the package was split into
subpackages) do when loaded, so that later code can be checked to load them the same way.

    python tests/golden/make_stored.py

``stored/registry`` was made by ``csql train`` (point-reach-left and point-reach-up, SQL, 300 steps, 2x16 networks,
``--checkpoint`` for the first: ``stored/checkpoint.pt``; maze-two-routes with soft-q and soft-dqn), ``csql compose``
(the two point reaches, the two maze entries) and ``csql registry export point-reach-left`` (``stored/*.pt``).
Per entry: the actions it takes over five steps from ``reset(seed=0)``, acting with a generator seeded 0.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).parent / "stored"
ENTRIES = ["point-reach-left@1", "point-reach-up@1", "point-reach-left+point-reach-up@1", "maze-two-routes@1",
           "maze-two-routes@2", "maze-two-routes+maze-two-routes@1"]


def actions(policy, task: str, steps: int = 5) -> list:
    """The actions ``policy`` takes on ``task`` from ``reset(seed=0)`` (sampled with a generator seeded 0)."""
    from composable_sql.tasks import make_env

    env = make_env(task)
    obs, _ = env.reset(seed=0)
    gen = torch.Generator().manual_seed(0)
    out = []
    for _ in range(steps):
        a = policy.act(np.asarray(obs), gen)
        out.append(np.asarray(a, dtype=np.float64).tolist())
        obs, *_ = env.step(a)
    return out


def main() -> None:
    from composable_sql.storage.registry import Registry

    reg = Registry(HERE / "registry")
    out = {}
    for ref in ENTRIES:
        policy, card = reg.load(ref)
        task = card["task"]
        out[ref] = {"task": task, "policy_class": card["policy_class"], "actions": actions(policy, task)}
    (HERE / "expected.json").write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
