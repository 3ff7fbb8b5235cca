"""Every task is a well-behaved gymnasium env (issue 38): gymnasium's ``check_env`` with its warnings as errors,
the first reset unseeded, on every registered task (``gymnasium.make("csql/<name>")``) and on a combined task of
every family (``gymnasium.make("csql/combined", tasks="a+b")``); combined tasks under gymnasium's wrappers, vector envs
and pickling."""

from __future__ import annotations

import copy
import multiprocessing
import pickle
import warnings
from functools import partial

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.wrappers import NormalizeObservation, RecordEpisodeStatistics, TimeLimit

from composable_sql.errors import CsqlError
from composable_sql.tasks import get_task, make_env, task_names
from composable_sql.tasks.catalog import COMBINED_ID
from tests.helpers import UNBOUNDED_WARNING

CHEAP_PREFIXES = ("multigoal", "point-", "maze-")
"""Tasks without a MuJoCo scene: built in milliseconds. The others are marked ``slow``."""

COMBINED = {
    "arm": "reach-left+avoid-obstacle",
    "point": "point-reach-left+point-avoid-disc",
    "multigoal": "multigoal+multigoal",  # multigoal's start differs from the point tasks': only itself shares it
    "maze": "maze-two-routes+maze-two-routes-blocked",
    "metaworld": "mw-reach-left+mw-reach-left",  # the goal is observed, so only a variant and itself share dynamics
    "swimmer": "swimmer-finish+swimmer-finish",
    "ant": "ant-umaze+ant-umaze",
}
"""A combined task of every family the combined resolver accepts (constituents with equal observations)."""


def _cheap(name: str) -> bool:
    return all(part.startswith(CHEAP_PREFIXES) for part in name.split("+"))


def _param(name: str, label: str | None = None):
    return pytest.param(name, id=label or name, marks=() if _cheap(name) else pytest.mark.slow)


def _unbounded(space: gym.Space) -> bool:
    return isinstance(space, gym.spaces.Box) and not (np.isfinite(space.low).all() and np.isfinite(space.high).all())


def _check(env: gym.Env) -> None:
    """Fresh ``env``: an unseeded first reset, then check_env, every warning an error (but UNBOUNDED_WARNING on an
    unbounded observation space, which is what that warning says)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        if _unbounded(env.observation_space):
            warnings.filterwarnings("ignore", message=UNBOUNDED_WARNING)
        obs, info = env.reset()
        assert obs in env.observation_space and isinstance(info, dict)
        check_env(env, skip_render_check=True)


def _same_reset_twice(env: gym.Env, seed: int = 11) -> None:
    a, _ = env.reset(seed=seed)
    b, _ = env.reset(seed=seed)
    np.testing.assert_array_equal(a, b)
    c, _ = env.reset()  # unseeded after seeded: the same draw both times
    env.reset(seed=seed)
    d, _ = env.reset()
    np.testing.assert_array_equal(c, d)


@pytest.mark.parametrize("name", [_param(n) for n in task_names()])
def test_every_registered_task_passes_check_env_with_warnings_as_errors(name):
    env = gym.make(f"csql/{name}").unwrapped  # its spec set: check_env also asserts seeded-reset determinism
    assert env.spec is not None and not env.spec.nondeterministic
    _check(env)
    _same_reset_twice(env)
    env.close()


@pytest.mark.parametrize("name", [_param(n, f) for f, n in COMBINED.items()])
def test_a_combined_task_of_every_family_passes_check_env_with_warnings_as_errors(name):
    # gymnasium ids cannot hold '+': every combined task is csql/combined, named by its tasks argument
    env = gym.make(COMBINED_ID, tasks=name).unwrapped  # its spec set: check_env asserts reset determinism, close()
    assert (env.spec.id, env.spec.kwargs, env.spec.nondeterministic) == (COMBINED_ID, {"tasks": name}, False)
    _check(env)
    _same_reset_twice(env)
    env.close()


@pytest.mark.parametrize("name", [COMBINED["point"], COMBINED["maze"]])
def test_gymnasium_make_of_a_combined_task_is_make_env_with_its_horizon(name):
    made, ours = gym.make(COMBINED_ID, tasks=name), make_env(name)
    horizon = get_task(name).horizon
    assert made.spec.max_episode_steps == horizon and horizon == min(get_task(p).horizon for p in name.split("+"))
    made.reset()  # unseeded first, as user code does
    for env in (made, ours):
        env.reset(seed=2)
        env.action_space.seed(0)
    steps, terminated, truncated = 0, False, False
    while not (terminated or truncated):
        a = made.action_space.sample()
        (obs, rew, terminated, truncated, _), (obs2, *rest) = (env.step(a) for env in (made, ours))
        np.testing.assert_array_equal(obs, obs2)
        assert [rew, terminated, truncated] == rest[:3]
        steps += 1
    assert (truncated and steps == horizon) or (terminated and steps <= horizon)


@pytest.mark.parametrize("kwargs, message", [
    ({"tasks": "multigoal"}, "tasks names two or more tasks joined by \"+\" (got 'multigoal'); a single task is "
                             "csql/<name>"),
    ({}, "(got '')"),
    ({"tasks": "multigoal+point-reach-left"}, "'multigoal' and 'point-reach-left' do not share dynamics"),
    ({"tasks": "nope+multigoal"}, "unknown task 'nope'"),
])
def test_gymnasium_make_of_a_bad_combination_is_a_one_line_csql_error(kwargs, message):
    with pytest.raises(CsqlError) as err:
        gym.make(COMBINED_ID, **kwargs).reset()
    assert message in str(err.value) and len(str(err.value).splitlines()) == 1


@pytest.mark.parametrize("name", [COMBINED["point"], COMBINED["maze"]])
def test_a_seeded_combined_reset_is_each_constituents_reset_with_that_seed(name):
    obs, _ = make_env(name).reset(seed=5)
    for part in name.split("+"):
        np.testing.assert_array_equal(obs, make_env(part).reset(seed=5)[0])


def test_tasks_that_do_not_share_dynamics_are_still_refused_on_an_unseeded_reset():
    with pytest.raises(CsqlError, match="'multigoal' and 'point-reach-left' do not share dynamics"):
        make_env("multigoal+point-reach-left").reset()


def test_unseeded_resets_draw_new_starts():
    env = make_env(COMBINED["point"])
    starts = {tuple(env.reset()[0]) for _ in range(5)}
    assert len(starts) == 5


def _episode_under_wrappers(name: str, horizon: int = 4) -> None:
    env = RecordEpisodeStatistics(TimeLimit(make_env(name), max_episode_steps=horizon))
    if isinstance(env.observation_space, gym.spaces.Box):
        env = NormalizeObservation(env)
    env.reset()
    env.action_space.seed(0)
    t = 0
    for t in range(horizon):  # noqa: B007 - t is the episode's last step
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert obs in env.observation_space or isinstance(env, NormalizeObservation)
        if terminated or truncated:
            break
    assert terminated or (truncated and t == horizon - 1)
    assert info["episode"]["l"] == t + 1 and np.isfinite(info["episode"]["r"])
    env.close()


@pytest.mark.parametrize("name", [_param(n, f) for f, n in COMBINED.items() if f in ("point", "maze", "arm")])
def test_combined_tasks_run_under_gymnasium_wrappers(name):
    _episode_under_wrappers(name)


def _vector_rollout(vec: gym.vector.VectorEnv, steps: int = 6) -> np.ndarray:
    obs, _ = vec.reset()  # unseeded
    assert len(obs) == 2
    vec.reset(seed=3)
    vec.action_space.seed(0)
    rows = []
    for _ in range(steps):
        obs, reward, terminated, truncated, info = vec.step(vec.action_space.sample())
        assert reward.shape == (2,) and np.isfinite(reward).all() and "parts" in info
        rows.append(np.asarray(obs, np.float64))
    vec.close()
    return np.stack(rows)


@pytest.mark.parametrize("name", [_param(n, f) for f, n in COMBINED.items() if f in ("point", "maze", "arm")])
def test_combined_tasks_in_a_sync_vector_env_of_two(name):
    _vector_rollout(gym.vector.SyncVectorEnv([partial(make_env, name)] * 2))


@pytest.mark.parametrize("name", [COMBINED["point"], COMBINED["maze"]])
def test_combined_tasks_in_an_async_vector_env_of_two_match_the_sync_one(name):
    sync = _vector_rollout(gym.vector.SyncVectorEnv([partial(make_env, name)] * 2))
    asynchronous = _vector_rollout(gym.vector.AsyncVectorEnv([partial(make_env, name)] * 2))
    np.testing.assert_array_equal(sync, asynchronous)


def _roundtrip_obs(env: gym.Env) -> tuple[np.ndarray, np.ndarray]:
    """(obs of env, obs of its pickled copy) after an unseeded reset and two equal steps of each."""
    env.reset(seed=4)
    copy = pickle.loads(pickle.dumps(env))
    action = env.action_space.sample()
    out = []
    for e in (env, copy):
        e.reset()
        e.step(action)
        out.append(np.asarray(e.step(action)[0], np.float64))
    return out[0], out[1]


@pytest.mark.parametrize("name", [_param(n, f) for f, n in COMBINED.items() if f in ("point", "maze", "arm")])
def test_a_combined_task_pickles_and_its_copy_draws_the_same_starts(name):
    a, b = _roundtrip_obs(make_env(name))
    np.testing.assert_array_equal(a, b)


def _reset_in_child(blob: bytes, queue) -> None:
    env = pickle.loads(blob)
    queue.put(np.asarray(env.reset(seed=9)[0]).tolist())


def test_a_pickled_combined_task_resets_in_a_fresh_subprocess():
    name = COMBINED["point"]
    ctx = multiprocessing.get_context("spawn")  # a fresh interpreter: nothing of this one's registry is inherited
    queue = ctx.Queue()
    proc = ctx.Process(target=_reset_in_child, args=(pickle.dumps(make_env(name)), queue))
    proc.start()
    got = queue.get(timeout=120)
    proc.join(timeout=60)
    assert proc.exitcode == 0
    np.testing.assert_allclose(got, make_env(name).reset(seed=9)[0])


def test_a_deep_copy_of_a_combined_task_keeps_its_episode():
    env = make_env(COMBINED["point"])
    env.reset(seed=1)
    env.step(np.array([0.5, 0.5], np.float32))
    twin = copy.deepcopy(env)  # unlike a pickle (a fresh env), the copy continues the episode
    action = np.array([0.2, -0.3], np.float32)
    np.testing.assert_array_equal(env.step(action)[0], twin.step(action)[0])
