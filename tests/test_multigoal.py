import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import composable_sql.tasks  # noqa: F401  (registers csql/<name>)
from composable_sql.errors import CsqlError
from composable_sql.tasks import get_task, make_env
from composable_sql.tasks.multigoal import MultiGoalEnv


def test_multigoal_passes_check_env_and_is_made_by_name():
    check_env(MultiGoalEnv(), skip_render_check=True)
    env = gym.make("csql/multigoal")
    obs, _ = env.reset(seed=0)
    assert obs.shape == (2,) and obs.dtype == np.float32


def test_multigoal_reward_follows_reference_constants():
    env = MultiGoalEnv()
    env.reset(seed=0)
    env.pos = np.array([1.0, 0.5])
    _, r, term, trunc, info = env.step(np.array([0.5, -0.5]))
    # s' = (1.5, 0); nearest goal (5, 0): squared distance 12.25; action cost 30 * 0.5
    assert r == pytest.approx(-30 * 0.5 - 12.25)
    assert not term and not trunc and info["goal"] == -1
    env.pos = np.array([4.5, 0.0])
    _, r, term, _, info = env.step(np.array([0.3, 0.0]))
    assert term and info["goal"] == 0 and info["success"]
    assert r == pytest.approx(-30 * 0.09 - 0.04 + 10)
    assert sum(info["reward_terms"].values()) == pytest.approx(r)


def test_multigoal_horizon_truncates_and_does_not_terminate():
    env = make_env("multigoal")
    env.reset(seed=1)
    flags = [env.step(np.zeros(2))[2:4] for _ in range(30)]
    assert not any(term for term, _ in flags)
    assert [trunc for _, trunc in flags] == [False] * 29 + [True]


def test_multigoal_seeding_reproduces_starts():
    env = make_env("multigoal")
    a, _ = env.reset(seed=5)
    b, _ = env.reset(seed=5)
    c, _ = env.reset(seed=6)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_unknown_task_lists_known_ones():
    with pytest.raises(CsqlError, match="known tasks: .*multigoal"):
        get_task("no-such-task")
