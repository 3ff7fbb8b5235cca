"""The neural discrete soft Q-learner: reaches the goal, soft targets, exact resume."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from composable_sql.cli.main import app
from composable_sql.learners.soft_dqn import FOURIER, SoftDQNConfig, SoftDQNLearner
from composable_sql.training.algos import train_on_task

runner = CliRunner()


def test_soft_dqn_reaches_the_goal_on_maze_two_routes(tmp_path):
    out = tmp_path / "dqn"
    res = runner.invoke(app, ["train", "--task", "maze-two-routes", "--algo", "soft-dqn", "--steps", "3000",
                              "--seed", "0", "--out", str(out), "--quiet", "--eval-every", "500"])
    assert res.exit_code == 0, res.output
    card = json.loads((out / "card.json").read_text())
    assert card["policy_class"] == "CoordQPolicy" and card["action"] == "discrete"
    assert card["curve"][0]["success_rate"] < 0.2  # after 500 uniform warm-up steps: it did have to learn
    res = runner.invoke(app, ["eval", str(out), "--task", "maze-two-routes", "--episodes", "30", "--json"])
    metrics = json.loads(res.output)
    assert metrics["success_rate"] >= 0.9 and metrics["mean_length"] <= 16  # shortest route: 10 moves


def test_td_target_is_reward_plus_discounted_soft_value_of_the_target_net():
    cfg = SoftDQNConfig(alpha=0.5, gamma=0.9, hidden=(8,))
    learner = SoftDQNLearner(6, 3, 2, 3, cfg, "cpu", seed=0)
    fixed = torch.tensor([[1.0, 2.0, 0.0], [0.5, 0.5, 0.5]])
    learner.q_target = lambda x: fixed  # Q_target(s', .) for the two next states
    batch = {"next_obs": torch.tensor([[4.0], [5.0]]), "rew": torch.tensor([0.1, -0.2]),
             "terminated": torch.tensor([0.0, 1.0])}
    y = learner.td_target(batch)
    v0 = 0.5 * math.log(sum(math.exp(q / 0.5) for q in (1.0, 2.0, 0.0)))
    assert y[0].item() == pytest.approx(0.1 + 0.9 * v0, rel=1e-6)
    assert y[1].item() == pytest.approx(-0.2)  # terminated: no bootstrap


def test_coordinate_features_locate_the_cell():
    learner = SoftDQNLearner(78, 4, 6, 13, SoftDQNConfig(hidden=(8,)), "cpu", seed=0)
    x = learner.policy.features(torch.tensor([0, 12, 65, 77]))
    assert x.shape == (4, 2 + 4 * FOURIER)  # (row, col), then sin / cos at frequencies 1..FOURIER
    assert torch.allclose(x[:, :2], torch.tensor([[-1.0, -1.0], [-1.0, 1.0], [1.0, -1.0], [1.0, 1.0]]))


def test_soft_dqn_resumes_exactly_from_a_checkpoint(tmp_path):
    # warm-up 0: the generic loop does not checkpoint the Discrete action space's own sampler (see report)
    loop = {"warmup_steps": 0, "learning_starts": 100, "eval_every": 0, "eval_episodes": 2}
    over = ["hidden=16", "batch_size=16", "target_update_interval=50"]
    full = train_on_task("maze-two-routes", "soft-dqn", steps=400, seed=1, overrides=over, train_overrides=loop)
    ckpt = tmp_path / "c.pt"
    train_on_task("maze-two-routes", "soft-dqn", steps=250, seed=1, overrides=over, train_overrides=loop,
                  checkpoint=ckpt)
    resumed = train_on_task("maze-two-routes", "soft-dqn", steps=400, seed=1, overrides=over, train_overrides=loop,
                            resume=ckpt)
    cells = torch.arange(78)
    with torch.no_grad():
        assert torch.allclose(full.policy.q_values(cells), resumed.policy.q_values(cells), atol=1e-6)
    assert [e["return"] for e in full.result.episodes] == [e["return"] for e in resumed.result.episodes]
    assert np.isfinite(full.result.final["mean_return"])
