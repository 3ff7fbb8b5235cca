"""Meta-World v3 tasks by name (mw/<task>): spaces, seeding, truncation, errors, CLI."""

import json
import warnings

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from typer.testing import CliRunner

from composable_sql.cli.main import app
from composable_sql.errors import CsqlError
from composable_sql.tasks import get_task, make_env
from tests.helpers import UNBOUNDED_WARNING

ACTIONS = np.random.default_rng(0).uniform(-1, 1, (40, 4)).astype(np.float32)


def trajectory(name: str, seed: int) -> np.ndarray:
    env = make_env(name)
    obs, _ = env.reset(seed=seed)
    return np.array([obs] + [env.step(a)[0] for a in ACTIONS])


@pytest.mark.parametrize("name", ["mw/reach-v3", "mw/push-v3"])
def test_metaworld_task_passes_check_env(name):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any other check_env warning fails the test
        # unbounded Box warnings: the Sawyer state has no bounds
        warnings.filterwarnings("ignore", message=UNBOUNDED_WARNING)
        check_env(make_env(name).unwrapped, skip_render_check=True)


def test_metaworld_reset_seed_reproduces_the_episode_and_picks_the_goal():
    a, b, c = trajectory("mw/reach-v3", 3), trajectory("mw/reach-v3", 3), trajectory("mw/reach-v3", 4)
    assert a.dtype == np.float32 and a.shape == (41, 39)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a[0, 36:39], c[0, 36:39])  # another seed, another goal (observable)


def test_metaworld_horizon_truncates_and_never_terminates():
    env = make_env("mw/reach-v3")
    env.reset(seed=1)
    flags = [env.step(ACTIONS[i % len(ACTIONS)])[2:5] for i in range(500)]
    assert not any(term for term, _, _ in flags)
    assert [trunc for _, trunc, _ in flags] == [False] * 499 + [True]
    info = flags[-1][2]
    assert isinstance(info["success"], bool) and set(info["reward_terms"]) == {"reward"}


def test_unknown_metaworld_task_lists_the_known_ones():
    with pytest.raises(CsqlError, match="unknown Meta-World task 'nope-v3'; known: .*reach-v3"):
        get_task("mw/nope-v3")


def test_cli_trains_and_evaluates_on_a_metaworld_task(tmp_path):
    runner = CliRunner()
    out = tmp_path / "mw"
    res = runner.invoke(app, [
        "train", "--task", "mw/reach-v3", "--steps", "120", "--out", str(out), "--quiet", "--eval-episodes", "1",
        "--set", "hidden=16,16", "--set", "batch_size=16", "--set", "kernel_particles=4", "--set",
        "value_particles=4", "--set", "learning_starts=60", "--set", "warmup_steps=60",
    ])
    assert res.exit_code == 0, res.output
    card = json.loads((out / "card.json").read_text())
    assert card["task"] == "mw/reach-v3" and card["observation_space"]["shape"] == [39]
    res = runner.invoke(app, ["eval", str(out), "--task", "mw/push-v3", "--episodes", "1", "--json"])
    assert res.exit_code == 0, res.output  # one policy's spaces fit every Meta-World task
    assert json.loads(res.stdout)["mean_length"] == 500
