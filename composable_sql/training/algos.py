"""Learning algorithms by name, and the one entry point that trains on a task.

An ``Algo`` pairs a config dataclass with a ``train_fn``; ``train_on_task`` resolves
defaults (task overrides, then user overrides), trains and returns the policy.
The discrete learners (mazes: soft-q, q-learning, soft-dqn) are registered at the end, the same way.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, replace

import gymnasium as gym
import numpy as np
import torch

from composable_sql.config_fields import apply_overrides, set_key, validate_config, validate_values
from composable_sql.errors import CsqlError
from composable_sql.learners.ddpg import DDPGConfig, DDPGLearner
from composable_sql.learners.soft_dqn import SoftDQNConfig, SoftDQNLearner
from composable_sql.learners.sql import SoftQLearner, SQLConfig
from composable_sql.learners.tabular import QLearningConfig, SoftQConfig, TabularLearner
from composable_sql.seeding import check_seed
from composable_sql.tasks import get_task, make_env
from composable_sql.training.loop import TrainConfig, TrainResult, loop_meta, train
from composable_sql.training.prefill import check_prefill_run
from composable_sql.training.tabular_loop import train_tabular


@dataclass
class TrainOutput:
    policy: torch.nn.Module
    result: TrainResult
    replay_states: np.ndarray | None
    learner_config: object
    train_config: TrainConfig
    replay_transitions: dict[str, np.ndarray] | None = None
    """A bounded sample of (obs, act, next_obs, terminated), for the composition bounds."""
    reward_mean: float | None = None
    """r_bar of reward centering at the end (None when centering is off): the policy's Q and soft values are
    those of the reward r - r_bar, i.e. the uncentered ones minus r_bar / (1 - gamma) (``centered_return``)."""


TrainFn = Callable[..., TrainOutput]


@dataclass(frozen=True)
class Algo:
    name: str
    config_cls: type
    action: str  # 'continuous' or 'discrete'
    train_fn: TrainFn
    description: str = ""
    replay: bool = True
    """Learns from a replay buffer (so ``learning_starts`` applies)."""


ALGOS: dict[str, Algo] = {}


def register_algo(algo: Algo) -> None:
    ALGOS[algo.name] = algo


def get_algo(name: str) -> Algo:
    try:
        return ALGOS[name]
    except KeyError:
        raise CsqlError(f"unknown algo {name!r}; choose one of {', '.join(sorted(ALGOS))}") from None


def check_algo_fits(algo_obj: Algo, spec) -> None:
    """An algo for continuous actions on a discrete task (or the reverse) is refused, naming the ones that fit."""
    if algo_obj.action != spec.action:
        raise CsqlError(
            f"algo {algo_obj.name!r} is for {algo_obj.action} actions but task {spec.name!r} has "
            f"{spec.action} actions; choose one of "
            f"{', '.join(sorted(a for a, o in ALGOS.items() if o.action == spec.action))}"
        )


def resolve_device(device: str) -> str:
    """Validate a torch device string; CUDA requested without CUDA is a clear error."""
    try:
        dev = torch.device(device)
    except RuntimeError:
        raise CsqlError(f"unknown device {device!r}; use cpu or cuda[:N]") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise CsqlError("cuda requested but no CUDA device is available to torch", field="device")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise CsqlError(f"{device}: torch sees {torch.cuda.device_count()} CUDA device(s)", field="device")
    if dev.type not in ("cpu", "cuda"):
        raise CsqlError(f"unsupported device {device!r}; use cpu or cuda[:N]")
    return str(dev)


def train_replay_learner(learner, spec, cfg, tcfg: TrainConfig, env_fn, progress, checkpoint, resume, meta,
                         on_eval=None, prefill=None):
    """Run the shared replay loop for a built learner and keep the bounded replay samples."""
    result, replay = train(
        learner, env_fn, tcfg, cfg.replay_size, cfg.batch_size, spec.metrics,
        checkpoint=checkpoint, resume=resume, progress=progress, meta=meta, on_eval=on_eval, prefill=prefill,
    )
    states = replay.sample_states(tcfg.state_sample, np.random.default_rng(tcfg.seed))
    transitions = replay.sample_transitions(tcfg.state_sample, np.random.default_rng(tcfg.seed + 1))
    return TrainOutput(learner.policy, result, states, cfg, tcfg, transitions, getattr(learner, "reward_mean", None))


def _continuous_train(
    learner_cls, spec, cfg, tcfg: TrainConfig, env_fn, device, progress, checkpoint, resume, meta, on_eval=None,
    prefill=None,
) -> TrainOutput:
    env = env_fn()
    if not isinstance(env.action_space, gym.spaces.Box):
        raise CsqlError(f"task {spec.name!r} has discrete actions; use a discrete algo")
    obs_dim = int(np.prod(env.observation_space.shape))
    act_dim = int(np.prod(env.action_space.shape))
    learner = learner_cls(obs_dim, act_dim, cfg, device, tcfg.seed)
    return train_replay_learner(learner, spec, cfg, tcfg, env_fn, progress, checkpoint, resume, meta, on_eval,
                                prefill)


def _sql_train(*args, **kwargs) -> TrainOutput:
    return _continuous_train(SoftQLearner, *args, **kwargs)


def _ddpg_train(*args, **kwargs) -> TrainOutput:
    return _continuous_train(DDPGLearner, *args, **kwargs)


register_algo(Algo("sql", SQLConfig, "continuous", _sql_train, "soft Q-learning + amortized SVGD"))
register_algo(Algo("ddpg", DDPGConfig, "continuous", _ddpg_train, "DDPG with OU noise (baseline)"))


def build_configs(
    spec,
    algo: Algo,
    steps: int | None = None,
    seed: int = 0,
    alpha: float | None = None,
    overrides: list[str] | None = None,
    train_overrides: dict | None = None,
):
    """Learner and loop configs: dataclass defaults < task overrides < user values."""
    check_seed(seed)
    if steps is not None and steps <= 0:  # the arguments first (then the overrides)
        raise CsqlError(f"must be a positive number of env steps (got {steps})", field="steps")
    if alpha is not None and not alpha > 0:
        raise CsqlError(f"must be > 0 (got {alpha})", field="alpha")
    cfg = algo.config_cls()
    fields = {f for f in asdict(cfg)}
    own_args = {"steps", "seed"}  # loop fields that ``csql config`` lists but the steps / seed arguments set
    loop_fields = set(asdict(TrainConfig())) - own_args
    for o in overrides or []:
        if (key := set_key(o)) in own_args:
            raise CsqlError(f"{key}: give it as `{key}` N, its own flag", field="set")
    task_vals = {k: v for k, v in spec.learner_overrides.items() if k in fields}
    if "alpha" in fields:
        task_vals.setdefault("alpha", spec.default_alpha)
    # an override key=value goes to the learner's config, or to the loop's for loop fields
    learner_sets = [o for o in overrides or [] if set_key(o) not in loop_fields]
    loop_sets = [o for o in overrides or [] if o not in learner_sets]
    cfg = apply_overrides(cfg, task_vals, learner_sets, other_fields=loop_fields)
    if alpha is not None:
        if "alpha" not in fields:
            raise CsqlError(f"algo {algo.name!r} has no alpha")
        cfg = replace(cfg, alpha=alpha)
    if "alpha" in fields and not cfg.alpha > 0:
        raise CsqlError(f"alpha must be > 0 (got {cfg.alpha})")
    validate_values(train_overrides or {})  # the loop values given as arguments, named as such
    tcfg = TrainConfig(steps=spec.default_steps if steps is None else steps, seed=seed)
    tcfg = replace(tcfg, **{**spec.train_overrides, **(train_overrides or {})})
    tcfg = apply_overrides(tcfg, None, loop_sets)
    if tcfg.steps <= 0:
        raise CsqlError(f"must be a positive number of env steps (got {tcfg.steps})", field="steps")
    validate_config(cfg)
    validate_config(tcfg)
    return cfg, tcfg


def prepare(
    task: str,
    algo: str = "sql",
    steps: int | None = None,
    seed: int = 0,
    alpha: float | None = None,
    overrides: list[str] | None = None,
    train_overrides: dict | None = None,
    device: str = "cpu",
):
    """Validate everything a training run needs; returns (spec, algo, cfg, tcfg, device)."""
    spec, algo_obj = get_task(task), get_algo(algo)
    check_algo_fits(algo_obj, spec)
    cfg, tcfg = build_configs(spec, algo_obj, steps, seed, alpha, overrides, train_overrides)
    return spec, algo_obj, cfg, tcfg, resolve_device(device)


def train_on_task(task: str, algo: str = "sql", *args, progress=None, checkpoint=None, resume=None,
                  on_eval=None, prefill=None, prefill_record: dict | None = None, **kwargs) -> TrainOutput:
    """Train ``algo`` on the named task with its defaults; the library's main job.

    Takes ``prepare``'s arguments (steps, seed, alpha, overrides, train_overrides, device),
    plus a progress callback, checkpoint/resume paths and ``on_eval(t, policy)``, called after
    each periodic evaluation (continuous algos only); ``prefill``: relabelled transitions put in the replay
    before the first step (``composable_sql.training.prefill.relabelled``; continuous algos, not with ``resume``);
    ``prefill_record``: where they came from (the card's ``prefill``), kept in the checkpoint so that a resumed run
    must name the same source (passed with ``resume`` too, without ``prefill``).
    """
    spec, algo_obj, cfg, tcfg, device = prepare(task, algo, *args, **kwargs)
    meta = {"task": task, "algo": algo, "seed": tcfg.seed, "config": asdict(cfg), "loop": loop_meta(tcfg)}
    if prefill_record is not None:
        meta["prefill"] = {k: prefill_record.get(k) for k in ("ref", "transitions", "transitions_sha256")}
    extra = {}
    if on_eval is not None:
        if algo_obj.action != "continuous":
            raise CsqlError(f"needs a continuous algo, not {algo!r}", field="on_eval")
        extra["on_eval"] = on_eval
    if prefill is not None:
        check_prefill_run(algo_obj.action, algo, resume)
        extra["prefill"] = prefill
    return algo_obj.train_fn(
        spec, cfg, tcfg, lambda: make_env(task), device, progress, checkpoint, resume, meta, **extra
    )

# --------------------------------------------------------------------------- the discrete-action algos
def _discrete_sizes(env: gym.Env, spec) -> tuple[int, int]:
    """(n_states, n_actions) of an env with Discrete observations and actions, else a CsqlError."""
    obs, act = env.observation_space, env.action_space
    if not isinstance(act, gym.spaces.Discrete):
        raise CsqlError(f"task {spec.name!r} has continuous actions; use sql or ddpg")
    if not isinstance(obs, gym.spaces.Discrete):
        raise CsqlError(f"task {spec.name!r} has non-discrete observations; discrete algos need cell indices")
    return int(obs.n), int(act.n)


def _tabular_train(spec, cfg, tcfg, env_fn, device, progress, checkpoint, resume, meta) -> TrainOutput:
    if checkpoint is not None or resume is not None:
        raise CsqlError("tabular learners (soft-q, q-learning) take no `checkpoint`/`resume`; a run takes seconds")
    env = env_fn()
    n_states, n_actions = _discrete_sizes(env, spec)
    try:
        learner = TabularLearner.from_config(cfg, n_states, n_actions, tcfg.seed)
    except ValueError as e:
        raise CsqlError(str(e)) from None
    result = train_tabular(learner, env, tcfg, eval_env=env_fn(), metrics_fn=spec.metrics, progress=progress)
    visited = np.flatnonzero(learner.visits.sum(1) > 0)
    rng = np.random.default_rng(tcfg.seed)
    states = rng.permutation(visited)[: tcfg.state_sample].astype(np.float32).reshape(-1, 1)
    return TrainOutput(learner.policy, result, states, cfg, tcfg)


def _soft_dqn_train(spec, cfg, tcfg, env_fn, device, progress, checkpoint, resume, meta) -> TrainOutput:
    env = env_fn()
    n_states, n_actions = _discrete_sizes(env, spec)
    base = env.unwrapped
    height, width = getattr(base, "height", 1), getattr(base, "width", n_states)
    if not cfg.gamma < 1 or not cfg.alpha > 0 or not cfg.hidden:
        raise CsqlError(f"soft-dqn needs 0 < alpha, gamma < 1 and a hidden layer (got {cfg})")
    learner = SoftDQNLearner(n_states, n_actions, height, width, cfg, device, tcfg.seed)
    return train_replay_learner(learner, spec, cfg, tcfg, env_fn, progress, checkpoint, resume, meta)


register_algo(Algo("soft-q", SoftQConfig, "discrete", _tabular_train, "tabular soft Q-learning, softmax(Q/alpha)",
                   replay=False))
register_algo(Algo("q-learning", QLearningConfig, "discrete", _tabular_train, "tabular Q-learning, epsilon-greedy",
                   replay=False))
register_algo(Algo("soft-dqn", SoftDQNConfig, "discrete", _soft_dqn_train, "neural soft Q-learning on cell coords"))
