"""The `sample` stage: diverse contact-agnostic grasps D, GraspIt!-style, batched.

For every seed (a, theta, d) -- an approach point ``a`` drawn uniformly on the surface, the
approach vector ``-n`` (inward normal at ``a``), a roll ``theta`` about it and a palm distance
``d`` -- one simulated-annealing chain minimizes GraspIt!'s contact energy over the hand's
eigengrasp amplitudes plus the palm pose (a distance along the approach vector and two wrist
angles, i.e. a cone around it). All chains advance together: one vectorized forward-kinematics
pass (:class:`HandKinematics`, checked against MuJoCo in the tests) and one signed-distance
query per annealing step for the whole batch. The best ``keep_per_seed`` unique states of each
chain are auto-closed (GraspIt!'s autoGrasp: every closing DOF moves until a link it drives
touches the object) and checked: grasps that may penetrate the object by more than
``max_penetration_m``, collide with themselves, leave the joint limits or touch the object
with fewer than ``min_contact_parts`` links are rejected. The penetration check is a proof,
not a sample: both surfaces are cut into cells of known radius, and a cell is passed only
when the distance measured at its sample leaves no room, by the 1-Lipschitz signed
distance, for any point of it deeper than the bound; the others are split and measured
again (:meth:`GraspSampler.penetration_check`). Each chain also lists
``spare_per_seed`` next-best states: a state whose palm is already too deep is dropped before
auto-close, and a chain that lost grasps to the checks tries its next states, so fewer seeds
reach the target; a chain still gives at most ``keep_per_seed``.

Approach points are seeded in chunks (``chunk_points``), each with its own random stream
(``np.random.SeedSequence(seed, spawn_key=(chunk,))``) consumed in a fixed order. Whoever is
free takes the next chunk: this process and, with ``workers`` > 1, worker processes,
while D may still need it. D is the shortest run of chunks from the first that reaches
``min_grasps``, merged in chunk order: the same inputs and seed give bitwise the same D,
whatever the number of workers. The worker processes stay for the process's later stage
calls (:func:`release_workers` stops them).
"""

from __future__ import annotations

import atexit
import contextlib
import dataclasses
import functools
import itertools
import logging
import math
import multiprocessing.util
import os
import threading
import time
import typing
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
from scipy import ndimage

from pipeline import sample_kernels
from pipeline.errors import HandCardError, InputError
from pipeline.grasps import GraspSet
from pipeline.io import write_json
from pipeline.params.sample import SampleParams
from pipeline.progress import track
from pipeline.sdf import portable_sdf
from pipeline.threads import one_blas_thread
from pipeline.workers import load_payload, payload_file, start_worker, worker_context

log = logging.getLogger("contactgrasp.sample")

GRASPS_FILE = "grasps.npz"
SUMMARY_FILE = "sample.json"


# --------------------------------------------------------------------------------------------
# Small rotation helpers (batched).


def _quat_to_mat(quat: np.ndarray) -> np.ndarray:
    """(..., 4) w-first unit quaternions -> (..., 3, 3) rotation matrices."""
    q = np.asarray(quat, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def _mat_to_quat(mat: np.ndarray) -> np.ndarray:
    """(M, 3, 3) rotation matrices -> (M, 4) w-first quaternions with w >= 0 (MuJoCo's routine)."""
    quat = np.empty((len(mat), 4))
    for i, m in enumerate(mat):
        mujoco.mju_mat2Quat(quat[i], np.ascontiguousarray(m).reshape(9))
    quat *= np.where(quat[:, :1] < 0, -1.0, 1.0)
    return quat


def _axis_angle_mat(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotations about unit axes by angles (Rodrigues).

    Args:
        axis: (3,) one axis for all, or (B, 3) one per angle.
        angle: (B,) radians.

    Returns:
        (B, 3, 3) rotation matrices.
    """
    axis = np.broadcast_to(np.asarray(axis, dtype=float), (len(angle), 3))
    k = np.zeros((len(angle), 3, 3))
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    k[:, 1, 0], k[:, 2, 0], k[:, 2, 1] = axis[:, 2], -axis[:, 1], axis[:, 0]
    s, c = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    return np.eye(3) + s * k + (1.0 - c) * (k @ k)


def _axis_angle_cross(axis: np.ndarray) -> np.ndarray:
    """(3, 3) cross-product matrix of a unit axis (``_axis_angle_mat``'s K)."""
    return np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])


def _perpendicular(v: np.ndarray) -> np.ndarray:
    """(B, 3) unit vectors perpendicular to the unit vectors ``v`` (deterministic choice)."""
    v = np.atleast_2d(v)
    helper = np.where(np.abs(v[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    u = np.cross(v, helper)
    return u / np.linalg.norm(u, axis=1, keepdims=True)


# --------------------------------------------------------------------------------------------
# Batched forward kinematics.


class HandKinematics:
    """Forward kinematics of a hand's body tree for a batch of palm poses and joint vectors.

    Follows ``mj_kinematics``: a child body sits at its parent's pose times its fixed offset
    (``body_pos``, ``body_quat``), then each of its hinge (slide) joints rotates (translates) it
    about (along) the joint axis through the joint anchor, in order. The palm's free joint
    sets the palm pose directly.

    Args:
        model: the hand model (palm with a free joint, articulation joints hinge or slide).
        palm_body_id: id of the palm body; only its subtree is computed.
        joint_qpos_adr: (J,) qpos address of each articulation joint, in the hand's joint order.
    """

    def __init__(self, model: mujoco.MjModel, palm_body_id: int, joint_qpos_adr: np.ndarray):
        in_tree = np.zeros(model.nbody, dtype=bool)
        in_tree[palm_body_id] = True
        for b in range(palm_body_id + 1, model.nbody):  # MuJoCo numbers parents before children
            in_tree[b] = in_tree[model.body_parentid[b]]
        self.body_ids = np.flatnonzero(in_tree)
        index_of = {int(b): i for i, b in enumerate(self.body_ids)}
        self.body_index = np.full(model.nbody, -1)
        self.body_index[self.body_ids] = np.arange(len(self.body_ids))
        self.parent = np.array([-1] + [index_of[int(model.body_parentid[b])] for b in self.body_ids[1:]])
        self.offset_pos = model.body_pos[self.body_ids].copy()
        self.offset_mat = _quat_to_mat(model.body_quat[self.body_ids])

        column_of_adr = {int(adr): j for j, adr in enumerate(joint_qpos_adr)}
        self.joints: list[list[tuple[int, int, np.ndarray, np.ndarray]]] = []
        for b in self.body_ids:
            body_joints = []
            for jid in range(model.body_jntadr[b], model.body_jntadr[b] + model.body_jntnum[b]):
                jtype = int(model.jnt_type[jid])
                if jtype == mujoco.mjtJoint.mjJNT_FREE:
                    continue
                if jtype not in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE):
                    raise HandCardError(
                        f"joint '{model.joint(jid).name}' is a ball joint; the sampler supports hinge "
                        f"and slide articulation joints only: split it into hinges in the hand MJCF")
                adr = int(model.jnt_qposadr[jid])
                if adr not in column_of_adr:
                    raise HandCardError(
                        f"joint '{model.joint(jid).name}' of the hand model is not in the hand's joint "
                        f"list; list every articulation joint in the hand card")
                body_joints.append((column_of_adr[adr], jtype, model.jnt_axis[jid].copy(),
                                    model.jnt_pos[jid].copy()))
            self.joints.append(body_joints)
        # (K, K @ K) of each joint axis: the parts of its rotations that do not depend on the angle.
        self.cross = [[(k, k @ k) for k in (_axis_angle_cross(axis) for _, _, axis, _ in body)]
                      for body in self.joints]
        # The same tables flat, body after body, for the compiled pass.
        flat = [joint for body in self.joints for joint in body]
        crosses = [pair for body in self.cross for pair in body]
        self._compiled_tables = (
            np.asarray(self.parent, dtype=np.int64), np.ascontiguousarray(self.offset_pos, dtype=float),
            np.ascontiguousarray(self.offset_mat, dtype=float),
            np.concatenate([[0], np.cumsum([len(body) for body in self.joints])]).astype(np.int64),
            np.array([j[0] for j in flat], dtype=np.int64),
            np.array([j[1] == mujoco.mjtJoint.mjJNT_HINGE for j in flat], dtype=np.bool_),
            np.array([j[2] for j in flat], dtype=float).reshape(-1, 3),
            np.array([j[3] for j in flat], dtype=float).reshape(-1, 3),
            np.array([k for k, _ in crosses], dtype=float).reshape(-1, 3, 3),
            np.array([k2 for _, k2 in crosses], dtype=float).reshape(-1, 3, 3))

    def forward(self, palm_pos: np.ndarray, palm_mat: np.ndarray,
                joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Body poses in the world (object) frame.

        Args:
            palm_pos: (B, 3) palm body positions, metres.
            palm_mat: (B, 3, 3) palm body rotations.
            joints: (B, J) joint values.

        Returns:
            xpos (B, nb, 3) and xmat (B, nb, 3, 3) of the subtree bodies (order ``body_ids``).
        """
        if sample_kernels.AVAILABLE:
            # The same arithmetic in one compiled pass (15 % of the stage's time in numpy
            # for the 20-joint human hand: thousands of (B, 3, 3) products per call).
            return sample_kernels.forward_kinematics(
                np.ascontiguousarray(palm_pos, dtype=float), np.ascontiguousarray(palm_mat, dtype=float),
                np.ascontiguousarray(joints, dtype=float), *self._compiled_tables)
        batch = len(palm_pos)
        xpos = np.empty((batch, len(self.body_ids), 3))
        xmat = np.empty((batch, len(self.body_ids), 3, 3))
        xpos[:, 0], xmat[:, 0] = palm_pos, palm_mat
        for i in range(1, len(self.body_ids)):
            parent_mat = xmat[:, self.parent[i]]
            pos = xpos[:, self.parent[i]] + parent_mat @ self.offset_pos[i]
            mat = parent_mat @ self.offset_mat[i]
            for (column, jtype, axis, anchor), (cross, cross2) in zip(self.joints[i], self.cross[i]):
                q = joints[:, column]
                if jtype == mujoco.mjtJoint.mjJNT_HINGE:
                    # Rodrigues with the axis' cross-product matrices computed once.
                    rot = np.eye(3) + np.sin(q)[:, None, None] * cross + (1.0 - np.cos(q))[:, None, None] * cross2
                    pos = pos + np.einsum("bij,bj->bi", mat, anchor - rot @ anchor)
                    mat = mat @ rot
                else:
                    pos = pos + (mat @ axis) * q[:, None]
            xpos[:, i], xmat[:, i] = pos, mat
        return xpos, xmat

    def frames(self, xpos: np.ndarray, xmat: np.ndarray, body_index: np.ndarray,
               local_pos: np.ndarray, local_mat: np.ndarray | None = None):
        """World poses of frames fixed on bodies (sites, geom points).

        Args:
            xpos, xmat: body poses from :meth:`forward`.
            body_index: (P,) index into ``body_ids`` of each frame's body.
            local_pos: (P, 3) frame positions in their body frame.
            local_mat: (P, 3, 3) frame rotations in their body frame, or None.

        Returns:
            (B, P, 3) positions, and (B, P, 3, 3) rotations if ``local_mat`` is given.
        """
        mats = xmat[:, body_index]
        pos = xpos[:, body_index] + np.einsum("bpij,pj->bpi", mats, local_pos)
        if local_mat is None:
            return pos
        return pos, mats @ local_mat


# --------------------------------------------------------------------------------------------
# Points on the hand's primitive collision geoms.


def _fibonacci_sphere(n: int) -> np.ndarray:
    """(n, 3) nearly uniform unit vectors."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _grid(lo: float, hi: float, spacing: float) -> np.ndarray:
    return np.linspace(lo, hi, max(2, int(math.ceil((hi - lo) / spacing)) + 1))


def primitive_surface_points(geom_type: int, size: np.ndarray, spacing: float) -> np.ndarray:
    """Points covering the surface of a primitive geom, in the geom's frame.

    Boxes keep their corners and edges (where they first touch things); curved primitives get
    a spacing-dependent number of points.

    Args:
        geom_type: a ``mujoco.mjtGeom`` primitive type.
        size: (3,) MuJoCo geom size.
        spacing: target distance between neighbouring points, metres.

    Returns:
        (P, 3) points, metres.
    """
    if geom_type == mujoco.mjtGeom.mjGEOM_BOX:
        faces = []
        for axis in range(3):
            u, v = [a for a in range(3) if a != axis]
            gu, gv = np.meshgrid(_grid(-size[u], size[u], spacing), _grid(-size[v], size[v], spacing))
            for sign in (-1.0, 1.0):
                face = np.zeros((gu.size, 3))
                face[:, axis], face[:, u], face[:, v] = sign * size[axis], gu.ravel(), gv.ravel()
                faces.append(face)
        return np.unique(np.round(np.concatenate(faces), 12), axis=0)
    if geom_type in (mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_ELLIPSOID):
        radii = np.full(3, size[0]) if geom_type == mujoco.mjtGeom.mjGEOM_SPHERE else size[:3]
        area = 4.0 * math.pi * np.mean(radii) ** 2
        return _fibonacci_sphere(max(8, int(math.ceil(area / spacing**2)))) * radii
    if geom_type in (mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_CYLINDER):
        radius, half = size[0], size[1]
        n_ring = max(6, int(math.ceil(2.0 * math.pi * radius / spacing)))
        angles = 2.0 * math.pi * np.arange(n_ring) / n_ring
        ring = np.stack([radius * np.cos(angles), radius * np.sin(angles)], axis=1)
        heights = _grid(-half, half, spacing)
        side = np.concatenate([np.column_stack([ring, np.full(n_ring, h)]) for h in heights])
        if geom_type == mujoco.mjtGeom.mjGEOM_CAPSULE:
            cap = _fibonacci_sphere(max(8, int(math.ceil(4.0 * math.pi * radius**2 / spacing**2)))) * radius
            caps = np.concatenate([cap[cap[:, 2] >= 0] + [0, 0, half], cap[cap[:, 2] < 0] - [0, 0, half]])
        else:
            disc = [np.zeros((1, 2))]
            for r in _grid(0.0, radius, spacing)[1:]:
                n = max(6, int(math.ceil(2.0 * math.pi * r / spacing)))
                a = 2.0 * math.pi * np.arange(n) / n
                disc.append(np.stack([r * np.cos(a), r * np.sin(a)], axis=1))
            disc = np.concatenate(disc)
            caps = np.concatenate([np.column_stack([disc, np.full(len(disc), s * half)]) for s in (-1, 1)])
        return np.concatenate([side, caps])
    raise HandCardError(f"geom type {mujoco.mjtGeom(geom_type).name} is not a primitive; hand collision "
                        f"geoms must be spheres, capsules, boxes, ellipsoids or cylinders")


# --------------------------------------------------------------------------------------------
# Surface cells with a proven radius (the final penetration check).
#
# The signed distance to a surface is 1-Lipschitz: every point of a cell whose points all lie
# within r of its sample p is at least d(p) - r from the other surface. The final check cuts
# both surfaces -- the hand geoms' and the object's -- into such cells, settles the cells
# whose sample leaves no room for a point deeper than the bound, and splits the others in
# two, down to a smallest radius: so the true depth, not only the sampled one, is bounded.

_PLANE, _DISC, _SIDE, _CUBE = range(4)  # chart kinds


@dataclasses.dataclass(frozen=True)
class SurfaceCharts:
    """Rectangular parametric charts that together cover the surfaces of a hand's geoms.

    Kinds: ``_PLANE`` (a box face: origin + u e_u + v e_v), ``_DISC`` (a cylinder cap: the
    plane chart pulled onto the disc of radius R, a projection onto a convex set),
    ``_SIDE`` (a cylinder or capsule side: angle u, height v) and ``_CUBE`` (a face of the
    unit cube, projected radially onto the unit sphere and scaled by the semi-axes: spheres,
    ellipsoids and capsule caps). A cell [u0, u1] x [v0, v1] of a chart has its sample at the
    image of its centre; :meth:`cell_radius` bounds the distance from the sample to every
    point of the cell's image.

    Attributes (one row per chart; frames are the geoms' own, points go to body frames with
    ``geom_pos`` / ``geom_mat``):
        kind (C,), geom (C,) column into ``geom_ids``, origin (C, 3), axes (C, 3, 3) columns
        e_u, e_v, e_n, scale (C, 3) semi-axes of ``_CUBE`` charts, radius (C,) R of ``_DISC``
        and ``_SIDE`` charts, lower (C, 2) and upper (C, 2) parameter ranges, geom_pos (C, 3),
        geom_mat (C, 3, 3).
    """

    kind: np.ndarray
    geom: np.ndarray
    origin: np.ndarray
    axes: np.ndarray
    scale: np.ndarray
    radius: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    geom_pos: np.ndarray
    geom_mat: np.ndarray

    @classmethod
    def from_geoms(cls, model: mujoco.MjModel, geom_ids: np.ndarray) -> "SurfaceCharts":
        rows = []
        eye = np.eye(3)

        def add(kind, column, origin, axes, lower, upper, scale=(0.0, 0.0, 0.0), radius=0.0):
            rows.append((kind, column, np.asarray(origin, float), np.column_stack(axes), np.asarray(scale, float),
                         float(radius), np.asarray(lower, float), np.asarray(upper, float)))

        def cube(column, centre, scale, half=0):  # half: +1 / -1 for the z >= 0 / z <= 0 half
            for axis in range(3):
                u, v = [a for a in range(3) if a != axis]
                for sign in (-1.0, 1.0):
                    if half and axis == 2 and sign != half:
                        continue
                    lo_v, hi_v = (-1.0, 1.0) if not half or v != 2 else ((0.0, 1.0) if half > 0 else (-1.0, 0.0))
                    add(_CUBE, column, centre, (eye[u], eye[v], sign * eye[axis]), (-1.0, lo_v), (1.0, hi_v),
                        scale=scale)

        for column, g in enumerate(geom_ids):
            kind, size = int(model.geom_type[g]), model.geom_size[g]
            if kind == mujoco.mjtGeom.mjGEOM_BOX:
                for axis in range(3):
                    u, v = [a for a in range(3) if a != axis]
                    for sign in (-1.0, 1.0):
                        add(_PLANE, column, sign * size[axis] * eye[axis], (eye[u], eye[v], sign * eye[axis]),
                            (-size[u], -size[v]), (size[u], size[v]))
            elif kind == mujoco.mjtGeom.mjGEOM_SPHERE:
                cube(column, np.zeros(3), np.full(3, size[0]))
            elif kind == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
                cube(column, np.zeros(3), size[:3])
            elif kind in (mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_CYLINDER):
                r, h = size[0], size[1]
                add(_SIDE, column, np.zeros(3), (eye[0], eye[1], eye[2]), (0.0, -h), (2.0 * math.pi, h), radius=r)
                for sign in (-1.0, 1.0):
                    if kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
                        cube(column, sign * h * eye[2], np.full(3, r), half=int(sign))
                    else:
                        add(_DISC, column, sign * h * eye[2], (eye[0], eye[1], sign * eye[2]), (-r, -r), (r, r),
                            radius=r)
            else:
                raise HandCardError(f"geom type {mujoco.mjtGeom(kind).name} is not a primitive; hand collision "
                                    f"geoms must be spheres, capsules, boxes, ellipsoids or cylinders")
        kind, column, origin, axes, scale, radius, lower, upper = (np.array(x) for x in zip(*rows))
        ids = np.asarray(geom_ids)[column]
        return cls(kind.astype(int), column.astype(int), origin, axes, scale, radius, lower, upper,
                   model.geom_pos[ids].copy(), _quat_to_mat(model.geom_quat[ids]))

    def metric_sides(self, chart: np.ndarray, du: np.ndarray, dv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Lengths in metres that parameter steps du, dv stand for (at most)."""
        kind = self.kind[chart]
        unit = np.where(kind == _CUBE, self.scale[chart].max(axis=1), 1.0)
        return np.where(kind == _SIDE, self.radius[chart] * du, unit * du), unit * dv

    def cell_radius(self, chart: np.ndarray, du: np.ndarray, dv: np.ndarray) -> np.ndarray:
        """(N,) bound on the distance from a cell's sample to any point of the cell, metres."""
        kind = self.kind[chart]
        side = np.hypot(2.0 * self.radius[chart] * np.sin(np.minimum(du, 2.0 * math.pi) / 4.0), 0.5 * dv)
        flat = 0.5 * np.hypot(du, dv) * np.where(kind == _CUBE, self.scale[chart].max(axis=1), 1.0)
        return np.where(kind == _SIDE, side, flat)

    def sample(self, chart: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """(N, 3) body-frame points at parameters (u, v) of the charts ``chart``."""
        kind, origin, axes = self.kind[chart], self.origin[chart], self.axes[chart]
        e_u, e_v, e_n = axes[:, :, 0], axes[:, :, 1], axes[:, :, 2]
        r = self.radius[chart][:, None]
        planar = np.column_stack([u, v])
        pull = np.where(kind == _DISC, np.minimum(1.0, self.radius[chart] / np.maximum(np.hypot(u, v), 1e-300)), 1.0)
        planar = planar * pull[:, None]
        local = origin + planar[:, :1] * e_u + planar[:, 1:] * e_v
        side = origin + r * (np.cos(u)[:, None] * e_u + np.sin(u)[:, None] * e_v) + v[:, None] * e_n
        q = e_n + u[:, None] * e_u + v[:, None] * e_v
        cube = origin + self.scale[chart] * q / np.linalg.norm(q, axis=1, keepdims=True)
        local = np.where((kind == _SIDE)[:, None], side, np.where((kind == _CUBE)[:, None], cube, local))
        return self.geom_pos[chart] + np.einsum("nij,nj->ni", self.geom_mat[chart], local)

    def initial_cells(self, spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Each chart cut into cells whose metric sides are at most ``spacing``.

        Returns:
            chart (N,), u0 (N,), u1 (N,), v0 (N,), v1 (N,).
        """
        span = self.upper - self.lower
        su, sv = self.metric_sides(np.arange(len(self.kind)), span[:, 0], span[:, 1])
        nu = np.maximum(1, np.ceil(su / spacing - 1e-9)).astype(int)
        nv = np.maximum(1, np.ceil(sv / spacing - 1e-9)).astype(int)
        counts = nu * nv
        chart = np.repeat(np.arange(len(self.kind)), counts)
        cell = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
        iu, iv = cell // nv[chart], cell % nv[chart]
        du, dv = span[chart, 0] / nu[chart], span[chart, 1] / nv[chart]
        u0, v0 = self.lower[chart, 0] + iu * du, self.lower[chart, 1] + iv * dv
        return chart, u0, u0 + du, v0, v0 + dv

    def split(self, chart, u0, u1, v0, v1):
        """Each cell cut in two across its longer metric side; returns the children (2N,)."""
        su, sv = self.metric_sides(chart, u1 - u0, v1 - v0)
        across_u = su >= sv
        um, vm = 0.5 * (u0 + u1), 0.5 * (v0 + v1)
        first = (chart, u0, np.where(across_u, um, u1), v0, np.where(across_u, v1, vm))
        second = (chart, np.where(across_u, um, u0), u1, np.where(across_u, v0, vm), v1)
        return tuple(np.concatenate([a, b]) for a, b in zip(first, second))


def mesh_lattice_points(mesh: Any, spacing: float) -> tuple[np.ndarray, float]:
    """Points covering a triangle mesh's surface to a proven radius (at most ``spacing / sqrt(2)``).

    Well-shaped triangles are cut into n x n similar sub-triangles (n = longest edge over
    ``spacing``, rounded up) and give their corners: a point of a triangle lies within
    (longest edge) / sqrt(3) of one of its corners. Skinny triangles (height below half the
    longest edge, where that would waste points) get the centres of a grid's cells over their
    bounding rectangle in their plane, each moved to its closest point on the triangle: every
    triangle point is within half a cell diagonal of a centre, and projecting onto a convex
    set never lengthens that distance.

    Args:
        mesh: a ``trimesh.Trimesh``.
        spacing: the target point spacing, metres.

    Returns:
        (P, 3) points, metres, and the covering radius, metres.
    """
    from pipeline.sdf import closest_point_on_triangles

    tri = np.asarray(mesh.triangles, dtype=float)
    edges = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2)  # edge k: corner k-1 -> k
    longest = edges.max(axis=1)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    skinny = 2.0 * area / np.maximum(longest, 1e-300) < 0.5 * longest
    chunks, cover = [], 0.0
    cuts = np.maximum(1, np.ceil(longest / spacing - 1e-9)).astype(int)
    for n in np.unique(cuts[~skinny]):
        i, j = (g.ravel() for g in np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij"))
        inside = i + j <= n
        i, j = i[inside] / n, j[inside] / n
        faces = tri[~skinny & (cuts == n)]
        chunks.append((faces[:, None, 0] + i[None, :, None] * (faces[:, None, 1] - faces[:, None, 0])
                       + j[None, :, None] * (faces[:, None, 2] - faces[:, None, 0])).reshape(-1, 3))
        cover = max(cover, float(np.max(longest[~skinny & (cuts == n)])) / n / math.sqrt(3.0))
    if skinny.any():
        t = tri[skinny]
        k = np.argmax(edges[skinny], axis=1)  # the longest edge runs from corner k-1 to corner k
        rows = np.arange(len(t))
        a, b, c = t[rows, (k - 1) % 3], t[rows, k], t[rows, (k + 1) % 3]
        length = np.linalg.norm(b - a, axis=1)
        e1 = (b - a) / length[:, None]
        offset = (c - a) - np.einsum("fi,fi->f", c - a, e1)[:, None] * e1
        h = np.linalg.norm(offset, axis=1)
        e2 = offset / np.maximum(h, 1e-300)[:, None]
        # One node at the centre of each grid cell: within half a cell diagonal of the cell.
        nu = np.maximum(1, np.ceil(length / spacing - 1e-9).astype(int))
        nv = np.maximum(1, np.ceil(h / spacing - 1e-9).astype(int))
        du, dv = length / nu, h / nv
        cover = max(cover, float(np.max(0.5 * np.hypot(du, dv))))
        counts = nu * nv
        face = np.repeat(rows, counts)
        node = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
        iu, iv = node // nv[face] + 0.5, node % nv[face] + 0.5
        grid = a[face] + (iu * du[face])[:, None] * e1[face] + (iv * dv[face])[:, None] * e2[face]
        if sample_kernels.AVAILABLE:
            chunks.append(sample_kernels.closest_points_of_pairs(grid, a[face], b[face], c[face]))
        else:
            chunks.append(closest_point_on_triangles(grid, a[face], b[face], c[face])[0])
    return np.concatenate(chunks), cover


@dataclasses.dataclass(frozen=True)
class PointCover:
    """Object surface points at one spacing with their proven covering radius, and a KD-tree.

    Attributes:
        points: (P, 3) points, metres; radius: every surface point is this close to one of them.
    """

    points: np.ndarray
    radius: float
    tree: Any
    cache: dict = dataclasses.field(default_factory=dict, compare=False, repr=False)

    CELL_LIST_SIDE_M: typing.ClassVar[float] = 0.01
    """Side of the cubes of :meth:`cell_lists`: about the radius of the hand geoms' covering
    balls, so that a ball query opens a few cubes of a few dozen points each."""

    @classmethod
    def of_mesh(cls, mesh: Any, spacing: float) -> "PointCover":
        from scipy.spatial import cKDTree

        points, radius = mesh_lattice_points(mesh, spacing)
        return cls(points, radius, cKDTree(points))

    def cell_lists(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, np.ndarray]:
        """The points sorted into cubes of ``CELL_LIST_SIDE_M`` (``sample_kernels.cell_lists``):
        order, cell_start, origin, side, shape; made once and kept."""
        if "cells" not in self.cache:
            order, start, origin, shape = sample_kernels.cell_lists(self.points, self.CELL_LIST_SIDE_M)
            self.cache["cells"] = (order, start, origin, self.CELL_LIST_SIDE_M, shape)
        return self.cache["cells"]

    def refine(self, finer: "PointCover", rows: np.ndarray, index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The finer points around some of these points, per row (here grasp x geom).

        A surface point within this cover's radius of point p has a finer point within the
        finer radius, so within the sum of both radii of p: those are returned for p.

        Args:
            finer: the next cover of the same surface.
            rows: (N,) row of each (row, point) pair; index: (N,) point index here.

        Returns:
            rows (N',) and index (N',) into ``finer.points``: unique (row, point) pairs.
        """
        if rows.size == 0:
            return rows, index
        start, count, data = self._children(finer, np.unique(index))
        per_pair = count[index]
        offset = np.arange(int(per_pair.sum())) - np.repeat(np.cumsum(per_pair) - per_pair, per_pair)
        child = data[np.repeat(start[index], per_pair) + offset]
        key = _unique_integers(np.repeat(rows.astype(np.int64), per_pair) * len(finer.points) + child)
        return key // len(finer.points), key % len(finer.points)

    def _children(self, finer: "PointCover", parents: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Children lists of the points ``parents`` (see :meth:`refine`), found once and kept:
        start (P,) and count (P,) per point (-1 / 0 where not asked yet) and the concatenated
        children (indices into ``finer.points``)."""
        cache = self.cache.setdefault(id(finer), {"start": np.full(len(self.points), -1),
                                                  "count": np.zeros(len(self.points), dtype=int),
                                                  "data": np.zeros(0, dtype=int)})
        new = parents[cache["start"][parents] < 0]
        if new.size:
            reach, size = self.radius + finer.radius + 1e-9, len(finer.points)
            # k nearest within the reach, k doubled for the points whose k are all within it.
            k, todo = 32, np.arange(len(new))
            child = np.full((len(new), 0), size)
            while todo.size:
                k = min(k, size)
                _, found = finer.tree.query(self.points[new[todo]], k=k, distance_upper_bound=reach)
                found = found.reshape(len(todo), -1)
                child = np.pad(child, ((0, 0), (0, max(0, k - child.shape[1]))), constant_values=size)
                child[todo, :k] = found
                todo = todo[found[:, -1] < size] if k < size else todo[:0]
                k *= 2
            valid = child < size
            counts = valid.sum(axis=1)
            cache["start"][new] = len(cache["data"]) + np.cumsum(counts) - counts
            cache["count"][new] = counts
            cache["data"] = np.concatenate([cache["data"], child[valid]])
        return cache["start"], cache["count"], cache["data"]


@dataclasses.dataclass(frozen=True)
class HandPoints:
    """Surface points of the hand's collision geoms, in groups (one per geom, or patches of it).

    Attributes:
        body_index: (G,) index into ``HandKinematics.body_ids`` of each group's body.
        centre: (G, 3) group centres in their body frame, metres.
        radius: (G,) radius of a sphere about the centre that holds the group's points, metres.
        local: one (P_g, 3) array per group: its points in the body frame, metres.
    """

    body_index: np.ndarray
    centre: np.ndarray
    radius: np.ndarray
    local: tuple[np.ndarray, ...]
    index: tuple[np.ndarray, ...] = ()
    """Optional: one (P_g,) array per group, its points' indices (cells of the final check)."""

    @classmethod
    def from_geoms(cls, model: mujoco.MjModel, kin: HandKinematics, geom_ids: np.ndarray,
                   spacing: float, bodies: np.ndarray | None = None,
                   patch_m: float | None = None) -> "HandPoints":
        """Points every ``spacing`` metres on the geoms ``geom_ids`` (of ``bodies`` only, if given).

        With ``patch_m``, each geom's points are split into patches (cubes of that side in the
        body frame), each with its own bounding sphere: a check then measures only the patches
        near the object, not every point of a large palm box whose corner touches it.
        """
        from pipeline.geometry import geom_bounding_radius

        keep = [int(g) for g in geom_ids
                if bodies is None or kin.body_index[model.geom_bodyid[g]] in bodies]
        local = tuple(
            primitive_surface_points(int(model.geom_type[g]), model.geom_size[g], spacing)
            @ _quat_to_mat(model.geom_quat[g]).T + model.geom_pos[g] for g in keep)
        body_index = kin.body_index[model.geom_bodyid[keep]]
        if patch_m is None:
            return cls(body_index, model.geom_pos[keep].copy(),
                       geom_bounding_radius(model, np.array(keep, dtype=int)), local)
        groups, bodies_of, centres, radii = [], [], [], []
        for body, points in zip(body_index, local):
            _, patch = np.unique(np.floor(points / patch_m).astype(np.int64), axis=0, return_inverse=True)
            for k in range(int(patch.max()) + 1):
                members = points[patch.reshape(-1) == k]
                centre = 0.5 * (members.min(axis=0) + members.max(axis=0))
                groups.append(members)
                bodies_of.append(body)
                centres.append(centre)
                radii.append(float(np.linalg.norm(members - centre, axis=1).max()))
        return cls(np.array(bodies_of, dtype=int), np.array(centres), np.array(radii), tuple(groups))

    @classmethod
    def from_samples(cls, points: np.ndarray, geom: np.ndarray, geom_body: np.ndarray,
                     patch_m: float) -> "HandPoints":
        """Body-frame points (P, 3) on the geom columns ``geom`` (P,), split into patches of side
        ``patch_m`` per geom, each group with the indices of its points (``index``)."""
        groups, index, bodies_of, centres, radii = [], [], [], [], []
        for g in np.unique(geom):
            members = np.flatnonzero(geom == g)
            _, patch = np.unique(np.floor(points[members] / patch_m).astype(np.int64), axis=0,
                                 return_inverse=True)
            patch = patch.reshape(-1)
            for k in range(int(patch.max()) + 1):
                idx = members[patch == k]
                centre = 0.5 * (points[idx].min(axis=0) + points[idx].max(axis=0))
                groups.append(points[idx])
                index.append(idx)
                bodies_of.append(int(geom_body[g]))
                centres.append(centre)
                radii.append(float(np.linalg.norm(points[idx] - centre, axis=1).max()))
        return cls(np.array(bodies_of, dtype=int), np.array(centres), np.array(radii), tuple(groups),
                   tuple(index))

    @property
    def count(self) -> int:
        return sum(len(p) for p in self.local)

    @functools.cached_property
    def flat_local(self) -> tuple[np.ndarray, np.ndarray]:
        """(P, 3) the groups' body-frame points one group after another, and (G + 1,) where
        each group starts: what the compiled ``posed_group_points`` takes."""
        sizes = np.fromiter((len(p) for p in self.local), dtype=np.int64, count=len(self.local))
        return (np.ascontiguousarray(np.concatenate(self.local), dtype=np.float64),
                np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64))

# --------------------------------------------------------------------------------------------
# Fast queries of the object's signed-distance grid.


def _trilinear(values: np.ndarray, coords: np.ndarray, mode: str, cval: float = 0.0) -> np.ndarray:
    """``ndimage.map_coordinates(values, coords.T, order=1, mode=mode, cval=cval)``, bitwise
    (:func:`_trilinear_channels` of the one grid)."""
    return _trilinear_channels(values[..., None], coords, mode, cval)[:, 0]


def _trilinear_channels(grid: np.ndarray, coords: np.ndarray, mode: str, cval: float = 0.0) -> np.ndarray:
    """(N, C) ``ndimage.map_coordinates(grid[..., c], coords.T, order=1, mode=mode, cval=cval)``
    of each of the C channels of a grid, bitwise.

    The compiled kernel evaluates the points inside the grid, on its faces and (in 'constant'
    mode) beyond it, with scipy's arithmetic and the cell's weights found once for all
    channels (the sampler's energy reads the distance and its three gradient channels at
    every annealing step); scipy answers the others.

    Args:
        grid: (nx, ny, nz, C) float64 grid, C-contiguous.
        coords: (N, 3) grid coordinates.
    """
    if not sample_kernels.AVAILABLE:
        return np.stack([ndimage.map_coordinates(grid[..., c], coords.T, order=1, mode=mode, cval=cval)
                         for c in range(grid.shape[-1])], axis=1)
    coords = np.ascontiguousarray(coords, dtype=np.float64)
    values, edge = sample_kernels.grid_channels(grid, coords, mode == "constant", float(cval))
    if edge.any():
        at = coords[edge].T
        for channel in range(grid.shape[-1]):
            values[edge, channel] = ndimage.map_coordinates(grid[..., channel], at, order=1, mode=mode, cval=cval)
    return values


# The 8 corners of a grid cell as offsets in cell units.
_CELL_CORNERS = np.array([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)], dtype=float)


def _cell_slack(coords: np.ndarray) -> np.ndarray:
    """(N,) sum_c w_c |f - c| over the corners c of each point's cell, in cell units, for
    (N, 3) grid coordinates (f: the position in the cell, w_c: the trilinear weights).

    The compiled ``sample_kernels.cell_slack`` and this numpy pass do the same arithmetic in
    the same order (each weight x, y, z in turn; squared offsets summed x, y, z: not einsum,
    whose summation order depends on the build's vector width), so both are bitwise equal.
    """
    if sample_kernels.AVAILABLE:
        return sample_kernels.cell_slack(np.ascontiguousarray(coords, dtype=np.float64))
    fraction = coords - np.floor(coords)
    slack = np.zeros(len(coords))
    for corner in _CELL_CORNERS:
        factor = np.where(corner, fraction, 1.0 - fraction)
        offset = fraction - corner
        squared = offset[:, 0] * offset[:, 0] + offset[:, 1] * offset[:, 1] + offset[:, 2] * offset[:, 2]
        slack += factor[:, 0] * factor[:, 1] * factor[:, 2] * np.sqrt(squared)
    return slack


class GridQuery:
    """The object's ``ObjectSDF`` with its grid part evaluated by scipy.ndimage's arithmetic.

    The sampler asks for tens of millions of distances per run. ``ObjectSDF.query`` serves
    about 0.7 M points/s here with numpy gathers; ``scipy.ndimage.map_coordinates`` evaluates
    the same trilinear interpolation of the same node values and central-difference gradients
    at about 10 M points/s, and :func:`_trilinear` bitwise the same again several times faster
    (a compiled loop for the points inside the grid's cells). Points that ``ObjectSDF`` answers exactly -- within its exact band
    of the surface (thin walls) -- are still passed to ``ObjectSDF.query``, so inside the grid
    the answers are the same (the tests compare them). Off the grid, ``distance`` returns a
    constant beyond any contact distance and ``query`` measures to the surface point nearest
    to the point's projection onto the grid: an upper bound of the true distance, exact where
    the two nearest points coincide, and good enough for contacts that are merely "far".

    Args:
        sdf: ``pipeline.sdf.ObjectSDF`` (``values``, ``origin``, ``spacing``, ``query``, and
            optionally ``exact_band_cells``).
    """

    def __init__(self, sdf: Any):
        self.sdf = sdf
        self.values = np.ascontiguousarray(sdf.values, dtype=float)
        self.origin = np.asarray(sdf.origin, dtype=float)
        self.spacing = float(sdf.spacing)
        self.band = float(getattr(sdf, "exact_band_cells", 0.0)) * self.spacing
        # The distance and its three gradient channels side by side (query reads all four).
        self.channels = np.ascontiguousarray(np.stack([self.values, *np.gradient(self.values, self.spacing)], axis=-1))
        self.gradients = [self.channels[..., axis] for axis in (1, 2, 3)]
        self.upper_index = np.array(self.values.shape, dtype=float) - 1.0

    def distance(self, points: np.ndarray, far: float, exact_band: bool = True) -> np.ndarray:
        """(N,) signed distances of (N, 3) points; points off the grid get about ``far``.

        ``exact_band=False`` skips ObjectSDF's exact answers near the surface: the grid alone,
        blind to walls thinner than a cell, for the annealing's quick legality test (the final
        checks are exact).
        """
        u = (points - self.origin) / self.spacing
        dist = _trilinear(self.values, u, "constant", far)
        exact = np.abs(dist) < self.band
        if exact_band and exact.any():
            dist[exact] = self.sdf.query(points[exact])[0]
        return dist

    def proven_distance(self, points: np.ndarray, need: np.ndarray, far: float) -> tuple[np.ndarray, np.ndarray]:
        """(N,) signed distances of (N, 3) points as :meth:`distance` gives them, and (N,) the
        same made exact wherever the grid cannot prove ``distance >= need`` (N,).

        Trilinear interpolation overestimates the distance near convex edges: outside the
        exact band by up to 0.64 mm on the knife's blade (0.42-0.49 mm on the other bundled
        objects, 100,000 points each). The nodes near the surface hold exact distances and
        the distance is 1-Lipschitz, so ``d(p) >= interp(p) - sum_c w_c |p - c|`` over the
        cell's corners c with their trilinear weights w_c: a point whose bound reaches
        ``need`` provably does; the others are measured exactly (as the band's points are).
        The bound holds where the corners are exact nodes, within 3 cells of the surface
        (``pipeline.sdf.grid_signed_distance``); farther points are farther than any ``need``
        of the penetration check.
        """
        u = (points - self.origin) / self.spacing
        dist = _trilinear(self.values, u, "constant", far)
        slack = _cell_slack(u)
        band = np.abs(dist) < self.band
        # float32 node values round by ~1e-8 m: 1 um covers it.
        unproven = band | (dist - self.spacing * slack - 1e-6 < need)
        unproven &= dist < far  # off the grid: farther than the padding from the object
        proven = dist.copy()
        if unproven.any():
            proven[unproven] = self.sdf.exact.query(points[unproven])[0]
        dist[band] = proven[band]  # exact in the band, as distance() answers
        return dist, proven

    def query(self, points: np.ndarray, exact_band: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """(N,) signed distances and (N, 3) outward unit gradients of (N, 3) points.

        ``exact_band=False``: the grid alone near the surface too (see :meth:`distance`);
        gradient-free nodes still ask ObjectSDF.
        """
        u = (points - self.origin) / self.spacing
        clamped = np.clip(u, 0.0, self.upper_index)
        off = np.any(clamped != u, axis=1)
        channels = _trilinear_channels(self.channels, clamped, "nearest")
        dist, grad = channels[:, 0], channels[:, 1:]
        norm = np.linalg.norm(grad, axis=1)
        grad /= np.maximum(norm, 1e-12)[:, None]
        if off.any():
            anchor = self.origin + clamped[off] * self.spacing
            offset = points[off] - (anchor - dist[off, None] * grad[off])
            length = np.linalg.norm(offset, axis=1)
            dist[off], grad[off] = length, offset / np.maximum(length, 1e-12)[:, None]
        exact = ~off & (((np.abs(dist) < self.band) & exact_band) | (norm < 1e-9))
        if exact.any():
            dist[exact], grad[exact] = self.sdf.query(points[exact])
        return dist, grad


# --------------------------------------------------------------------------------------------
# The sampler.


@dataclasses.dataclass
class _State:
    """Search variables of B chains: approach offset, two wrist angles, eigengrasp amplitudes."""

    values: np.ndarray  # (B, V): [offset_m, wrist_x_rad, wrist_y_rad, amp_0 .. amp_{E-1}]


class GraspSampler:
    """Batched simulated annealing of GraspIt!'s contact energy for one object and one hand.

    Args:
        obj: a ``PreparedObject`` (``.mesh``, ``.sdf`` with ``signed_distance`` and ``gradient``).
        hand: a ``Hand`` (see docs/CONTRACTS.md).
        params: the stage parameters.
    """

    def __init__(self, obj: Any, hand: Any, params: SampleParams):
        self.obj, self.hand, self.params = obj, hand, params
        model = hand.model
        self.kin = HandKinematics(model, hand.palm_body_id, np.asarray(hand.joint_qpos_adr))
        sites = np.asarray(hand.virtual_contact_site_ids, dtype=int)
        if sites.size == 0:
            raise HandCardError(f"hand '{hand.name}' has no virtual contact sites; the contact energy "
                                f"needs them: list them in its card")
        self.contact_body = self.kin.body_index[model.site_bodyid[sites]]
        self.contact_pos = model.site_pos[sites].copy()
        self.contact_normal = _quat_to_mat(model.site_quat[sites])[:, :, 2]
        palm_site = int(hand.palm_site_id)
        if model.site_bodyid[palm_site] != hand.palm_body_id:
            raise HandCardError(f"hand '{hand.name}': the palm-centre site must sit on the palm body "
                                f"'{hand.palm_body}'")
        self.palm_site_local = model.site_pos[palm_site].copy()

        # The hand's approach frame in palm coordinates: z = approach axis, x a fixed perpendicular.
        z = np.asarray(hand.approach_axis, dtype=float)
        z = z / np.linalg.norm(z)
        x = _perpendicular(z)[0]
        self.approach_frame = np.column_stack([x, np.cross(z, x), z])

        # Eigengrasp space: dofs = clip(origin + amplitudes @ eigengrasps, dof limits).
        self.eigengrasps = np.atleast_2d(np.asarray(hand.eigengrasps, dtype=float))
        self.origin = np.asarray(hand.eigengrasp_origin, dtype=float)
        self.dof_lower = np.asarray(hand.dof_lower, dtype=float)
        self.dof_upper = np.asarray(hand.dof_upper, dtype=float)
        self.amp_lower, self.amp_upper = self._amplitude_limits()
        closing = np.asarray(hand.closing_dofs, dtype=float)
        open_dofs = np.where(closing > 0, self.dof_lower, np.where(closing < 0, self.dof_upper, self.origin))
        amp_open, *_ = np.linalg.lstsq(self.eigengrasps.T, open_dofs - self.origin, rcond=None)
        self.amp_open = np.clip(amp_open, self.amp_lower, self.amp_upper)
        self.closing_dofs = closing

        lo, hi = params.approach_offset_range_m
        w = params.wrist_range_rad
        self.var_lower = np.concatenate([[lo, -w, -w], self.amp_lower])
        self.var_upper = np.concatenate([[hi, w, w], self.amp_upper])
        self.var_jump = np.concatenate([[params.approach_offset_jump_m, params.wrist_jump_rad,
                                         params.wrist_jump_rad],
                                        params.eigengrasp_jump_fraction * (self.amp_upper - self.amp_lower)])
        self.energy_evaluations = 0
        self.box_lower, self.box_upper = np.asarray(obj.mesh.bounds, dtype=float)
        has_grid = all(hasattr(obj.sdf, name) for name in ("values", "origin", "spacing", "query"))
        self.grid = GridQuery(obj.sdf) if has_grid else None
        # Beyond this distance from the object's box a point can be neither touching nor inside.
        self.clearance_cap = 2.0 * max(params.contact_distance_m, params.max_penetration_m) + 0.005
        # The largest over-estimate of the grid's trilinear distance (1-Lipschitz distance,
        # exact nodes near the surface): half a cell's diagonal, plus the nodes' float32 rounding.
        self.grid_slack_m = 0.5 * math.sqrt(3.0) * self.grid.spacing + 1e-6 if self.grid is not None else 0.0

        # DOFs that move each body: a DOF drives a body when it drives a joint on its path.
        coupling = np.asarray(hand.coupling_matrix, dtype=float)  # (J, K)
        drives = np.zeros((len(self.kin.body_ids), coupling.shape[1]), dtype=bool)
        for i in range(len(self.kin.body_ids)):
            own = np.zeros(coupling.shape[1], dtype=bool)
            for column, *_ in self.kin.joints[i]:
                own |= coupling[column] != 0
            drives[i] = own | (drives[self.kin.parent[i]] if i > 0 else False)
        self.body_drives = drives
        # Closing DOFs that turn the joint nearest to each body (its own, else its nearest
        # ancestor's): the ones to open a little when that body ends up too deep in the object.
        own = np.zeros_like(drives)
        for i in range(len(self.kin.body_ids)):
            for column, *_ in self.kin.joints[i]:
                own[i] |= coupling[column] != 0
            if not own[i].any() and i > 0:
                own[i] = own[self.kin.parent[i]]
        self.body_backoff_dofs = own & (np.asarray(hand.closing_dofs) != 0)

        geoms = np.asarray(hand.collision_geom_ids, dtype=int)
        from pipeline.geometry import check_primitive_geoms, geom_bounding_radius

        self.geom_ids = check_primitive_geoms(model, geoms)
        self.geom_body = self.kin.body_index[model.geom_bodyid[self.geom_ids]]
        self.coarse = HandPoints.from_geoms(model, self.kin, geoms, params.coarse_point_spacing_m)
        closing_bodies = np.flatnonzero(drives[:, self.closing_dofs != 0].any(axis=1))
        self.closing_points = HandPoints.from_geoms(model, self.kin, geoms, params.close_point_spacing_m,
                                                    bodies=closing_bodies, patch_m=params.point_patch_m)
        # The final check's cells: the hand geoms' surfaces (their samples are the dense points)
        # and the object's surface (object features poking into a hand geom between the hand's
        # own points: a cube edge into a palm face).
        self.charts = SurfaceCharts.from_geoms(model, self.geom_ids)
        self.hand_cells = self.charts.initial_cells(params.dense_point_spacing_m)
        chart, u0, u1, v0, v1 = self.hand_cells
        self.hand_cell_points = self.charts.sample(chart, 0.5 * (u0 + u1), 0.5 * (v0 + v1))
        self.hand_cell_radius = self.charts.cell_radius(chart, u1 - u0, v1 - v0)
        self.dense = HandPoints.from_samples(self.hand_cell_points, self.charts.geom[chart], self.geom_body,
                                             params.dense_patch_m)
        self._group_layouts: dict[int, tuple] = {}  # see _group_layout
        self.object_covers = [PointCover.of_mesh(obj.mesh, s)
                              for s in (params.object_point_spacing_m, *params.object_refine_spacings_m)]
        self.geom_radius = geom_bounding_radius(model, self.geom_ids)
        self.geom_half_extent = _geom_half_extents(model, self.geom_ids)
        self.geom_local_mat = _quat_to_mat(model.geom_quat[self.geom_ids])
        self.ball_column, self.ball_centre, self.ball_radius = _covering_balls(
            self.geom_half_extent, self.geom_radius)
        # Body pairs that already overlap in the hand's own open pose are a property of the
        # model (a thumb link seated in the palm), not of a grasp: they are not self-collisions.
        self.structural_pairs: set[tuple[int, int]] = set()
        open_q = hand.qpos(np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), hand.joints_from_dofs(hand.open_dofs()))
        self.structural_pairs = {tuple(sorted(pair)) for pair in self._overlapping_bodies(open_q)}
        if self.structural_pairs:
            names = ", ".join(f"{model.body(a).name}-{model.body(b).name}" for a, b in sorted(self.structural_pairs))
            log.warning("hand '%s' overlaps itself in its open pose (%s); these pairs are not counted "
                        "as self-collisions (exclude them in the hand MJCF)", hand.name, names)

    # -- search space ------------------------------------------------------------------------

    def _amplitude_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """Amplitude range of each eigengrasp beyond which every DOF it moves is saturated."""
        lower, upper = [], []
        for e in self.eigengrasps:
            moving = np.abs(e) > 1e-9
            if not moving.any():
                raise HandCardError(f"hand '{self.hand.name}' has an all-zero eigengrasp; remove it from its card")
            a = (self.dof_lower[moving] - self.origin[moving]) / e[moving]
            b = (self.dof_upper[moving] - self.origin[moving]) / e[moving]
            lower.append(np.minimum(a, b).min())
            upper.append(np.maximum(a, b).max())
        return np.array(lower), np.array(upper)

    def dofs_from_amplitudes(self, amps: np.ndarray) -> np.ndarray:
        """(B, E) eigengrasp amplitudes -> (B, K) independent DOFs within their limits."""
        return np.clip(self.origin + amps @ self.eigengrasps, self.dof_lower, self.dof_upper)

    def seed_frames(self, points: np.ndarray, normals: np.ndarray, roll: np.ndarray) -> np.ndarray:
        """World approach frames of the seeds: z = -n, x = a reference perpendicular rolled by theta.

        Returns:
            (B, 3, 3) frames, columns x, y, z.
        """
        z = -normals
        x0 = _perpendicular(z)
        y0 = np.cross(z, x0)
        c, s = np.cos(roll)[:, None], np.sin(roll)[:, None]
        x = c * x0 + s * y0
        return np.stack([x, np.cross(z, x), z], axis=2)

    def palm_pose(self, centre: np.ndarray, frame: np.ndarray,
                  values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Palm body pose from the seed (palm-centre point, approach frame) and the pose variables.

        GraspIt!'s approach state: move the palm centre along the approach vector by the offset,
        then turn the hand about the frame's x and y axes through the palm centre.

        Returns:
            palm_pos (B, 3) and palm_mat (B, 3, 3).
        """
        turned = frame @ _axis_angle_mat([1.0, 0.0, 0.0], values[:, 1]) @ _axis_angle_mat(
            [0.0, 1.0, 0.0], values[:, 2])
        palm_mat = turned @ self.approach_frame.T
        palm_centre = centre + values[:, :1] * frame[:, :, 2]
        return palm_centre - palm_mat @ self.palm_site_local, palm_mat

    # -- energy --------------------------------------------------------------------------------

    def _query(self, points: np.ndarray, exact_band: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Signed distances (N,) and outward unit gradients (N, 3) of the object."""
        if self.grid is not None:
            return self.grid.query(points, exact_band)
        return self.obj.sdf.signed_distance(points), self.obj.sdf.gradient(points)

    def contact_energy(self, xpos: np.ndarray, xmat: np.ndarray, exact_band: bool = True) -> np.ndarray:
        """GraspIt!'s contact energy of B hand configurations (contactEnergy.cpp).

        Per virtual contact: distance to the object (in GraspIt!'s millimetres) plus
        ``normal_weight * (1 - cos)`` of the angle between the contact's outward normal and the
        direction to the closest object point; averaged over the contacts.

        Args:
            xpos, xmat: (B, nb, 3) and (B, nb, 3, 3) body poses from ``HandKinematics.forward``.
            exact_band: ObjectSDF's exact answers near the surface (False: the grid alone, for
                the annealing's many evaluations).

        Returns:
            (B,) energies.
        """
        pos = self.kin.frames(xpos, xmat, self.contact_body, self.contact_pos)
        normals = np.einsum("bpij,pj->bpi", xmat[:, self.contact_body], self.contact_normal)
        dist, grad = self._query(pos.reshape(-1, 3), exact_band)
        dist, grad = dist.reshape(pos.shape[:2]), grad.reshape(pos.shape)
        towards_object = -np.where(dist < 0, -1.0, 1.0)[..., None] * grad
        misalignment = 1.0 - np.einsum("bpi,bpi->bp", normals, towards_object)
        self.energy_evaluations += len(xpos)
        p = self.params
        return np.mean(p.distance_weight_per_m * np.abs(dist) + p.normal_weight * misalignment, axis=1)

    def _distance_lower_bound(self, points: np.ndarray, exact_band: bool = True) -> np.ndarray:
        """(N,) signed distances of points, exact near the object; far ones may get any value
        beyond ``clearance_cap`` (they only need to be known as far)."""
        if self.grid is not None:
            return self.grid.distance(points, far=1.0, exact_band=exact_band)
        outside = np.maximum(np.maximum(self.box_lower - points, points - self.box_upper), 0.0)
        bound = np.sqrt(np.einsum("ij,ij->i", outside, outside))
        near = bound < self.clearance_cap
        if near.any():
            bound[near] = self.obj.sdf.signed_distance(points[near])
        return bound

    def _proven_distance(self, points: np.ndarray, need: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N,) signed distances as :meth:`_distance_lower_bound` gives them, and (N,) the same
        made exact wherever the grid alone cannot prove ``distance >= need`` (see
        ``GridQuery.proven_distance``)."""
        if self.grid is not None:
            return self.grid.proven_distance(points, need, far=1.0)
        dist = self._distance_lower_bound(points)  # exact near the object already
        return dist, dist

    def body_clearance(self, xpos: np.ndarray, xmat: np.ndarray, points: HandPoints,
                       exact_band: bool = True, bodies: np.ndarray | None = None,
                       cap: float | None = None) -> np.ndarray:
        """Smallest signed distance to the object of each body's surface points, capped.

        A geom patch whose bounding sphere lies farther than the cap from the object can be
        neither in contact nor penetrating: its points are not queried (most patches, most of
        the time).

        Args:
            xpos, xmat: (B, nb, 3) and (B, nb, 3, 3) body poses from ``HandKinematics.forward``.
            points: the hand surface points to measure.
            exact_band: ObjectSDF's exact answers near the surface (False: the grid alone).
            bodies: optional (B, nb) mask of the bodies the caller needs; the others get the cap.
            cap: metres; distances at or above it are reported as it (default
                ``clearance_cap``). Patches are culled by the grid's distance of their centre,
                which may over-estimate by up to ``grid_slack_m``: the answers are exact below
                ``cap - grid_slack_m``, so a caller that only compares with a smaller distance
                than the default's passes that plus ``grid_slack_m`` (fewer patches measured).

        Returns:
            (B, nb) metres (negative: the body penetrates), at most the cap; bodies without
            points (or not asked for) get the cap.
        """
        cap = self.clearance_cap if cap is None else float(cap)
        batch = len(xpos)
        if batch == 0:  # every seed of a round rejected: nothing to measure
            return np.full((0, len(self.kin.body_ids)), cap)
        rot = xmat[:, points.body_index]  # (B, G, 3, 3)
        centres = xpos[:, points.body_index] + np.einsum("bgij,gj->bgi", rot, points.centre)
        # The grid alone decides which patches are near: its over-estimate (at most
        # grid_slack_m) is within the margin that the cap leaves above the caller's distances.
        centre_dist = self._distance_lower_bound(centres.reshape(-1, 3), exact_band=False).reshape(batch, -1)
        close = centre_dist < points.radius + cap  # (B, G)
        if bodies is not None:
            close &= bodies[:, points.body_index]
        clearance = np.full((batch, len(self.kin.body_ids)), cap)
        if sample_kernels.AVAILABLE:
            world, pair_row, pair_group, pair_start = sample_kernels.posed_group_points(
                xpos, xmat, close, points.body_index, *points.flat_local)
            if len(world):
                dist = np.minimum(self._distance_lower_bound(world, exact_band), cap)
                sizes = np.diff(pair_start)
                _scatter(clearance, np.repeat(pair_row, sizes), np.repeat(points.body_index[pair_group], sizes),
                         dist, largest=False)
            return clearance
        rows_of = [np.flatnonzero(close[:, g]) for g in range(len(points.local))]
        world = [xpos[rows, b, None, :] + local @ np.swapaxes(xmat[rows, b], 1, 2)
                 for rows, b, local in zip(rows_of, points.body_index, points.local)]
        sizes = [w.shape[0] * w.shape[1] for w in world]
        if sum(sizes) == 0:
            return clearance
        dist = np.minimum(self._distance_lower_bound(np.concatenate([w.reshape(-1, 3) for w in world]),
                                                     exact_band), cap)
        ends = np.cumsum([0] + sizes)
        for g, rows in enumerate(rows_of):
            if rows.size:
                geom_min = dist[ends[g]:ends[g + 1]].reshape(len(rows), -1).min(axis=1)
                b = points.body_index[g]
                clearance[rows, b] = np.minimum(clearance[rows, b], geom_min)
        return clearance

    def configure(self, centre, frame, values) -> tuple[np.ndarray, np.ndarray]:
        """Body poses (xpos, xmat) of B states."""
        palm_pos, palm_mat = self.palm_pose(centre, frame, values)
        joints = self.hand.joints_from_dofs(self.dofs_from_amplitudes(values[:, 3:]))
        return self.kin.forward(palm_pos, palm_mat, joints)

    def legal(self, xpos: np.ndarray, xmat: np.ndarray) -> np.ndarray:
        """(B,) True where no coarse hand point enters the object deeper than allowed (grid only:
        a quick test; auto-close and the final checks use ObjectSDF's exact band)."""
        clearance = self.body_clearance(xpos, xmat, self.coarse, exact_band=False)
        return clearance.min(axis=1) >= -self.params.search_penetration_m

    # -- annealing -----------------------------------------------------------------------------

    def _cooling(self, step: int, c: float, dims: int) -> float:
        """GraspIt!'s Ingber schedule T = T0 exp(-c k^(1/d)) at our step mapped onto its counter."""
        p = self.params
        k = p.graspit_start_step + step * p.graspit_steps / max(1, p.n_steps)
        return p.t0 * math.exp(-c * k ** (1.0 / dims))

    def _neighbour(self, values: np.ndarray, temperature: float, rng: np.random.Generator) -> np.ndarray:
        """GraspIt!'s neighbour: Ingber's distribution times each variable's maximum jump,
        redrawn where it leaves the variable's range (clamped after 10 redraws)."""
        new = values.copy()
        redraw = np.ones(values.shape, dtype=bool)
        for _ in range(10):
            u = rng.random(int(redraw.sum()))
            v = np.abs(2.0 * u - 1.0)
            y = temperature * ((1.0 + 1.0 / temperature) ** v - 1.0) * np.where(u < 0.5, -1.0, 1.0)
            new[redraw] = values[redraw] + y * np.broadcast_to(self.var_jump, values.shape)[redraw]
            redraw = (new < self.var_lower) | (new > self.var_upper)
            if not redraw.any():
                break
        return np.clip(new, self.var_lower, self.var_upper)

    def _state_distance(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return np.max(np.abs(a - b) / self.var_jump, axis=1)

    def anneal(self, centre: np.ndarray, frame: np.ndarray, rng: np.random.Generator,
               checkpoint: typing.Callable[[], None] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Runs one chain per seed; returns its best ``keep_per_seed + spare_per_seed`` unique
        legal states, lowest energy first.

        Args:
            checkpoint: called before every step; it may raise to stop the chains.

        Returns:
            values (B, L, V) and energies (B, L) (+inf where a chain found fewer).
        """
        p = self.params
        batch, keep = len(centre), p.keep_per_seed + p.spare_per_seed
        current = np.tile(np.concatenate([[0.0, 0.0, 0.0], self.amp_open]), (batch, 1))
        xpos, xmat = self.configure(centre, frame, current)
        # The chains rank states by the grid's energy (within 0.5 mm of the exact distances, 99 %
        # of the time); the energies of D are measured again with ObjectSDF's exact band.
        energy, legal = self.contact_energy(xpos, xmat, exact_band=False), self.legal(xpos, xmat)
        energy = np.where(legal, energy, np.inf)  # an illegal start is left at the first legal move
        best_values = np.repeat(current[:, None], keep, axis=1)
        best_energy = np.full((batch, keep), np.inf)
        self._offer(best_values, best_energy, current, energy, legal)
        for step in track(range(p.n_steps), f"sample: annealing {batch} chains"):
            if checkpoint is not None:
                checkpoint()
            t_move = self._cooling(step, p.neighbor_cooling, p.neighbor_dims) * p.neighbor_scale
            t_accept = self._cooling(step, p.accept_cooling, p.accept_dims)
            proposal = self._neighbour(current, t_move, rng)
            xpos, xmat = self.configure(centre, frame, proposal)
            new_energy = self.contact_energy(xpos, xmat, exact_band=False)
            with np.errstate(over="ignore", invalid="ignore"):
                prob = np.where(new_energy < energy, 1.0,
                                np.exp(p.energy_scale * (energy - new_energy) / t_accept))
            jump = prob > rng.random(batch)
            # Only a state the chain would jump to needs the (costly) collision check.
            candidates = np.flatnonzero(jump)
            jump[candidates] = self.legal(xpos[candidates], xmat[candidates])
            current[jump], energy[jump] = proposal[jump], new_energy[jump]
            self._offer(best_values, best_energy, current, energy, jump)
        return best_values, best_energy

    def _offer(self, best_values, best_energy, values, energy, mask) -> None:
        """GraspIt!'s unique best list, per chain, vectorized: a state close to a listed one
        replaces it only when better; otherwise it replaces the worst when better than it.

        Args:
            best_values: (B, keep, V) listed states, updated in place.
            best_energy: (B, keep) their energies (+inf: empty slot), updated in place.
            values: (B, V) offered states; energy: (B,) their energies; mask: (B,) offered.
        """
        rows = np.flatnonzero(mask & (energy < best_energy[:, -1]))
        if rows.size == 0:
            return
        listed, listed_energy = best_values[rows], best_energy[rows]
        gap = np.max(np.abs(listed - values[rows, None]) / self.var_jump, axis=2)  # (R, keep)
        near = (gap < self.params.unique_state_distance) & np.isfinite(listed_energy)
        slot = np.where(near.any(axis=1), np.argmax(near, axis=1), listed_energy.shape[1] - 1)
        better = energy[rows] < listed_energy[np.arange(len(rows)), slot]
        rows, slot = rows[better], slot[better]
        best_values[rows, slot], best_energy[rows, slot] = values[rows], energy[rows]
        order = np.argsort(best_energy[rows], axis=1, kind="stable")
        best_energy[rows] = np.take_along_axis(best_energy[rows], order, axis=1)
        best_values[rows] = np.take_along_axis(best_values[rows], order[..., None], axis=1)

    # -- auto-close ----------------------------------------------------------------------------

    def auto_close(self, palm_pos: np.ndarray, palm_mat: np.ndarray,
                   dofs: np.ndarray) -> np.ndarray:
        """GraspIt!'s autoGrasp: closing DOFs advance until a link they drive touches the object.

        Each closing DOF moves by ``close_step_rad`` per iteration in its closing direction; it
        stops when a link it drives comes within ``contact_distance_m`` of the object or when
        it reaches its limit. A step that drives a link into the object deeper than
        ``search_penetration_m`` is undone and retried at half the increment, down to
        ``close_min_step_rad``.

        Args:
            palm_pos: (B, 3) and palm_mat: (B, 3, 3) palm poses (fixed while closing).
            dofs: (B, K) starting DOFs.

        Returns:
            (B, K) closed DOFs.
        """
        p = self.params
        dofs = dofs.copy()
        direction = np.sign(self.closing_dofs).astype(float)
        step = np.where(direction != 0, p.close_step_rad, 0.0) * np.ones((len(dofs), 1))
        while True:
            moving = step >= p.close_min_step_rad
            rows = np.flatnonzero(moving.any(axis=1))
            if rows.size == 0:
                return dofs
            moving, before = moving[rows], dofs[rows]
            trial = np.clip(before + direction * step[rows] * moving, self.dof_lower, self.dof_upper)
            xpos, xmat = self.kin.forward(palm_pos[rows], palm_mat[rows], self.hand.joints_from_dofs(trial))
            # Only links driven by a DOF still moving can stop one; the others are not measured.
            needed = (moving.astype(int) @ self.body_drives.T.astype(int)) > 0  # (R, nb)
            # Only "touching" (below the contact distance) and "too deep" are asked.
            clearance = self.body_clearance(xpos, xmat, self.closing_points, bodies=needed,
                                            cap=p.contact_distance_m + self.grid_slack_m)  # (R, nb)
            touching = (clearance < p.contact_distance_m).astype(int) @ self.body_drives > 0  # (R, K)
            too_deep = (clearance < -p.search_penetration_m).astype(int) @ self.body_drives > 0
            overshoot = moving & too_deep
            accepted = np.where(overshoot, before, trial)
            at_limit = moving & ~overshoot & (np.abs(accepted - before) < 1e-12)
            new_step = step[rows]
            new_step[overshoot] *= 0.5
            new_step[(moving & touching & ~overshoot) | at_limit] = 0.0
            dofs[rows], step[rows] = accepted, new_step

    # -- checks --------------------------------------------------------------------------------

    def _overlapping_bodies(self, qpos: np.ndarray) -> list[tuple[int, int]]:
        """Body pairs whose collision geoms overlap deeper than the tolerance at one ``qpos``."""
        model = self.hand.model
        data = mujoco.MjData(model)
        data.qpos[:] = qpos
        mujoco.mj_kinematics(model, data)
        mujoco.mj_collision(model, data)
        collides = np.zeros(model.ngeom, dtype=bool)
        collides[self.geom_ids] = True
        pairs = []
        for c in data.contact[: data.ncon]:
            b1, b2 = int(model.geom_bodyid[c.geom1]), int(model.geom_bodyid[c.geom2])
            if c.dist < -self.params.self_collision_depth_m and collides[c.geom1] and collides[c.geom2] and b1 != b2:
                pairs.append((b1, b2))
        return pairs

    def hand_checks(self, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Self-collision of hand configurations (MuJoCo's collision detection).

        Args:
            qpos: (M, nq) hand configurations.

        Returns:
            hit (M,): True where bodies of the hand overlap deeper than ``self_collision_depth_m``;
            involved (M, K): the DOFs driving those bodies.
        """
        model = self.hand.model
        data = mujoco.MjData(model)
        collides = np.zeros(model.ngeom, dtype=bool)
        collides[self.geom_ids] = True
        hit = np.zeros(len(qpos), dtype=bool)
        involved = np.zeros((len(qpos), self.body_drives.shape[1]), dtype=bool)
        for i, q in enumerate(qpos):  # MuJoCo's collision detection runs one configuration at a time
            data.qpos[:] = q
            mujoco.mj_kinematics(model, data)
            mujoco.mj_collision(model, data)
            if data.ncon == 0:
                continue
            contact = data.contact[: data.ncon]
            g1, g2 = contact.geom[:, 0], contact.geom[:, 1]
            b1, b2 = model.geom_bodyid[g1], model.geom_bodyid[g2]
            deep = (contact.dist < -self.params.self_collision_depth_m) & collides[g1] & collides[g2] & (b1 != b2)
            for a, b in zip(b1[deep], b2[deep]):
                if (min(a, b), max(a, b)) not in self.structural_pairs:
                    hit[i] = True
                    involved[i] |= self.body_drives[self.kin.body_index[a]] | self.body_drives[self.kin.body_index[b]]
        return hit, involved

    def penetration_check(self, xpos: np.ndarray, xmat: np.ndarray, bodies: np.ndarray | None = None,
                          certify: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The final check: per body, is the hand provably no deeper than ``max_penetration_m``?

        Both ways: the hand's geom surfaces inside the object (:meth:`hand_certificate`) and the
        object's surface inside the hand's geoms (:meth:`object_certificate`). A body passes
        only when every covering cell is shown shallow enough, so the true depth of a passing
        body -- not only its sampled depth -- is within the bound.

        Args:
            xpos, xmat: (M, nb, 3) and (M, nb, 3, 3) body poses from ``HandKinematics.forward``.
            bodies: optional (nb,) or (M, nb) mask of the bodies to check (the others pass,
                depth 0, clearance capped).
            certify: False measures the dense points and the coarsest object points only
                (no refinement): ``too_deep`` then marks the bodies whose *sampled* depth
                exceeds the bound -- certainly too deep, while the others are not yet shown
                shallow (the cheap test for back-offs and the palm pre-check).

        Returns:
            clearance (M, nb): smallest distance of each body's dense points to the object
            (capped at ``clearance_cap``; see :meth:`body_clearance`); too_deep (M, nb): True
            where the depth could exceed the bound; depth (M, nb): deepest sampled point, metres.
        """
        mask = None if bodies is None else np.broadcast_to(bodies, xpos.shape[:2])
        clearance, hand_deep, hand_depth = self.hand_certificate(xpos, xmat, mask, certify)
        columns = None if bodies is None else np.flatnonzero(mask.any(axis=0)[self.geom_body])
        object_deep, object_depth = self.object_certificate(xpos, xmat, columns, certify, mask)
        return clearance, hand_deep | object_deep, np.maximum(hand_depth, object_depth)

    def proven_within_bound(self, palm_pos: np.ndarray, palm_quat: np.ndarray, joints: np.ndarray) -> np.ndarray:
        """(M,) bool: True where :meth:`penetration_check` proves every body of the hand
        posed by ``palm_pos`` (M, 3) metres, ``palm_quat`` (M, 4) w-first and ``joints``
        (M, n_joints) radians no deeper than ``max_penetration_m``."""
        xpos, xmat = self.kin.forward(palm_pos, _quat_to_mat(palm_quat), joints)
        _, too_deep, _ = self.penetration_check(xpos, xmat)
        return ~too_deep.any(axis=1)

    def hand_certificate(self, xpos: np.ndarray, xmat: np.ndarray, bodies: np.ndarray | None = None,
                         certify: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Hand geom surfaces inside the object, bounded through cells of the geoms' charts.

        The cells' samples are the dense points; those in patches near the object are
        measured. A cell of radius r whose sample p is at distance d(p) is settled when
        d(p) - r >= -max_penetration_m; the others are split in two and measured again, down
        to ``min_cell_radius_m``, where an unsettled cell marks its body too deep.

        Returns:
            clearance (M, nb), too_deep (M, nb), depth (M, nb) as in :meth:`penetration_check`.
        """
        batch, nb = xpos.shape[:2]
        limit, smallest = self.params.max_penetration_m, self.params.min_cell_radius_m
        clearance = np.full((batch, nb), self.clearance_cap)
        too_deep = np.zeros((batch, nb), dtype=bool)
        depth = np.zeros((batch, nb))
        rows, index = self._near_points(xpos, xmat, self.dense, bodies)
        cells = tuple(a[index] for a in self.hand_cells)
        local, radius = self.hand_cell_points[index], self.hand_cell_radius[index]
        first = True
        while rows.size:
            body = self.geom_body[self.charts.geom[cells[0]]]
            world = xpos[rows, body] + np.einsum("pij,pj->pi", xmat[rows, body], local)
            # A cell settles when its sample's distance leaves room for its radius: that
            # distance must be proven, not interpolated (the grid can overestimate it). The
            # clearance stays body_clearance's measure of the same points.
            if certify:
                measured, dist = self._proven_distance(world, radius - limit)
            else:
                measured = dist = self._distance_lower_bound(world)
            if first:
                _scatter(clearance, rows, body, np.minimum(measured, self.clearance_cap), largest=False)
                first = False
            _scatter(depth, rows, body, -dist, largest=True)
            unsettled = dist - radius < -limit
            # Sampled deeper than the bound, or unsettled at the smallest cells: too deep.
            final = unsettled & ((radius <= smallest) | (dist < -limit))
            too_deep[rows[final], body[final]] = True
            if not certify:
                break
            keep = unsettled & ~final & ~too_deep[rows, body]
            rows = np.concatenate([rows[keep], rows[keep]])
            cells = self.charts.split(*(a[keep] for a in cells))
            chart, u0, u1, v0, v1 = cells
            local = self.charts.sample(chart, 0.5 * (u0 + u1), 0.5 * (v0 + v1))
            radius = self.charts.cell_radius(chart, u1 - u0, v1 - v0)
        return clearance, too_deep, np.maximum(depth, 0.0)

    def _near_points(self, xpos: np.ndarray, xmat: np.ndarray, points: HandPoints,
                     bodies: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """(row, level-0 index) of the points of ``points`` (made by ``HandPoints.from_level``)
        in patches near the object: a patch whose bounding sphere is farther than
        ``clearance_cap`` (far beyond any covering radius) holds no point that needs measuring."""
        batch = len(xpos)
        # Patch centres body by body: gathering a (B, G, 3, 3) copy of the body rotations for
        # thousands of patches cost more than the distances themselves. (A centre that differs
        # in its last bit can only move a patch whose points all lie beyond the clearance cap
        # in or out, and such points change no clearance, depth or verdict.)
        centres = np.empty((batch, len(points.body_index), 3))
        for b in np.unique(points.body_index):
            of_body = np.flatnonzero(points.body_index == b)
            centres[:, of_body] = xpos[:, b, None, :] + points.centre[of_body] @ np.swapaxes(xmat[:, b], 1, 2)
        # Only the (grasp, patch) pairs of the bodies asked for are measured (a back-off
        # re-measures the links it moved, not the whole hand); the grid distance is pointwise,
        # so the measured pairs get the same values as in a full call.
        asked = (np.ones((batch, len(points.body_index)), dtype=bool) if bodies is None
                 else bodies[:, points.body_index])
        candidates = np.flatnonzero(asked)
        centre_dist = self._distance_lower_bound(centres.reshape(-1, 3)[candidates], exact_band=False)
        pair = candidates[centre_dist < np.tile(points.radius, batch)[candidates] + self.clearance_cap]
        rows, group = np.divmod(pair, len(points.body_index))
        all_sizes, all_starts, flat = self._group_layout(points)
        sizes, starts = all_sizes[group], all_starts[group]
        offset = np.arange(int(sizes.sum())) - np.repeat(np.cumsum(sizes) - sizes, sizes)
        return np.repeat(rows, sizes), flat[np.repeat(starts, sizes) + offset]

    def _group_layout(self, points: HandPoints) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(G,) sizes and start offsets of ``points``' groups in the (P,) concatenation of their
        indices, and that concatenation; built once per point set (every check reads them)."""
        layouts = self._group_layouts
        if id(points) not in layouts:  # the point set is kept too, so that its id stays its own
            sizes = np.fromiter((len(i) for i in points.index), dtype=int, count=len(points.index))
            layouts[id(points)] = (points, sizes, np.cumsum(sizes) - sizes, np.concatenate(points.index))
        return layouts[id(points)][1:]

    def object_certificate(self, xpos: np.ndarray, xmat: np.ndarray, columns: np.ndarray | None = None,
                           certify: bool = True, bodies: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Object surface inside the hand's geoms, bounded through ``object_covers``.

        The coarsest object points near each geom (its covering balls and local bounding box
        grown by the margin below) are measured with the geom's exact signed distance. A
        point p settles the surface within the cover's radius r when sdf_geom(p) - r >=
        -max_penetration_m; around the others the next cover's points are measured; at the
        finest cover an unsettled point marks the geom's body too deep.

        Args:
            xpos, xmat: body poses from ``HandKinematics.forward``.
            columns: optional indices into ``geom_ids`` of the geoms to check.
            certify: False: the coarsest points only (see :meth:`penetration_check`).
            bodies: optional (M, nb) mask: the (grasp, body) pairs to check.

        Returns:
            too_deep (M, nb) and depth (M, nb): deepest sampled object point inside each
            body's geoms, metres (0 where none is inside).
        """
        columns = np.arange(len(self.geom_ids)) if columns is None else np.asarray(columns, dtype=int)
        grasps, count, nb = len(xpos), len(columns), xpos.shape[1]
        too_deep = np.zeros((grasps, nb), dtype=bool)
        depth = np.zeros((grasps, nb))
        if grasps == 0 or count == 0:
            return too_deep, depth
        limit = self.params.max_penetration_m
        body = self.geom_body[columns]
        body_mat = xmat[:, body]  # (M, G, 3, 3)
        geom_pos = xpos[:, body] + np.einsum("mgij,gj->mgi", body_mat, self.hand.model.geom_pos[self.geom_ids[columns]])
        geom_mat = body_mat @ self.geom_local_mat[columns]
        # Points that may be unsettled: within the margin of a geom, found through the geom's
        # grown covering balls (geom k of grasp i at row i * count + k).
        cover = self.object_covers[0]
        margin = max(0.0, cover.radius - limit) if certify else 0.0
        position_of = np.full(len(self.geom_ids), -1)
        position_of[columns] = np.arange(count)
        balls = np.flatnonzero(position_of[self.ball_column] >= 0)
        ball_geom = position_of[self.ball_column[balls]]  # (S,) index into columns
        centres = geom_pos[:, ball_geom] + np.einsum("msij,sj->msi", geom_mat[:, ball_geom], self.ball_centre[balls])
        reach = np.broadcast_to(self.ball_radius[balls] + margin + 1e-6, (grasps, len(balls))).reshape(-1)
        # Balls of (grasp, body) pairs not asked for hold no point that is measured, and balls
        # far from the object (by the grid, whose error is far below the clearance cap) hold no
        # object point: neither is queried.
        candidates = (np.arange(grasps * len(balls)) if bodies is None
                      else np.flatnonzero(bodies[:, body[ball_geom]]))
        queried = candidates[self._distance_lower_bound(centres.reshape(-1, 3)[candidates], exact_band=False)
                             < reach[candidates] + self.clearance_cap]
        ball_row = (queried // len(balls)) * count + ball_geom[queried % len(balls)]  # grasp * G + geom
        flat_pos, flat_mat = geom_pos.reshape(-1, 3), geom_mat.reshape(-1, 3, 3)
        # Outside a geom's local bounding box grown by the margin: farther than the margin.
        half = self.geom_half_extent[columns][ball_geom[queried % len(balls)]] + margin
        rows, index = _ball_box_hits(cover, centres.reshape(-1, 3)[queried], reach[queried], ball_row, half,
                                     flat_pos, flat_mat)
        if rows.size:  # overlapping balls find some points twice
            key = _unique_integers(rows.astype(np.int64) * len(cover.points) + index)
            rows, index = key // len(cover.points), key % len(cover.points)
        model, ids = self.hand.model, self.geom_ids[columns]
        for level, cover in enumerate(self.object_covers):
            if rows.size == 0:
                break
            dist = _geom_pair_distance(model, ids, flat_pos, flat_mat, rows, cover.points[index])
            owner = (rows // count, body[rows % count])
            _scatter(depth, owner[0], owner[1], -dist, largest=True)
            unsettled = dist - cover.radius < -limit
            last = level == len(self.object_covers) - 1
            # Sampled deeper than the bound, or unsettled at the finest cover: too deep.
            final = (unsettled & last) | (dist < -limit)
            too_deep[owner[0][final], owner[1][final]] = True
            if not certify or last:
                break
            keep = unsettled & ~too_deep[owner]
            rows, index = cover.refine(self.object_covers[level + 1], rows[keep], index[keep])
        return too_deep, np.maximum(depth, 0.0)

    def fixed_bodies_too_deep(self, palm_pos: np.ndarray, palm_mat: np.ndarray,
                              dofs: np.ndarray) -> np.ndarray:
        """(M,) True where a body that no DOF moves (the palm) could be deeper in the object than
        the bound: auto-close and the retries cannot change that, so such a state is rejected
        before them. The uncertified test of :meth:`penetration_check` on the fixed bodies: a
        sampled depth beyond the bound is certainly too deep (the final check certifies the rest)."""
        fixed = ~self.body_drives.any(axis=1)  # (nb,)
        xpos, xmat = self.kin.forward(palm_pos, palm_mat, self.hand.joints_from_dofs(dofs))
        return self.penetration_check(xpos, xmat, fixed, certify=False)[1].any(axis=1)


def _ball_box_hits(cover: PointCover, centres: np.ndarray, reach: np.ndarray, rows: np.ndarray, half: np.ndarray,
                   flat_pos: np.ndarray, flat_mat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(row, point) pairs of ``cover``'s points within a ball (centres (Q, 3), reach (Q,))
    and within its geom's box (half extents (Q, 3), in the frame of geom ``rows`` (Q,) of
    ``flat_pos`` (R, 3) / ``flat_mat`` (R, 3, 3)); repeats included, in no set order."""
    if sample_kernels.AVAILABLE:
        return sample_kernels.ball_box_hits(np.ascontiguousarray(centres), np.ascontiguousarray(reach),
                                            rows.astype(np.int64), np.ascontiguousarray(half), flat_pos,
                                            np.ascontiguousarray(flat_mat), cover.points, *cover.cell_lists())
    hits = cover.tree.query_ball_point(centres, reach, return_sorted=False)
    sizes = np.fromiter((len(h) for h in hits), dtype=int, count=len(hits))
    index = np.fromiter(itertools.chain.from_iterable(hits), dtype=int, count=int(sizes.sum()))
    # Each ball's hits share its geom's pose: repeated per ball, cheaper than gathered per hit.
    local = np.einsum("pji,pj->pi", np.repeat(flat_mat[rows], sizes, axis=0),
                      cover.points[index] - np.repeat(flat_pos[rows], sizes, axis=0))
    near = np.all(np.abs(local) <= np.repeat(half, sizes, axis=0), axis=1)
    return np.repeat(rows, sizes)[near], index[near]


def _scatter(target: np.ndarray, rows: np.ndarray, cols: np.ndarray, values: np.ndarray, largest: bool) -> None:
    """target[rows, cols] = max (``largest``) or min of itself and values, repeated indices
    included (``np.maximum.at`` / ``np.minimum.at``), in place."""
    if sample_kernels.AVAILABLE:
        sample_kernels.scatter_extreme(target, np.asarray(rows, dtype=np.int64), np.asarray(cols, dtype=np.int64),
                                       np.asarray(values, dtype=np.float64), largest)
    else:
        (np.maximum if largest else np.minimum).at(target, (rows, cols), values)


def _geom_pair_distance(model: mujoco.MjModel, ids: np.ndarray, flat_pos: np.ndarray, flat_mat: np.ndarray,
                        rows: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(P,) exact signed distance of each point to geom ``ids[row % G]`` posed at ``flat_pos[row]``,
    ``flat_mat[row]`` (geoms stacked over grasps: row = grasp * G + geom)."""
    from pipeline.geometry import pair_signed_distance

    if rows.size == 0:
        return np.zeros(0)
    count = len(ids)
    used, local_rows = np.unique(rows, return_inverse=True)
    stacked_model = _StackedGeoms(model.geom_type[ids][used % count], model.geom_size[ids][used % count])
    stacked_data = _StackedPoses(flat_pos[used], flat_mat[used].reshape(-1, 9))
    return pair_signed_distance(stacked_model, stacked_data, local_rows.reshape(-1), points)[0]


def _unique_integers(keys: np.ndarray) -> np.ndarray:
    """Sorted unique values of an int64 array (a sort and a mask: faster here than np.unique)."""
    keys = np.sort(keys)
    keep = np.ones(len(keys), dtype=bool)
    keep[1:] = keys[1:] != keys[:-1]
    return keys[keep]


def _covering_balls(half_extent: np.ndarray, radius: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Balls that together cover each geom's local bounding box, for tighter neighbour queries.

    A flat palm box's bounding sphere holds several times more object samples than the box:
    the box is tiled into near-cubic sub-boxes (side about twice its smallest half extent),
    each covered by its own bounding ball. A geom left whole keeps its bounding sphere.

    Args:
        half_extent: (G, 3) half extents of the geoms' local bounding boxes, metres.
        radius: (G,) the geoms' bounding-sphere radii, metres.

    Returns:
        geom (S,) index of each ball's geom, centre (S, 3) in the geom frame, radius (S,).
    """
    geoms, centres, radii = [], [], []
    for g, (half, whole) in enumerate(zip(half_extent, radius)):
        pieces = np.maximum(1, np.ceil(half / max(half.min(), 1e-6) - 1e-9)).astype(int)
        if pieces.prod() == 1:
            geoms.append(g), centres.append(np.zeros(3)), radii.append(float(whole))
            continue
        sub = half / pieces
        axes = [(-half[i] + sub[i] * (2 * np.arange(pieces[i]) + 1)) for i in range(3)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        geoms += [g] * len(grid)
        centres += list(grid)
        radii += [float(np.linalg.norm(sub))] * len(grid)
    return np.array(geoms, dtype=int), np.array(centres), np.array(radii)


def _geom_half_extents(model: mujoco.MjModel, geom_ids: np.ndarray) -> np.ndarray:
    """(G, 3) half extents of the primitive geoms' bounding boxes in their own frames, metres."""
    size = model.geom_size[geom_ids]
    kind = model.geom_type[geom_ids][:, None]
    radius = size[:, :1]
    return np.select(
        [kind == mujoco.mjtGeom.mjGEOM_SPHERE, kind == mujoco.mjtGeom.mjGEOM_CAPSULE,
         kind == mujoco.mjtGeom.mjGEOM_CYLINDER],
        [np.repeat(radius, 3, axis=1), np.column_stack([radius, radius, size[:, 1:2] + radius]),
         np.column_stack([radius, radius, size[:, 1:2]])],
        size)  # boxes and ellipsoids: their sizes


@dataclasses.dataclass(frozen=True)
class _StackedGeoms:
    """The geom fields ``pair_signed_distance`` reads from a model, for geoms stacked over grasps."""

    geom_type: np.ndarray  # (M * G,)
    geom_size: np.ndarray  # (M * G, 3)


@dataclasses.dataclass(frozen=True)
class _StackedPoses:
    """The geom poses ``pair_signed_distance`` reads from an MjData, stacked over grasps."""

    geom_xpos: np.ndarray  # (M * G, 3)
    geom_xmat: np.ndarray  # (M * G, 9)


def sample_surface(mesh: Any, count: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Points uniform on a mesh surface and their outward face normals.

    Args:
        mesh: a ``trimesh.Trimesh``.
        count: number of points.
        rng: the random generator (consumed: 2 * count + count uniforms).

    Returns:
        points (count, 3) and unit normals (count, 3).
    """
    areas = np.asarray(mesh.area_faces, dtype=float)
    cdf = np.cumsum(areas)
    faces = np.minimum(np.searchsorted(cdf, rng.random(count) * cdf[-1], side="right"), len(areas) - 1)
    u, v = rng.random(count), rng.random(count)
    flip = u + v > 1.0
    u, v = np.where(flip, 1.0 - u, u), np.where(flip, 1.0 - v, v)
    tri = np.asarray(mesh.triangles)[faces]
    points = tri[:, 0] + u[:, None] * (tri[:, 1] - tri[:, 0]) + v[:, None] * (tri[:, 2] - tri[:, 0])
    return points, np.asarray(mesh.face_normals)[faces]


def coverage_fraction(mesh: Any, palm_centres: np.ndarray, radius: float, samples: int,
                      seed: int = 0) -> float:
    """Fraction of uniform surface samples with at least one palm centre within ``radius``.

    Args:
        mesh: the object's ``trimesh.Trimesh``.
        palm_centres: (M, 3) palm-centre positions of the grasps, metres.
        radius: metres.
        samples: number of surface samples.
        seed: seed of the surface samples.
    """
    from scipy.spatial import cKDTree

    points, _ = sample_surface(mesh, samples, np.random.default_rng(seed))
    if len(palm_centres) == 0:
        return 0.0
    dist, _ = cKDTree(palm_centres).query(points, k=1)
    return float(np.mean(dist <= radius))


def palm_centres(hand: Any, grasps: GraspSet) -> np.ndarray:
    """(M, 3) world positions of the hand's palm-centre site for the grasps of ``grasps``."""
    site = hand.model.site_pos[int(hand.palm_site_id)]
    return grasps.palm_pos + _quat_to_mat(grasps.palm_quat) @ site


@dataclasses.dataclass
class _Chunk:
    """Accepted grasps of one chunk of seeds, plus its counters."""

    palm_pos: np.ndarray
    palm_quat: np.ndarray
    joints: np.ndarray
    dofs: np.ndarray
    energy: np.ndarray
    penetration: np.ndarray
    seed_point: np.ndarray
    seed_theta: np.ndarray
    seed_distance: np.ndarray
    counts: dict[str, int]
    evaluations: int = 0  # contact-energy evaluations the chunk ran


def _close_and_check(sampler: GraspSampler, centre: np.ndarray, frame: np.ndarray, values: np.ndarray,
                     checkpoint: typing.Callable[[], None] | None = None) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Auto-closes annealed states and runs the final checks on them.

    Args:
        centre: (M, 3) seed palm centres; frame: (M, 3, 3) seed approach frames.
        values: (M, V) annealed search variables.
        checkpoint: called between the costly steps; it may raise to stop the work.

    Returns:
        ok (M,): the grasps that pass every check; and a dict of (M, ...) arrays: palm_pos,
        palm_quat, joints, dofs, energy, penetration, and the rejection masks penetration,
        joint_limits, self_collision, few_contacts.
    """
    hand, params = sampler.hand, sampler.params
    palm_pos, palm_mat = sampler.palm_pose(centre, frame, values)
    palm_quat = _mat_to_quat(palm_mat)
    dofs = sampler.auto_close(palm_pos, palm_mat, sampler.dofs_from_amplitudes(values[:, 3:]))
    if checkpoint is not None:
        checkpoint()

    # Links that collide with the hand move the DOFs driving them half way towards the open
    # hand (free of self-collision), a few times; what still collides is rejected below.
    open_dofs = np.asarray(hand.open_dofs(), dtype=float)
    self_hit, involved = sampler.hand_checks(hand.qpos(palm_pos, palm_quat, hand.joints_from_dofs(dofs)))
    for _ in range(params.self_collision_retries):
        rows = np.flatnonzero(self_hit)
        if rows.size == 0:
            break
        dofs[rows] = np.where(involved[rows], 0.5 * (dofs[rows] + open_dofs), dofs[rows])
        self_hit[rows], involved[rows] = sampler.hand_checks(
            hand.qpos(palm_pos[rows], palm_quat[rows], hand.joints_from_dofs(dofs[rows])))

    xpos, xmat = sampler.kin.forward(palm_pos, palm_mat, hand.joints_from_dofs(dofs))
    clearance, deep, depth = sampler.penetration_check(xpos, xmat)  # (M, bodies) each
    if checkpoint is not None:
        checkpoint()

    # Auto-close measures coarser points than the final check, so a link can end up deeper
    # than the bound; its nearest closing DOFs open by a small step, a few times, while the
    # final check cannot show it within the bound (the bound itself is unchanged).
    direction = np.sign(sampler.closing_dofs)
    drivable = sampler.body_backoff_dofs.any(axis=1)
    for _ in range(params.penetration_backoffs):
        fixable = deep.any(axis=1) & ~(deep & ~drivable).any(axis=1) & ~self_hit
        rows = np.flatnonzero(fixable)
        if rows.size == 0:
            break
        opening = (deep[rows].astype(int) @ sampler.body_backoff_dofs) > 0  # (R, K)
        dofs[rows] = np.clip(dofs[rows] - params.penetration_backoff_rad * direction * opening,
                             sampler.dof_lower, sampler.dof_upper)
        self_hit[rows], involved[rows] = sampler.hand_checks(
            hand.qpos(palm_pos[rows], palm_quat[rows], hand.joints_from_dofs(dofs[rows])))
        xpos_r, xmat_r = sampler.kin.forward(palm_pos[rows], palm_mat[rows], hand.joints_from_dofs(dofs[rows]))
        # Only the bodies that the opened DOFs move can change.
        moved = (opening.astype(int) @ sampler.body_drives.T) > 0  # (R, nb)
        new_clearance, new_deep, new_depth = sampler.penetration_check(xpos_r, xmat_r, moved)
        clearance[rows] = np.where(moved, new_clearance, clearance[rows])
        deep[rows] = np.where(moved, new_deep, deep[rows])
        depth[rows] = np.where(moved, new_depth, depth[rows])

    joints = hand.joints_from_dofs(dofs)
    xpos, xmat = sampler.kin.forward(palm_pos, palm_mat, joints)
    touching = np.sum(clearance <= params.contact_part_distance_m, axis=1) >= params.min_contact_parts
    lower, upper = np.asarray(hand.joint_lower), np.asarray(hand.joint_upper)
    within_limits = np.all((joints >= lower - 1e-9) & (joints <= upper + 1e-9), axis=1)
    shallow = ~deep.any(axis=1)
    ok = within_limits & shallow & ~self_hit & touching
    return ok, {"palm_pos": palm_pos, "palm_quat": palm_quat, "joints": joints, "dofs": dofs,
                "energy": sampler.contact_energy(xpos, xmat), "penetration": depth.max(axis=1, initial=0.0),
                "rejected_penetration": ~shallow, "rejected_joint_limits": ~within_limits,
                "rejected_self_collision": self_hit, "rejected_few_contacts": ~touching}


def _sample_chunk(sampler: GraspSampler, n_points: int, rng: np.random.Generator,
                  checkpoint: typing.Callable[[], None] | None = None) -> _Chunk:
    """Seeds ``n_points`` approach points, anneals, auto-closes and checks; keeps what passes.

    The best ``keep_per_seed`` states of every chain are auto-closed and checked first; chains
    that lost some to the checks then try their next-best listed states (``spare_per_seed``
    of them, best first), so that each chain still gives at most ``keep_per_seed`` grasps:
    cheaper than annealing new seeds. A state whose palm is already too deep
    (:meth:`GraspSampler.fixed_bodies_too_deep`) is passed over before auto-close and counts
    as a penetration rejection.

    Args:
        checkpoint: called during annealing and the checks; it may raise to abandon the chunk.
    """
    params = sampler.params
    points, normals = sample_surface(sampler.obj.mesh, n_points, rng)
    rolls = np.deg2rad(np.asarray(params.roll_angles_deg, dtype=float))
    dists = np.asarray(params.approach_distances_m, dtype=float)
    # Seeds in (point, roll, distance) order.
    pi, ri, di = (g.ravel() for g in np.meshgrid(np.arange(n_points), np.arange(len(rolls)),
                                                  np.arange(len(dists)), indexing="ij"))
    seed_point, seed_theta, seed_distance = points[pi], rolls[ri], dists[di]
    frame = sampler.seed_frames(seed_point, normals[pi], seed_theta)
    centre = seed_point + seed_distance[:, None] * normals[pi]

    values, energies = sampler.anneal(centre, frame, rng, checkpoint)  # (B, L, V), (B, L); sorted, inf last
    batch, listed = energies.shape
    # States whose palm is already too deep can never pass (nothing moves the palm): they are
    # rejected before auto-close, so the chain's next state takes their place.
    usable = np.isfinite(energies)
    prechecked = np.zeros_like(usable)

    kept = np.zeros(batch, dtype=int)  # grasps each chain gave so far
    next_slot = np.zeros(batch, dtype=int)  # its first listed state not tried yet
    palm_rejections = 0
    parts: list[tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]] = []
    while True:
        # Each chain short of keep_per_seed grasps takes as many of its next usable states.
        slots = np.minimum(next_slot[:, None] + np.arange(listed)[None, :], listed)  # (B, L)
        ahead = np.take_along_axis(np.pad(usable, ((0, 0), (0, 1))), slots, axis=1)
        take = ahead & (np.cumsum(ahead, axis=1) <= (params.keep_per_seed - kept)[:, None])
        chain, column = np.nonzero(take)
        if chain.size == 0:
            break
        slot = slots[chain, column]
        fresh = ~prechecked[chain, slot]
        if fresh.any():  # pick again once the new picks' palms have been checked
            c, k = chain[fresh], slot[fresh]
            palm_pos, palm_mat = sampler.palm_pose(centre[c], frame[c], values[c, k])
            usable[c, k] = ~sampler.fixed_bodies_too_deep(palm_pos, palm_mat,
                                                          sampler.dofs_from_amplitudes(values[c, k, 3:]))
            prechecked[c, k] = True
            if not usable[c, k].all():
                continue
        # The states passed over on the way (palm too deep) count as rejected candidates.
        last = np.full(batch, -1)
        np.maximum.at(last, chain, column)
        passed = (np.arange(listed)[None, :] <= last[:, None]) & ~ahead
        passed &= np.isfinite(np.take_along_axis(np.pad(energies, ((0, 0), (0, 1)), constant_values=np.inf),
                                                 slots, axis=1))
        palm_rejections += int(passed.sum())
        next_slot += last + 1
        ok, result = _close_and_check(sampler, centre[chain], frame[chain], values[chain, slot], checkpoint)
        parts.append((chain, slot, result | {"ok": ok}))
        np.add.at(kept, chain[ok], 1)

    counts = {"seeds": int(batch), "candidates": palm_rejections, "grasps": 0,
              "rejected_penetration": palm_rejections, "rejected_joint_limits": 0,
              "rejected_self_collision": 0, "rejected_few_contacts": 0}
    if not parts:  # every listed state of every chain rejected (or none found)
        empty = np.zeros((0, 3))
        return _Chunk(empty, np.zeros((0, 4)), np.zeros((0, len(sampler.hand.joint_names))),
                      np.zeros((0, len(sampler.dof_lower))), np.zeros(0), np.zeros(0), empty,
                      np.zeros(0), np.zeros(0), counts)
    # Grasps in (chain, listed rank) order, whatever pass found them.
    chain = np.concatenate([p[0] for p in parts])
    slot = np.concatenate([p[1] for p in parts])
    result = {key: np.concatenate([p[2][key] for p in parts]) for key in parts[0][2]}
    order = np.lexsort((slot, chain))
    chain, result = chain[order], {key: value[order] for key, value in result.items()}
    ok = result["ok"]
    src = chain[ok]
    counts["candidates"] += int(len(chain))
    counts["grasps"] = int(ok.sum())
    for key in counts:
        if key.startswith("rejected_"):
            counts[key] += int(result[key].sum())
    return _Chunk(result["palm_pos"][ok], result["palm_quat"][ok], result["joints"][ok],
                  result["dofs"][ok], result["energy"][ok], result["penetration"][ok],
                  seed_point[src], seed_theta[src], seed_distance[src], counts)


# --------------------------------------------------------------------------------------------
# Chunks of seeds and worker processes.


@dataclasses.dataclass(frozen=True)
class _ChunkPlan:
    """The chunks of approach points a stage may seed, and which of them D needs.

    The first ``n_approach_points`` are split as evenly as possible into chunks of at most
    ``chunk_points``; further chunks of ``chunk_points`` follow, up to ``max_approach_points``
    in all. D is the shortest run of chunks from the first (at least the ``first`` ones) whose
    grasps reach ``min_grasps``: a fact of the chunks' results alone, whoever ran them.
    """

    sizes: tuple[int, ...]  # approach points of every chunk that may be seeded
    first: int  # chunks seeded in any case (the first n_approach_points)
    min_grasps: int

    @classmethod
    def of(cls, params: SampleParams) -> _ChunkPlan:
        size, first_points = params.chunk_points, params.n_approach_points
        first = [len(a) for a in np.array_split(np.arange(first_points), -(-first_points // size))]
        more, last = divmod(params.max_approach_points - first_points, size)
        return cls(tuple(first + [size] * more + ([last] if last else [])), len(first), params.min_grasps)

    def stream(self, seed: int, chunk: int) -> np.random.SeedSequence:
        """Chunk ``chunk``'s random stream: fixed by the seed and the chunk's index alone."""
        return np.random.SeedSequence(seed, spawn_key=(chunk,))

    def bound(self, grasps: dict[int, int]) -> int:
        """The first chunk that D cannot need, given the grasps of the chunks finished so far
        (index -> grasps): chunk k is needed while it is one of the first, or while the finished
        chunks before it hold fewer than ``min_grasps``. Once every chunk below the bound has
        finished, those chunks are D."""
        total = 0
        for chunk in range(len(self.sizes)):
            if chunk >= self.first and total >= self.min_grasps:
                return chunk
            total += grasps.get(chunk, 0)
        return len(self.sizes)


def _merge_chunks(parts: list[_Chunk]) -> _Chunk:
    """One result from chunks, in their order (counts summed)."""
    fields = [f.name for f in dataclasses.fields(_Chunk) if f.name not in ("counts", "evaluations")]
    merged = {name: np.concatenate([getattr(p, name) for p in parts]) for name in fields}
    counts = {key: sum(p.counts[key] for p in parts) for key in parts[0].counts}
    return _Chunk(**merged, counts=counts, evaluations=sum(p.evaluations for p in parts))


class _ChunkAbandoned(Exception):
    """Raised inside a chunk that D stopped needing while it ran."""


def _run_chunk_with(sampler: GraspSampler, task: tuple[int, int, np.random.SeedSequence],
                    needed: typing.Callable[[], bool] | None = None) -> _Chunk | None:
    """One chunk: ``task`` = (index, approach points, random stream).

    Args:
        needed: asked during the chunk's work; False abandons it (None: never).

    Returns:
        The chunk's grasps and counters; None if it was abandoned.
    """
    _, n_points, stream = task

    def checkpoint() -> None:
        if not needed():
            raise _ChunkAbandoned

    before = sampler.energy_evaluations
    try:
        result = _sample_chunk(sampler, n_points, np.random.default_rng(stream),
                               None if needed is None else checkpoint)
    except _ChunkAbandoned:
        return None
    result.evaluations = sampler.energy_evaluations - before
    return result


_LEAD_TAKES_CHUNKS = True  # False (tests): the workers run every chunk

# In a worker process: the sampler of the stage call it last served, and the lead's shared
# [call, bound] (a chunk runs on while its call is the current one and it is below the bound).
_WORKER_SAMPLER: GraspSampler | None = None
_WORKER_CALL = -1
_WORKER_SHARED: Any = None
_WORKER_READY_AT = 0.0  # time.time() when this worker had started
_WORKER_CPU_REPORTED = 0.0  # this worker's CPU seconds reported with its earlier chunks


def _init_worker(shared: Any) -> None:
    """A sampling worker's start-up: its imports (the modules of this function), one BLAS thread."""
    global _WORKER_SHARED, _WORKER_READY_AT
    start_worker()
    _WORKER_SHARED = shared
    _WORKER_READY_AT = time.time()


def _worker_ready() -> tuple[int, float]:
    """This worker's process id and when it finished its start-up (a no-op task: it runs
    after the initializer)."""
    return os.getpid(), _WORKER_READY_AT


def _worker_chunk(call: int, payload_path: str, task: tuple[int, int, np.random.SeedSequence]
                  ) -> tuple[_Chunk | None, float]:
    """One chunk of stage call ``call`` in a worker, which builds that call's sampler from the
    file of ``pipeline.workers.payload_file`` on its first chunk of it.

    Returns:
        The chunk (None if abandoned), and this worker's CPU seconds since its last report.
    """
    global _WORKER_SAMPLER, _WORKER_CALL, _WORKER_CPU_REPORTED
    if call != _WORKER_CALL:
        _WORKER_SAMPLER = None  # the last call's tables go before the next ones are built
        obj, hand, params = load_payload(payload_path)
        _WORKER_SAMPLER, _WORKER_CALL = GraspSampler(obj, hand, params), call
    result = _run_chunk_with(_WORKER_SAMPLER, task,
                             lambda: _WORKER_SHARED[0] == call and task[0] < _WORKER_SHARED[1])
    cpu = time.process_time()
    spent, _WORKER_CPU_REPORTED = cpu - _WORKER_CPU_REPORTED, cpu
    return result, spent


class _WorkerPool:
    """Sampling workers, kept for this process's later stage calls (as joblib's reusable
    executor keeps its workers): a call after the first finds them started, so a spawned
    worker does not pay its imports and compiled-kernel loading again (~1.2 s of its ~1.6 s
    start-up; a forked one starts in hundredths of a second, see
    ``pipeline.workers.worker_context``). Each call sends its own start-up file; a worker
    builds that call's sampler on its first chunk of it and keeps it until the next call or
    its exit.
    """

    def __init__(self, processes: int):
        from concurrent.futures import ProcessPoolExecutor

        context = worker_context()
        self.processes, self.owner = processes, os.getpid()
        self.started_at = time.time()
        self.shared = context.Array("q", 2, lock=False)  # [call, bound], written by the lead only
        self.executor = ProcessPoolExecutor(max_workers=processes, mp_context=context,
                                            initializer=_init_worker, initargs=(self.shared,))
        # A worker takes its first chunk only once it has started (see _run_shared): a chunk
        # handed to a starting worker would wait while the lead runs out of chunks.
        self.ready = [self.executor.submit(_worker_ready) for _ in range(processes)]
        self.calls = 0

    def usable_for(self, processes: int) -> bool:
        """Whether this pool serves a call with ``processes`` workers from this process."""
        return (self.processes == processes and self.owner == os.getpid()
                and not getattr(self.executor, "_broken", False))

    def started(self) -> dict[int, float]:
        """Process id -> start-up end (time.time()) of the workers known to have started."""
        return dict(f.result() for f in self.ready if f.done() and not f.cancelled() and f.exception() is None)

    def close(self, wait: bool) -> None:
        self.executor.shutdown(wait=wait, cancel_futures=True)


_POOL: _WorkerPool | None = None


def _worker_pool(processes: int) -> tuple[_WorkerPool, bool]:
    """This process's sampling pool with ``processes`` workers, and whether it was just started."""
    global _POOL
    if _POOL is not None and _POOL.usable_for(processes):
        return _POOL, False
    if _POOL is not None and _POOL.owner == os.getpid():
        _POOL.close(wait=False)
    _POOL = _WorkerPool(processes)
    # A process that multiprocessing started (a batch job) joins its children before it
    # exits and runs no atexit callback first: this pool's idle workers would keep it, and
    # the batch waiting on it, from ever ending. Its exit runs this finalizer before the join.
    multiprocessing.util.Finalize(None, release_workers, exitpriority=100)
    return _POOL, True


def release_workers() -> None:
    """Stops this process's sampling workers (the next stage call with workers > 1 starts
    new ones); they also stop when the process exits."""
    global _POOL
    if _POOL is not None and _POOL.owner == os.getpid():
        _POOL.close(wait=True)
    _POOL = None


# Left to the interpreter's shutdown, a live pool's executor is collected after the modules
# its callbacks use are gone: every command that sampled in workers ended on an
# "Exception ignored in ... weakref_cb" traceback.
atexit.register(release_workers)


def _portable_object(obj: Any) -> Any:
    """A copy of the prepared object whose SDF drops its lazily built caches (smaller to send)."""
    if dataclasses.is_dataclass(obj) and hasattr(obj, "sdf"):
        return dataclasses.replace(obj, sdf=portable_sdf(obj.sdf))
    return obj


_CALLS = itertools.count()  # stage calls of this process: the workers' key of their sampler


class _ChunkRunner:
    """Runs the chunks of a plan until D is complete: here, and with ``workers`` > 1 also in
    ``workers - 1`` worker processes (:class:`_WorkerPool`, started on entering the context
    unless an earlier call left them). Whoever is free takes the next chunk that D may still
    need (this process works meanwhile, so the workers' start-up overlaps useful work), and a
    chunk that D stops needing while it runs is abandoned. D's chunks are merged in their
    order, so the result does not depend on who ran which chunk.
    """

    def __init__(self, obj: Any, hand: Any, params: SampleParams, workers: int, plan: _ChunkPlan, seed: int):
        self.inputs = (obj, hand, params)
        self.workers, self.plan, self.seed = max(1, int(workers)), plan, seed
        self.sampler: GraspSampler | None = None  # this process's own (see run)
        self.pool: _WorkerPool | None = None
        self.new_pool = False  # whether this call started the workers
        self.call = next(_CALLS)
        self.payload_path = ""
        self._payload = contextlib.ExitStack()  # this call's start-up file, removed on exit
        self.results: dict[int, _Chunk] = {}
        self.bound = len(plan.sizes)  # the first chunk D cannot need (plan.bound of the results)
        self.worker_ran: set[int] = set()  # chunks the workers finished
        self.worker_cpu_s = 0.0  # CPU seconds the workers reported for this call
        self.abandoned = 0  # chunks stopped because D stopped needing them
        self._lock = threading.Lock()
        self._next = 0  # the next chunk to hand out

    def __enter__(self) -> "_ChunkRunner":
        if self.workers > 1 and len(self.plan.sizes) > 1:
            self.pool, self.new_pool = _worker_pool(self.workers - 1)
            self.pool.shared[1] = self.bound
            self.pool.shared[0] = self.call
            obj, hand, params = self.inputs
            self.payload_path = self._payload.enter_context(payload_file((_portable_object(obj), hand, params)))
        return self

    def __exit__(self, *exc) -> None:
        with self._payload:
            if self.pool is not None:
                self.pool.shared[1] = 0  # nothing of this call runs on
                if exc[0] is not None:
                    release_workers()  # after an error the workers start afresh next time

    @property
    def startup_s(self) -> float:
        """Seconds from starting the workers until the last of them was ready, if this call
        started them (0: they were already running, or none had started)."""
        ready_at = self.pool.started().values() if self.pool is not None and self.new_pool else ()
        return max(ready_at) - self.pool.started_at if ready_at else 0.0

    @property
    def worker_chunks(self) -> int:
        """Chunks of D that the workers ran."""
        return sum(1 for chunk in self.worker_ran if chunk < self.bound)

    def _task(self, chunk: int) -> tuple[int, int, np.random.SeedSequence]:
        return chunk, self.plan.sizes[chunk], self.plan.stream(self.seed, chunk)

    def _claim(self) -> int | None:
        """The next chunk D may need, or None."""
        with self._lock:
            if self._next >= self.bound:
                return None
            self._next += 1
            return self._next - 1

    def _finish(self, chunk: int, result: _Chunk | None, by_worker: bool) -> None:
        with self._lock:
            if result is None:
                self.abandoned += 1
                return
            self.results[chunk] = result
            if by_worker:
                self.worker_ran.add(chunk)
            self.bound = self.plan.bound({k: r.counts["grasps"] for k, r in self.results.items()})
            if self.pool is not None:
                self.pool.shared[1] = self.bound

    def _stop(self) -> None:
        """No further chunks are handed out, and running ones are abandoned (after an error)."""
        with self._lock:
            self.bound = 0
            if self.pool is not None:
                self.pool.shared[1] = 0

    def run(self, sampler: GraspSampler) -> list[_Chunk]:
        """Runs chunks until D is complete, this process with ``sampler``; returns D's chunks
        in order."""
        self.sampler = sampler
        if self.pool is not None:
            self._run_shared()
        else:
            while (chunk := self._claim()) is not None:
                self._finish(chunk, _run_chunk_with(self.sampler, self._task(chunk)), by_worker=False)
        missing = [chunk for chunk in range(self.bound) if chunk not in self.results]
        if missing:  # defensive: every chunk D needs must have run
            raise RuntimeError(f"sample: chunks {missing} of D were handed out but never finished")
        return [self.results[chunk] for chunk in range(self.bound)]

    def _run_shared(self) -> None:
        """Chunks go, in order, to whoever is free: each worker holds one chunk at a time (a
        feeder thread hands it the next when it returns one), this process takes the others."""
        import concurrent.futures
        import queue

        errors: list[BaseException] = []

        def feed() -> None:
            try:
                feed_workers()
            except BaseException as error:  # a broken pool: re-raised by the caller's thread
                errors.append(error)
                self._stop()

        def feed_workers() -> None:
            finished: queue.Queue = queue.Queue()

            def submit(chunk: int) -> None:
                self.pool.executor.submit(_worker_chunk, self.call, self.payload_path, self._task(chunk)
                                          ).add_done_callback(lambda future: finished.put((chunk, future)))

            active = 0
            for ready in self.pool.ready:
                # Wait for the worker's start-up, unless this process has taken every chunk.
                while not ready.done() and self._next < self.bound:
                    concurrent.futures.wait([ready], timeout=0.02)
                if not ready.done() or (chunk := self._claim()) is None:
                    break
                ready.result()  # a worker that failed to start raises here
                submit(chunk)
                active += 1
            while active:
                chunk, future = finished.get()
                active -= 1
                try:
                    result, cpu_s = future.result()
                    self.worker_cpu_s += cpu_s
                    self._finish(chunk, result, by_worker=True)
                except BaseException as error:  # re-raised by the caller's thread
                    errors.append(error)
                    self._stop()
                    continue
                if (chunk := self._claim()) is not None:
                    submit(chunk)
                    active += 1

        feeder = threading.Thread(target=feed, name="sample-chunk-feeder", daemon=True)
        feeder.start()
        try:
            with one_blas_thread():  # this process samples beside its workers
                while _LEAD_TAKES_CHUNKS and (chunk := self._claim()) is not None:
                    result = _run_chunk_with(self.sampler, self._task(chunk), lambda: chunk < self.bound)
                    self._finish(chunk, result, by_worker=False)
        except BaseException:
            self._stop()  # no further chunks are handed out, running ones are abandoned
            raise
        finally:
            feeder.join()
        if errors:
            raise errors[0]


def sample_grasps(obj: Any, hand: Any, out_dir: Path, params: SampleParams, seed: int,
                  workers: int = 1) -> GraspSet:
    """Samples the contact-agnostic grasp set D of one object and hand; writes ``grasps.npz``.

    Approach points are seeded in chunks (:class:`_ChunkPlan`): the first
    ``n_approach_points`` in any case, then chunks of ``chunk_points`` while D holds fewer than
    ``min_grasps`` grasps (at most ``max_approach_points`` in all), so that every hand and
    object reaches the target without paying for the worst case everywhere.

    Each chunk has its own random stream (``np.random.SeedSequence(seed, spawn_key=(chunk,))``);
    with ``workers`` > 1 chunks also run in ``workers - 1`` worker processes. D is the
    shortest run of chunks from the first that reaches the target, merged in chunk order, so it
    is bitwise the same for any ``workers``.

    Args:
        obj: the ``PreparedObject``.
        hand: the ``Hand``.
        out_dir: the stage folder (written: ``grasps.npz``, ``sample.json``).
        params: stage parameters.
        seed: random seed; the same seed gives bitwise the same D.
        workers: processes that run the chunks (1: this process alone).

    Returns:
        The GraspSet D (intent ""), with scores ``contact_energy`` and ``contact_energy_rank``
        (0 = lowest energy) and ``penetration_mm``, extras ``seed_point (M, 3)``,
        ``seed_theta (M,)`` radians, ``seed_distance (M,)`` metres.

    Raises:
        InputError: parameters that cannot give any seed.
        StageError: no grasp survives the checks.
    """
    from pipeline.errors import StageError

    if params.n_approach_points < 1 or not params.roll_angles_deg or not params.approach_distances_m:
        raise InputError("sample: n_approach_points, roll_angles_deg and approach_distances_m must be "
                         "non-empty; set e.g. sample.n_approach_points=64")
    if params.keep_per_seed < 1 or params.n_steps < 0 or params.chunk_points < 1:
        raise InputError("sample: keep_per_seed and chunk_points must be >= 1 and n_steps >= 0; "
                         "set e.g. sample.keep_per_seed=2 sample.chunk_points=16")
    if params.max_approach_points < params.n_approach_points:
        raise InputError(f"sample: max_approach_points={params.max_approach_points} is below "
                         f"n_approach_points={params.n_approach_points}; raise sample.max_approach_points")
    started = time.perf_counter()
    plan = _ChunkPlan.of(params)
    with _ChunkRunner(obj, hand, params, workers, plan, seed) as runner:  # workers start first
        chunks = runner.run(GraspSampler(obj, hand, params))
    merged = _merge_chunks(chunks)

    energy = merged.energy
    if len(energy) == 0:
        raise StageError(f"sample: no grasp of hand '{hand.name}' on object '{obj.name}' passed the "
                         f"penetration, joint-limit and self-collision checks; raise "
                         f"sample.max_approach_points or sample.n_steps")
    rank = np.empty(len(energy))
    rank[np.argsort(energy, kind="stable")] = np.arange(len(energy))
    grasps = GraspSet(
        hand=hand.name, object=obj.name, intent="",
        joint_names=list(hand.joint_names), dof_names=list(hand.dof_names),
        palm_pos=merged.palm_pos, palm_quat=merged.palm_quat,
        joints=merged.joints, dofs=merged.dofs,
        scores={"contact_energy": energy, "contact_energy_rank": rank,
                "penetration_mm": 1000.0 * merged.penetration},
        extra={"seed_point": merged.seed_point, "seed_theta": merged.seed_theta,
               "seed_distance": merged.seed_distance},
    )
    total_s = time.perf_counter() - started
    approach_points = sum(plan.sizes[:len(chunks)])
    if len(grasps) < params.min_grasps:
        log.warning("sample %s/%s: D has %d grasps, fewer than sample.min_grasps=%d after %d approach "
                    "points; raise sample.max_approach_points", obj.name, hand.name, len(grasps),
                    params.min_grasps, approach_points)
    out_dir = Path(out_dir)
    grasps.save(out_dir / GRASPS_FILE)
    summary: dict[str, Any] = {"hand": hand.name, "object": obj.name, "seed": seed,
                               "approach_points": approach_points, "chunks": len(chunks),
                               "chunk_points": params.chunk_points, "annealing_steps": params.n_steps,
                               "workers": runner.workers}
    summary.update(merged.counts)
    summary.update({
        "energy_evaluations": int(merged.evaluations), "total_s": total_s,
        "worker_startup_s": runner.startup_s, "workers_reused": runner.pool is not None and not runner.new_pool,
        "worker_cpu_s": runner.worker_cpu_s, "worker_chunks": runner.worker_chunks,
        "abandoned_chunks": runner.abandoned,
        "coverage": coverage_fraction(obj.mesh, palm_centres(hand, grasps), params.coverage_radius_m,
                                      params.coverage_samples, seed),
    })
    write_json(out_dir / SUMMARY_FILE, summary)
    log.info("sample %s/%s: %d grasps from %d seeds in %d chunk(s), %.1f s (coverage %.2f)", obj.name,
             hand.name, len(grasps), summary["seeds"], len(chunks), total_s, summary["coverage"])
    return grasps
