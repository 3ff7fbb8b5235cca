"""swimmer-finish and the ant tasks (composable_sql.tasks.locomotion): spaces, seeding, ends, rewards, walls."""

import warnings

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from composable_sql.tasks import get_task, make_env
from composable_sql.tasks.locomotion import (
    FINISH_BONUS,
    FINISH_X,
    GOAL_BONUS,
    HALLWAY,
    UMAZE,
    WALL_HALF_HEIGHT,
    maze_layout,
    swimmer_metrics,
)
from tests.helpers import UNBOUNDED_WARNING

TASKS = ["swimmer-finish", "ant-any", "ant-hallway", "ant-umaze"]


def actions(name: str, n: int, seed: int = 0) -> np.ndarray:
    dim = make_env(name).action_space.shape[0]
    return np.random.default_rng(seed).uniform(-1, 1, (n, dim)).astype(np.float32)


def trajectory(name: str, seed: int, n: int = 30) -> np.ndarray:
    env = make_env(name)
    obs, _ = env.reset(seed=seed)
    return np.array([obs] + [env.step(a)[0] for a in actions(name, n)])


@pytest.mark.parametrize("name", TASKS)
def test_task_passes_check_env(name):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any other check_env warning fails the test
        # unbounded Box warnings: MuJoCo states have no bounds
        warnings.filterwarnings("ignore", message=UNBOUNDED_WARNING)
        check_env(make_env(name).unwrapped, skip_render_check=True)


@pytest.mark.parametrize("name", TASKS)
def test_reset_seed_reproduces_the_episode(name):
    a, b, c = trajectory(name, 3), trajectory(name, 3), trajectory(name, 4)
    env = make_env(name)
    assert a.dtype == np.float32 and a.shape[1:] == env.observation_space.shape
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a[0], c[0])  # another seed, another initial state


@pytest.mark.parametrize("name", TASKS)
def test_reward_terms_are_the_declared_ones_and_sum_to_the_reward(name):
    """The terms recomputed from the positions in info (finite differences over dt) and the actions."""
    env, spec = make_env(name), get_task(name)
    dt = env.unwrapped.dt
    _, prev = env.reset(seed=0)
    crossed = False
    torso = env.unwrapped._env.data.body("torso") if name == "ant-any" else None
    for a in actions(name, 50):
        xy_before = torso.xpos[:2].copy() if torso is not None else None
        _, reward, terminated, _, info = env.step(a)
        assert set(info["reward_terms"]) == set(spec.reward_terms)
        if name == "swimmer-finish":
            away = (abs(info["x_position"]) - abs(prev["x_position"])) / dt
            newly = not crossed and info["x_position"] >= FINISH_X
            crossed = crossed or newly
            want = {"speed": away, "ctrl": -1e-4 * float(np.sum(a.astype(np.float64) ** 2)),
                    "finish_bonus": FINISH_BONUS if newly else 0.0}
        else:
            want = {"healthy": 0.0 if terminated else 1.0, "ctrl": -0.5 * float(np.sum(a.astype(np.float64) ** 2))}
            if name == "ant-any":
                # gymnasium's velocity: of the torso body's xpos (one MuJoCo substep behind qpos)
                want["speed"] = float(np.linalg.norm(torso.xpos[:2] - xy_before)) / dt
            else:
                want["progress"] = (prev["goal_distance"] - info["goal_distance"]) / dt
                want["goal_bonus"] = GOAL_BONUS if info["goal_distance"] <= 1.0 else 0.0
        assert info["reward_terms"] == pytest.approx(want, rel=1e-6, abs=1e-9)
        assert sum(info["reward_terms"].values()) == pytest.approx(reward, abs=1e-9)
        prev = info
        if terminated:  # random torques can flip the ant (a real end)
            break


def test_ant_observation_is_shared_by_the_three_ant_tasks():
    spaces = {n: make_env(n).observation_space for n in TASKS[1:]}
    assert all(s == spaces["ant-any"] and s.shape == (29,) for s in spaces.values())


@pytest.mark.parametrize("name", ["swimmer-finish", "ant-any"])
def test_horizon_end_is_truncated_not_terminated(name):
    env = make_env(name)  # zero actions: the ant stands, stays healthy, and the time limit ends it
    env.reset(seed=1)
    zero = np.zeros(env.action_space.shape, np.float32)
    flags = [env.step(zero)[2:4] for _ in range(get_task(name).horizon)]
    assert not any(term for term, _ in flags)
    assert [trunc for _, trunc in flags] == [False] * (len(flags) - 1) + [True]


def test_unhealthy_ant_terminates():
    env = make_env("ant-hallway")
    env.reset(seed=0)
    inner = env.unwrapped._env
    qpos, qvel = inner.data.qpos.copy(), inner.data.qvel.copy()
    qpos[2] = 1.6  # torso above the healthy range z in [0.2, 1.0]: a real end, not a time limit
    inner.set_state(qpos, qvel)
    _, _, terminated, truncated, _ = env.step(np.zeros(8, np.float32))
    assert terminated and not truncated


def set_swimmer_x(env, dx: float) -> None:
    """Shift the swimmer's slider x by dx (qpos[0]): the whole body, so its centre of mass, moves by dx."""
    inner = env.unwrapped._env
    qpos = inner.data.qpos.copy()
    qpos[0] += dx
    inner.set_state(qpos, np.zeros_like(inner.data.qvel))


def test_crossing_the_finish_line_pays_once_and_sets_success():
    env = make_env("swimmer-finish")
    obs, info = env.reset(seed=0)
    assert not info["crossed"] and obs[1] == 0.0
    zero = np.zeros(2, np.float32)
    _, _, _, _, info = env.step(zero)
    assert info["reward_terms"]["finish_bonus"] == 0.0 and not info["success"]
    set_swimmer_x(env, FINISH_X + 0.2 - info["x_position"])  # put the body past the line
    obs, _, _, _, info = env.step(zero)
    assert info["crossed"] and info["success"] and obs[1] == 1.0
    assert info["x_position"] > FINISH_X and obs[0] == pytest.approx(info["x_position"], abs=1e-5)
    assert info["reward_terms"]["finish_bonus"] == FINISH_BONUS
    _, _, _, _, info = env.step(zero)  # still past the line: no second bonus, still a success
    assert info["reward_terms"]["finish_bonus"] == 0.0 and info["success"]


def test_speed_term_is_a_function_of_consecutive_observations():
    """Markov: speed = (|obs'[0]| - |obs[0]|) / dt, with x (the centre of mass) the observation's first entry."""
    env = make_env("swimmer-finish")
    obs, _ = env.reset(seed=3)
    dt = env.unwrapped.dt
    for a in actions("swimmer-finish", 40):
        nxt, _, _, _, info = env.step(a)
        want = (abs(float(nxt[0])) - abs(float(obs[0]))) / dt
        assert info["reward_terms"]["speed"] == pytest.approx(want, abs=1e-4)  # obs is float32
        obs = nxt


def test_backward_swimming_pays_speed_but_never_the_bonus():
    env = make_env("swimmer-finish")
    env.reset(seed=0)
    _, _, _, _, before = env.step(np.zeros(2, np.float32))
    set_swimmer_x(env, -5.0)  # a jump of 5 m backward within one step, away from the line x = 0
    _, _, _, _, after = env.step(np.zeros(2, np.float32))
    dt = env.unwrapped.dt
    want = (abs(after["x_position"]) - abs(before["x_position"])) / dt  # ~5 m / dt
    assert after["reward_terms"]["speed"] == pytest.approx(want, rel=1e-9) and want > 4.8 / dt
    assert after["x_velocity"] < 0 and after["x_displacement"] < -4.9
    assert after["reward_terms"]["finish_bonus"] == 0.0 and not after["crossed"]


def test_swinging_back_and_forth_earns_no_speed_reward():
    """The speed term telescopes: out and back to the same x sums to zero, either side of the start line."""
    env = make_env("swimmer-finish")
    env.reset(seed=0)
    zero = np.zeros(2, np.float32)
    for side in (1.0, -1.0):
        x0 = env.step(zero)[4]["x_position"]
        total = 0.0
        for dx in (0.3, 0.2, -0.2, -0.3):  # away then back
            set_swimmer_x(env, side * dx)
            total += env.step(zero)[4]["reward_terms"]["speed"]
        x1 = env.step(zero)[4]["x_position"]
        assert total == pytest.approx((abs(x1) - abs(x0)) / env.unwrapped.dt, abs=0.05)
        assert abs(total) < 0.5  # against 1.0 m / dt = 25 of |v_x| paid for the same path


def test_swimmer_metrics_count_forward_and_crossed_episodes():
    infos = [{"x_displacement": 1.0, "crossed": True}, {"x_displacement": -0.5, "crossed": False},
             {"x_displacement": 0.2, "crossed": False}, {"x_displacement": -0.1, "crossed": False}]
    m = swimmer_metrics(infos)
    assert m == {"forward_fraction": 0.5, "crossed_fraction": 0.25, "mean_x_displacement": pytest.approx(0.15)}


def test_maze_layouts_put_start_at_origin_and_goals_at_the_far_end():
    walls, start, goal = maze_layout(HALLWAY)
    np.testing.assert_array_equal(start, [0, 0])
    np.testing.assert_array_equal(goal, [8, 0])
    assert len(walls) == 12
    walls, _, goal = maze_layout(UMAZE)
    np.testing.assert_array_equal(goal, [0, -8])
    assert {(0.0, -4.0), (4.0, -4.0)} <= {tuple(w) for w in walls}  # the wall between the two arms
    with pytest.raises(ValueError, match="exactly one"):
        maze_layout(("#S#",))


@pytest.mark.parametrize("name,maze", [("ant-hallway", HALLWAY), ("ant-umaze", UMAZE)])
def test_wall_geoms_are_in_the_model_where_the_layout_says(name, maze):
    model = make_env(name).unwrapped._env.model
    walls, _, _ = maze_layout(maze)
    for k, (x, y) in enumerate(walls):
        g = model.geom(f"wall_{k}")
        np.testing.assert_allclose(g.pos, [x, y, WALL_HALF_HEIGHT])
        np.testing.assert_allclose(g.size, [2.0, 2.0, WALL_HALF_HEIGHT])
        assert g.contype[0] == 1 and g.conaffinity[0] == 1
    plain = make_env("ant-any").unwrapped._env.model
    assert plain.ngeom == model.ngeom - len(walls)
    assert not any(plain.geom(i).name.startswith("wall") for i in range(plain.ngeom))


def throw_ant(name: str, xy, vxy, steps: int = 40) -> np.ndarray:
    """Put the torso at xy with planar velocity vxy, step with zero actions; the torso's xy path."""
    env = make_env(name)
    env.reset(seed=0)
    inner = env.unwrapped._env
    qpos, qvel = inner.data.qpos.copy(), np.zeros_like(inner.data.qvel)
    qpos[0:2], qvel[0:2] = xy, vxy
    inner.set_state(qpos, qvel)
    path = []
    for _ in range(steps):
        obs, *_ = env.step(np.zeros(8, np.float32))
        path.append(obs[0:2].copy())
    return np.array(path)


def test_torso_cannot_pass_the_hallway_end_wall():
    path = throw_ant("ant-hallway", (8.5, 0.0), (6.0, 0.0))  # the end wall's face is at x = 10
    assert path[:, 0].max() < 10.0 - 0.2
    free = throw_ant("ant-any", (8.5, 0.0), (6.0, 0.0))  # without walls the same throw goes past it
    assert free[:, 0].max() > 10.5


def test_torso_cannot_pass_the_umaze_middle_wall():
    path = throw_ant("ant-umaze", (0.0, -0.5), (0.0, -6.0))  # the wall between the arms spans y in [-6, -2]
    assert path[:, 1].min() > -2.0 + 0.2
    free = throw_ant("ant-any", (0.0, -0.5), (0.0, -6.0))
    assert free[:, 1].min() < -2.5


@pytest.mark.parametrize("name,goal", [("ant-hallway", (8.0, 0.0)), ("ant-umaze", (0.0, -8.0))])
def test_reaching_the_goal_sets_success_and_pays_the_bonus(name, goal):
    env = make_env(name)
    _, info = env.reset(seed=0)
    assert not info["success"] and info["goal_distance"] > 7.0
    inner = env.unwrapped._env
    qpos = inner.data.qpos.copy()
    qpos[0:2] = goal
    inner.set_state(qpos, np.zeros_like(inner.data.qvel))
    _, reward, _, _, info = env.step(np.zeros(8, np.float32))
    assert info["success"] and info["goal_distance"] < 1.0
    assert info["reward_terms"]["goal_bonus"] == GOAL_BONUS


@pytest.mark.parametrize("name", ["ant-hallway", "ant-umaze"])
def test_progress_sums_to_the_distance_covered_toward_the_goal(name):
    env = make_env(name)  # progress_t = (d_{t-1} - d_t) / dt, so sum_t progress_t * dt = d_0 - d_T
    _, info = env.reset(seed=2)
    d0, total = info["goal_distance"], 0.0
    for a in actions(name, 40, seed=1):
        _, _, terminated, _, info = env.step(a)
        total += info["reward_terms"]["progress"] * env.unwrapped.dt
        if terminated:
            break
    assert total == pytest.approx(d0 - info["goal_distance"], abs=1e-9)
    assert abs(total) > 1e-4  # the torso did move


def test_a_policy_trained_on_ant_any_runs_on_ant_umaze(tmp_path):
    import json

    from typer.testing import CliRunner

    from composable_sql.cli.main import app

    runner, out = CliRunner(), tmp_path / "ant"
    res = runner.invoke(app, [
        "train", "--task", "ant-any", "--steps", "120", "--out", str(out), "--quiet", "--eval-episodes", "1",
        "--set", "hidden=16,16", "--set", "batch_size=16", "--set", "kernel_particles=4", "--set",
        "value_particles=4", "--set", "learning_starts=60", "--set", "warmup_steps=60",
    ])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["eval", str(out), "--task", "ant-umaze", "--episodes", "1", "--json"])
    assert res.exit_code == 0, res.output
    metrics = json.loads(res.stdout)
    assert 1 <= metrics["mean_length"] <= 1000  # the ant may fall (terminated) before the horizon
    assert 0 < metrics["final_goal_distance"] < 100, metrics  # a real distance on the U maze (metres)
