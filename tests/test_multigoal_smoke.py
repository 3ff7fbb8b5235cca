"""A short fixed-seed learning run on multigoal (the CI-sized learning claim).

Budget chosen from seeds 0-5 at the task's default config (alpha 10, K 32, M 16,
2x128, batch 128), warm-up 500, evaluated with 50 rollouts every 500 steps: at 3000
env steps every seed reached all 4 goals with success 0.30-0.52; at 2000 steps some
seeds reached only 1 goal. So 3000 steps with the assertion ">= 2 goals, success >= 0.2"
has margin on every seed tried, not just on the one fixed here.
(Command: python /tmp/smoke_budget.py SEED, the same call as below; see README.)
"""

from composable_sql.algos import train_on_task


def test_sql_reaches_several_goals_on_multigoal_in_3000_steps():
    out = train_on_task(
        "multigoal", "sql", steps=3000, seed=0,
        train_overrides={"eval_every": 3000, "eval_episodes": 50, "warmup_steps": 500, "learning_starts": 500},
    )
    final = out.result.curve[-1]
    assert final["step"] == 3000
    assert final["goals_reached"] >= 2, final
    assert final["success_rate"] >= 0.2, final
