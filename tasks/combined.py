"""Combined tasks ``a+b[+c...]``: the constituents' dynamics, the weighted mean of their rewards.

A combined task steps one env per constituent in lockstep with the same actions (they must
share dynamics: equal spaces, and equal observations after every reset and step, checked).
Constituents that can share one simulator step it once: when the first env has ``view(task)`` (the
arm family), the others are views of its scene, which report their part of each reset and step
(``view_reset``, ``view_step``) from the state the first env's reset and step left, the same
observations, rewards and infos as separate envs given the same seed and actions.
Its reward is the composition's r_C = sum_i w_i r_i with w_i = 1/n (the paper's mean; docs/design.md),
where r_i is the sum of the terms the constituent declares in ``info['reward_terms']`` (checked
against its reward, so an undeclared term is an error, not a silent mismatch). It ends when
any constituent ends; ``info['success']`` is the conjunction of the constituents' successes.
``info['reward_terms']`` lists every weighted term as ``task/term``; ``info['parts']`` holds
each constituent's own info.

It behaves as one gymnasium env: ``reset(seed=s)`` resets every constituent with ``s``; an unseeded
``reset()`` draws one seed from the combined env's own ``np_random`` and resets every constituent
with it (so their starts agree, and ``reset(seed=s)`` then ``reset()`` repeats). A pickled combined
env is rebuilt by name in the process that unpickles it (the constituents, such as MuJoCo scenes, need
not pickle): a fresh env with the same random state, to be reset before it is stepped.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from composable_sql.errors import CsqlError
from composable_sql.storage.spaces import space_to_json
from composable_sql.tasks.catalog import TaskSpec, get_task, register_resolver

SEPARATOR = "+"
SEED_BOUND = 2**31 - 1
"""Seeds drawn for the constituents' resets lie in [0, SEED_BOUND)."""


class CombinedEnv(gym.Env):
    """Constituent envs stepped together; reward = sum_i w_i (sum of the terms of r_i), reward units."""

    metadata = {"render_modes": []}

    def __init__(self, specs: Sequence[TaskSpec], weights: Sequence[float] | None = None, **kwargs: Any):
        self.names = [s.name for s in specs]
        self._kwargs = dict(kwargs)
        first = specs[0].factory(**kwargs)
        views = _views(first, [s.name for s in specs[1:]])
        self.shared = views is not None  # one simulator: envs[1:] are views of envs[0]'s
        self.envs = [first, *(views if views is not None else [s.factory(**kwargs) for s in specs[1:]])]
        n = len(self.envs)
        self.weights = np.full(n, 1.0 / n) if weights is None else np.asarray(weights, np.float64)
        first = self.envs[0]
        for name, env in zip(self.names[1:], self.envs[1:], strict=True):
            for key in ("observation_space", "action_space"):
                if space_to_json(getattr(env, key)) != space_to_json(getattr(first, key)):
                    raise CsqlError(
                        f"tasks {self.names[0]!r} and {name!r} cannot be combined: their {key.replace('_', ' ')}s "
                        f"differ ({getattr(first, key)} vs {getattr(env, key)})"
                    )
        self.observation_space, self.action_space = first.observation_space, first.action_space

    def _same(self, observations: list, when: str):
        for name, o in zip(self.names[1:], observations[1:], strict=True):
            if not np.allclose(np.asarray(o, np.float64), np.asarray(observations[0], np.float64)):
                raise CsqlError(
                    f"tasks {self.names[0]!r} and {name!r} do not share dynamics: their observations differ "
                    f"after {when}, so they cannot be combined"
                )
        return observations[0]

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is None:  # one start for all: each constituent's own unseeded reset would draw its own
            seed = int(self.np_random.integers(SEED_BOUND))
        if self.shared:
            outs = [self.envs[0].reset(seed=seed, options=options), *(e.view_reset() for e in self.envs[1:])]
        else:
            outs = [env.reset(seed=seed, options=options) for env in self.envs]
        obs = self._same([o for o, _ in outs], "reset")
        return obs, {**outs[0][1], "parts": dict(zip(self.names, [i for _, i in outs], strict=True))}

    def step(self, action):
        if self.shared:
            outs = [self.envs[0].step(action), *(e.view_step() for e in self.envs[1:])]
        else:
            outs = [env.step(action) for env in self.envs]
        obs = self._same([o[0] for o in outs], "a step")
        terms, parts, total = {}, {}, 0.0
        for name, w, (_, rew, _, _, info) in zip(self.names, self.weights, outs, strict=True):
            declared = info.get("reward_terms")
            if not isinstance(declared, dict):
                raise CsqlError(f"task {name!r} does not declare its reward terms in info['reward_terms']")
            r_i = float(sum(declared.values()))
            if abs(r_i - float(rew)) > 1e-6 * (1.0 + abs(float(rew))):
                raise CsqlError(f"task {name!r}: its declared reward terms sum to {r_i:g}, but its reward is {rew:g}")
            terms.update({f"{name}/{k}": float(w) * float(v) for k, v in declared.items()})
            parts[name] = info
            total += float(w) * r_i
        info = {**outs[0][4], "reward_terms": terms, "parts": parts,
                "success": all(bool(o[4].get("success", False)) for o in outs)}
        terminated = any(bool(o[2]) for o in outs)
        truncated = any(bool(o[3]) for o in outs)
        return obs, total, terminated, truncated, info

    def close(self) -> None:
        for env in self.envs[:1] if self.shared else self.envs:  # views share the first env's simulator
            env.close()

    def __reduce__(self):
        """Pickled by name (see the module docstring): rebuilt with :func:`rebuild`, its ``np_random`` state kept."""
        rng = None if self._np_random is None else self._np_random.bit_generator.state
        return rebuild, (list(self.names), self.weights.tolist(), self._kwargs, rng)

    def __deepcopy__(self, memo: dict) -> CombinedEnv:
        """A full copy, episode state included (not :meth:`__reduce__`'s fresh env): the constituents deep-copied."""
        new = type(self).__new__(type(self))
        memo[id(self)] = new
        new.__dict__.update(copy.deepcopy(self.__dict__, memo))
        return new

    def mujoco_model_data(self):
        """The first constituent's (MjModel, MjData) for recordings; None when it has no MuJoCo scene."""
        base = getattr(self.envs[0], "unwrapped", self.envs[0])
        return base.mujoco_model_data() if hasattr(base, "mujoco_model_data") else None

    def markers(self) -> dict:
        """The constituents' ``markers()`` merged (the first constituent's wins on equal names)."""
        out: dict = {}
        for env in self.envs:
            fn = getattr(getattr(env, "unwrapped", env), "markers", None)
            got = fn() if fn is not None else None
            for k, v in (got if isinstance(got, dict) else {}).items():
                out.setdefault(k, v)
        return out


def _views(first: gym.Env, names: list[str]) -> list[gym.Env] | None:
    """Views of ``first``'s simulator for the tasks ``names`` (``first.view``), or None when it has none or one of
    the tasks is not of its family."""
    view = getattr(first, "view", None)
    if view is None:
        return None
    try:
        return [view(name) for name in names]
    except CsqlError:
        return None


def rebuild(names: list[str], weights: list[float], kwargs: dict, rng_state: dict | None) -> CombinedEnv:
    """The combined env of ``names`` built anew (unpickling): the constituents made by name, the random state
    restored."""
    import composable_sql.tasks  # noqa: F401  (in a fresh process, unpickling: registers every task first)

    env = CombinedEnv([get_task(p) for p in names], weights, **kwargs)
    if rng_state is not None:
        rng = np.random.Generator(getattr(np.random, rng_state["bit_generator"])())
        rng.bit_generator.state = rng_state
        env._np_random = rng
    return env


def split_name(name: str) -> list[str]:
    """``"a+b+c"`` -> ``["a", "b", "c"]`` (at least two non-empty parts, else a CsqlError)."""
    parts = name.split(SEPARATOR)
    if len(parts) < 2 or any(not p for p in parts):
        raise CsqlError(f"combined task {name!r} must name two or more tasks joined by '+', e.g. a+b")
    return parts


def combined_spec(name: str, lookup) -> TaskSpec:
    """The TaskSpec of ``a+b[+...]`` from the constituents' specs (``lookup(name) -> TaskSpec``).

    Horizon: the shortest constituent horizon. Defaults (alpha, steps, learner and loop
    overrides) come from the first constituent; every constituent must have the same action
    kind and declare reward terms.
    """
    specs = [lookup(p) for p in split_name(name)]
    for s in specs:
        if not s.reward_terms:
            raise CsqlError(f"task {s.name!r} declares no reward terms, so it cannot be part of a combined task")
        if s.action != specs[0].action:
            raise CsqlError(
                f"tasks {specs[0].name!r} ({specs[0].action} actions) and {s.name!r} ({s.action} actions) "
                "cannot be combined"
            )
    first = specs[0]
    metric_fns = list(dict.fromkeys(s.metrics for s in specs if s.metrics is not None))

    def metrics(final_infos: list[dict]) -> dict:
        out: dict = {}
        for fn in metric_fns:
            out.update(fn(final_infos))
        return out

    return TaskSpec(
        name=name,
        factory=lambda **kw: CombinedEnv(specs, **kw),
        horizon=min(s.horizon for s in specs),
        description="combined: mean of " + ", ".join(s.name for s in specs),
        action=first.action,
        default_alpha=first.default_alpha,
        default_steps=first.default_steps,
        reward_terms=tuple(f"{s.name}/{t}" for s in specs for t in s.reward_terms),
        learner_overrides=dict(first.learner_overrides),
        train_overrides=dict(first.train_overrides),
        metrics=metrics if metric_fns else None,
        probe_states=first.probe_states,
        relabel=_mean_relabel([s.relabel for s in specs]),
        dynamics=first.dynamics if all(s.dynamics == first.dynamics for s in specs) else "",
    )


def _mean_relabel(parts: list):
    """r_C = (1/n) sum_i r_i of stored transitions, when every constituent can relabel (else None)."""
    if any(f is None for f in parts):
        return None

    def relabel(obs, act, next_obs):
        return np.mean([f(obs, act, next_obs) for f in parts], 0).astype(np.float32)

    return relabel


def _resolve(name: str) -> TaskSpec | None:
    """a+b: the combined task of registered tasks."""
    return combined_spec(name, get_task) if "+" in name else None


register_resolver(_resolve)
