"""Maze envs: parsing and its errors, dynamics, the change, gymnasium compliance, task names."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from composable_sql.errors import CsqlError
from composable_sql.tasks import get_task, make_env, task_names
from composable_sql.tasks.maze import MazeEnv, load_maze, parse_maze, shortest_path_length

MAZE_TASKS = ["maze-two-routes", "maze-two-routes-blocked", "maze-large", "maze-large-blocked"]


def test_shipped_maze_tasks_are_registered():
    assert set(MAZE_TASKS) <= set(task_names())
    for name in MAZE_TASKS:
        assert get_task(name).action == "discrete"


@pytest.mark.parametrize("name", MAZE_TASKS)
def test_every_shipped_maze_passes_gymnasium_check_env(name):
    env = gym.make(f"csql/{name}")  # through gymnasium's registry, so the render check runs too
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any checker warning fails the test
        check_env(env.unwrapped, skip_render_check=False)


@pytest.mark.parametrize("kwargs", [{"moves": 8}, {"slip": 0.2}, {"change_after": 2}])
def test_maze_variants_pass_check_env(kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(gym.make("csql/maze-two-routes", **kwargs).unwrapped, skip_render_check=False)


def test_shipped_change_closes_the_shortest_route():
    for name, short, long in (("two_routes", 10, 14), ("large", 32, 48)):
        maze = load_maze(name)
        assert shortest_path_length(maze.layout) == short
        assert shortest_path_length(maze.change) == long
        added = maze.change.walls & ~maze.layout.walls
        assert added.sum() == 1 and not (maze.layout.walls & ~maze.change.walls).any()


@pytest.mark.parametrize(
    "text, message",
    [
        ("#####\n#...#\n#..G#\n#####", "no start S"),
        ("#####\n#S..#\n#...#\n#####", "no goal G"),
        ("#####\n#S.S#\n#..G#\n#####", "more than one start S: at row 2, column 2 and row 2, column 4"),
        ("#####\n#S..#\n#..G##\n#####",
         "ragged rows: row 3 has 6 characters, row 1 has 5 (trailing spaces not counted)"),
        ("#####\n#S..#\n#..G \n#####",
         "ragged rows: row 3 has 4 characters, row 1 has 5 (trailing spaces not counted)"),
        ("#####\n#S.x#\n#..G#\n#####", "unknown character 'x' at row 2, column 4"),
        ("#####\n#S#.#\n##.G#\n#####", "goal G at row 3, column 4 is not reachable from start S at row 2, column 2"),
        ("#####\n#S..#\n\n#..G#\n#####", "blank row 3 inside the maze"),
        ("#####\n#S.G#\n#####\n---\n####\n#SG#\n####", "the change layout is 3x4 but the maze is 3x5"),
        ("#####\n#S.G#\n#####\n---\n#####\n#S#G#\n#####",
         "(change): goal G at row 6, column 4 is not reachable from start S at row 6, column 2"),
        ("#####\n#S.G#\n#####\n---\n#####\n#S.G#\n#####\n---\n", "more than one change separator"),
        ("", "no rows"),
    ],
)
def test_malformed_mazes_give_a_one_line_error_naming_the_problem(text, message):
    with pytest.raises(CsqlError) as err:
        MazeEnv(parse_maze(text, "m.txt"))
    assert message in str(err.value)
    assert str(err.value).startswith("maze m.txt") and "\n" not in str(err.value)


def test_trailing_spaces_blank_lines_and_a_commented_separator_are_accepted():
    maze = parse_maze("\n#####  \n#S.G#\n#####\n\n--- after 3 episodes: a wall\n#####\n#S#G#\n#####\n")
    assert maze.change_after == 3 and maze.layout.shape == maze.change.shape == (3, 5)
    assert maze.layout.start == (1, 1) and maze.change.walls[1, 2]


def test_moves_walls_goal_reward_and_termination():
    env = MazeEnv(parse_maze("#####\n#S.G#\n#####"), step_cost=0.1, goal_reward=2.0)
    s, info = env.reset(seed=0)
    assert s == env.cell(1, 1) and info["cell"] == (1, 1)
    s, r, term, trunc, info = env.step(0)  # up: wall, stay
    assert (s, r, term) == (env.cell(1, 1), pytest.approx(-0.1), False)
    s, r, term, _, _ = env.step(1)  # right
    assert s == env.cell(1, 2) and not term
    s, r, term, trunc, info = env.step(1)  # right into G
    assert s == env.cell(1, 3) and term and not trunc and info["success"]
    assert r == pytest.approx(2.0 - 0.1)
    assert info["reward_terms"] == {"step_cost": -0.1, "goal_reward": 2.0}


def test_diagonal_moves_do_not_cut_corners():
    env = MazeEnv(parse_maze("#####\n#S.##\n#.#G#\n#...#\n#####"), moves=8)
    env.reset(seed=0)
    s, *_ = env.step(5)  # down-right from (1,1) to (2,2) is a wall: stay
    assert s == env.cell(1, 1)
    env.state = env.cell(3, 2)
    s, *_ = env.step(4)  # up-right from (3,2) to (2,3)=G, but (2,2) is a wall: no corner cutting
    assert s == env.cell(3, 2)
    env.state = env.cell(3, 3)
    s, _, term, *_ = env.step(0)  # up into G
    assert term


def test_slip_replaces_the_move_at_the_stated_rate():
    env = MazeEnv("two_routes", slip=0.3)
    env.reset(seed=1)
    slips = 0
    for _ in range(4000):
        env.state = env.cell(1, 5)
        *_, info = env.step(1)
        slips += info["slipped"]
    assert abs(slips / 4000 - 0.3) < 0.03


def test_change_applies_after_the_stated_number_of_episodes():
    env = MazeEnv("two_routes", change_after=2)
    wall = env.cell(4, 6)
    for episode in range(4):
        env.reset(seed=episode)
        assert env.changed == (episode >= 2)
        env.state = env.cell(4, 5)
        s, *_ = env.step(1)
        assert (s == env.cell(4, 5)) == (episode >= 2)  # blocked once changed
    assert env.cell(4, 6) == wall
    env2 = MazeEnv("two_routes")
    env2.reset(seed=0)
    env2.apply_change()
    assert not env2.step(1)[4]["changed"]  # takes effect at the next reset
    env2.reset(seed=0)
    assert env2.changed


def test_mdp_matches_sampled_dynamics_with_slip():
    env = MazeEnv("two_routes", slip=0.25, step_cost=0.05)
    P, R = env.mdp()
    env.reset(seed=3)
    for s, a in ((env.cell(4, 10), 1), (env.cell(1, 1), 0), (env.cell(2, 5), 2)):
        nexts, rewards = [], []
        for _ in range(3000):
            env.state = s
            s2, r, *_ = env.step(a)
            nexts.append(s2)
            rewards.append(r)
        freq = np.bincount(nexts, minlength=P.shape[0]) / len(nexts)
        assert np.abs(freq - P[s, a]).max() < 0.03, (s, a)
        assert abs(np.mean(rewards) - R[s, a]) < 0.03


def test_mdp_rows_are_distributions_and_terminal_cells_have_zero_soft_value():
    from composable_sql.maxent.soft_vi import soft_value_iteration

    env = MazeEnv("two_routes")
    P, R = env.mdp(alpha=0.05)
    assert np.allclose(P.sum(-1), 1.0)
    sol = soft_value_iteration(P, R, 0.05, 0.99)
    assert abs(sol.v[env.goal_cell]) < 1e-8 and abs(sol.v[0]) < 1e-8  # G and a wall: an ended episode


def test_maze_file_task_name_loads_a_users_maze(tmp_path):
    f = tmp_path / "my maze.txt"
    f.write_text("#######\n#S...G#\n#######\n")
    name = f"maze:{f}"
    spec = get_task(name)
    env = make_env(name)
    assert spec.action == "discrete" and env.observation_space.n == 21
    assert env.unwrapped.goal_cell == env.unwrapped.cell(1, 5)
    with pytest.raises(CsqlError, match="no maze file at"):
        get_task(f"maze:{tmp_path / 'missing.txt'}")
    with pytest.raises(CsqlError, match="unknown task"):
        get_task("maze-nope")


def test_render_ansi_marks_the_agent():
    env = MazeEnv("two_routes", render_mode="ansi")
    env.reset(seed=0)
    env.step(1)
    assert env.render().splitlines()[4] == "#SA........G#"
