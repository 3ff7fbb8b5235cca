"""Write ``expected_actions.json`` for the golden entry (run once, after making the entry).

    python tests/golden/make_expected.py

Fixed observations and fixed sampler noise xi (stored in the file, so the test does
not depend on any RNG) -> the sampler's actions, the xi = 0 actions and Q(s, a).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from composable_sql.storage.registry import Registry

HERE = Path(__file__).parent
REF = "golden-multigoal@1"
OBS = [[0.0, 0.0], [-2.5, 0.0], [2.5, 2.5], [5.0, 0.0], [-1.0, 3.0], [6.5, -6.5]]


def expected(policy, obs: np.ndarray, xi: np.ndarray) -> dict:
    """Actions for the given noise, deterministic actions and Q values, as lists."""
    with torch.no_grad():
        o = torch.as_tensor(obs, dtype=torch.float32)
        actions = policy.sampler(o, torch.as_tensor(xi, dtype=torch.float32))
        q = policy.q_value(o, actions)
    return {
        "actions": actions.numpy().tolist(),
        "deterministic_actions": policy.act(obs, deterministic=True).tolist(),
        "q_values": q.numpy().tolist(),
    }


def main() -> None:
    policy, card = Registry(HERE / "registry").load(REF)
    obs = np.asarray(OBS, np.float32)
    xi = np.random.default_rng(0).standard_normal((len(obs), card["policy_spec"]["act_dim"])).astype(np.float32)
    out = {"ref": REF, "observations": obs.tolist(), "noise": xi.tolist(), **expected(policy, obs, xi)}
    (HERE / "expected_actions.json").write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
