"""Exact soft value iteration on maze MDPs (hand-computed answers) and the `csql solve` command."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from typer.testing import CliRunner

from composable_sql.cli.main import app
from composable_sql.maxent.soft_vi import soft_value_iteration
from composable_sql.tasks.maze import MazeEnv, parse_maze

runner = CliRunner()


def test_one_step_maze_matches_the_hand_computed_soft_value():
    """S next to G: 'right' ends with g - c; the 3 other moves stay at S with -c. So
    V = alpha log(exp((g - c)/alpha) + 3 exp((-c + gamma V)/alpha)), a scalar fixed point."""
    c, g, gamma, alpha = 0.1, 1.0, 0.9, 0.3
    env = MazeEnv(parse_maze("####\n#SG#\n####"), step_cost=c, goal_reward=g)
    v = 0.0
    for _ in range(500):
        v = alpha * math.log(math.exp((g - c) / alpha) + 3 * math.exp((-c + gamma * v) / alpha))
    P, R = env.mdp(alpha)
    sol = soft_value_iteration(P, R, alpha, gamma)
    s = env.start_cell
    assert sol.v[s] == pytest.approx(v, abs=1e-9)
    assert sol.pi[s, 1] == pytest.approx(math.exp((g - c - v) / alpha), abs=1e-9)
    hard = soft_value_iteration(*env.mdp(0.0), 0.0, gamma)
    assert hard.v[s] == pytest.approx(g - c) and hard.pi[s, 1] == 1.0


def test_hard_optimum_on_two_routes_is_the_short_route_value():
    c, gamma = 0.05, 0.99
    env = MazeEnv("two_routes", step_cost=c)
    sol = soft_value_iteration(*env.mdp(0.0), 0.0, gamma)
    expected = -c * sum(gamma**k for k in range(10)) + gamma**9 * 1.0  # 10 moves, G on the last
    assert sol.v[env.start_cell] == pytest.approx(expected, abs=1e-9)
    assert sol.pi[env.start_cell].argmax() == 1  # right: the short route
    blocked = MazeEnv("two_routes", step_cost=c, changed=True)
    sol_b = soft_value_iteration(*blocked.mdp(0.0), 0.0, gamma)
    expected_b = -c * sum(gamma**k for k in range(14)) + gamma**13
    assert sol_b.v[blocked.start_cell] == pytest.approx(expected_b, abs=1e-9)


@pytest.mark.parametrize("alpha", [1e-2, 1e-3, 1e-4])
def test_soft_solution_tends_to_the_hard_optimum_as_alpha_shrinks(alpha):
    env = MazeEnv("two_routes", slip=0.1)
    gamma = 0.95
    hard = soft_value_iteration(*env.mdp(0.0), 0.0, gamma)
    soft = soft_value_iteration(*env.mdp(alpha), alpha, gamma)
    live = env.live_cells()
    gap = soft.v[live] - hard.v[live]
    assert (gap >= -1e-9).all() and gap.max() <= alpha * math.log(4) / (1 - gamma) + 1e-9


def test_solve_prints_the_soft_optimal_policy():
    res = runner.invoke(app, ["solve", "--task", "maze-two-routes", "--alpha", "0"])
    assert res.exit_code == 0, res.output
    lines = res.output.splitlines()
    assert lines[4] == "#S→→→→→→→→→G#"
    expected = -0.05 * sum(0.99**k for k in range(10)) + 0.99**9
    assert f"V(S) = {expected:.4f}" in res.output


def test_solve_saves_json_png_and_a_policy_folder_that_evaluates(tmp_path):
    out = tmp_path / "sol.json"
    res = runner.invoke(app, ["solve", "--task", "maze-two-routes-blocked", "--alpha", "0.01", "-o", str(out)])
    assert res.exit_code == 0, res.output
    data = json.loads(out.read_text())
    pi = np.asarray(data["pi"])
    assert pi.shape == (78, 4) and np.allclose(pi.sum(1), 1.0) and data["alpha"] == 0.01
    assert data["layout"].splitlines()[4] == "#S....#....G#"
    png = tmp_path / "sol.png"
    assert runner.invoke(app, ["solve", "--task", "maze-large", "-o", str(png)]).exit_code == 0
    assert png.read_bytes()[:4] == b"\x89PNG"
    before = out.read_text()
    res = runner.invoke(app, ["solve", "--task", "maze-large", "-o", str(out)])
    assert res.exit_code == 1 and "already exists; choose another -o or pass --overwrite" in res.output
    assert out.read_text() == before
    folder = tmp_path / "solved"
    res = runner.invoke(app, ["solve", "--task", "maze-two-routes-blocked", "--alpha", "0", "-o", str(folder)])
    assert res.exit_code == 0, res.output
    card = json.loads((folder / "card.json").read_text())
    assert card["kind"] == "solved" and card["action"] == "discrete" and card["policy_class"] == "TabularPolicy"
    res = runner.invoke(app, ["eval", str(folder), "--task", "maze-two-routes-blocked", "--episodes", "5", "--json"])
    assert res.exit_code == 0, res.output
    metrics = json.loads(res.output)
    assert metrics["success_rate"] == 1.0 and metrics["mean_length"] == 14


@pytest.mark.parametrize(
    "args, message",
    [
        (["--task", "multigoal"], "is not a maze"),
        (["--alpha", "-1"], "--alpha must be finite and >= 0"),
        (["--alpha", "inf"], "--alpha must be finite and >= 0"),
        (["--gamma", "1"], "--gamma must be in [0, 1)"),
        (["-o", "x.txt"], "-o must name a .json file, a .png file or a policy folder"),
        (["--task", "maze:/no/such/maze.txt"], "no maze file at /no/such/maze.txt"),
    ],
)
def test_solve_errors_are_one_line(args, message):
    res = runner.invoke(app, ["solve", *args])
    assert res.exit_code == 1
    assert message in res.output and res.output.count("\n") == 1
