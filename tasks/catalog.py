"""Named tasks: every environment of the project is made by its name.

A ``TaskSpec`` holds how to build the env and what the CLI needs to train on it with
no other flag (horizon, default alpha, suggested steps, learner overrides), plus the
reward terms it declares (for combined tasks) and its extra evaluation metrics.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
from gymnasium.wrappers import TimeLimit

from composable_sql.errors import CsqlError


@dataclass(frozen=True)
class TaskSpec:
    name: str
    """Name used by the CLI and as gymnasium id ``csql/<name>``."""
    factory: Callable[..., gym.Env]
    """Builds the bare env (no time limit) from keyword arguments."""
    horizon: int
    """Episode length; the time limit truncates (never terminates) there."""
    description: str = ""
    action: str = "continuous"
    """'continuous' (Box actions in [-1, 1]^D) or 'discrete'."""
    default_alpha: float = 1.0
    default_steps: int = 10_000
    reward_terms: tuple[str, ...] = ()
    """Names of the reward terms reported in ``info['reward_terms']``."""
    learner_overrides: dict[str, Any] = field(default_factory=dict)
    """Learner config values that differ from the defaults on this task."""
    train_overrides: dict[str, Any] = field(default_factory=dict)
    """Training-loop config values that differ from the defaults on this task."""
    metrics: Callable[[list[dict]], dict] | None = None
    """Extra evaluation metrics from the final ``info`` of each episode."""
    probe_states: Callable[[Any, Any], Any] | None = None
    """(obs batch [B, S] tensor, torch.Generator) -> [B, S] observations spread over the task's state space, for the
    learner's off-data flatness prior (``SQLConfig.flat_weight``); None: the task has none."""
    relabel: Callable[[Any, Any, Any], Any] | None = None
    """(obs [N, S], act [N, A], next_obs [N, S]) numpy arrays -> [N] float32: this task's reward of stored
    transitions, so another entry's data can pre-fill a replay (``csql train --prefill``); exact where the reward
    is a function of the transition. None: the task cannot relabel."""
    dynamics: str = ""
    """The simulator setup the task's transitions come from (scene, robot, controller): tasks with the same non-empty
    value differ in their reward only, so one's stored transitions can pre-fill the other's replay (``--prefill``).
    '': not shared with any other task."""
    default_prefill: str | None = None
    """A packaged exploration dataset (``composable_sql.tasks.exploration_data``) whose transitions, relabelled with
    this task's reward, pre-fill the replay of ``csql train`` by default (``--no-prefill``: none). None: no pre-fill."""


_TASKS: dict[str, TaskSpec] = {}
_RESOLVERS: list[Callable[[str], TaskSpec | None]] = []


def register_resolver(resolver: Callable[[str], TaskSpec | None]) -> None:
    """Add a resolver for names that are not registered (``maze:FILE``, ``a+b``).

    A resolver returns a spec for names it understands and None otherwise; specs it
    builds are not cached (an edited maze file is re-read) nor registered with gymnasium.
    """
    _RESOLVERS.append(resolver)


def register_task(spec: TaskSpec) -> TaskSpec:
    """Add a task to the registry and to gymnasium as ``csql/<name>``."""
    _TASKS[spec.name] = spec
    env_id = f"csql/{spec.name}"
    if env_id not in gym.registry:
        gym.register(env_id, entry_point=spec.factory, max_episode_steps=spec.horizon)
    return spec


def task_names() -> list[str]:
    return sorted(_TASKS)


def get_task(name: str) -> TaskSpec:
    """The spec of a task, or a CsqlError that lists the known names."""
    if name in _TASKS:
        return _TASKS[name]
    for resolver in _RESOLVERS:
        spec = resolver(name)
        if spec is not None:
            return spec
    raise CsqlError(f"unknown task {name!r}; known tasks: {', '.join(task_names())}")


COMBINED_ID = "csql/combined"
"""The gymnasium id of every combined task: ``gymnasium.make("csql/combined", tasks="a+b")`` (an id cannot hold '+':
gymnasium's ``ENV_ID_RE`` allows letters, digits, ``_``, ``:``, ``.`` and ``-`` only)."""


def make_combined(tasks: str = "", **kwargs: Any) -> gym.Env:
    """``gymnasium.make(COMBINED_ID, tasks="a+b[+c...]")``: the combined task with its time limit (``make_env``)."""
    if not isinstance(tasks, str) or "+" not in tasks:
        raise CsqlError(f'gymnasium.make("{COMBINED_ID}", tasks="a+b"): tasks names two or more tasks joined by "+" '
                        f"(got {tasks!r}); a single task is csql/<name>")
    return make_env(tasks, **kwargs)


if COMBINED_ID not in gym.registry:  # no max_episode_steps: make_env's TimeLimit has each combination's horizon
    gym.register(COMBINED_ID, entry_point=make_combined)


def make_env(name: str, **kwargs: Any) -> gym.Env:
    """The task's env with its time limit (truncated=True at the horizon)."""
    spec = get_task(name)
    return TimeLimit(spec.factory(**kwargs), max_episode_steps=spec.horizon)
