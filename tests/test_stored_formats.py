"""Files csql wrote before the package was split into subpackages still load and act as they did then.

``tests/golden/stored`` holds a registry (SQL, soft-Q, soft-DQN, a composed continuous and a composed tabular entry),
a ``.pt`` export and a training checkpoint, all written by the earlier layout (``tests/golden/make_stored.py`` says
how); ``expected.json`` holds the actions each entry took then.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from tests.golden.make_stored import ENTRIES, HERE, actions

EXPECTED = json.loads((HERE / "expected.json").read_text())


@pytest.fixture(scope="module")
def registry(tmp_path_factory) -> Path:
    """A copy of the stored registry (nothing is written into the repository's)."""
    path = tmp_path_factory.mktemp("stored") / "registry"
    shutil.copytree(HERE / "registry", path)
    return path


@pytest.mark.parametrize("ref", ENTRIES)
def test_an_entry_written_before_the_move_loads_and_acts_as_then(registry, ref):
    from composable_sql.storage.registry import Registry

    policy, card = Registry(registry).load(ref)
    want = EXPECTED[ref]
    assert card["policy_class"] == want["policy_class"]
    np.testing.assert_allclose(actions(policy, want["task"]), want["actions"], rtol=0, atol=1e-6)


def test_the_stored_registry_verifies(registry):
    from composable_sql.storage.registry import Registry

    checks = Registry(registry).verify()
    assert len(checks) == len(ENTRIES) and all(ok for _, ok, _ in checks), checks


def test_a_pt_export_written_before_the_move_imports_and_acts_as_its_entry():
    from composable_sql.storage.pt_file import policy_from_pt

    policy, card, *_ = policy_from_pt(HERE / "point-reach-left.pt")
    assert card["task"] == "point-reach-left"
    np.testing.assert_allclose(actions(policy, "point-reach-left"), EXPECTED["point-reach-left@1"]["actions"],
                               rtol=0, atol=1e-6)


def test_a_checkpoint_written_before_the_move_resumes(tmp_path):
    from composable_sql.training.algos import train_on_task

    ck = tmp_path / "checkpoint.pt"
    shutil.copy2(HERE / "checkpoint.pt", ck)
    sets = ["hidden=16,16", "state_sample=64"]
    out = train_on_task("point-reach-left", "sql", 400, 0, None, sets, {"eval_every": 300, "eval_episodes": 1},
                        resume=ck)
    assert out.result.steps == 400
    assert [row["step"] for row in out.result.curve] == [300, 400]  # the stored evaluation at 300, a new one at 400
