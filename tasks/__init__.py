"""Every task of the project, made by name; importing this registers ``csql/<name>``."""

from composable_sql.tasks.catalog import TaskSpec, get_task, make_env, register_task, task_names
from composable_sql.tasks.multigoal import MultiGoalEnv, multigoal_metrics

register_task(
    TaskSpec(
        name="multigoal",
        factory=MultiGoalEnv,
        horizon=30,
        description="2-D point, four goals (Soft Q-Learning paper, Fig. 1)",
        default_alpha=10.0,
        default_steps=10_000,
        reward_terms=("action_cost", "distance_cost", "goal_bonus"),
        learner_overrides={"kernel_particles": 32},
        metrics=multigoal_metrics,
    )
)

__all__ = ["TaskSpec", "get_task", "make_env", "register_task", "task_names", "MultiGoalEnv"]
from composable_sql.tasks import combined as _combined  # noqa: F401,E402  (resolves a+b combined tasks)
from composable_sql.tasks import locomotion as _locomotion  # noqa: F401,E402  (swimmer-finish, ant-* tasks)
from composable_sql.tasks import maze as _maze  # noqa: F401,E402  (registers the maze-* tasks)
from composable_sql.tasks import point as _point  # noqa: F401,E402  (registers the point-* tasks)
from composable_sql.tasks.metaworld import suite as _mw  # noqa: F401,E402  (resolves mw/<task>)
from composable_sql.tasks.metaworld import variants as _mw_variants  # noqa: F401,E402  (mw-explore, mw-reach-left)
from composable_sql.tasks.robosuite import arm_family as _rs  # noqa: F401,E402  (registers reach-left, avoid-obstacle ...)
from composable_sql.tasks.robosuite import standard as _rs_std  # noqa: F401,E402  (resolves rs/<Env>)
