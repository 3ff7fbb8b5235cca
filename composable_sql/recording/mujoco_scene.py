"""The static geometry of a MuJoCo model and its per-step body poses, as Rerun data (no task knowledge).

Entity layout (``root`` defaults to ``world/bodies``):

- ``<root>/<body>``: the body's world pose per step, a ``Transform3D`` (translation ``data.xpos``,
  rotation ``data.xquat``). Bodies are flat siblings, not nested, because ``xpos``/``xquat`` are
  already world-frame: nesting them would compose the parent's pose twice.
- ``<root>/<body>/<geom>``: each drawn geom once, static: a ``Transform3D`` with the geom's local
  pose in its body (``geom_pos``, ``geom_quat``) plus its shape at the origin of that frame.

Shapes: box -> ``Boxes3D(half_sizes=size)``; sphere -> ``Ellipsoids3D`` (r, r, r); ellipsoid ->
``Ellipsoids3D(size)``; capsule and cylinder -> ``Capsules3D`` (radius size[0], length 2 size[1],
centred: MuJoCo's axis is the geom's z from -size[1] to +size[1], Rerun's capsule starts at its
origin); mesh -> ``Mesh3D`` from ``mesh_vert``/``mesh_face``; plane -> a flat box (half sizes
size[0], size[1], 1 mm; an infinite plane, size 0, is drawn 5 m x 5 m). Height fields and SDFs are
skipped. MuJoCo quaternions are (w, x, y, z); Rerun takes (x, y, z, w) as a plain array (numpy<2:
``rr.Quaternion`` fails inside rerun-sdk 0.23.1).

Which geoms are drawn (``drawn_geoms``): not fully transparent (rgba alpha > 0), in geom group
0-2 (what MuJoCo's viewer shows by default), and, in a body that has a visible visual-only geom
(contype = conaffinity = 0), not a collidable one: those are the collision duplicates of its visuals.
The world body is exempt from that last rule: its geoms are the arena (a collidable floor next to
visual-only walls), not one body's visual/collision pairs.

The backdrop (``backdrop`` defaults to ``world/backdrop``): the world body's own geoms (an arena's
floor and walls: ``<backdrop>/<geom>``, static, world frame) and mocap bodies (kinematic handles the
program moves, e.g. robosuite's teleoperation targets parked at z = -1 under the floor:
``<backdrop>/<body>`` posed per step, ``<backdrop>/<body>/<geom>``). It is recorded but kept out of the
recording's 3-D view: robosuite's arena walls (white boxes, a 5 m x 6 m room 3 m high) enclose the
scene, and a camera framing them sees one grey box (issue 42).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

# mujoco.mjtGeom values (fixed by MuJoCo's C API)
GEOM_PLANE, GEOM_HFIELD, GEOM_SPHERE, GEOM_CAPSULE, GEOM_ELLIPSOID, GEOM_CYLINDER, GEOM_BOX, GEOM_MESH = range(8)
PLANE_HALF_SIZE = 2.5
"""Half size (m) used for an infinite plane (MuJoCo size 0)."""
PLANE_THICKNESS = 0.001


def wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    """MuJoCo (w, x, y, z) quaternions -> Rerun (x, y, z, w), any leading shape [..., 4]."""
    q = np.asarray(q, np.float32)
    return np.concatenate([q[..., 1:4], q[..., 0:1]], axis=-1)


def z_to_axis_xyzw(axis) -> np.ndarray:
    """The (x, y, z, w) quaternion rotating +z onto ``axis`` (shortest arc; +z itself: identity)."""
    a = np.asarray(axis, np.float64).reshape(3)
    a = a / np.linalg.norm(a)
    c = float(a[2])  # cos of the angle between z and a
    if c < -1 + 1e-9:  # opposite: half a turn about x
        return np.array([1.0, 0.0, 0.0, 0.0], np.float32)
    xyz = np.cross([0.0, 0.0, 1.0], a)  # sin(angle) * rotation axis
    q = np.array([*xyz, 1.0 + c])  # (sin t * n, 1 + cos t) is 2 cos(t/2) * (sin(t/2) n, cos(t/2))
    return (q / np.linalg.norm(q)).astype(np.float32)


def entity_name(name: str, fallback: str) -> str:
    """A Rerun entity path part: MuJoCo names may hold characters an entity path would need escaped."""
    clean = re.sub(r"[^A-Za-z0-9_\-]", "_", name or "")
    return clean or fallback


def _names(model, kind: str, count: int) -> list[str]:
    """Unique entity names for all bodies or geoms (``kind``: 'body' | 'geom')."""
    import mujoco  # deferred: MuJoCo, only when a scene is drawn

    obj = mujoco.mjtObj.mjOBJ_BODY if kind == "body" else mujoco.mjtObj.mjOBJ_GEOM
    out, seen = [], set()
    for i in range(count):
        name = entity_name(mujoco.mj_id2name(model, obj, i) or "", f"{kind}{i}")
        if name in seen:
            name = f"{name}_{i}"
        seen.add(name)
        out.append(name)
    return out


@dataclass
class SceneGeom:
    """One drawn geom: its body, local pose and shape parameters (metres)."""

    body: int
    name: str
    kind: int
    """mujoco.mjtGeom value."""
    pos: np.ndarray
    """[3] position in the body frame."""
    quat_xyzw: np.ndarray
    """[4] rotation in the body frame (Rerun order)."""
    size: np.ndarray
    """[3] MuJoCo geom_size."""
    rgba: np.ndarray
    """[4] uint8 colour."""
    vertices: np.ndarray | None = None
    """Mesh vertices [V, 3] in the geom frame (meshes only)."""
    faces: np.ndarray | None = None
    """Mesh triangles [F, 3] (meshes only)."""


def drawn_geoms(model) -> list[int]:
    """Indices of the geoms to draw (module docstring: visible, group 0-2, no collision duplicates)."""
    visible = (model.geom_rgba[:, 3] > 0) & (model.geom_group <= 2)
    visual_only = (model.geom_contype == 0) & (model.geom_conaffinity == 0)
    kind_ok = ~np.isin(model.geom_type, [GEOM_HFIELD, 8])  # no height fields, no SDFs
    has_visual = np.zeros(model.nbody, bool)
    has_visual[model.geom_bodyid[visible & visual_only]] = True
    has_visual[0] = False  # the world body's collidable geoms (a floor) are no duplicates of its walls
    duplicate = ~visual_only & has_visual[model.geom_bodyid]
    return np.flatnonzero(visible & kind_ok & ~duplicate).tolist()


def scene_geoms(model) -> list[SceneGeom]:
    """The drawn geoms of a compiled ``mujoco.MjModel`` with their shapes (see ``drawn_geoms``)."""
    names = _names(model, "geom", model.ngeom)
    out = []
    for g in drawn_geoms(model):
        rgba = model.geom_rgba[g]
        if model.geom_matid[g] >= 0:  # a material's colour wins over the geom's default grey
            rgba = model.mat_rgba[model.geom_matid[g]]
        geom = SceneGeom(
            body=int(model.geom_bodyid[g]), name=names[g], kind=int(model.geom_type[g]),
            pos=np.asarray(model.geom_pos[g], np.float32), quat_xyzw=wxyz_to_xyzw(model.geom_quat[g]),
            size=np.asarray(model.geom_size[g], np.float32),
            rgba=np.clip(np.round(np.asarray(rgba) * 255), 0, 255).astype(np.uint8),
        )
        if geom.kind == GEOM_MESH:
            m = int(model.geom_dataid[g])
            v0, nv = int(model.mesh_vertadr[m]), int(model.mesh_vertnum[m])
            f0, nf = int(model.mesh_faceadr[m]), int(model.mesh_facenum[m])
            geom.vertices = np.asarray(model.mesh_vert[v0:v0 + nv], np.float32)
            geom.faces = np.asarray(model.mesh_face[f0:f0 + nf], np.uint32)  # indices are per mesh
        out.append(geom)
    return out


def geom_archetype(geom: SceneGeom):
    """The Rerun archetype drawing ``geom`` in its own frame (module docstring for each shape)."""
    import rerun as rr  # deferred: rerun-sdk, only when recording

    s, color = geom.size, [geom.rgba]
    if geom.kind == GEOM_BOX:
        return rr.Boxes3D(half_sizes=[s], colors=color, fill_mode="solid")
    if geom.kind == GEOM_PLANE:
        hx, hy = (s[0] or PLANE_HALF_SIZE), (s[1] or PLANE_HALF_SIZE)
        return rr.Boxes3D(half_sizes=[[hx, hy, PLANE_THICKNESS]], centers=[[0, 0, -PLANE_THICKNESS]], colors=color,
                          fill_mode="solid")
    if geom.kind == GEOM_SPHERE:
        return rr.Ellipsoids3D(half_sizes=[[s[0]] * 3], colors=color, fill_mode="solid")
    if geom.kind == GEOM_ELLIPSOID:
        return rr.Ellipsoids3D(half_sizes=[s], colors=color, fill_mode="solid")
    if geom.kind in (GEOM_CAPSULE, GEOM_CYLINDER):  # axis z, from -size[1] to +size[1]
        return rr.Capsules3D(lengths=[2 * s[1]], radii=[s[0]], translations=[[0, 0, -s[1]]], colors=color)
    if geom.kind == GEOM_MESH:
        return rr.Mesh3D(vertex_positions=geom.vertices, triangle_indices=geom.faces, albedo_factor=geom.rgba)
    raise ValueError(f"geom type {geom.kind} is not drawn")


BACKDROP = "world/backdrop"
"""Default entity root of the backdrop: the world body's geoms and the mocap bodies (module docstring)."""


class MujocoScene:
    """Static geometry + body poses of one MuJoCo model, logged under ``root`` (the backdrop under ``backdrop``).

    Only bodies that carry a drawn geom get a pose (the others draw nothing); the world body never
    moves and gets none (its geoms' poses are world-frame already).
    """

    def __init__(self, model, root: str = "world/bodies", backdrop: str = BACKDROP):
        self.model, self.root, self.backdrop = model, root.strip("/"), backdrop.strip("/")
        self.geoms = scene_geoms(model)
        self.body_names = _names(model, "body", model.nbody)
        self.mocap = {int(b) for b in np.flatnonzero(np.asarray(model.body_mocapid) >= 0)}
        self.bodies = sorted({g.body for g in self.geoms} - {0})

    def body_path(self, body: int) -> str:
        """``<backdrop>`` for the world body, ``<backdrop>/<body>`` for a mocap body, else ``<root>/<body>``."""
        if body == 0:
            return self.backdrop
        return f"{self.backdrop if body in self.mocap else self.root}/{self.body_names[body]}"

    def log_static(self, rec) -> None:
        """Each drawn geom once (static), under its body entity with its local pose."""
        import rerun as rr  # deferred: rerun-sdk, only when recording

        for g in self.geoms:
            path = f"{self.body_path(g.body)}/{g.name}"
            rec.log(path, rr.Transform3D(translation=g.pos, quaternion=g.quat_xyzw), static=True)
            rec.log(path, geom_archetype(g), static=True)

    def poses(self, data) -> tuple[np.ndarray, np.ndarray]:
        """World poses of the posed bodies now: positions [n, 3] and xyzw quaternions [n, 4] (copies)."""
        return (np.array(data.xpos[self.bodies], np.float32), wxyz_to_xyzw(data.xquat[self.bodies]))

    def send_poses(self, rec, indexes: list, positions: np.ndarray, quats_xyzw: np.ndarray) -> None:
        """One ``send_columns`` call per body for a whole episode: positions [T, n, 3], quats [T, n, 4]."""
        import rerun as rr  # deferred: rerun-sdk, only when recording

        for k, body in enumerate(self.bodies):
            rec.send_columns(
                self.body_path(body), indexes=indexes,
                columns=rr.Transform3D.columns(translation=positions[:, k], quaternion=quats_xyzw[:, k]),
            )
