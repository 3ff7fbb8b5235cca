"""A short fixed-seed learning run on multigoal (the CI-sized learning claim).

Budget chosen from seeds 0-5 at the task's default config (alpha 10, K 32, M 16,
2x128, batch 128), warm-up 500, evaluated with 50 rollouts every 500 steps: at 3000
env steps every seed reached all 4 goals with success 0.30-0.52; at 2000 steps some
seeds reached only 1 goal.

Success and goals alone do not prove learning here: a uniform random policy's 30-step walk
spreads ~3 units per axis, so it touches goals too (success 0.44, 4 goals on the same 50
evaluation episodes). What separates learning from chance is the return (the action cost and
the distance terms): the trained policy (seed 0: about -450) against uniform random actions
(about -820) on the same episodes, measured in the test itself.
"""

import numpy as np
import torch

from composable_sql.evaluation import rollout, summarize
from composable_sql.tasks import make_env
from composable_sql.training.algos import train_on_task

EVAL = {"eval_every": 3000, "eval_episodes": 50, "warmup_steps": 500, "learning_starts": 500}


class UniformPolicy:
    """Uniform actions in [-1, 1]^2 from the evaluation's own generator (the chance baseline)."""

    device = torch.device("cpu")

    def act(self, obs, generator, deterministic=False):
        return (torch.rand(2, generator=generator) * 2 - 1).numpy().astype(np.float32)


def test_sql_beats_uniform_random_actions_on_multigoal_in_3000_steps():
    out = train_on_task("multigoal", "sql", steps=3000, seed=0, train_overrides=EVAL)
    final = out.result.curve[-1]
    assert final["step"] == 3000
    # the same 50 evaluation episodes (the loop evaluates with seed + 7919)
    chance = summarize(rollout(UniformPolicy(), make_env("multigoal"), 50, 0 + 7919))
    assert chance["mean_return"] < -700, chance  # the baseline itself is what the docstring says
    assert final["mean_return"] > chance["mean_return"] + 200, (final, chance)
    assert final["goals_reached"] >= 3, final
    assert final["success_rate"] >= 0.2, final
