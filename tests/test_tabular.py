"""Tabular soft / hard Q-learning: convergence to the exact solution, acting rules, save/load, CLI."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from gymnasium.wrappers import TimeLimit
from typer.testing import CliRunner

from composable_sql.cli.main import app
from composable_sql.learners.tabular import TabularLearner
from composable_sql.maxent.soft_vi import soft_value_iteration
from composable_sql.models.discrete_policies import CoordQPolicy, TabularPolicy
from composable_sql.storage.policy_folder import load_policy, save_policy
from composable_sql.tasks.maze import MazeEnv, parse_maze
from composable_sql.training.algos import train_on_task
from composable_sql.training.loop import TrainConfig
from composable_sql.training.tabular_loop import train_tabular

runner = CliRunner()
SMALL = "#####\n#S..#\n#.#.#\n#..G#\n#####"  # two 4-step routes around a pillar


def _learn(alpha, steps, slip=0.0, lr=0.5, lr_power=0.0, epsilon=0.0, seed=0):
    """Train on SMALL (step cost 1, goal 1, gamma 0.9); return (learner, exact solution, live mask)."""
    env = TimeLimit(MazeEnv(parse_maze(SMALL), slip=slip, step_cost=1.0, goal_reward=1.0), 30)
    learner = TabularLearner(25, 4, 0.9, alpha=alpha, epsilon=epsilon, lr=lr, lr_power=lr_power, seed=seed)
    train_tabular(learner, env, replace(TrainConfig(), steps=steps, warmup_steps=0, seed=seed))
    base = env.unwrapped
    return learner, soft_value_iteration(*base.mdp(alpha), alpha, 0.9), base.live_cells()


def test_soft_q_learning_converges_to_the_exact_soft_q_on_a_small_maze():
    # deterministic moves: the soft target alpha logsumexp(Q(s')/alpha) is exact, so a constant step converges
    learner, sol, live = _learn(alpha=0.5, steps=5000)
    assert learner.visits[live].min() > 0
    assert np.abs(learner.q[live] - sol.q[live]).max() < 1e-3  # |Q*| up to 2.4 here


def test_soft_q_learning_with_slip_approaches_the_exact_soft_q():
    # slip 0.2: sampled successors, decaying steps lr / n^0.7 (Robbins-Monro)
    learner, sol, live = _learn(alpha=0.5, steps=20_000, slip=0.2, lr=1.0, lr_power=0.7)
    err = np.abs(learner.q[live] - sol.q[live]).max()
    assert err < 0.15  # |Q*| up to 2.6; a wrong target (e.g. max instead of logsumexp) is off by > 0.5
    wrong = soft_value_iteration(*MazeEnv(parse_maze(SMALL), slip=0.2, step_cost=1.0).mdp(0.0), 0.0, 0.9)
    assert np.abs(learner.q[live] - wrong.q[live]).max() > 0.5


def test_hard_q_learning_converges_to_the_hard_optimum():
    learner, sol, live = _learn(alpha=0.0, steps=5000, epsilon=0.3)
    assert np.abs(learner.q[live] - sol.q[live]).max() < 1e-3


def test_soft_backup_is_logsumexp_and_hard_backup_is_max():
    soft = TabularLearner(2, 3, gamma=0.5, alpha=0.2, lr=1.0)
    hard = TabularLearner(2, 3, gamma=0.5, alpha=0.0, lr=1.0)
    for learner in (soft, hard):
        learner.q[1] = [1.0, 2.0, 0.5]
        learner.update(0, 1, 0.3, 1, terminated=False)
    v_soft = 0.2 * math.log(sum(math.exp(q / 0.2) for q in (1.0, 2.0, 0.5)))
    assert soft.q[0, 1] == pytest.approx(0.3 + 0.5 * v_soft)
    assert hard.q[0, 1] == pytest.approx(0.3 + 0.5 * 2.0)
    hard.update(0, 2, -1.0, 1, terminated=True)  # no bootstrap after termination
    assert hard.q[0, 2] == pytest.approx(-1.0)


def test_soft_q_samples_softmax_and_q_learning_is_epsilon_greedy():
    q = np.array([0.0, 0.1, -0.2, 0.1])
    soft = TabularLearner(1, 4, 0.9, alpha=0.1, seed=3)
    hard = TabularLearner(1, 4, 0.9, alpha=0.0, epsilon=0.2, seed=3)
    soft.q[0] = hard.q[0] = q
    n = 20_000
    f_soft = np.bincount([soft.act(0) for _ in range(n)], minlength=4) / n
    f_hard = np.bincount([hard.act(0) for _ in range(n)], minlength=4) / n
    expected = np.exp(q / 0.1) / np.exp(q / 0.1).sum()
    assert np.abs(f_soft - expected).max() < 0.015
    assert np.abs(f_hard - [0.05, 0.45, 0.05, 0.45]).max() < 0.015  # ties split, epsilon uniform


def test_same_seed_gives_the_same_q_table_and_curve():
    a = train_on_task("maze-two-routes", "soft-q", steps=2000, seed=5)
    b = train_on_task("maze-two-routes", "soft-q", steps=2000, seed=5)
    c = train_on_task("maze-two-routes", "soft-q", steps=2000, seed=6)
    assert torch.equal(a.policy.q, b.policy.q) and a.result.episodes == b.result.episodes
    assert not torch.equal(a.policy.q, c.policy.q)


@pytest.mark.parametrize("kind", ["tabular", "coord"])
def test_discrete_policies_round_trip_through_a_policy_folder(tmp_path, kind):
    torch.manual_seed(0)
    if kind == "tabular":
        policy = TabularPolicy(78, 4, 0.05, 0.99, np.random.default_rng(0).normal(size=(78, 4)))
    else:
        policy = CoordQPolicy(78, 4, 6, 13, (16, 16), 0.05, 0.99, fourier=2)
    path = save_policy(tmp_path / kind, policy, {"kind": "trained", "action": "discrete"})
    loaded, card = load_policy(path)
    cells = torch.arange(78)
    assert card["action"] == "discrete" and card["policy_spec"]["alpha"] == 0.05
    assert torch.equal(loaded.q_values(cells), policy.q_values(cells))
    g1, g2 = torch.Generator().manual_seed(1), torch.Generator().manual_seed(1)
    obs = np.arange(78)
    assert np.array_equal(policy.act(obs, g1), loaded.act(obs, g2))
    assert np.allclose(loaded.probs(cells).detach().sum(-1).numpy(), 1.0)
    assert isinstance(loaded.act(np.int64(14)), np.integer)  # scalar in, scalar out


@pytest.mark.parametrize("algo", ["soft-q", "q-learning"])
def test_cli_train_eval_plot_on_a_maze(tmp_path, algo):
    out = tmp_path / algo
    res = runner.invoke(app, ["train", "--task", "maze-two-routes", "--algo", algo, "--steps", "4000",
                              "--out", str(out), "--quiet"])
    assert res.exit_code == 0, res.output
    card = json.loads((out / "card.json").read_text())
    assert card["action"] == "discrete" and card["algo"] == algo and card["policy_class"] == "TabularPolicy"
    assert card["alpha"] == (0.01 if algo == "soft-q" else 0.0)
    res = runner.invoke(app, ["eval", str(out), "--task", "maze-two-routes", "--episodes", "20", "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.output)["success_rate"] >= 0.9
    png = tmp_path / f"{algo}.png"
    res = runner.invoke(app, ["plot", str(out), "--task", "maze-two-routes", "-o", str(png), "--episodes", "5"])
    assert res.exit_code == 0, res.output
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_cli_trains_on_a_users_maze_file(tmp_path):
    maze = tmp_path / "corridor.txt"
    maze.write_text("#########\n#S.....G#\n#########\n")
    out = tmp_path / "p"
    res = runner.invoke(app, ["train", "--task", f"maze:{maze}", "--algo", "soft-q", "--steps", "1500",
                              "--out", str(out), "--quiet"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["eval", str(out), "--task", f"maze:{maze}", "--episodes", "10", "--json",
                              "--deterministic"])
    assert json.loads(res.output)["mean_length"] == 6


@pytest.mark.parametrize(
    "args, message",
    [
        (["--task", "maze-two-routes", "--algo", "sql"], "is for continuous actions but task 'maze-two-routes'"),
        (["--task", "multigoal", "--algo", "soft-q"], "is for discrete actions"),
        (["--task", "maze-two-routes", "--algo", "soft-q", "--checkpoint", "c.pt"], "take no --checkpoint"),
        (["--task", "maze-two-routes", "--algo", "q-learning", "--alpha", "0.1"], "has no alpha"),
        (["--task", "maze-two-routes", "--algo", "soft-q", "--set", "lr=2"], "0 < lr <= 1"),
    ],
)
def test_cli_train_errors_are_one_line(tmp_path, args, message):
    res = runner.invoke(app, ["train", *args, "--steps", "100", "--out", str(tmp_path / "x"), "--quiet"])
    assert res.exit_code == 1
    assert message in res.output and res.output.count("\n") == 1, res.output


def test_cli_config_lists_the_tabular_fields():
    res = runner.invoke(app, ["config", "--algo", "q-learning", "--task", "maze-two-routes"])
    assert res.exit_code == 0 and "epsilon" in res.output and "lr_power" in res.output
