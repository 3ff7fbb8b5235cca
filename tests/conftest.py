import os

import pytest
import torch

# Small, fixed thread count: tests are many tiny ops, and two test processes (or a
# test and a benchmark) each spinning two OpenMP threads on two cores slow down a lot.
torch.set_num_threads(int(os.environ.get("CSQL_TEST_THREADS", "1")))


@pytest.fixture
def tmp_policy_dir(tmp_path):
    return tmp_path / "policy"


@pytest.fixture(autouse=True, scope="session")
def _isolated_registry(tmp_path_factory):
    """Tests never write into the checkout's policies/ store: the default registry is a temp folder."""
    patch = pytest.MonkeyPatch()
    patch.setenv("CSQL_REGISTRY", str(tmp_path_factory.mktemp("registry")))
    yield
    patch.undo()
