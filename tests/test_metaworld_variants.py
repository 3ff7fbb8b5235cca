"""mw-explore, mw-reach-left, mw-reach-point-*: spaces, seeding, ends, rewards, goals (tasks.metaworld_variants)."""

import warnings

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from composable_sql.storage.spaces import space_to_json
from composable_sql.tasks import get_task, make_env
from composable_sql.tasks.metaworld.variants import (
    LEFT_GOAL_HIGH,
    LEFT_GOAL_LOW,
    POINT_GOALS,
    WORKSPACE_HIGH,
    WORKSPACE_LOW,
    explore_terms,
    outside_distance,
)
from tests.helpers import UNBOUNDED_WARNING

TASKS = ["mw-explore", "mw-reach-left", "mw-reach-point-left", "mw-reach-point-right"]
ACTIONS = np.random.default_rng(0).uniform(-1, 1, (40, 4)).astype(np.float32)


def trajectory(name: str, seed: int) -> np.ndarray:
    env = make_env(name)
    obs, _ = env.reset(seed=seed)
    return np.array([obs] + [env.step(a)[0] for a in ACTIONS])


@pytest.mark.parametrize("name", TASKS)
def test_variant_passes_check_env(name):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any other check_env warning fails the test
        # unbounded Box warnings: the Sawyer state has no bounds
        warnings.filterwarnings("ignore", message=UNBOUNDED_WARNING)
        check_env(make_env(name).unwrapped, skip_render_check=True)


def test_variants_share_the_spaces_of_every_metaworld_task():
    mw = make_env("mw/reach-v3")  # slow to build (MT1's 50 goals): once for both variants
    for name in TASKS:
        env = make_env(name)
        assert space_to_json(env.observation_space) == space_to_json(mw.observation_space)
        assert space_to_json(env.action_space) == space_to_json(mw.action_space)


@pytest.mark.parametrize("name", TASKS)
def test_reset_seed_reproduces_the_episode_and_picks_the_goal(name):
    a, b, c = trajectory(name, 3), trajectory(name, 3), trajectory(name, 4)
    assert a.dtype == np.float32 and a.shape == (41, 39)
    np.testing.assert_array_equal(a, b)
    if name.startswith("mw-reach-point"):  # one fixed goal; another seed moves the puck only
        np.testing.assert_array_equal(a[0, 36:39], c[0, 36:39])
        assert not np.allclose(a[0, 4:7], c[0, 4:7])
    else:
        assert not np.allclose(a[0, 36:39], c[0, 36:39])  # another seed, another (observable) goal


@pytest.mark.parametrize("name", TASKS)
def test_horizon_truncates_at_500_and_never_terminates(name):
    env, spec = make_env(name), get_task(name)
    obs, _ = env.reset(seed=1)
    inner = env.unwrapped._env
    hand = np.array(inner.tcp_center, np.float64)
    flags = []
    for i in range(500):
        a = ACTIONS[i % len(ACTIONS)]
        before = hand
        obs, *rest = env.step(a)
        reward, _, _, info = rest
        # the hand (tcp, between the fingers) read from the simulation before and after the step; obs[0:3] is
        # the end-effector body, ~1 cm away from it, so it moves by nearly (not exactly) the same
        hand = np.array(inner.tcp_center, np.float64)
        assert np.linalg.norm(hand - obs[0:3]) < 0.05
        if name == "mw-explore":
            outside = np.maximum(np.maximum(WORKSPACE_LOW - hand, 0.0), hand - WORKSPACE_HIGH)
            want = {"hand_speed": 100.0 * np.linalg.norm(hand - before),
                    "outside_penalty": -100.0 * np.linalg.norm(outside)}
        else:  # Meta-World's own reach reward of the state reached
            want = {"reward": float(inner.compute_reward(a, obs)[0])}
        assert info["reward_terms"] == pytest.approx(want, rel=1e-9, abs=1e-9)
        assert sum(info["reward_terms"].values()) == pytest.approx(reward, abs=1e-9)
        flags.append((reward, *rest[1:]))
    assert not any(term for _, term, _, _ in flags)
    assert [trunc for _, _, trunc, _ in flags] == [False] * 499 + [True]
    assert all(set(info["reward_terms"]) == set(spec.reward_terms) for *_, info in flags)
    if name == "mw-explore":
        assert max(info["reward_terms"]["hand_speed"] for *_, info in flags) > 0.1  # the hand did move


def test_reach_left_goals_lie_on_the_left_and_are_observed():
    env = make_env("mw-reach-left")
    goals = []
    for seed in range(12):
        obs, _ = env.reset(seed=seed)
        goal = np.asarray(env.unwrapped._env._target_pos)
        np.testing.assert_allclose(obs[36:39], goal, atol=1e-6)
        goals.append(goal)
    goals = np.array(goals)
    assert np.all(goals >= LEFT_GOAL_LOW - 1e-9) and np.all(goals <= LEFT_GOAL_HIGH + 1e-9)
    assert goals[:, 0].max() <= -0.1 and np.ptp(goals[:, 0]) > 0.05  # left, and spread over the box


def test_reach_left_success_when_the_hand_reaches_the_goal():
    env = make_env("mw-reach-left")
    obs, _ = env.reset(seed=5)
    success = False
    for _ in range(200):  # a scripted reach: move the hand straight at the goal
        delta = obs[36:39] - obs[0:3]
        obs, reward, _, _, info = env.step(np.append(np.clip(delta * 100, -1, 1), 0.0).astype(np.float32))
        success = success or info["success"]
    assert success and reward > 5.0


@pytest.mark.parametrize("variant", sorted(POINT_GOALS))
def test_point_reach_has_one_fixed_observed_goal_that_a_scripted_reach_attains(variant):
    env = make_env(f"mw-{variant}")
    for seed in (0, 7, 123):
        obs, _ = env.reset(seed=seed)
        np.testing.assert_allclose(env.unwrapped._env._target_pos, POINT_GOALS[variant], atol=1e-9)
        np.testing.assert_allclose(obs[36:39], POINT_GOALS[variant], atol=1e-6)
    assert np.all(POINT_GOALS[variant] >= WORKSPACE_LOW) and np.all(POINT_GOALS[variant] <= WORKSPACE_HIGH)
    assert 0.2 < np.linalg.norm(POINT_GOALS[variant] - obs[0:3]) < 0.3  # ~0.23 m from the hand's start
    success, steps = False, 0
    while not success and steps < 200:  # move the hand straight at the goal
        obs, reward, _, _, info = env.step(np.append(np.clip((obs[36:39] - obs[0:3]) * 100, -1, 1), 0.0))
        success, steps = info["success"], steps + 1
    assert success and steps > 5 and reward > 5.0  # not at the goal from the start; found by moving there


def test_outside_distance_is_zero_inside_and_euclidean_outside():
    assert outside_distance(np.array([0.0, 0.6, 0.2])) == 0.0
    assert outside_distance(np.array([0.4, 0.6, 0.2])) == pytest.approx(0.1)
    assert outside_distance(np.array([0.33, 0.6, 0.39])) == pytest.approx(np.hypot(0.03, 0.04))


def test_explore_terms_pay_the_same_for_every_direction_of_motion():
    rng = np.random.default_rng(0)
    start = np.array([0.0, 0.6, 0.2])
    speeds = [explore_terms(start, start + 0.01 * d / np.linalg.norm(d))["hand_speed"] for d in rng.normal(size=(8, 3))]
    np.testing.assert_allclose(speeds, 1.0)  # 1 cm per step, whichever way


def test_explore_rewards_motion_and_penalises_leaving_the_workspace():
    env = make_env("mw-explore")
    env.reset(seed=0)
    info = env.step(np.zeros(4, np.float32))[4]
    assert info["reward_terms"]["hand_speed"] < 0.2  # standing still earns (almost) nothing
    push_x = np.array([1.0, 0.0, 0.0, 0.0], np.float32)
    speeds, penalties, xs = [], [], []
    for _ in range(60):  # mocap +1 cm per step in x: from x ~ 0 past the box edge at x = 0.3
        info = env.step(push_x)[4]
        speeds.append(info["reward_terms"]["hand_speed"])
        penalties.append(info["reward_terms"]["outside_penalty"])
        xs.append(info["hand_pos"][0])
    assert np.mean(speeds[5:25]) > 0.5  # moving at ~1 cm per step is paid ~1 per step
    assert xs[-1] > WORKSPACE_HIGH[0] + 0.1 and info["outside"]
    assert penalties[-1] == pytest.approx(-100 * outside_distance(info["hand_pos"]))
    assert penalties[-1] < -10 and all(p == 0 for p, x in zip(penalties, xs, strict=True) if x <= 0.29)


def test_a_policy_pretrained_on_mw_explore_runs_on_mw_reach_left(tmp_path):
    import json

    from typer.testing import CliRunner

    from composable_sql.cli.main import app

    runner, out = CliRunner(), tmp_path / "explore"
    res = runner.invoke(app, [
        "train", "--task", "mw-explore", "--steps", "120", "--out", str(out), "--quiet", "--eval-episodes", "1",
        "--set", "hidden=16,16", "--set", "batch_size=16", "--set", "kernel_particles=4", "--set",
        "value_particles=4", "--set", "learning_starts=60", "--set", "warmup_steps=60",
    ])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["eval", str(out), "--task", "mw-reach-left", "--episodes", "1", "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["mean_length"] == 500


@pytest.mark.parametrize("name", TASKS)
def test_variant_gives_recordings_the_scene_the_hand_and_the_goal(name):
    import mujoco

    env = make_env(name)
    env.reset(seed=2)
    obs, _, _, _, info = env.step(ACTIONS[0])
    np.testing.assert_allclose(info["eef_pos"], obs[0:3], atol=1e-6)
    np.testing.assert_allclose(info["target"], obs[36:39], atol=1e-6)
    model, data = env.unwrapped.mujoco_model_data()
    assert isinstance(model, mujoco.MjModel) and isinstance(data, mujoco.MjData)
    hand = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "hand")
    np.testing.assert_allclose(data.xpos[hand], obs[0:3], atol=1e-5)  # the live simulation, not a copy
