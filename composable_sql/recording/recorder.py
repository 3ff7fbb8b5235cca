"""Roll a policy out and write what happened as a Rerun recording (``.rrd``); docs/recording.md.

Knows no task: everything comes from the env's ``info`` (``reward_terms``, ``success``,
``collision``, ``eef_pos`` or a 2-D ``pos``, ``target``), from an optional ``markers()`` and
``mujoco_model_data()`` -> (MjModel, MjData) on the bare env, and from the policy
(``q_value``, ``soft_value``, and for a ComposedPolicy ``q_parts``).

One timeline, ``step``: env steps over the whole recording (episodes play back to back, so its row
count is the number of steps taken). It is the only timeline of the recording's own, which is what
makes the viewer open on it: rerun 0.23's blueprint cannot name the active timeline, and its viewer
opens on the first user timeline in name order (an ``episode`` timeline opened first, at #0, with the
plots empty). The episode index of every row is the ``episode`` series; episodes are told apart by the
colour of their path and points, and their starts and ends are ``events``.
Row k is the k-th decision: the action a_k taken at s_k, Q(s_k, a_k), V(s_k), and its result
(reward r_k, body poses and end-effector after the step).

Everything per step is buffered for the episode and sent with one ``send_columns`` call per
entity per episode; the episode's end-effector path is one line strip logged once, at the
episode's first step.
"""

from __future__ import annotations

import math
import os
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from composable_sql.composition.bounds import composition_steps_importance
from composable_sql.composition.qsum import ComposedPolicy
from composable_sql.errors import CsqlError
from composable_sql.evaluation import rollout, step_success
from composable_sql.models.energy_policy import EnergyPolicy
from composable_sql.recording.mujoco_scene import BACKDROP, MujocoScene, entity_name, z_to_axis_xyzw

VALUE_SAMPLES = 64
"""Default uniform actions per state for the recorded soft value V(s) (importance sampling, docs/design.md;
the same M as ``EnergyPolicy.soft_value``): the dominant recording cost with 2x256 networks."""
DIVERGENCE_SAMPLES = 1024
"""Uniform actions per state for the composed policy's per-state divergence terms."""
DIVERGENCE_POINTS = 50
"""Default: at most this many divergence states per episode (every ceil(T / 50) steps; 1 for T <= 50)."""
VIDEO_SIZE = (240, 320)
"""(height, width) of ``video`` frames."""
TIMELINE = "step"
"""The recording's timeline (module docstring)."""
EPISODE_COLORS = np.array([[255, 140, 0], [0, 170, 255], [230, 60, 200], [120, 220, 60], [255, 220, 40],
                           [160, 110, 255]], np.uint8)
"""End-effector path and point colour of episode i: ``EPISODE_COLORS[i % 6]``."""
MARKER_COLORS = ((0.9, 0.2, 0.2, 0.6), (0.65, 0.65, 0.65, 0.6), (0.1, 0.85, 0.3, 0.8), (0.2, 0.5, 1.0, 0.7),
                 (1.0, 0.85, 0.1, 0.7))
"""rgba in [0, 1] of the i-th ``markers()`` entry that has none (robosuite tasks: obstacle red, workspace grey,
target region green)."""


@dataclass
class EpisodeBuffer:
    """One episode, step by step (row k: decision at s_k, its result after the step)."""

    obs: list[np.ndarray] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)
    terms: dict[str, list[float]] = field(default_factory=dict)
    eef: list[np.ndarray] = field(default_factory=list)
    positions: list[np.ndarray] = field(default_factory=list)
    quats: list[np.ndarray] = field(default_factory=list)
    events: list[tuple[int, str, str]] = field(default_factory=list)
    """(row, level, text)."""
    frames: list[tuple[int, np.ndarray]] = field(default_factory=list)
    """(row, RGB frame) every ``video_every`` rows."""
    target: np.ndarray | None = None
    markers: dict | None = None

    def __len__(self) -> int:
        return len(self.rewards)


@dataclass
class RecordingSummary:
    path: Path
    episodes: list[dict]
    """Per episode: episode, seed, return, length, success (and collisions when the env reports them)."""
    steps: int
    rollout_s: float
    """Acting and env stepping (what an evaluation costs anyway)."""
    record_s: float
    """Everything the recording adds: buffering poses, Q/V/divergence evaluation, logging, writing."""
    composed: bool = False
    divergence_every: int | None = None
    """Steps between the divergence states (composed policies; the largest used over the episodes)."""

    @property
    def overhead_per_episode_s(self) -> float:
        return self.record_s / max(len(self.episodes), 1)


def position_3d(info: dict) -> np.ndarray | None:
    """The end-effector position to draw: ``info['eef_pos']`` (3-D), else a 2-D ``info['pos']`` at z = 0."""
    for key in ("eef_pos", "pos"):
        if key in info:
            p = np.asarray(info[key], np.float32).reshape(-1)
            if p.size in (2, 3):
                return np.pad(p, (0, 3 - p.size))
    return None


def bare_env(env: gym.Env):
    return getattr(env, "unwrapped", env)


def check_recordable(policy) -> None:
    """Refuse anything but a continuous energy-based policy (one line, naming the type)."""
    if not isinstance(policy, EnergyPolicy):
        raise CsqlError(
            "recording needs a continuous energy-based policy (EnergyPolicy / ComposedPolicy); "
            f"got {type(policy).__name__}"
        )


@torch.no_grad()
def value_series(
    policy, obs: np.ndarray, actions: np.ndarray, generator: torch.Generator, divergence_every: int = 1,
    value_samples: int = VALUE_SAMPLES,
) -> dict[str, np.ndarray | tuple[np.ndarray, np.ndarray]]:
    """Per-step value curves of one episode (plain tensors in, numpy out).

    ``q``: Q(s_k, a_k) of the chosen actions [T]; ``soft_v``: V(s_k) = alpha log INT exp(Q/alpha) da,
    importance-sampled with ``value_samples`` uniform actions [T]
    (V ~= alpha [logsumexp_j(Q(s, a_j)/alpha - log q(a_j)) - log M], ``maxent.soft_value.soft_value_importance``).
    For a ComposedPolicy also ``q_parts``: each constituent's Q_i(s_k, a_k) [n, T], and ``gap`` / ``lemma1``
    as (rows, values): the per-state terms g(s) = sum_i w_i V_i - V_Sigma and alpha D(s) = sum_i V_i - n V_mean of
    ``composition.bounds.composition_steps_importance`` (reward units), every ``divergence_every`` rows.
    """
    dev = policy.device
    o = torch.as_tensor(np.asarray(obs, np.float32), device=dev).reshape(len(obs), policy.obs_dim)
    a = torch.as_tensor(np.asarray(actions, np.float32), device=dev).reshape(len(obs), policy.act_dim)
    out: dict = {
        "q": policy.q_value(o, a).cpu().numpy(),
        "soft_v": policy.soft_value(o, value_samples, generator).cpu().numpy(),
    }
    if isinstance(policy, ComposedPolicy):
        out["q_parts"] = policy.q_parts(o, a[:, None, :])[:, :, 0].cpu().numpy()  # [n, T, 1] -> [n, T]
        rows = np.arange(0, len(obs), divergence_every)
        gap, spread = composition_steps_importance(
            policy.q_parts, policy.weights, o[rows], policy.alpha, policy.act_dim, generator, DIVERGENCE_SAMPLES
        )
        out["gap"], out["lemma1"] = (rows, gap.cpu().numpy()), (rows, spread.cpu().numpy())
    return out


def default_recording_path(policy_name: str, task: str, seed: int, root: Path | str = "recordings") -> Path:
    """``recordings/<name>-<task>-seed<S>.rrd`` with path separators and odd characters made safe."""
    name = entity_name(Path(str(policy_name).rstrip("/")).name.removesuffix(".pt").replace("@", "-v"), "policy")
    return Path(root) / f"{name}-{entity_name(task.replace('/', '-'), 'task')}-seed{seed}.rrd"


def _markers(base) -> dict:
    """``markers()`` of the bare env, if any: {name: {"pos": xyz, "radius" | "half_sizes": ..., "rgba": ...}}."""
    fn = getattr(base, "markers", None)
    if fn is None:
        return {}
    got = fn()
    return dict(got) if isinstance(got, dict) else {}


class _Renderer:
    """Camera frames of the MuJoCo scene (``MUJOCO_GL=egl`` headless); a one-line error if unavailable."""

    def __init__(self, model, size: tuple[int, int] = VIDEO_SIZE):
        # MuJoCo picks its GL backend when it is first imported: this only helps if it was not yet
        os.environ.setdefault("MUJOCO_GL", "egl")
        try:
            import mujoco  # deferred: MuJoCo, only when a scene is drawn

            h = min(size[0], int(model.vis.global_.offheight))
            w = min(size[1], int(model.vis.global_.offwidth))
            self._r = mujoco.Renderer(model, h, w)
        except Exception as e:  # noqa: BLE001 - any GL failure means: no video here
            msg = str(e).splitlines()[0] if str(e) else type(e).__name__
            raise CsqlError(
                f"--video: MuJoCo cannot render here ({msg}); start with MUJOCO_GL=egl (or osmesa) set"
            ) from None

    def frame(self, data) -> np.ndarray:
        self._r.update_scene(data)
        return self._r.render().copy()

    def close(self) -> None:
        self._r.close()


SCENE_CONTENTS = ["+ $origin/**", f"- /{BACKDROP}/**"]
"""The 3-D view's contents (origin ``world``): everything but the backdrop (``recording.mujoco_scene.BACKDROP``:
an arena's floor and walls, mocap handles), so that the view's default camera, which frames the
bounding box of what the view shows, frames the workspace: the table, the arm, the objects, the
``markers()`` (column, target region, workspace box), the target and the end-effector path."""


def _blueprint(composed: bool, video: bool):
    """Scene (+ camera) and events on the left; rewards, Q/V, actions (+ divergence) on the right.

    The 3-D view shows ``world`` without the backdrop (``SCENE_CONTENTS``); its ``world/eef`` points are
    the path so far: a visible range on the ``step`` timeline up to the time cursor, each episode in its
    colour (the current episode's whole path is the line strip ``world/eef_path``).
    """
    import rerun.blueprint as rrb  # deferred: rerun-sdk, only when recording

    # the cursor itself as a plain int: TimeRangeBoundary.cursor_relative(seq=0) makes a TimeInt, whose
    # __array__ passes copy= to np.asarray, which numpy < 2 refuses (a RerunWarning, the range dropped)
    at_cursor = rrb.TimeRangeBoundary(kind="cursor_relative", inner=0)
    so_far = rrb.VisibleTimeRange(TIMELINE, start=rrb.TimeRangeBoundary.infinite(), end=at_cursor)
    trail = rrb.VisibleTimeRanges([so_far])
    left = [rrb.Spatial3DView(origin="world", contents=SCENE_CONTENTS, name="scene", overrides={"world/eef": trail})]
    if video:
        left.append(rrb.Spatial2DView(origin="camera", name="camera"))
    left.append(rrb.TextLogView(origin="events", name="events"))
    right = [
        rrb.TimeSeriesView(origin="reward", name="reward and its terms"),
        rrb.TimeSeriesView(origin="value", name="Q(s, a), V(s)" + (", constituents' Q" if composed else "")),
        rrb.TimeSeriesView(origin="action", name="action"),
    ]
    if composed:
        right.append(rrb.TimeSeriesView(origin="divergence", name="per-state divergence (reward units)"))
    shares = [3, 2, 1] if video else [2, 1]  # the scene the largest view
    return rrb.Blueprint(rrb.Horizontal(rrb.Vertical(*left, row_shares=shares), rrb.Vertical(*right),
                                        column_shares=[3, 2]), collapse_panels=True)


def check_recording_args(episodes: int, video_every: int, value_samples: int, divergence_every: int | None) -> None:
    """The numbers of a recording, checked (``record_rollouts`` does; a caller may first, before loading anything)."""
    if episodes < 1:
        raise CsqlError(f"must be >= 1 (got {episodes})", field="episodes")
    if divergence_every is not None and divergence_every < 1:
        raise CsqlError(f"must be >= 1 (got {divergence_every})", field="divergence_every")
    if value_samples < 1:
        raise CsqlError(f"must be >= 1 (got {value_samples})", field="value_samples")
    if video_every < 1:
        raise CsqlError(f"must be >= 1 (got {video_every})", field="video_every")


def record_rollouts(
    policy,
    env_fn: Callable[[], gym.Env],
    episodes: int,
    seed: int,
    path: str | Path,
    deterministic: bool = False,
    video: bool = False,
    divergence_every: int | None = None,
    video_every: int = 1,
    part_names: list[str] | None = None,
    value_samples: int = VALUE_SAMPLES,
    application_id: str = "csql",
    greedy: int = 0,
) -> RecordingSummary:
    """Roll ``policy`` out for ``episodes`` episodes and write them to the ``.rrd`` at ``path``.

    The episodes are ``evaluation.rollout``'s (its loop, with the recording in its hooks): episode i resets with
    ``episode_seed(seed, EVAL_EPISODES, i)`` and the action noise comes from a generator seeded with ``seed``, the
    same episodes as ``csql eval`` (the value estimates use a generator of their own, so they do not change the
    actions); an episode's ``success`` is ``evaluation.step_success`` at some step.
    ``part_names`` labels a ComposedPolicy's constituents (default q0, q1, ...); their per-state
    divergence terms cost 1024 Q evaluations per constituent and state, so they are computed every
    ``divergence_every`` steps (None: every ceil(T / DIVERGENCE_POINTS) steps of a T-step episode).
    ``greedy=N`` acts best-of-N by Q (``EnergyPolicy.act``), as ``evaluation.rollout`` does.
    """
    import rerun as rr  # deferred: rerun-sdk, only when recording


    check_recordable(policy)
    check_recording_args(episodes, video_every, value_samples, divergence_every)
    composed = isinstance(policy, ComposedPolicy)
    if composed:
        n = policy.n_parts
        names = part_names if part_names and len(part_names) == n else [f"q{i}" for i in range(n)]
        part_paths = [f"value/q_parts/{entity_name(s, f'q{i}')}" for i, s in enumerate(names)]
        if len(set(part_paths)) < n:
            part_paths = [f"value/q_parts/q{i}" for i in range(n)]
    env = env_fn()
    base = bare_env(env)
    model_data = base.mujoco_model_data() if hasattr(base, "mujoco_model_data") else None
    if video and model_data is None:
        raise CsqlError("needs a MuJoCo task (this env has no mujoco_model_data())", field="video")

    t_record = time.perf_counter()
    renderer = _Renderer(model_data[0]) if video else None  # fails (one line) before any file is made
    scene = MujocoScene(model_data[0]) if model_data is not None else None
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec_id = str(uuid.uuid4())
    # written next to the target and renamed into place only on success: a failure leaves an existing file as it was
    tmp = path.with_name(f".{path.stem}.{rec_id[:8]}.tmp.rrd")
    rec = rr.RecordingStream(application_id, recording_id=rec_id)
    rec.save(tmp, default_blueprint=_blueprint(composed, video))  # streams to the temp file from here on
    # BRU: x back (towards the viewer), y right, z up; right-handed and z up like RIGHT_HAND_Z_UP (RFU). It only
    # turns the 3-D view's default camera: it looks along -x, at a robot whose x points away from its base
    # from the front (robosuite's frontview), instead of from its right side
    rec.log("world", rr.ViewCoordinates.BRU, static=True)
    if scene is not None:
        scene.log_static(rec)
    record_s = time.perf_counter() - t_record

    # the episodes of evaluation.rollout (its seeds, its action generator); the value estimates use a generator
    # of their own, so they do not change the actions
    hooks = _RecordingHooks(rec, policy, base, model_data, scene, renderer, video_every, divergence_every,
                            value_samples, part_paths if composed else [],
                            torch.Generator(device=policy.device).manual_seed(seed + 1), record_s)
    try:
        rollout(policy, env, episodes, seed, deterministic, greedy=greedy,
                on_reset=hooks.reset, on_step=hooks.step, on_episode=hooks.end)
        t0 = time.perf_counter()
        rec.flush(blocking=True)
        rec.disconnect()
        os.replace(tmp, path)
        hooks.record_s += time.perf_counter() - t0
    except BaseException:
        rec.disconnect()
        tmp.unlink(missing_ok=True)  # no half-written recording left behind; an existing ``path`` is untouched
        raise
    finally:
        if renderer is not None:
            renderer.close()
    return RecordingSummary(path, hooks.rows, hooks.step0, hooks.rollout_s, hooks.record_s, composed,
                            hooks.div_used if composed else None)


class _RecordingHooks:
    """``evaluation.rollout``'s hooks while recording: buffer each step (``step``), send each episode when it ends
    (``end``). The clock splits the time into acting and env stepping (``rollout_s``, from the end of the last piece
    of recording work to the next step's return: resets included) and what the recording adds (``record_s``)."""

    def __init__(self, rec, policy, base, model_data, scene, renderer, video_every: int,
                 divergence_every: int | None, value_samples: int, part_paths: list[str], value_gen: torch.Generator,
                 record_s: float):
        self.rec, self.policy, self.base, self.model_data, self.scene = rec, policy, base, model_data, scene
        self.renderer, self.video_every, self.divergence_every = renderer, video_every, divergence_every
        self.value_samples, self.part_paths, self.value_gen = value_samples, part_paths, value_gen
        self.rows: list[dict] = []
        """``RecordingSummary.episodes``."""
        self.step0, self.div_used = 0, 0
        self.rollout_s, self.record_s = 0.0, record_s
        self.mark = time.perf_counter()

    def reset(self, episode: int, ep_seed: int, obs, info: dict) -> None:
        if self.model_data is not None:  # a reset may rebuild the simulation's data (robosuite hard resets)
            self.model_data = self.base.mujoco_model_data()
        self.buf, self.seed = EpisodeBuffer(), ep_seed
        self.succeeded, self.colliding, self.collisions = False, False, 0

    def step(self, episode: int, obs, action, reward: float, info: dict) -> None:
        """Row k = the decision at s_k (``obs``) and its result (``reward``, ``info``, the poses after the step)."""
        r1 = time.perf_counter()
        self.rollout_s += r1 - self.mark
        buf = self.buf
        k = len(buf)
        buf.obs.append(np.asarray(obs, np.float32).reshape(-1))
        buf.actions.append(np.asarray(action, np.float32).reshape(-1))
        buf.rewards.append(reward)
        for name, v in (info.get("reward_terms") or {}).items():
            buf.terms.setdefault(str(name), [math.nan] * k).append(float(v))
        for vals in buf.terms.values():  # a term missing at this step is NaN
            if len(vals) < k + 1:
                vals.append(math.nan)
        pos = position_3d(info)
        if pos is not None:
            buf.eef.append(pos)
        if buf.target is None and "target" in info:
            buf.target = np.asarray(info["target"], np.float32).reshape(-1)
        if self.scene is not None:
            p, q = self.scene.poses(self.model_data[1])
            buf.positions.append(p)
            buf.quats.append(q)
        if self.renderer is not None and k % self.video_every == 0:
            buf.frames.append((k, self.renderer.frame(self.model_data[1])))
        if step_success(info) and not self.succeeded:  # the first step that counts the episode a success
            self.succeeded = True
            buf.events.append((k, "INFO", f"episode {episode}: success at step {k}"))
        hit = bool(info.get("collision", False))
        if hit and not self.colliding:
            self.collisions += 1
            buf.events.append((k, "WARN", f"episode {episode}: collision at step {k}"))
        self.colliding = hit
        self.mark = time.perf_counter()
        self.record_s += self.mark - r1

    def end(self, episode: int, success: bool, info: dict) -> None:
        """The episode's summary row, then the episode sent (``_send_episode``)."""
        t0 = time.perf_counter()
        buf = self.buf
        buf.markers = _markers(self.base)
        row = {"episode": episode, "seed": self.seed, "return": float(np.sum(buf.rewards)), "length": len(buf),
               "success": success}
        if "collision" in info:
            row["collisions"] = self.collisions
        self.rows.append(row)
        every = self.divergence_every or max(1, math.ceil(len(buf) / DIVERGENCE_POINTS))
        self.div_used = max(self.div_used, every)
        _send_episode(self.rec, buf, episode, self.step0, self.policy, self.value_gen, self.scene, every,
                      self.value_samples, self.part_paths)
        self.step0 += len(buf)
        self.mark = time.perf_counter()
        self.record_s += self.mark - t0


def _send_episode(rec, buf: EpisodeBuffer, episode: int, step0: int, policy, gen, scene, divergence_every: int,
                  value_samples: int, part_paths: list[str]) -> None:
    """Send one buffered episode: one ``send_columns`` per entity, the path once, the events."""
    import rerun as rr  # deferred: rerun-sdk, only when recording

    T = len(buf)
    steps = np.arange(step0, step0 + T)

    def idx(rows: np.ndarray | None = None) -> list:
        return [rr.TimeColumn(TIMELINE, sequence=steps if rows is None else steps[rows])]

    def scalars(entity: str, values: np.ndarray, rows: np.ndarray | None = None) -> None:
        rec.send_columns(entity, indexes=idx(rows), columns=rr.Scalars.columns(scalars=np.asarray(values, np.float64)))

    scalars("episode", np.full(T, episode))
    scalars("reward/total", np.asarray(buf.rewards))
    for name, vals in buf.terms.items():
        scalars(f"reward/terms/{_safe(name)}", np.asarray(vals))
    acts = np.stack(buf.actions)
    for d in range(acts.shape[1]):
        scalars(f"action/a{d}", acts[:, d])
    vals = value_series(policy, np.stack(buf.obs), acts, gen, divergence_every, value_samples)
    scalars("value/q", vals["q"])
    scalars("value/soft_v", vals["soft_v"])
    for p, series in zip(part_paths, vals.get("q_parts", []), strict=False):
        scalars(p, series)
    for key in ("gap", "lemma1"):
        if key in vals:
            rows, v = vals[key]
            scalars(f"divergence/{key}", v, rows)
    if scene is not None:
        scene.send_poses(rec, idx(), np.stack(buf.positions), np.stack(buf.quats))
    for k, frame in buf.frames:
        rec.set_time(TIMELINE, sequence=int(steps[k]))
        rec.log("camera/image", _image(frame))
    # the whole episode's path: once, at its first step (replaced by the next episode's)
    rec.set_time(TIMELINE, sequence=step0)
    color = EPISODE_COLORS[episode % len(EPISODE_COLORS)]
    if buf.eef:
        eef = np.stack(buf.eef)
        rgba = np.full(len(eef), int.from_bytes(bytes([*color, 255]), "big"), np.uint32)  # one packed colour per row
        rec.send_columns("world/eef", indexes=idx(), columns=rr.Points3D.columns(
            positions=eef, colors=rgba, radii=np.full(len(eef), 0.01, np.float32)))
        rec.log("world/eef_path", rr.LineStrips3D([eef], colors=[color], radii=[0.003]))
    if buf.target is not None and buf.target.size in (2, 3):
        rec.log("world/target", rr.Points3D([np.pad(buf.target, (0, 3 - buf.target.size))], radii=[0.02],
                                            colors=[[0, 200, 0]]))
    for j, (name, m) in enumerate((buf.markers or {}).items()):
        _log_marker(rec, f"world/markers/{_safe(str(name))}", m, MARKER_COLORS[j % len(MARKER_COLORS)])
    rec.log("events", rr.TextLog(f"episode {episode} starts (step {step0})", level="INFO"))
    for k, level, text in buf.events:
        rec.set_time(TIMELINE, sequence=int(steps[k]))
        rec.log("events", rr.TextLog(text, level=level))
    rec.set_time(TIMELINE, sequence=int(steps[-1]))
    rec.log("events", rr.TextLog(f"episode {episode} ends (step {int(steps[-1])}): return "
                                 f"{float(np.sum(buf.rewards)):.4g}", level="INFO"))


def _image(frame: np.ndarray):
    """A camera frame as a JPEG (``EncodedImage``, ~15x smaller) when Pillow is there, else raw RGB."""
    import rerun as rr  # deferred: rerun-sdk, only when recording

    try:
        import PIL  # noqa: F401 - rerun's compress() needs it
    except ImportError:
        return rr.Image(frame)
    return rr.Image(frame).compress(jpeg_quality=85)


def _log_marker(rec, entity: str, m: dict, default_rgba: tuple[float, ...] = MARKER_COLORS[0]) -> None:
    """One ``markers()`` entry, world frame, metres: {"pos": xyz, "kind": "box" | "sphere" | "capsule", ...}.

    box: "half_sizes" (drawn as a wireframe); sphere: "radius"; capsule: "radius", "half_length" and
    "axis" (default z), centred on "pos"; no kind: box if "half_sizes", sphere if "radius", else a point.
    Optional "rgba" in [0, 1] (default ``default_rgba``). Anything else is skipped (a recording never fails on
    a marker).
    """
    import rerun as rr  # deferred: rerun-sdk, only when recording


    if not isinstance(m, dict) or "pos" not in m:
        return
    pos = np.asarray(m["pos"], np.float32).reshape(3)
    rgba = np.asarray(m.get("rgba", default_rgba), np.float64)
    color = [np.clip(np.round(rgba * 255), 0, 255).astype(np.uint8)]
    kind = m.get("kind") or ("box" if "half_sizes" in m else "sphere" if "radius" in m else "point")
    if kind == "box" and "half_sizes" in m:
        rec.log(entity, rr.Boxes3D(centers=[pos], half_sizes=[np.asarray(m["half_sizes"], np.float32)], colors=color))
    elif kind == "sphere" and "radius" in m:
        r = float(m["radius"])
        rec.log(entity, rr.Ellipsoids3D(centers=[pos], half_sizes=[[r, r, r]], colors=color, fill_mode="solid"))
    elif kind == "capsule" and "radius" in m and "half_length" in m:
        axis = np.asarray(m.get("axis", (0.0, 0.0, 1.0)), np.float64)
        h = float(m["half_length"])
        start = pos - h * axis / np.linalg.norm(axis)  # Rerun's capsule runs from its origin along its +z
        rec.log(entity, rr.Capsules3D(lengths=[2 * h], radii=[float(m["radius"])], translations=[start],
                                      quaternions=[z_to_axis_xyzw(axis)], colors=color))
    else:
        rec.log(entity, rr.Points3D([pos], colors=color, radii=[0.01]))


def _safe(name: str) -> str:
    """An entity path from a label: each '/'-separated part made safe (``task/term`` stays two levels)."""
    return "/".join(entity_name(part, "term") for part in name.split("/") if part) or "term"


class PeriodicRecorder:
    """``on_eval`` callback for ``training.loop.train``: one recorded evaluation episode every ``every`` env steps.

    Recordings happen at evaluation points: at the first evaluation at or after each multiple of
    ``every`` (so with ``every`` a multiple of ``eval_every`` exactly every ``every`` steps), and at
    the final evaluation (step ``final_step``). Given ``eval_every``, whether a step is due depends on
    the step alone, so a resumed run records at the steps the uninterrupted run would have.
    Each writes ``<out_dir>/<name>-step<t>.rrd`` with ``record_rollouts`` (1 episode, evaluation
    seed ``seed``) and calls ``report(t, summary)``.
    If ``<out_dir>`` already holds recordings of ``<name>`` (an earlier run), this run's are
    ``<name>-run<k>-step<t>.rrd`` with the smallest free k >= 2: a run never replaces another's.
    With ``on_error``, a failed recording calls ``on_error(t, exc)`` and training goes on.
    """

    def __init__(
        self,
        every: int,
        env_fn: Callable[[], gym.Env],
        out_dir: str | Path,
        name: str,
        seed: int,
        final_step: int | None = None,
        report: Callable[[int, RecordingSummary], None] | None = None,
        on_error: Callable[[int, Exception], None] | None = None,
        eval_every: int | None = None,
    ):
        if every < 1:
            raise CsqlError(f"must be >= 1 env steps (got {every})", field="record_every")
        # with the evaluation period known, "due" depends on t alone (a resumed run records where the
        # uninterrupted one would); without it, on the steps seen so far
        self.eval_every = eval_every
        self.every, self.env_fn, self.out_dir = int(every), env_fn, Path(out_dir)
        self.name, self.seed, self.final_step, self.report = name, int(seed), final_step, report
        self.on_error = on_error
        self.prefix = self._free_prefix()
        self.next_due = self.every
        self.written: list[Path] = []
        self._env: gym.Env | None = None

    def _free_prefix(self) -> str:
        """``<name>``, or ``<name>-run<k>`` (smallest k >= 2) when ``out_dir`` has recordings of that prefix."""
        base = entity_name(self.name, "run")
        prefix, k = base, 1
        while self.out_dir.is_dir() and any(self.out_dir.glob(f"{prefix}-step*.rrd")):
            k += 1
            prefix = f"{base}-run{k}"
        return prefix

    def path_at(self, t: int) -> Path:
        return self.out_dir / f"{self.prefix}-step{t}.rrd"

    def due(self, t: int) -> bool:
        """The first evaluation at or after a multiple of ``every``, or the final one."""
        if t == self.final_step:
            return True
        if self.eval_every:  # a multiple of every lies in (t - eval_every, t]
            return t // self.every > max(t - self.eval_every, 0) // self.every
        return t >= self.next_due

    def __call__(self, t: int, policy) -> None:
        if not self.due(t):
            return
        self.next_due = (t // self.every + 1) * self.every
        was_training = policy.training
        if self._env is None:  # built once, reused by every recording of the run
            self._env = self.env_fn()
        try:
            summary = record_rollouts(policy.eval(), lambda: self._env, 1, self.seed, self.path_at(t))
        except Exception as e:  # noqa: BLE001 - with on_error, a recording never costs the training run
            if self.on_error is None:
                raise
            self.on_error(t, e)
            return
        finally:
            policy.train(was_training)
        self.written.append(summary.path)
        if self.report is not None:
            self.report(t, summary)
