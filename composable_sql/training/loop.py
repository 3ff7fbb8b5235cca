"""The training loop: collect, store, update, evaluate, checkpoint (reads top to bottom).

Works for any learner with ``act(obs)``, ``update(batch)``, ``policy``, ``state_dict()``
and ``load_state_dict()``. Checkpoints really resume: learner (networks, optimizers,
generators), replay, loop counters, numpy RNG, and the current episode, which is
re-simulated from its reset seed and the actions taken so far.
"""

from __future__ import annotations

import glob
import json
import os
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from composable_sql.config_fields import check_removed_fields
from composable_sql.errors import CsqlError, one_line
from composable_sql.evaluation import rollout, step_success, summarize
from composable_sql.learners.replay import ReplayBuffer
from composable_sql.seeding import TRAIN_EPISODES, episode_seed
from composable_sql.storage.atomic import fsync_folder, is_leftover, temp_suffix


@dataclass
class TrainConfig:
    """Training-loop settings (the learner's hyperparameters live in its own config)."""

    steps: int = 10_000
    """Total environment steps."""
    warmup_steps: int = 1000
    """Steps with uniform-random actions before the learner acts."""
    learning_starts: int = 1000
    """Replay size at which gradient updates begin."""
    updates_per_step: int = 1
    """Gradient steps per environment step."""
    eval_every: int = 2000
    """Environment steps between evaluations (0: only at the end)."""
    eval_episodes: int = 10
    """Episodes per periodic evaluation."""
    checkpoint_every: int = 0
    """Environment steps between checkpoints (0: only at the end, if a path is set)."""
    state_sample: int = 2000
    """Replay states kept with the saved policy (for fitting composed samplers)."""
    seed: int = 0
    """Seeds networks, noise, replay sampling and episode resets."""


@dataclass
class TrainResult:
    curve: list[dict] = field(default_factory=list)
    """One row per evaluation: step, wall_s, train_wall_s and the evaluation metrics."""
    episodes: list[dict] = field(default_factory=list)
    """One row per training episode: step, return, length, success (and final info goal)."""
    final: dict = field(default_factory=dict)
    steps: int = 0
    wall_s: float = 0.0


ProgressFn = Callable[[int, dict], None]


def loop_meta(cfg: TrainConfig) -> dict:
    """The loop settings a resumed run must share with its checkpoint (for the checkpoint's metadata)."""
    return {"warmup_steps": cfg.warmup_steps, "learning_starts": cfg.learning_starts,
            "updates_per_step": cfg.updates_per_step}


def train(
    learner,
    env_fn: Callable[[], gym.Env],
    cfg: TrainConfig,
    replay_size: int,
    batch_size: int,
    metrics_fn=None,
    checkpoint: str | Path | None = None,
    resume: str | Path | None = None,
    progress: ProgressFn | None = None,
    meta: dict | None = None,
    on_eval: Callable[[int, torch.nn.Module], None] | None = None,
    prefill: dict[str, np.ndarray] | None = None,
) -> tuple[TrainResult, ReplayBuffer]:
    """Train ``learner`` for ``cfg.steps`` env steps in total (a resumed run continues).

    ``on_eval(t, policy)``, if given, is called after each evaluation (e.g. to write a recording);
    its time counts as evaluation time. ``prefill``: transitions (obs, act, rew, next_obs, terminated) put in
    the replay before the first step (``training.prefill``; not with ``resume``, whose replay holds them).
    """
    env, eval_env = env_fn(), env_fn()
    obs_dim = int(np.prod(env.observation_space.shape)) if env.observation_space.shape else 1
    discrete = isinstance(env.action_space, gym.spaces.Discrete)
    act_dim = 1 if discrete else int(np.prod(env.action_space.shape))
    replay = ReplayBuffer(obs_dim, act_dim, replay_size, discrete)  # np.zeros: pages on touch
    rng = np.random.default_rng(cfg.seed)  # warm-up actions and replay sampling
    device = getattr(learner, "device", torch.device("cpu"))
    # n-step TD targets (a learner that has them; n may change with its update count): n-step windows
    gamma = float(getattr(learner, "gamma", 1.0))

    result = TrainResult()
    t, episode, ep_ret, ep_len, ep_actions = 0, 0, 0.0, 0, []
    wall_offset, eval_time = 0.0, 0.0
    if resume is not None:
        state = _load_checkpoint(resume, meta)
        try:
            learner.load_state_dict(state["learner"])
            replay.load_state_dict(state["replay"])
            rng.bit_generator.state = json.loads(state["rng"])
            loop = json.loads(state["loop"])
            t, episode, ep_ret, ep_len = loop["t"], loop["episode"], loop["ep_ret"], loop["ep_len"]
            wall_offset, eval_time = loop["wall_s"], loop["eval_s"]
            result.curve, result.episodes = loop["curve"], loop["episodes"]
            saved = state["ep_actions"].numpy()
            width = saved.reshape(len(saved), -1).shape[1] if saved.size else act_dim
            if not discrete and width != act_dim:
                raise ValueError(f"the episode's saved actions have {width} dimensions, the task {act_dim}")
        except (KeyError, ValueError, TypeError, RuntimeError, AttributeError) as e:  # JSONDecodeError is a ValueError
            raise _damaged(resume, e) from None
        ep_actions = [int(a) for a in saved] if discrete else list(saved)
        if t > cfg.steps:
            raise CsqlError(f"checkpoint is at step {t}, beyond the requested {cfg.steps} steps")
    elif prefill is not None:
        replay.add_rows(prefill)
    obs, _ = env.reset(seed=episode_seed(cfg.seed, TRAIN_EPISODES, episode))
    ep_success = False  # a success at some step so far (evaluation.step_success: the rule evaluation counts by)
    for a in ep_actions:  # re-simulate the interrupted episode to its current state (and its success so far)
        obs, _, _, _, info = env.step(a)
        ep_success = ep_success or step_success(info)
    if not ep_actions and hasattr(learner, "episode_start"):
        learner.episode_start()

    recent = deque(result.episodes[-20:], maxlen=20)
    start = time.perf_counter() - wall_offset
    rate_t0, rate_clock, rate_eval = t, time.perf_counter(), eval_time  # the rate window: training time only
    n_updates = rate_u0 = 0  # gradient steps, for the progress bar's updates/s
    while t < cfg.steps:
        # 1. act: uniform random during warm-up, then the learner's policy
        if t < cfg.warmup_steps:
            # from the checkpointed rng (not env.action_space's own), so a resume is exact
            n_act = env.action_space.n if discrete else 0
            action = int(rng.integers(n_act)) if discrete else rng.uniform(-1, 1, act_dim).astype(np.float32)
        else:
            action = learner.act(obs)
        next_obs, reward, terminated, truncated, info = env.step(action)
        # 2. store: terminated and truncated kept apart (a time limit is not an end)
        replay.add(obs, action, reward, next_obs, terminated, truncated)
        ep_ret, ep_len = ep_ret + float(reward), ep_len + 1
        ep_success = ep_success or step_success(info)
        ep_actions.append(np.asarray(action))
        t += 1
        if terminated or truncated:
            row = {
                "step": t,
                "return": ep_ret,
                "length": ep_len,
                "success": ep_success,
            }
            if "goal" in info:
                row["goal"] = int(info["goal"])
            result.episodes.append(row)
            recent.append(row)
            episode, ep_ret, ep_len, ep_success, ep_actions = episode + 1, 0.0, 0, False, []
            obs, _ = env.reset(seed=episode_seed(cfg.seed, TRAIN_EPISODES, episode))
            if hasattr(learner, "episode_start"):
                learner.episode_start()
        else:
            obs = next_obs
        # 3. learn: one (or updates_per_step) gradient step(s) per env step
        if len(replay) >= cfg.learning_starts:
            for _ in range(cfg.updates_per_step):
                learner.update(replay.sample(batch_size, rng, device, int(getattr(learner, "n_step", 1)), gamma))
                n_updates += 1
        # 4. evaluate on a separate env with its own seeds
        if (cfg.eval_every and t % cfg.eval_every == 0) or t == cfg.steps:
            e0 = time.perf_counter()
            ev = summarize(
                rollout(learner.policy, eval_env, cfg.eval_episodes, cfg.seed + 7919), metrics_fn
            )
            if on_eval is not None:
                on_eval(t, learner.policy)
            eval_time += time.perf_counter() - e0
            wall = time.perf_counter() - start
            alpha = getattr(learner.policy, "alpha", None)  # the temperature then (scheduled or adapted)
            result.curve.append({"step": t, "wall_s": wall, "train_wall_s": wall - eval_time, **ev,
                                 **({"alpha": float(alpha)} if isinstance(alpha, (int, float)) else {})})
        # 5. checkpoint
        if checkpoint is not None and (
            (cfg.checkpoint_every and t % cfg.checkpoint_every == 0) or t == cfg.steps
        ):
            loop = {
                "t": t, "episode": episode, "ep_ret": ep_ret, "ep_len": ep_len,
                "wall_s": time.perf_counter() - start, "eval_s": eval_time,
                "curve": result.curve, "episodes": result.episodes,
            }
            _save_checkpoint(checkpoint, learner, replay, rng, loop, ep_actions, act_dim, meta)
        if progress is not None and (t % 50 == 0 or t == cfg.steps):
            now = time.perf_counter()
            dt = max(now - rate_clock - (eval_time - rate_eval), 1e-9)  # an evaluation's time is not training's
            sps, ups = (t - rate_t0) / dt, (n_updates - rate_u0) / dt
            rate_t0, rate_u0, rate_clock, rate_eval = t, n_updates, now, eval_time
            progress(t, _stats(recent, result.curve, sps, ups))
    result.steps, result.wall_s = t, time.perf_counter() - start
    result.final = result.curve[-1] if result.curve else {}
    return result, replay


def _stats(recent, curve, sps: float, ups: float) -> dict:
    """The progress bar's fields: env steps/s and gradient updates/s since the last tick, the mean return and
    success of the last 20 training episodes, the last evaluation's return."""
    out = {"steps_per_s": sps, "updates_per_s": ups}
    if recent:
        out["return"] = float(np.mean([r["return"] for r in recent]))
        out["success"] = float(np.mean([r["success"] for r in recent]))
    if curve:
        out["eval_return"] = curve[-1]["mean_return"]
    return out


def _save_checkpoint(path, learner, replay, rng, loop, ep_actions, act_dim, meta) -> None:
    """Plain tensors, numbers and JSON strings only: loadable with weights_only=True."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # actions of the episode in progress: [n, act_dim] floats, or [n] ints (discrete)
    acts = np.stack(ep_actions) if ep_actions else np.zeros((0, act_dim), np.float32)
    state = {
        "format": "csql-checkpoint-1",
        "meta": json.dumps(meta or {}, default=str, sort_keys=True),
        "learner": learner.state_dict(),
        "replay": replay.state_dict(),
        "rng": json.dumps(rng.bit_generator.state),
        "loop": json.dumps(loop, default=float),
        "ep_actions": torch.from_numpy(np.ascontiguousarray(acts)),
    }
    # as crash-safe as a registry save (composable_sql.storage.atomic): a temp file of this write only, fsynced, renamed
    # over the previous checkpoint, the folder fsynced; a kill at any point leaves the previous checkpoint whole
    prefix = checkpoint_temp_prefix(path)
    for p in path.parent.glob(f"{glob.escape(prefix)}*"):  # what killed writes of this checkpoint left
        if p.is_file() and is_leftover(p, prefix):
            p.unlink(missing_ok=True)
    tmp = path.with_name(prefix + temp_suffix())
    try:
        with open(tmp, "wb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        fsync_folder(path.parent)
    except (OSError, RuntimeError) as e:  # torch's writer reports a failed write (a full disk) as a RuntimeError
        raise CsqlError(f"could not write the checkpoint {path} ({type(e).__name__}: {one_line(e)}); "
                        "the previous checkpoint, if any, is unchanged") from None
    finally:
        tmp.unlink(missing_ok=True)


def checkpoint_temp_prefix(path: Path) -> str:
    """The name prefix of ``path``'s temp files: ``.<name>.tmp-`` (then ``<pid>-<hex>-<host>``)."""
    return f".{path.name}.tmp-"


ADDED_CONFIG_FIELDS = {"reward_center": 0.0}
"""Learner config fields added after checkpoints were first written, with the value an older run behaved as:
a checkpoint without the field resumes a run that has it at this value (and is refused at any other). Fields
removed since are ``config_fields.REMOVED_FIELDS``."""


def first_difference(a, b, prefix: str = "") -> tuple[str, object, object] | None:
    """The first (dotted key, a's value, b's value) where two nested dicts differ, or None."""
    if isinstance(a, dict) and isinstance(b, dict):
        for key in sorted(set(a) | set(b)):
            found = first_difference(a.get(key), b.get(key), f"{prefix}.{key}" if prefix else str(key))
            if found is not None:
                return found
        return None
    return None if a == b else (prefix, a, b)


def _damaged(path, err: Exception) -> CsqlError:
    return CsqlError(f"checkpoint {path} is damaged ({type(err).__name__}: {one_line(err)})")


def check_checkpoint_file(path) -> None:
    """``path`` is a readable csql checkpoint (the CLI checks this before it prints anything about the run; whether
    it fits the run is checked when the run resumes). Memory-mapped, so a large replay is not read twice."""
    _load_checkpoint(path, None, mmap=True)


def _load_checkpoint(path, meta, mmap: bool = False) -> dict:
    path = Path(path)
    if not path.is_file():
        raise CsqlError(f"no checkpoint at {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True, mmap=mmap)
    except Exception as e:  # noqa: BLE001 - any unpickling failure is a bad file
        raise CsqlError(f"{path} is not a readable csql checkpoint ({type(e).__name__})") from None
    if not isinstance(state, dict) or state.get("format") != "csql-checkpoint-1":
        raise CsqlError(f"{path} is not a csql checkpoint")
    if meta is not None:
        try:
            saved = json.loads(state["meta"])
            if not isinstance(saved, dict):
                raise ValueError("meta is not a JSON object")
        except (KeyError, TypeError, ValueError) as e:
            raise _damaged(path, e) from None
        want = json.loads(json.dumps(meta, default=str, sort_keys=True))
        if isinstance(saved.get("config"), dict) and isinstance(want.get("config"), dict):
            # a removed field at the value runs now behave as is dropped, at another value refused
            saved["config"] = check_removed_fields(str(saved.get("algo")), saved["config"], "checkpoint")
            # written before a config field existed: that run behaved as the field's original value
            added = {k: v for k, v in ADDED_CONFIG_FIELDS.items() if k in want["config"]}
            saved["config"] = {**added, **saved["config"]}
        diff = first_difference(saved, want)
        if diff is not None:  # name the innermost field that differs
            key, a, b = diff
            raise CsqlError(f"checkpoint was made with {key}={a!r}, this run has {b!r}")
    return state

