"""Rerun recordings: `csql rollout`, `csql train --record-every`, the MuJoCo scene; read back with rerun.dataframe."""

import contextlib
import math
import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np
import pytest
import rerun as rr
import rerun.dataframe as rdf
import torch
from typer.testing import CliRunner

from composable_sql.errors import CsqlError
from composable_sql.evaluation import rollout
from composable_sql.models.energy_policy import EnergyPolicy
from composable_sql.recording.mujoco_scene import (
    GEOM_BOX,
    GEOM_CAPSULE,
    GEOM_MESH,
    GEOM_PLANE,
    GEOM_SPHERE,
    MujocoScene,
    drawn_geoms,
    scene_geoms,
    wxyz_to_xyzw,
    z_to_axis_xyzw,
)
from composable_sql.recording.recorder import PeriodicRecorder, default_recording_path, record_rollouts
from composable_sql.storage.registry import load_any
from composable_sql.tasks import make_env
from tests.helpers import TINY_SQL

runner = CliRunner()
GOLDEN = Path(__file__).parent / "golden" / "registry" / "golden-multigoal" / "1"


@pytest.fixture(autouse=True)
def _strict_rerun():
    """Rerun warnings (e.g. a rotation silently dropped) are errors in these tests."""
    rr.set_strict_mode(True)
    yield
    rr.set_strict_mode(False)


def _app():
    from composable_sql.cli.main import app

    return app


@contextlib.contextmanager
def _cwd(path: Path):
    old = Path.cwd()
    os.chdir(path)
    try:
        yield
    finally:
        os.chdir(old)


def _entities(path: Path) -> set[str]:
    rec = rdf.load_recording(str(path))
    return {c.entity_path for c in rec.schema().component_columns()}


def _series(path: Path, entity: str, component: str = "Scalar") -> np.ndarray:
    """The values of one entity on the `step` timeline, in step order, as float64 (rows, ...)."""
    rec = rdf.load_recording(str(path))
    table = rec.view(index="step", contents=entity).select().read_all()
    steps = np.asarray(table.column("step").to_pylist())
    assert np.all(np.diff(steps.astype(np.int64)) > 0), f"{entity}: steps not increasing"
    rows = table.column(f"{entity}:{component}").to_pylist()
    return np.asarray([np.asarray(r, np.float64).reshape(-1) for r in rows])


# --------------------------------------------------------------------------- plain functions
def test_wxyz_to_xyzw_moves_w_last():
    q = np.array([[0.5, 0.1, 0.2, 0.3], [1.0, 0.0, 0.0, 0.0]])
    np.testing.assert_allclose(wxyz_to_xyzw(q), [[0.1, 0.2, 0.3, 0.5], [0.0, 0.0, 0.0, 1.0]], rtol=1e-6)


@pytest.mark.parametrize("axis", [(0, 0, 1), (1, 0, 0), (0, 1, 1), (0, 0, -1), (0.3, -0.2, 0.9)])
def test_z_to_axis_quaternion_turns_z_onto_the_axis(axis):
    q = z_to_axis_xyzw(axis)
    out = np.zeros(3)
    mujoco.mju_rotVecQuat(out, np.array([0.0, 0.0, 1.0]), np.r_[q[3], q[:3]].astype(np.float64))  # MuJoCo: wxyz
    np.testing.assert_allclose(out, np.asarray(axis) / np.linalg.norm(axis), atol=1e-6)


def test_default_recording_path_is_safe_for_refs_and_task_names():
    p = default_recording_path("golden-multigoal@1", "mw/reach-v3", 3)
    assert p == Path("recordings/golden-multigoal-v1-mw-reach-v3-seed3.rrd")
    assert default_recording_path("runs/left.pt", "multigoal", 0).name == "left-multigoal-seed0.rrd"


SCENE_XML = """
<mujoco>
  <asset><mesh name="tet" vertex="0 0 0  1 0 0  0 1 0  0 0 1"/></asset>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 1"/>
    <body name="box body" pos="0 0 1">
      <freejoint/>
      <geom name="visual" type="box" size=".1 .2 .3" contype="0" conaffinity="0" rgba="1 0 0 1"/>
      <geom name="collision" type="box" size=".1 .2 .3"/>
      <geom name="hidden" type="sphere" size=".1" group="3"/>
      <geom name="clear" type="sphere" size=".1" rgba="1 1 1 0"/>
    </body>
    <body name="arm" pos="1 0 1" quat="0.7071068 0 0.7071068 0">
      <geom name="cap" type="capsule" size=".05 .2"/>
      <geom name="ball" type="sphere" size=".07" pos="0 0 .3"/>
      <geom name="tet" type="mesh" mesh="tet"/>
    </body>
  </worldbody>
</mujoco>
"""


def test_scene_draws_visible_geoms_once_and_skips_collision_duplicates_and_hidden_ones():
    model = mujoco.MjModel.from_xml_string(SCENE_XML)
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) for g in drawn_geoms(model)]
    assert names == ["floor", "visual", "cap", "ball", "tet"]
    geoms = {g.name: g for g in scene_geoms(model)}
    assert geoms["floor"].kind == GEOM_PLANE and geoms["visual"].kind == GEOM_BOX
    np.testing.assert_allclose(geoms["visual"].size, [0.1, 0.2, 0.3])
    assert list(geoms["visual"].rgba) == [255, 0, 0, 255]
    assert geoms["cap"].kind == GEOM_CAPSULE and geoms["ball"].kind == GEOM_SPHERE
    np.testing.assert_allclose(geoms["ball"].pos, [0, 0, 0.3])
    tet = geoms["tet"]
    assert tet.kind == GEOM_MESH and tet.vertices.shape == (4, 3) and tet.faces.shape[1] == 3
    assert tet.faces.max() < 4


def test_scene_poses_are_world_frame_xyzw_and_read_back_from_the_recording(tmp_path):
    model = mujoco.MjModel.from_xml_string(SCENE_XML)
    data = mujoco.MjData(model)
    scene = MujocoScene(model)
    assert [scene.body_names[b] for b in scene.bodies] == ["box_body", "arm"]  # the world body never moves
    pos, quat = [], []
    for _ in range(5):  # the free box falls; the arm is fixed, rotated 90 degrees about y
        mujoco.mj_step(model, data)
        p, q = scene.poses(data)
        pos.append(p)
        quat.append(q)
    rec = rr.RecordingStream("csql-test")
    path = tmp_path / "scene.rrd"
    rec.save(path)
    scene.log_static(rec)
    scene.send_poses(rec, [rr.TimeColumn("step", sequence=np.arange(5))], np.stack(pos), np.stack(quat))
    rec.flush(blocking=True)
    rec.disconnect()
    ents = _entities(path)
    assert {"/world/bodies/box_body/visual", "/world/bodies/arm/cap", "/world/bodies/arm/tet"} <= ents
    assert "/world/backdrop/floor" in ents and not any(e.startswith("/world/bodies/world") for e in ents)
    assert "/world/bodies/box_body/collision" not in ents
    q_arm = _series(path, "/world/bodies/arm", "RotationQuat")
    np.testing.assert_allclose(q_arm, np.tile([0.0, 0.7071068, 0.0, 0.7071068], (5, 1)), atol=1e-6)
    z_box = _series(path, "/world/bodies/box_body", "Translation3D")[:, 2]
    assert z_box.shape == (5,) and np.all(np.diff(z_box) < 0)  # falling
    np.testing.assert_allclose(z_box, np.stack(pos)[:, 0, 2], rtol=1e-6)  # box_body: the first posed body


# --------------------------------------------------------------------------- point task (no MuJoCo)
def test_point_recording_matches_the_rollout_and_the_policy(tmp_path):
    policy, card = load_any(GOLDEN)
    path = tmp_path / "mg.rrd"
    summary = record_rollouts(policy, lambda: make_env("multigoal"), 2, 5, path)
    # the same episodes as evaluation.rollout / csql eval with that seed
    ref = rollout(policy, make_env("multigoal"), 2, 5)
    np.testing.assert_allclose([e["return"] for e in summary.episodes], ref.returns)
    n = sum(ref.lengths)
    assert summary.steps == n and [e["length"] for e in summary.episodes] == ref.lengths
    det = record_rollouts(policy, lambda: make_env("multigoal"), 2, 5, tmp_path / "det.rrd", deterministic=True)
    ref_det = rollout(policy, make_env("multigoal"), 2, 5, deterministic=True)
    np.testing.assert_allclose([e["return"] for e in det.episodes], ref_det.returns)
    assert not np.allclose(ref_det.returns, ref.returns)

    ents = _entities(path)
    terms = {f"/reward/terms/{t}" for t in card["reward_terms"]}
    want = {"/reward/total", "/action/a0", "/action/a1", "/value/q", "/value/soft_v", "/world/eef",
            "/world/eef_path", "/events", *terms}
    assert want <= ents, want - ents
    assert not any(e.startswith("/world/bodies") for e in ents)  # no MuJoCo scene here
    series = {e: _series(path, e) for e in ("/reward/total", "/action/a0", "/value/q", "/value/soft_v", *terms)}
    for e, v in series.items():
        assert v.shape == (n, 1), (e, v.shape)
        assert np.isfinite(v).all(), e
    total = sum(series[t] for t in terms)
    np.testing.assert_allclose(series["/reward/total"], total, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(series["/reward/total"].sum(), sum(ref.returns), rtol=1e-5)

    # row k is the decision at s_k: Q(s_k, a_k) with s_k the point drawn at row k - 1 (within an episode)
    eef = _series(path, "/world/eef", "Position3D")
    assert eef.shape == (n, 3) and np.all(eef[:, 2] == 0)
    acts = np.hstack([_series(path, "/action/a0"), _series(path, "/action/a1")])
    k = np.arange(1, ref.lengths[0])
    with torch.no_grad():
        q = policy.q_value(torch.as_tensor(eef[k - 1, :2], dtype=torch.float32),
                           torch.as_tensor(acts[k], dtype=torch.float32)).numpy()
    np.testing.assert_allclose(series["/value/q"][k, 0], q, rtol=1e-5, atol=1e-5)


def test_cli_rollout_writes_the_default_file_and_prints_its_path(tmp_path):
    with _cwd(tmp_path):
        res = runner.invoke(_app(), ["rollout", str(GOLDEN), "--task", "multigoal", "--seed", "3", "--episodes", "2"])
    assert res.exit_code == 0, res.output
    want = Path("recordings/golden-multigoal-v1-multigoal-seed3.rrd")
    assert (tmp_path / want).is_file()
    assert f"open it with: rerun {want}" in res.stdout
    assert f"or in a browser: rerun --web-viewer {want}" in res.stdout
    rows = _series(tmp_path / want, "/reward/total")
    ref = rollout(load_any(GOLDEN)[0], make_env("multigoal"), 2, 3)
    assert rows.shape[0] == sum(ref.lengths)
    assert f"{ref.returns[0]:.4g}" in res.stdout


@pytest.mark.parametrize("args, message", [
    (["--task", "mw/reach-v3"], "does not fit this task: observation space shape is [2] in the policy but [39]"),
    (["--task", "multigoal", "--episodes", "0"], "--episodes must be >= 1 (got 0)"),
    (["--task", "multigoal", "--episodes", "-2"], "--episodes must be >= 1 (got -2)"),
    (["--task", "multigoal", "--rrd", "out.txt"], "--rrd must name a .rrd file"),
    (["--task", "no-such-task"], "unknown task 'no-such-task'"),
    (["--task", "multigoal", "--video"], "--video needs a MuJoCo task"),
])
def test_cli_rollout_refuses_bad_input_in_one_line_and_writes_nothing(tmp_path, args, message):
    with _cwd(tmp_path):  # with and without --rrd (a Meta-World env takes ~2 s to build: once there)
        results = [runner.invoke(_app(), ["rollout", str(GOLDEN), "--rrd", "x.rrd", *args])]
        if "mw/reach-v3" not in args:
            results.append(runner.invoke(_app(), ["rollout", str(GOLDEN), *args]))
    for r in results:
        assert r.exit_code == 1, r.output
        assert message in r.stderr and r.stderr.startswith("error:") and len(r.stderr.strip().splitlines()) == 1
    assert list(tmp_path.iterdir()) == []


def test_cli_rollout_refuses_a_missing_policy(tmp_path):
    res = runner.invoke(_app(), ["rollout", str(tmp_path / "nothing"), "--task", "multigoal"])
    assert res.exit_code == 1 and "no policy folder" in res.stderr


# --------------------------------------------------------------------------- Meta-World (MuJoCo) + --record-every
@pytest.fixture(scope="module")
def mw_run(tmp_path_factory):
    """A tiny mw/reach-v3 run with --record-every (its recordings and its entry)."""
    root = tmp_path_factory.mktemp("mw")
    tiny = [f"--set={s}" for s in TINY_SQL]
    with pytest.MonkeyPatch.context() as mp, _cwd(root):
        mp.setenv("CSQL_REGISTRY", str(root / "reg"))
        res = runner.invoke(_app(), [
            "train", "--task", "mw/reach-v3", "--steps", "120", "--set", "learning_starts=60", "--set",
            "warmup_steps=60", "--eval-every", "40", "--eval-episodes", "1", "--record-every", "80", "--quiet",
            "--name", "mwtiny", *tiny,
        ])
    assert res.exit_code == 0, res.output
    return root, res


def test_train_record_every_writes_recordings_at_evaluation_points(mw_run):
    root, res = mw_run
    # evaluations at 40, 80, 120: recorded at 80 (first at or after 80) and 120 (the final one)
    got = sorted(p.name for p in (root / "recordings").iterdir())
    assert got == ["mwtiny-seed0-step120.rrd", "mwtiny-seed0-step80.rrd"]  # the training seed is in the name
    for name in got:
        assert f"recorded recordings/{name}" in res.stdout
        assert _series(root / "recordings" / name, "/value/q").shape == (500, 1)


def test_periodic_recorder_rounds_to_evaluation_points_and_keeps_the_final_one(tmp_path):
    policy, _ = load_any(GOLDEN)
    seen = []
    rec = PeriodicRecorder(70, lambda: make_env("multigoal"), tmp_path, "mg", 0, final_step=240,
                           report=lambda t, s: seen.append((t, s.path.name)))
    for t in range(40, 241, 40):  # evaluations every 40 steps
        rec(t, policy)
    # first evaluation at or after 70, 140, 210 (-> 80, 160, 240); 240 is also the final one
    assert [t for t, _ in seen] == [80, 160, 240]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mg-step160.rrd", "mg-step240.rrd", "mg-step80.rrd"]
    with pytest.raises(CsqlError, match="^record_every must be >= 1"):
        PeriodicRecorder(0, lambda: make_env("multigoal"), tmp_path, "mg", 0)


def test_periodic_recorder_knowing_the_evaluation_period_is_due_where_an_uninterrupted_run_is(tmp_path):
    policy, _ = load_any(GOLDEN)

    def recorded(steps, folder, **kw):
        seen = []
        rec = PeriodicRecorder(70, lambda: make_env("multigoal"), tmp_path / folder, "mg", 0, final_step=240,
                               report=lambda t, s: seen.append(t), **kw)
        for t in steps:
            rec(t, policy)
        return seen

    steps = list(range(40, 241, 40))
    assert recorded(steps, "a", eval_every=40) == recorded(steps, "b") == [80, 160, 240]
    # resumed at step 120 with a fresh recorder: the next recordings are the uninterrupted run's
    assert recorded(steps[2:], "c", eval_every=40) == [160, 240]
    assert recorded(steps[2:], "d") == [120, 160, 240]  # without the period it cannot tell



def test_mujoco_rollout_recording_has_the_scene_poses_and_series(mw_run, tmp_path):
    root, _ = mw_run
    out = tmp_path / "mw.rrd"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("CSQL_REGISTRY", str(root / "reg"))
        res = runner.invoke(_app(), ["rollout", "mwtiny", "--task", "mw/reach-v3", "--rrd", str(out)])
    assert res.exit_code == 0, res.output
    assert f"wrote {out}" in res.stdout
    ents = _entities(out)
    bodies = {e for e in ents if e.count("/") == 3 and e.startswith("/world/bodies/")}
    geoms = {e for e in ents if e.count("/") == 4 and e.startswith("/world/bodies/")}
    assert {"/world/bodies/right_hand", "/world/bodies/tablelink"} <= bodies
    assert len(geoms) >= 10 and all(g.rsplit("/", 1)[0] in bodies for g in geoms)
    rec = rdf.load_recording(str(out))
    static = {c.entity_path for c in rec.schema().component_columns() if c.is_static}
    assert geoms <= static and not (bodies & static)
    assert any(c.component_name.endswith("Mesh3DIndicator") for c in rec.schema().component_columns())
    n = 500
    for e in ("/reward/total", "/reward/terms/reward", "/action/a0", "/action/a3", "/value/q", "/value/soft_v"):
        v = _series(out, e)
        assert v.shape == (n, 1) and np.isfinite(v).all(), e
    hand = _series(out, "/world/bodies/right_hand", "Translation3D")
    quat = _series(out, "/world/bodies/right_hand", "RotationQuat")
    assert hand.shape == (n, 3) and quat.shape == (n, 4)
    np.testing.assert_allclose(np.linalg.norm(quat, axis=1), 1.0, atol=1e-4)
    eef = _series(out, "/world/eef", "Position3D")  # the hand xyz of the observation
    assert eef.shape == (n, 3) and np.isfinite(eef).all()
    assert np.abs(eef - hand).max() < 0.2  # the hand point is near the right_hand body


# --------------------------------------------------------------------------- composed policy
def test_composed_recording_has_each_constituents_q_and_the_divergence(tmp_path):
    tiny = [f"--set={s}" for s in TINY_SQL]
    with pytest.MonkeyPatch.context() as mp, _cwd(tmp_path):
        mp.setenv("CSQL_REGISTRY", str(tmp_path / "reg"))
        for task in ("point-reach-left", "point-reach-up"):
            res = runner.invoke(_app(), ["train", "--task", task, "--steps", "120", "--set", "learning_starts=60",
                                         "--set", "warmup_steps=60", "--eval-every", "120", "--eval-episodes", "1",
                                         "--quiet", *tiny])
            assert res.exit_code == 0, res.output
        res = runner.invoke(_app(), ["compose", "point-reach-left", "point-reach-up", "--weights", "0.3,0.7",
                                     "--fit-steps", "5", "--bound-iterations", "1", "--eval-episodes", "0",
                                     "--no-correct"])  # the energy is then Q_Sigma itself
        assert res.exit_code == 0, res.output
        task = "point-reach-left+point-reach-up"
        outs = {}
        for every in (0, 7):  # 0: the default, every step of these 30-step episodes
            outs[every] = tmp_path / f"c{every}.rrd"
            res = runner.invoke(_app(), ["rollout", task, "--task", task, "--episodes", "2", "--rrd",
                                         str(outs[every]), "--divergence-every", str(every)])
            assert res.exit_code == 0, res.output
            assert f"per-state divergence every {every or 1} step(s)" in res.stdout
    n = 60  # two 30-step episodes
    ents = _entities(outs[0])
    parts = sorted(e for e in ents if e.startswith("/value/q_parts/"))
    assert parts == ["/value/q_parts/point-reach-left_1", "/value/q_parts/point-reach-up_1"]
    q = _series(outs[0], "/value/q")
    q_parts = [_series(outs[0], p) for p in parts]
    assert all(v.shape == (n, 1) for v in [q, *q_parts])
    np.testing.assert_allclose(q, 0.3 * q_parts[0] + 0.7 * q_parts[1], rtol=1e-4, atol=1e-4)  # Q_Sigma
    gap, lemma1 = _series(outs[0], "/divergence/gap"), _series(outs[0], "/divergence/lemma1")
    assert gap.shape == lemma1.shape == (n, 1) and np.isfinite(gap).all() and np.isfinite(lemma1).all()
    # an independent estimate: the soft values by midpoint quadrature over the action square [-1, 1]^2,
    # at the states s_k = the point drawn at row k - 1 (rows 1..29 of each episode)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("CSQL_REGISTRY", str(tmp_path / "reg"))
        policy = load_any(task)[0]
    eef = _series(outs[0], "/world/eef", "Position3D")
    rows = np.r_[1:30, 31:60]
    want_gap, want_lemma1 = _quadrature_terms(policy, eef[rows - 1, :2], (0.3, 0.7))
    np.testing.assert_allclose(gap[rows, 0], want_gap, atol=0.15 * np.abs(want_gap).max())
    np.testing.assert_allclose(lemma1[rows, 0], want_lemma1, atol=0.15 * np.abs(want_lemma1).max())
    ratio = want_lemma1.mean() / want_gap.mean()  # 2 exactly at weights 1/2; not at 0.3 / 0.7
    assert abs(ratio - 2.0) > 0.2
    np.testing.assert_allclose(lemma1[rows, 0].mean() / gap[rows, 0].mean(), ratio, rtol=0.02)
    assert _series(outs[7], "/divergence/gap").shape == (math.ceil(30 / 7) * 2, 1)
    assert _series(outs[7], "/value/q").shape == (n, 1)


def _quadrature_terms(policy, obs: np.ndarray, weights, grid: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """g(s) = sum_i w_i V_i - V_Sigma and sum_i V_i - n V_mean with V = alpha log INT exp(Q / alpha) da on a grid."""
    centres = (np.arange(grid) + 0.5) / grid * 2.0 - 1.0
    acts = np.stack(np.meshgrid(centres, centres, indexing="ij"), -1).reshape(-1, 2)
    with torch.no_grad():
        o = torch.as_tensor(obs, dtype=torch.float32)
        a = torch.as_tensor(acts, dtype=torch.float32).expand(len(obs), -1, -1)
        parts = policy.q_parts(o, a).double()  # [n, B, G*G]
    alpha, log_da = float(policy.alpha), math.log((2.0 / grid) ** 2)

    def soft_v(q):
        return (alpha * (torch.logsumexp(q / alpha, -1) + log_da)).numpy()

    w = torch.tensor(weights, dtype=torch.float64)
    v_i = np.stack([soft_v(p) for p in parts])
    v_sigma = soft_v(torch.einsum("n,nbm->bm", w, parts))
    v_mean = soft_v(parts.mean(0))
    return (np.asarray(weights)[:, None] * v_i).sum(0) - v_sigma, v_i.sum(0) - len(weights) * v_mean


# --------------------------------------------------------------------------- a generic MuJoCo env, video
class _BoxEnv(gym.Env):
    """A free box pushed by a 2-D force for 6 steps: any env with mujoco_model_data() gets a scene."""

    def __init__(self):
        self.model = mujoco.MjModel.from_xml_string(SCENE_XML)
        self.data = mujoco.MjData(self.model)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def mujoco_model_data(self):
        return self.model, self.data

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        mujoco.mj_resetData(self.model, self.data)
        mujoco.mj_forward(self.model, self.data)
        self.t = 0
        return self.data.xpos[1].astype(np.float32), {}

    def step(self, action):
        self.data.qfrc_applied[:2] = np.asarray(action, np.float64)
        mujoco.mj_step(self.model, self.data)
        self.t += 1
        obs = self.data.xpos[1].astype(np.float32)
        info = {"eef_pos": obs.copy(), "target": [0.0, 0.0, 0.5], "collision": self.t in (2, 3, 5),
                "success": self.t == 4, "reward_terms": {"height": float(obs[2])}}
        return obs, float(obs[2]), False, self.t == 6, info


def _box_policy():
    torch.manual_seed(0)
    return EnergyPolicy(3, 2, (8, 8), 1.0, 0.9)


def test_events_target_and_poses_of_a_generic_mujoco_env(tmp_path):
    path = tmp_path / "box.rrd"
    summary = record_rollouts(_box_policy(), _BoxEnv, 2, 0, path)
    # collisions at steps 2-3 (one onset) and 5: two per episode; success at step 4 (row 3)
    assert [(e["length"], e["success"], e["collisions"]) for e in summary.episodes] == [(6, True, 2)] * 2
    rec = rdf.load_recording(str(path))
    table = rec.view(index="step", contents="/events").select().read_all()
    texts = [t[0] for t in table.column("/events:Text").to_pylist()]
    steps = table.column("step").to_pylist()
    logged = sorted(zip(steps, texts, strict=True))
    assert (3, "episode 0: success at step 3") in logged and (9, "episode 1: success at step 3") in logged
    assert [s for s, t in logged if "collision" in t] == [1, 4, 7, 10]
    ents = _entities(path)
    assert {"/world/target", "/world/bodies/box_body", "/world/bodies/box_body/visual"} <= ents
    z = _series(path, "/world/bodies/box_body", "Translation3D")[:, 2]
    np.testing.assert_allclose(z, _series(path, "/reward/terms/height")[:, 0], rtol=1e-6)


def test_video_frames_are_recorded_per_step(tmp_path):
    """In a fresh process with MUJOCO_GL=egl (MuJoCo picks its GL backend when first imported)."""
    path = tmp_path / "video.rrd"
    code = ("import rerun as rr; rr.set_strict_mode(True); "
            "from tests.test_recording import _BoxEnv, _box_policy; from composable_sql.recording.recorder import "
            f"record_rollouts; record_rollouts(_box_policy(), _BoxEnv, 1, 0, {str(path)!r}, video=True)")
    env = {**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120,
                         cwd=Path(__file__).parent.parent)
    if res.returncode != 0 and "MuJoCo cannot render here" in res.stderr:
        pytest.skip("no offscreen GL on this machine (the error path is tested below)")
    assert res.returncode == 0, res.stderr[-2000:]
    rec = rdf.load_recording(str(path))
    table = rec.view(index="step", contents="/camera/image").select().read_all()
    assert table.num_rows == 6 and table.column("step").to_pylist() == list(range(6))
    if "/camera/image:Blob" in table.column_names:  # JPEG (Pillow present)
        import io

        from PIL import Image

        blob = bytes(np.asarray(table.column("/camera/image:Blob").to_pylist()[0][0], np.uint8))
        pixels = np.asarray(Image.open(io.BytesIO(blob)).convert("RGB"))
    else:
        raw = np.asarray(table.column("/camera/image:ImageBuffer").to_pylist()[0][0], np.uint8)
        pixels = raw.reshape(240, 320, 3)
    assert pixels.shape == (240, 320, 3) and pixels.std() > 0  # a picture, not a blank frame


def test_video_without_gl_is_a_one_line_error(tmp_path, monkeypatch):
    def broken(*a, **k):
        raise RuntimeError("cannot create an EGL context\nmore detail")

    monkeypatch.setattr(mujoco, "Renderer", broken)
    with pytest.raises(CsqlError, match=r"--video: MuJoCo cannot render here \(cannot create an EGL context\)"):
        record_rollouts(_box_policy(), _BoxEnv, 1, 0, tmp_path / "v.rrd", video=True)
    assert not (tmp_path / "v.rrd").exists()


def _arm_env_and_policy(task: str):
    """An arm task's env and a small untrained seeded policy for it (skips without robosuite)."""
    pytest.importorskip("robosuite")
    from composable_sql.tasks import task_names

    if "avoid-obstacle" not in task_names():
        pytest.skip("the robosuite tasks are not registered in this checkout")
    env = make_env(task)
    torch.manual_seed(0)
    return env, EnergyPolicy(env.observation_space.shape[0], env.action_space.shape[0], (16, 16), 0.1, 0.99)


def test_robosuite_task_recording_has_markers_and_collision_counts(tmp_path):
    env, policy = _arm_env_and_policy("avoid-obstacle")
    path = tmp_path / "rs.rrd"
    summary = record_rollouts(policy, lambda: env, 1, 0, path)
    (ep,) = summary.episodes
    from composable_sql.tasks import get_task

    assert "collisions" in ep and ep["length"] == summary.steps == get_task("avoid-obstacle").horizon
    ents = _entities(path)
    assert "/world/markers/obstacle" in ents and "/world/eef" in ents
    assert sum(e.startswith("/world/bodies/") for e in ents) > 10
    assert _series(path, "/value/q").shape == (summary.steps, 1)


def test_recording_carries_a_blueprint_with_the_scene_and_the_series_views(tmp_path):
    import shutil

    exe = shutil.which("rerun") or str(Path(sys.executable).parent / "rerun")
    if not Path(exe).exists():
        pytest.skip("no rerun executable to inspect the blueprint with")
    path = tmp_path / "bp.rrd"
    record_rollouts(load_any(GOLDEN)[0], lambda: make_env("multigoal"), 1, 0, path)
    out = subprocess.run([exe, "rrd", "print", str(path)], capture_output=True, text=True, timeout=60).stdout
    views = {line.split(" - ")[1] for line in out.splitlines() if "columns: [ViewBlueprintIndicator]" in line}
    assert len(views) == 5  # scene, events, reward, value, action
    assert "/viewport" in out and "kind: Blueprint" in out


# --------------------------------------------------------------------------- existing files, failures, combined scenes
def test_cli_rollout_refuses_an_existing_recording_without_overwrite_and_keeps_it(tmp_path):
    with _cwd(tmp_path):
        args = ["rollout", str(GOLDEN), "--task", "multigoal", "--seed", "3"]
        assert runner.invoke(_app(), args).exit_code == 0
        want = tmp_path / "recordings" / "golden-multigoal-v1-multigoal-seed3.rrd"
        before = want.read_bytes()
        (tmp_path / "mine.rrd").write_bytes(b"not yours")
        for extra, named in (([], "recordings/golden-multigoal-v1-multigoal-seed3.rrd"), (["--rrd", "mine.rrd"],
                                                                                          "mine.rrd")):
            res = runner.invoke(_app(), [*args, *extra])
            assert res.exit_code == 1, res.output
            assert res.stderr.startswith("error:") and len(res.stderr.strip().splitlines()) == 1
            assert named in res.stderr and "--overwrite" in res.stderr
        assert want.read_bytes() == before and (tmp_path / "mine.rrd").read_bytes() == b"not yours"
        res = runner.invoke(_app(), [*args, "--rrd", "mine.rrd", "--overwrite"])
        assert res.exit_code == 0, res.output
    assert _series(tmp_path / "mine.rrd", "/reward/total").shape[0] > 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine.rrd", "recordings"]  # no temp file left


class _FailingBoxEnv(_BoxEnv):
    """Fails at its third step (a rollout that breaks half-way)."""

    def step(self, action):
        if self.t == 2:
            raise RuntimeError("simulation exploded")
        return super().step(action)


def test_a_failed_recording_leaves_an_existing_file_untouched(tmp_path):
    path = tmp_path / "box.rrd"
    record_rollouts(_box_policy(), _BoxEnv, 1, 0, path)
    before = path.read_bytes()
    with pytest.raises(RuntimeError, match="simulation exploded"):
        record_rollouts(_box_policy(), _FailingBoxEnv, 1, 0, path)
    assert path.read_bytes() == before
    with pytest.raises(RuntimeError, match="simulation exploded"):
        record_rollouts(_box_policy(), _FailingBoxEnv, 1, 0, tmp_path / "new.rrd")
    assert [p.name for p in tmp_path.iterdir()] == ["box.rrd"]  # neither a partial file nor a temp file


def test_periodic_recorder_never_replaces_an_earlier_runs_files_and_survives_a_failed_recording(tmp_path):
    policy, _ = load_any(GOLDEN)
    first = PeriodicRecorder(40, lambda: make_env("multigoal"), tmp_path, "mg", 0, final_step=40)
    first(40, policy)
    before = (tmp_path / "mg-step40.rrd").read_bytes()
    second = PeriodicRecorder(40, lambda: make_env("multigoal"), tmp_path, "mg", 1, final_step=40)
    second(40, policy)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mg-run2-step40.rrd", "mg-step40.rrd"]
    assert (tmp_path / "mg-step40.rrd").read_bytes() == before
    errors = []
    broken = PeriodicRecorder(40, _FailingBoxEnv, tmp_path / "box", "box", 0, final_step=80,
                              on_error=lambda t, e: errors.append((t, str(e))))
    box = _box_policy().train()
    broken(40, box)  # no exception: reported, and the policy is back in training mode
    broken(80, box)
    assert errors == [(40, "simulation exploded"), (80, "simulation exploded")] and box.training
    assert not (tmp_path / "box").exists() or list((tmp_path / "box").iterdir()) == []


def test_train_record_every_into_an_unwritable_folder_is_one_line_before_training(tmp_path):
    with _cwd(tmp_path):
        Path("recordings").write_text("a file where the folder should be")
        res = runner.invoke(_app(), ["train", "--task", "point-reach-left", "--steps", "60", "--record-every", "30",
                                     "--set", "learning_starts=30", "--set", "warmup_steps=30", "--out", "run",
                                     "--quiet", *[f"--set={s}" for s in TINY_SQL]])
    assert res.exit_code == 1, res.output
    assert res.stderr.startswith("error: --record-every: cannot write recordings to recordings/")
    assert len(res.stderr.strip().splitlines()) == 1 and res.stdout == ""
    assert not (tmp_path / "run").exists()  # nothing trained, nothing saved


def test_combined_arm_task_recording_has_the_scene_and_all_markers(tmp_path):
    env, policy = _arm_env_and_policy("reach-left+avoid-obstacle")
    path = tmp_path / "combined.rrd"
    summary = record_rollouts(policy, lambda: env, 1, 0, path)
    ents = _entities(path)
    assert {"/world/markers/obstacle", "/world/markers/target", "/world/markers/workspace"} <= ents
    assert {"/world/eef", "/world/target"} <= ents
    assert sum(e.startswith("/world/bodies/") for e in ents) > 10  # the arm scene of the first constituent
    hand = _series(path, "/world/eef", "Position3D")
    assert hand.shape == (summary.steps, 3) and np.isfinite(hand).all()


def test_combined_task_without_a_mujoco_scene_records_without_one(tmp_path):
    env = make_env("point-reach-left+point-reach-up")
    assert env.unwrapped.mujoco_model_data() is None and env.unwrapped.markers() == {}
    torch.manual_seed(0)
    policy = EnergyPolicy(env.observation_space.shape[0], env.action_space.shape[0], (8, 8), 0.1, 0.99)
    path = tmp_path / "points.rrd"
    record_rollouts(policy, lambda: env, 1, 0, path)
    ents = _entities(path)
    assert "/world/eef" in ents and not any(e.startswith(("/world/bodies", "/world/markers")) for e in ents)
    with pytest.raises(CsqlError, match="^video needs a MuJoCo task"):
        record_rollouts(policy, lambda: env, 1, 0, tmp_path / "v.rrd", video=True)


# --------------------------------------------------------------------------- what the viewer opens on (issue 42)
ARENA_XML = """
<mujoco>
  <worldbody>
    <geom name="floor" type="plane" size="3 3 .1" group="1"/>
    <geom name="wall" type="box" pos="0 3 1.5" size="3 .01 1.5" contype="0" conaffinity="0" group="1"/>
    <body name="target" mocap="true" pos="0 0 -1">
      <geom name="handle" type="box" size=".05 .05 .05" contype="0" conaffinity="0" group="2"/>
    </body>
    <body name="link" pos="0 0 1">
      <freejoint/>
      <geom name="link_vis" type="capsule" size=".05 .2" contype="0" conaffinity="0" group="1"/>
      <geom name="link_col" type="capsule" size=".05 .2" group="0"/>
    </body>
  </worldbody>
</mujoco>
"""


def test_arena_and_mocap_handles_are_the_backdrop_and_the_world_floor_is_no_collision_duplicate(tmp_path):
    model = mujoco.MjModel.from_xml_string(ARENA_XML)
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) for g in drawn_geoms(model)]
    assert names == ["floor", "wall", "handle", "link_vis"]  # the collidable floor is not a duplicate of the wall
    scene = MujocoScene(model)
    assert [scene.body_names[b] for b in scene.bodies] == ["target", "link"]  # the mocap handle moves: posed
    paths = {g.name: f"{scene.body_path(g.body)}/{g.name}" for g in scene.geoms}
    assert paths == {"floor": "world/backdrop/floor", "wall": "world/backdrop/wall",
                     "handle": "world/backdrop/target/handle", "link_vis": "world/bodies/link/link_vis"}


def _rrd_print_blueprint(path: Path) -> dict[str, dict[str, str]]:
    """The blueprint a .rrd carries, read back with `rerun rrd print -vvv`: {entity: {component: cell}}.

    Only the blueprint store's entities (/view/..., /container/..., /viewport, /*_panel); a cell is the
    printed text of the entity's one row, e.g. '[3D]' or '[+ $origin/**, - /world/backdrop/**]'.
    """
    import shutil

    exe = shutil.which("rerun") or str(Path(sys.executable).parent / "rerun")
    if not Path(exe).exists():
        pytest.skip("no rerun executable to read the blueprint back with")
    out = subprocess.run([exe, "rrd", "print", "-vvv", str(path)], capture_output=True, text=True, timeout=120,
                         check=True).stdout
    rows: dict[str, dict[str, str]] = {}
    entity, header = None, None
    for line in out.splitlines():
        if line.startswith("Chunk("):
            entity, header = line.split(" - ")[1].strip(), None
        elif entity and entity.startswith(("/view", "/container", "/viewport", "/time_panel", "/blueprint_panel",
                                           "/selection_panel")):
            cells = [c.strip(" │") for c in line.split("┆")]
            if header is None and cells[0].endswith("RowId"):
                header = [c.split()[-1] if c.split() else "" for c in cells]
            elif header is not None and cells[0].lstrip("│ ").startswith("row_"):
                rows.setdefault(entity, {}).update(zip(header, cells, strict=False))
    return rows


def _in_view(entity: str, rules: list[str], origin: str) -> bool:
    """Whether a view's contents (Rerun query rules, '$origin' substituted) include ``entity``: the most
    specific matching rule wins (an exact path before a subtree, a longer subtree before a shorter one)."""
    best: tuple[int, bool] | None = None
    for rule in rules:
        sign, path = rule.split(" ", 1) if rule[:1] in "+-" else ("+", rule)
        path = "/" + path.replace("$origin", origin).strip("/")
        subtree = path.endswith("/**")
        base = path.removesuffix("/**") or "/"
        hit = entity == base or (subtree and (base == "/" or entity.startswith(base + "/")))
        if hit:
            rank = 2 * len(base) + (0 if subtree else 1)
            if best is None or rank >= best[0]:
                best = (rank, sign == "+")
    return bool(best and best[1])


def test_recording_opens_on_step_with_a_3d_view_of_the_world_without_its_backdrop(tmp_path):
    """Read back from the file: the blueprint's 3-D view (origin, contents, the step-timeline trail), the timelines."""
    path = tmp_path / "box.rrd"
    record_rollouts(_box_policy(), _BoxEnv, 2, 0, path)
    rec = rdf.load_recording(str(path))
    # rerun 0.23's blueprint cannot name the active timeline; its viewer opens on the first timeline of the
    # recording's own in name order (not log_time / log_tick): with `step` the only one, that is `step`
    assert {c.name for c in rec.schema().index_columns()} == {"step", "log_time", "log_tick"}

    bp = _rrd_print_blueprint(path)
    views = {e: r for e, r in bp.items() if e.count("/") == 2 and e.startswith("/view/") and "ViewClass" in r}
    (scene,) = [e for e, r in views.items() if r["ViewClass"] == "[3D]"]
    assert views[scene]["ViewOrigin"] == "[world]" and views[scene]["Name"] == "[scene]"
    rules = [r.strip() for r in bp[f"{scene}/ViewContents"]["QueryExpression"].strip("[]").split(",")]
    assert rules == ["+ $origin/**", "- /world/backdrop/**"]
    trail = bp[f"{scene}/ViewContents/overrides/world/eef"]["VisibleTimeRange"]
    assert "timeline: step" in trail and "CursorRelative=0" in trail  # the path so far, on the step timeline
    assert {r["ViewClass"] for r in views.values()} == {"[3D]", "[TextLog]", "[TimeSeries]"}
    assert "/viewport" in bp and "/time_panel" in bp

    # the view covers the workspace: every /world entity but the backdrop, which is recorded but left out
    world = {e for e in _entities(path) if e.startswith("/world/")}
    backdrop = {e for e in world if e.startswith("/world/backdrop")}
    assert backdrop == {"/world/backdrop/floor"}
    assert {"/world/bodies/box_body/visual", "/world/bodies/arm/cap", "/world/eef", "/world/eef_path",
            "/world/target"} <= world
    assert all(_in_view(e, rules, "world") for e in world - backdrop)
    assert not any(_in_view(e, rules, "world") for e in backdrop)


def test_episodes_are_told_apart_on_the_one_timeline(tmp_path):
    path = tmp_path / "box.rrd"
    record_rollouts(_box_policy(), _BoxEnv, 3, 0, path)
    np.testing.assert_array_equal(_series(path, "/episode")[:, 0], np.repeat([0, 1, 2], 6))
    colors = _series(path, "/world/eef", "Color")[:, 0]  # one packed rgba per row, one colour per episode
    assert [len(set(colors[i * 6:(i + 1) * 6])) for i in range(3)] == [1, 1, 1] and len(set(colors)) == 3
    table = rdf.load_recording(str(path)).view(index="step", contents="/events").select().read_all()
    logged = set(zip(table.column("step").to_pylist(), (t[0] for t in table.column("/events:Text").to_pylist()),
                     strict=True))
    for i in range(3):
        assert (6 * i, f"episode {i} starts (step {6 * i})") in logged
        assert any(s == 6 * i + 5 and t.startswith(f"episode {i} ends (step {6 * i + 5}): return") for s, t in logged)


def test_the_arm_scene_in_view_is_the_workspace_not_the_arena_walls():
    """The 3-D view's default camera frames the bounding box of what the view shows (issue 42: robosuite's
    arena walls, a room around everything, filled the view as one grey box): the drawn geoms in view at the
    reset pose and the markers lie within a box not much bigger than the workspace; the walls do not."""
    from composable_sql.recording.recorder import SCENE_CONTENTS
    from composable_sql.tasks.robosuite.arm_family import COLUMN_XY, TABLE_TOP, WORKSPACE

    env, _ = _arm_env_and_policy("reach-left")
    env.reset(seed=0)
    model, data = env.unwrapped.mujoco_model_data()
    scene = MujocoScene(model)

    def corners(g: int) -> np.ndarray:
        """World-frame corners of geom g's box hull (its mesh's vertices for a mesh)."""
        kind, size = model.geom_type[g], model.geom_size[g]
        if kind == GEOM_MESH:
            m = model.geom_dataid[g]
            local = model.mesh_vert[model.mesh_vertadr[m]:model.mesh_vertadr[m] + model.mesh_vertnum[m]]
        else:
            half = {GEOM_BOX: size, GEOM_SPHERE: [size[0]] * 3, GEOM_CAPSULE: [size[0], size[0], size[0] + size[1]],
                    GEOM_PLANE: [size[0], size[1], 0.0]}.get(kind, [size[0], size[0], size[1]])
            local = np.array(np.meshgrid(*[[-h, h] for h in half])).reshape(3, -1).T
        return data.geom_xpos[g] + local @ data.geom_xmat[g].reshape(3, 3).T

    in_view, out_of_view = [], []
    for g in drawn_geoms(model):
        entity = f"/{scene.body_path(int(model.geom_bodyid[g]))}/geom"
        (in_view if _in_view(entity, SCENE_CONTENTS, "world") else out_of_view).append(corners(g))
    for m in env.unwrapped.markers().values():
        half = np.asarray(m.get("half_sizes", [m.get("radius", 0.0)] * 2 + [m.get("half_length", 0.0)]))
        in_view.append(np.asarray(m["pos"]) + np.array([-half, half]))
    pts = np.concatenate(in_view)
    low, high = pts.min(0), pts.max(0)
    w_low, w_high = WORKSPACE
    assert np.all(low <= w_low + 1e-6) and np.all(high >= w_high - 1e-6)  # the workspace box is in view
    assert low[2] <= TABLE_TOP[2] and np.all(low[:2] <= COLUMN_XY) and np.all(high[:2] >= COLUMN_XY)
    assert np.all(high - low < 2.0), (low, high)  # ~1.5 m: the table, the arm on its pedestal, the workspace
    walls = np.concatenate(out_of_view)
    assert np.any(walls.max(0) - walls.min(0) > 4.0)  # the arena (left out) spans metres
