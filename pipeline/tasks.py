"""mink tasks of the contact optimization (ContactGrasp, paper Eq. 2-5).

Every task is a least-squares residual ``e(q)`` with an analytic Jacobian ``de/dq`` (in
MuJoCo's tangent space, nv columns), so that ``L = sum over tasks of |e|^2`` and one
``mink.solve_ik`` call is one Gauss-Newton / Levenberg-Marquardt step:

- :class:`ContactTask`: attractive points ``sqrt(w_a) * SDF_k(p)`` and repulsive points
  ``sqrt(w_r) * (d_r - SDF_k(p))`` (k = nearest hand part), with the paper's activation;
- :class:`ThumbContactTask`: ``sqrt(lambda_t) * SDF_object(thumb point)``;
- :class:`PenetrationTask`: ``sqrt(lambda_i) * SDF_object(s)`` for hand surface samples
  ``s`` inside the object;
- :class:`SelfCollisionTask`: ``sqrt(lambda_self) * SDF_part(s)`` for samples of one
  finger inside a part of another finger;
- :class:`PalmPositionTask` (not a term of L): holds the palm at a target, for probing
  which poses a map cannot tell apart (``pipeline.recovery.equivalent_pose``).

The number of active residuals changes with the configuration, so the tasks hand mink
their weighted residual directly (``compute_qp_residual``) instead of a fixed cost vector.
All tasks of one problem share a :class:`Kinematics` cache, so the body Jacobians are
computed once per configuration.

The object is fixed at the world origin (object frame = world frame); the object SDF is
any object with ``signed_distance(points (N,3)) -> (N,)`` and ``gradient(points) -> (N,3)``
(``pipeline.sdf.ObjectSDF``).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Protocol

import mink
import mujoco
import numpy as np

from pipeline import kernels
from pipeline.errors import ContactMapError, HandCardError, name_list
from pipeline.geometry import (
    BOX,
    CAPSULE,
    CYLINDER,
    ELLIPSOID,
    SPHERE,
    GeomPairs,
    check_primitive_geoms,
    clip_values,
    geom_bounding_radius,
    geom_segment_bounds,
    pair_signed_distance,
    segment_distances,
)
from pipeline.params.optimize import OptimizeParams


class SignedDistanceField(Protocol):
    def signed_distance(self, points: np.ndarray) -> np.ndarray: ...
    def gradient(self, points: np.ndarray) -> np.ndarray: ...


# --------------------------------------------------------------------------------------
# The hand as the tasks see it


def _geom_runs(geom_of_point: np.ndarray, n_geoms: int) -> tuple[np.ndarray, np.ndarray]:
    """Start (G,) and count (G,) of each geom's run in points stored geom by geom, given
    each point's geom index (P,); int64, as the compiled kernels take them."""
    counts = np.bincount(geom_of_point, minlength=n_geoms).astype(np.int64)
    return np.cumsum(counts) - counts, counts


@dataclasses.dataclass
class HandGeometry:
    """What the tasks need of a hand: collision primitives, fingers, thumb point, samples.

    Attributes:
        model: MuJoCo model with the palm free joint (nq = 7 + J, nv = 6 + J).
        geom_ids: (G,) primitive collision geoms.
        geom_body: (G,) body of every geom.
        bound_radius: (G,) radius of a sphere about each geom centre holding the geom, m.
        geom_finger: (G,) finger index of every geom, -1 for the palm and other bodies.
        thumb_site_id: site of the thumb contact point (paper's thumb term).
        sample_geom: (S,) index into ``geom_ids`` of every surface sample.
        sample_local: (S, 3) samples on the geom surfaces, in geom frames, metres.
        self_pairs_excluded: (G, G) bool, geom pairs left out of the self-collision
            term because they overlap in the open hand (structural overlaps).
        probe_geom: (Q,) index into ``geom_ids`` of every axis probe (capsules, spheres).
        probe_local: (Q, 3) probes on the geoms' axes, in geom frames, metres.
        probe_radius: (Q,) the geom's radius at each probe: a probe whose object SDF is d
            has the geom's surface around it d - radius from the object, metres.
        attract_distance_m: activation distance of attractive points for this hand.
        palm_body_id: the palm body (carries the free joint).
        approach_axis: (3,) direction the palm faces, in the palm frame, or None.
    """

    model: mujoco.MjModel
    geom_ids: np.ndarray
    geom_body: np.ndarray
    bound_radius: np.ndarray
    geom_finger: np.ndarray
    thumb_site_id: int
    sample_geom: np.ndarray
    sample_local: np.ndarray
    self_pairs_excluded: np.ndarray
    attract_distance_m: float
    palm_body_id: int = 1
    approach_axis: np.ndarray | None = None
    probe_geom: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, dtype=int))
    probe_local: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))
    probe_radius: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))

    @classmethod
    def build(
        cls,
        model: mujoco.MjModel,
        geom_ids: np.ndarray,
        thumb_site_id: int,
        finger_bodies: dict[str, list[str]],
        params: OptimizeParams,
        attract_distance_m: float | None = None,
        open_qpos: np.ndarray | None = None,
        palm_body_id: int | None = None,
        approach_axis: np.ndarray | None = None,
    ) -> "HandGeometry":
        """Builds the task view of a hand from its model.

        Args:
            model: MuJoCo model of the hand with its palm free joint.
            geom_ids: (G,) collision geoms (primitives).
            thumb_site_id: id of the thumb contact site.
            finger_bodies: finger name -> names of its bodies (palm excluded).
            params: optimizer parameters (sample density).
            attract_distance_m: per-hand attraction distance, or None for the params'.
            open_qpos: (nq,) an open-hand configuration used to find structural overlaps;
                default: ``model.qpos0`` with joints clipped into their ranges.
            palm_body_id: the palm body; default: the root body of the first geom.
            approach_axis: (3,) palm-frame direction the palm faces, if known.

        Raises:
            HandCardError: a finger body name does not exist in the model.
        """
        geom_ids = check_primitive_geoms(model, geom_ids)
        geom_body = model.geom_bodyid[geom_ids].copy()
        body_finger = np.full(model.nbody, -1)
        for index, (finger, bodies) in enumerate(finger_bodies.items()):
            for body in bodies:
                body_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)
                if body_id < 0:
                    names = [model.body(i).name for i in range(model.nbody)]
                    raise HandCardError(
                        f"finger '{finger}' names body '{body}' that the hand model lacks; "
                        f"bodies: {name_list(names)}")
                body_finger[body_id] = index
        sample_geom, sample_local = [], []
        for column, geom in enumerate(geom_ids):
            points = sample_geom_surface(int(model.geom_type[geom]), model.geom_size[geom],
                                         params.hand_samples_per_cm2, params.hand_edge_spacing_m)
            sample_local.append(points)
            sample_geom.append(np.full(len(points), column))
        probe_geom, probe_local, probe_radius = axis_probes(model, geom_ids, params.capsule_axis_spacing_m)
        hand = cls(
            model=model, geom_ids=geom_ids, geom_body=geom_body,
            bound_radius=geom_bounding_radius(model, geom_ids),
            geom_finger=body_finger[geom_body], thumb_site_id=int(thumb_site_id),
            sample_geom=np.concatenate(sample_geom), sample_local=np.concatenate(sample_local),
            self_pairs_excluded=np.zeros((len(geom_ids), len(geom_ids)), dtype=bool),
            attract_distance_m=float(params.attract_distance_m if attract_distance_m is None
                                     else attract_distance_m),
            palm_body_id=int(model.body_rootid[geom_body[0]] if palm_body_id is None else palm_body_id),
            approach_axis=None if approach_axis is None else np.asarray(approach_axis, dtype=float),
            probe_geom=probe_geom, probe_local=probe_local, probe_radius=probe_radius,
        )
        hand.self_pairs_excluded = hand._structural_overlaps(open_qpos)
        return hand

    @classmethod
    def from_hand(cls, hand: Any, params: OptimizeParams) -> "HandGeometry":
        """Builds it from a ``pipeline.hands.Hand``; the card's ``[optimize]`` table may set
        ``attract_distance_m`` (the Allegro card sets the authors' 5 cm)."""
        card = getattr(hand, "card", None)
        section = _card_section(card, "optimize")
        attract = section.get("attract_distance_m")
        return cls.build(
            hand.model, hand.collision_geom_ids, hand.thumb_site_id, hand.finger_bodies, params,
            attract_distance_m=None if attract is None else float(attract),
            palm_body_id=hand.palm_body_id, approach_axis=hand.approach_axis)

    def compiled_view(self) -> tuple:
        """The hand's arrays as :func:`pipeline.kernels.self_collision_pairs` takes them
        (after the model geom poses): built on first use, rebuilt if the exclusions change."""
        key = self.self_pairs_excluded.tobytes()
        cached = getattr(self, "_compiled_view", None)
        if cached is None or cached[0] != key:
            starts, counts = _geom_runs(self.sample_geom, len(self.geom_ids))
            view = (np.asarray(self.geom_ids, dtype=np.int64),
                    self.model.geom_type[self.geom_ids].astype(np.int64),
                    np.ascontiguousarray(self.model.geom_size[self.geom_ids]),
                    np.ascontiguousarray(self.bound_radius, dtype=float),
                    np.asarray(self.geom_finger, dtype=np.int64),
                    np.ascontiguousarray(self.self_pairs_excluded, dtype=np.bool_),
                    starts, counts,
                    np.ascontiguousarray(self.sample_local, dtype=float))
            cached = (key, view)
            self._compiled_view = cached
        return cached[1]

    @functools.cached_property
    def compiled_probes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The axis probes as :func:`pipeline.kernels.hand_object_queries` takes them: start
        (G,) and count (G,) per geom (they are stored geom by geom, as :func:`axis_probes`
        lists them), local points (Q, 3) and radii (Q,)."""
        return (*_geom_runs(self.probe_geom, len(self.geom_ids)),
                np.ascontiguousarray(self.probe_local, dtype=float),
                np.ascontiguousarray(self.probe_radius, dtype=float))

    def sample_world(self, data: mujoco.MjData, index: np.ndarray | None = None) -> np.ndarray:
        """(S, 3) world positions of the surface samples (or of those at ``index``)."""
        index = slice(None) if index is None else np.asarray(index, dtype=int)
        return geom_points_world(data, self.geom_ids[self.sample_geom[index]], self.sample_local[index])

    def probe_world(self, data: mujoco.MjData) -> np.ndarray:
        """(Q, 3) world positions of the axis probes."""
        return geom_points_world(data, self.geom_ids[self.probe_geom], self.probe_local)

    def _structural_overlaps(self, open_qpos: np.ndarray | None) -> np.ndarray:
        """Geom pairs of different fingers that overlap in the open hand (never separable)."""
        model = self.model
        data = mujoco.MjData(model)
        if open_qpos is None:
            open_qpos = model.qpos0.copy()
            for joint in range(model.njnt):
                if model.jnt_limited[joint] and model.jnt_type[joint] in (2, 3):  # slide, hinge
                    adr = model.jnt_qposadr[joint]
                    open_qpos[adr] = np.clip(open_qpos[adr], *model.jnt_range[joint])
        data.qpos[:] = open_qpos
        mujoco.mj_kinematics(model, data)
        pairs = self_collision_pairs(self, data)
        excluded = np.zeros((len(self.geom_ids), len(self.geom_ids)), dtype=bool)
        if pairs is not None:
            sample, column, dist, _ = pairs
            hit = dist < 0.0
            a, b = self.sample_geom[sample[hit]], column[hit]
            excluded[a, b] = excluded[b, a] = True
        return excluded


def geom_points_world(data: mujoco.MjData, geoms: np.ndarray, local: np.ndarray) -> np.ndarray:
    """(N, 3) world positions of points fixed in the frames of ``geoms`` (N,) at ``local`` (N, 3)."""
    rot = data.geom_xmat[geoms].reshape(-1, 3, 3)
    return data.geom_xpos[geoms] + np.einsum("sij,sj->si", rot, local)


def axis_probes(model: mujoco.MjModel, geom_ids: np.ndarray, spacing_m: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points on the axes of the capsules and at the centres of the spheres among
    ``geom_ids`` (G,), at most ``spacing_m`` apart along an axis, its ends included.

    Returns:
        geom (Q,) index into ``geom_ids``, local (Q, 3) points in the geom frames (a
        capsule's axis is its z), radius (Q,) the geom's radius, metres; empty with a
        spacing of 0 or no such geom.
    """
    geom, local, radius = [], [], []
    if spacing_m > 0.0:
        for column, g in enumerate(geom_ids):
            kind, size = int(model.geom_type[g]), model.geom_size[g]
            if kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
                count = int(np.ceil(2.0 * size[1] / spacing_m)) + 1
                z = np.linspace(-size[1], size[1], count)
            elif kind == mujoco.mjtGeom.mjGEOM_SPHERE:
                z = np.zeros(1)
            else:
                continue
            local.append(np.column_stack([np.zeros_like(z), np.zeros_like(z), z]))
            geom.append(np.full(len(z), column))
            radius.append(np.full(len(z), float(size[0])))
    if not geom:
        return np.zeros(0, dtype=int), np.zeros((0, 3)), np.zeros(0)
    return np.concatenate(geom), np.concatenate(local), np.concatenate(radius)


def _card_section(card: Any, name: str) -> dict:
    if card is None:
        return {}
    if isinstance(card, dict):
        return dict(card.get(name, {}) or {})
    value = getattr(card, name, None)
    if isinstance(value, dict):
        return value
    raw = getattr(card, "raw", None)
    return dict(raw.get(name, {}) or {}) if isinstance(raw, dict) else {}


def sample_geom_surface(geom_type: int, size: np.ndarray, per_cm2: float,
                        edge_spacing_m: float = 0.0) -> np.ndarray:
    """Deterministic, roughly even samples on a primitive's surface, in its frame.

    Args:
        geom_type: a MuJoCo primitive type.
        size: the geom's size vector (MuJoCo meaning per type), metres.
        per_cm2: samples per square centimetre (at least 4 per geom).
        edge_spacing_m: a box's 12 edges and a cylinder's two rims also get samples at most
            this far apart, metres (0: only the face grids' own, at the faces' spacing).

    Returns:
        (S, 3) local surface points, metres.
    """
    r, h = float(size[0]), float(size[1])
    if geom_type == BOX:
        half = np.asarray(size[:3], dtype=float)
        faces = []
        for axis in range(3):
            u, v = [a for a in range(3) if a != axis]
            count_u, count_v = (max(2, int(np.ceil(2 * half[a] * 100 * np.sqrt(per_cm2))) + 1)
                                for a in (u, v))
            grid_u, grid_v = np.meshgrid(np.linspace(-half[u], half[u], count_u),
                                         np.linspace(-half[v], half[v], count_v))
            for sign in (-1.0, 1.0):
                face = np.zeros((grid_u.size, 3))
                face[:, u], face[:, v], face[:, axis] = grid_u.ravel(), grid_v.ravel(), sign * half[axis]
                faces.append(face)
            if edge_spacing_m > 0.0:
                # An edge pressed into the object sinks deepest, and the object's surface
                # beside it lies only part of that depth inside the box.
                along = np.linspace(-half[axis], half[axis], int(np.ceil(2 * half[axis] / edge_spacing_m)) + 1)
                for su in (-1.0, 1.0):
                    for sv in (-1.0, 1.0):
                        edge = np.zeros((len(along), 3))
                        edge[:, axis], edge[:, u], edge[:, v] = along, su * half[u], sv * half[v]
                        faces.append(edge)
        return np.unique(np.round(np.concatenate(faces), 12), axis=0)
    if geom_type == SPHERE:
        return r * _fibonacci_sphere(_count(4 * np.pi * r * r, per_cm2))
    if geom_type == ELLIPSOID:
        radii = np.asarray(size[:3], dtype=float)
        area = 4 * np.pi * (((radii[0] * radii[1]) ** 1.6 + (radii[0] * radii[2]) ** 1.6
                             + (radii[1] * radii[2]) ** 1.6) / 3) ** (1 / 1.6)
        return radii * _fibonacci_sphere(_count(area, per_cm2))
    if geom_type in (CAPSULE, CYLINDER):
        rings = max(2, int(np.ceil(2 * h * 100 * np.sqrt(per_cm2))) + 1)
        around = max(4, int(np.ceil(2 * np.pi * r * 100 * np.sqrt(per_cm2))))
        angle = 2 * np.pi * np.arange(around) / around
        z = np.linspace(-h, h, rings)
        side = np.stack([np.repeat(r * np.cos(angle)[None], rings, 0).ravel(),
                         np.repeat(r * np.sin(angle)[None], rings, 0).ravel(),
                         np.repeat(z[:, None], around, 1).ravel()], axis=1)
        if geom_type == CAPSULE:
            ball = r * _fibonacci_sphere(_count(4 * np.pi * r * r, per_cm2))
            ball[:, 2] += np.where(ball[:, 2] >= 0, h, -h)
            return np.concatenate([side, ball])
        disc_count = _count(np.pi * r * r, per_cm2)
        radius = r * np.sqrt((np.arange(disc_count) + 0.5) / disc_count)
        theta = np.arange(disc_count) * np.pi * (3 - np.sqrt(5))
        disc = np.stack([radius * np.cos(theta), radius * np.sin(theta)], axis=1)
        caps = [np.column_stack([disc, np.full(disc_count, s * h)]) for s in (-1.0, 1.0)]
        rims = []
        if edge_spacing_m > 0.0:
            # A cylinder's two rims are its edges, sampled like a box's.
            count = int(np.ceil(2 * np.pi * r / edge_spacing_m))
            rim_angle = 2 * np.pi * np.arange(count) / count
            rims = [np.column_stack([r * np.cos(rim_angle), r * np.sin(rim_angle), np.full(count, s * h)])
                    for s in (-1.0, 1.0)]
        return np.concatenate([side, *caps, *rims])
    raise ValueError(f"not a primitive geom type: {geom_type}")


def _count(area_m2: float, per_cm2: float) -> int:
    return max(4, int(np.ceil(area_m2 * 1e4 * per_cm2)))


def _fibonacci_sphere(count: int) -> np.ndarray:
    """(count, 3) unit vectors spread evenly over the sphere (golden-angle spiral)."""
    i = np.arange(count) + 0.5
    z = 1 - 2 * i / count
    theta = np.pi * (3 - np.sqrt(5)) * i
    ring = np.sqrt(1 - z * z)
    return np.stack([ring * np.cos(theta), ring * np.sin(theta), z], axis=1)


# --------------------------------------------------------------------------------------
# Shared kinematics


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross products of (N, 3) arrays: np.cross's arithmetic without its
    per-call overhead (axis handling costs more than the products for a few hundred rows)."""
    a0, a1, a2 = a[:, 0], a[:, 1], a[:, 2]
    b0, b1, b2 = b[:, 0], b[:, 1], b[:, 2]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    np.subtract(a1 * b2, a2 * b1, out=out[:, 0])
    np.subtract(a2 * b0, a0 * b2, out=out[:, 1])
    np.subtract(a0 * b1, a1 * b0, out=out[:, 2])
    return out


class Kinematics:
    """Body Jacobians of the current configuration, computed once for all tasks.

    The velocity of a point ``p`` fixed to body ``b`` is ``Jp[b] qvel + w x (p - x_b)``
    with ``w = Jr[b] qvel``, so ``d . v_p = (d . Jp[b] + ((p - x_b) x d) . Jr[b]) qvel``:
    any number of projected point Jacobians come from one ``mj_jacBody`` per body.
    """

    def __init__(self, model: mujoco.MjModel, bodies: np.ndarray):
        self.model = model
        self.bodies = np.unique(np.asarray(bodies, dtype=int))
        self._row_of_body = np.full(model.nbody, -1)
        self._row_of_body[self.bodies] = np.arange(len(self.bodies))
        self._jac_pos = np.zeros((len(self.bodies), 3, model.nv))
        self._jac_rot = np.zeros((len(self.bodies), 3, model.nv))
        self._key: bytes | None = None
        self.shared: dict[str, Any] = {}
        """Helpers the tasks of one problem share (e.g. one object SDF query per configuration)."""

    def update(self, data: mujoco.MjData) -> None:
        """Recomputes the Jacobians if ``data.qpos`` changed (kinematics must be current)."""
        key = data.qpos.tobytes()
        if key == self._key:
            return
        for row, body in enumerate(self.bodies):
            mujoco.mj_jacBody(self.model, data, self._jac_pos[row], self._jac_rot[row], int(body))
        self._key = key

    def projected_rows(self, data: mujoco.MjData, bodies: np.ndarray, points: np.ndarray,
                       directions: np.ndarray) -> np.ndarray:
        """``direction . J_point`` for body-fixed points now at ``points``.

        Args:
            data: MjData of the configuration :meth:`update` saw.
            bodies: (N,) body of each point (among those given at construction).
            points: (N, 3) world points, metres.
            directions: (N, 3) world directions.

        Returns:
            (N, nv) rows.
        """
        bodies = np.asarray(bodies, dtype=int)
        if kernels.AVAILABLE:
            return kernels.projected_rows(self._jac_pos, self._jac_rot, self._row_of_body, data.xpos, bodies,
                                          np.ascontiguousarray(points, dtype=float),
                                          np.ascontiguousarray(directions, dtype=float))
        rows = np.take(self._row_of_body, bodies)
        lever = points - np.take(data.xpos, bodies, axis=0)
        return (np.einsum("ni,nij->nj", directions, np.take(self._jac_pos, rows, axis=0))
                + np.einsum("ni,nij->nj", cross3(lever, directions), np.take(self._jac_rot, rows, axis=0)))


# --------------------------------------------------------------------------------------
# Object SDF access


def object_query(object_sdf: SignedDistanceField, points: np.ndarray,
                 exact: bool = True, in_grid: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(dist (N,), grad (N,3)) from the object SDF, in one call where it offers ``query``.

    ``exact=False`` asks an ``ObjectSDF`` for its trilinear grid alone (no exact mesh
    queries near the surface): the optimizer's iterations use it, its final report not.
    ``in_grid=True`` says every point passed :func:`object_near` (an ``ObjectSDF`` then
    skips that test).
    """
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    if len(points) == 0:
        return np.zeros(0), np.zeros((0, 3))
    query = getattr(object_sdf, "query", None)
    grid_sdf = hasattr(object_sdf, "exact_band_cells")
    if callable(query) and grid_sdf:
        dist, grad = query(points, exact_band=exact, all_in_grid=in_grid)
    elif callable(query):
        dist, grad = query(points)
    else:
        dist, grad = object_sdf.signed_distance(points), object_sdf.gradient(points)
    return np.asarray(dist, dtype=float).reshape(-1), np.asarray(grad, dtype=float).reshape(-1, 3)


def object_near(object_sdf: SignedDistanceField, points: np.ndarray) -> np.ndarray:
    """(N,) bool: points where the SDF must be evaluated (inside its grid, if it has one).

    ``ObjectSDF``'s grid covers the object's bounds plus a padding; outside it a point is
    at least that padding away from the surface, so it can neither penetrate nor touch,
    and the slow exact query there is skipped.
    """
    in_grid = getattr(object_sdf, "in_grid", None)
    if callable(in_grid):
        return np.asarray(in_grid(points), dtype=bool)
    return np.ones(len(points), dtype=bool)


# --------------------------------------------------------------------------------------
# Task base: residual + Jacobian with a per-configuration cache


class _ResidualTask(mink.Task):
    """A mink task whose weighted residual comes from :meth:`_evaluate`, its Jacobian
    from :meth:`_jacobian`.

    ``compute_error`` returns the weighted residual ``e`` (the task adds ``|e|^2`` to L)
    and ``compute_jacobian`` its derivative ``de/dqvel``. The states of the two most
    recently used configurations stay cached (a rejected LM step returns to the previous
    one), and a Jacobian is computed from the cached state without evaluating distances
    again.
    """

    def __init__(self, kinematics: Kinematics):
        super().__init__(cost=np.zeros(0), gain=1.0, lm_damping=0.0)
        self.kinematics = kinematics
        self._cache: dict[bytes, dict[str, Any]] = {}
        self._gate_version = 0

    def _evaluate(self, configuration: mink.Configuration) -> dict[str, Any]:
        raise NotImplementedError

    def _jacobian(self, configuration: mink.Configuration, state: dict[str, Any]) -> np.ndarray:
        raise NotImplementedError

    def state(self, configuration: mink.Configuration, jacobian: bool = False) -> dict[str, Any]:
        """The cached evaluation at the configuration's q (with "jacobian" if asked)."""
        key = configuration.data.qpos.tobytes() + self._gate_version.to_bytes(8, "little")
        state = self._cache.pop(key, None)
        if state is None:
            state = self._evaluate(configuration)
            if len(self._cache) >= 2:
                self._cache.pop(next(iter(self._cache)))
        # Least recently used goes first: after refused steps the LM loop keeps coming back
        # to its current point while trying new ones.
        self._cache[key] = state
        if jacobian and "jacobian" not in state:
            self.kinematics.update(configuration.data)
            state["jacobian"] = self._jacobian(configuration, state)
        return state

    def freeze(self, configuration: mink.Configuration) -> None:
        """Holds the activation of every term as it is at this configuration.

        Activations (distance thresholds, the repulsive cylinder) switch terms on with a
        non-zero residual, so L jumps where they flip and a Levenberg-Marquardt step can
        look bad for that reason alone. The optimizer freezes them at the start of every
        step (the frozen L is smooth, and its Jacobian is exactly the one computed here),
        then refreezes at the accepted point. Tasks without activations ignore it.
        """

    def unfreeze(self) -> None:
        """Back to activations evaluated at every configuration."""

    def _new_gates(self) -> None:
        self._gate_version += 1

    def set_exact_sdf(self, exact: bool) -> None:
        """Object SDF queries exact near the surface (True) or from the grid alone (False).

        Tasks that do not query the object ignore it. Cached states are dropped on a change.
        """
        if getattr(self, "exact_sdf", None) is not None and self.exact_sdf != exact:
            self.exact_sdf = exact
            self._new_gates()

    def compute_error(self, configuration: mink.Configuration) -> np.ndarray:
        """Weighted residual e (K,), K = terms active now."""
        return self.state(configuration)["error"]

    def compute_jacobian(self, configuration: mink.Configuration) -> np.ndarray:
        """de/dqvel (K, nv)."""
        return self.state(configuration, jacobian=True)["jacobian"]

    def value(self, configuration: mink.Configuration) -> float:
        """This task's share of L (with the activations in force): sum of squared residuals."""
        error = self.compute_error(configuration)
        return float(error @ error)

    def true_value(self, configuration: mink.Configuration) -> float:
        """This task's share of L with activations evaluated here, frozen or not."""
        state = self.state(configuration)
        return float(state.get("true_value", float(state["error"] @ state["error"])))

    def compute_qp_residual(self, configuration: mink.Configuration):
        state = self.state(configuration, jacobian=True)
        return state["jacobian"], -state["error"], 0.0

    def compute_qp_objective(self, configuration: mink.Configuration) -> mink.Objective:
        jac, weighted_error, _ = self.compute_qp_residual(configuration)
        return mink.Objective(jac.T @ jac, -weighted_error @ jac)


# --------------------------------------------------------------------------------------
# Contact term


@dataclasses.dataclass
class ContactPoints:
    """The contact-map points one optimization uses (after subsampling).

    Attributes:
        points: (N, 3) object-frame points, metres.
        normals: (N, 3) outward unit normals.
        attractive: (N,) bool, True for c_i = +1.
    """

    points: np.ndarray
    normals: np.ndarray
    attractive: np.ndarray

    @classmethod
    def select(cls, contact_map: Any, params: OptimizeParams, seed: int) -> "ContactPoints":
        """Subsamples at most ``max_attractive_points`` / ``max_repulsive_points``.

        The subsample depends only on the map and ``seed`` (np.random.default_rng), so rank
        and eval see the same points as the optimizer.

        Raises:
            ContactMapError: the map has no attractive point.
        """
        labels = np.asarray(contact_map.labels)
        points = np.asarray(contact_map.points, dtype=float)
        normals = np.asarray(contact_map.normals, dtype=float)
        attractive = np.flatnonzero(labels > 0)
        repulsive = np.flatnonzero(labels < 0)
        if attractive.size == 0:
            source = getattr(contact_map, "source", "") or "the contact map"
            raise ContactMapError(
                f"{source} (intent '{getattr(contact_map, 'intent', '')}') has no attractive point: "
                "nothing to optimize towards; rebuild it with a lower contact threshold (contact.tau_t)")
        rng = np.random.default_rng(seed)
        if attractive.size > params.max_attractive_points:
            attractive = np.sort(rng.choice(attractive, params.max_attractive_points, replace=False))
        if repulsive.size > params.max_repulsive_points:
            repulsive = np.sort(rng.choice(repulsive, params.max_repulsive_points, replace=False))
        keep = np.concatenate([attractive, repulsive])
        return cls(points[keep], normals[keep], labels[keep] > 0)


CLUSTER_EDGE_M = 0.02
"""Cell edge of the contact-point clusters of :func:`point_clusters`, metres. It only decides
how much work the candidate refresh does, never its answer: on the mug with Allegro's 21
parts, 2 cm cells (80 clusters of 2048 points) made the refresh 1.8x faster than no
clusters, 1 cm cells 1.5x and 5 mm cells 1.25x (the cluster pass costs more), 3 cm 1.7x."""


def point_clusters(points: np.ndarray, reach: np.ndarray, edge_m: float
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Points (N, 3) grouped by the cubic cell of edge ``edge_m`` they fall in.

    Returns:
        cluster_of_point (N,), and per cluster: centre (C, 3) (its points' mean), radius (C,)
        (largest distance of a member from the centre, plus 1 nm) and reach (C,) (largest
        of the members' ``reach`` (N,)).
    """
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 3)), np.zeros(0), np.zeros(0)
    cells = np.floor((points - points.min(axis=0)) / edge_m).astype(np.int64)
    _, cluster_of_point = np.unique(cells, axis=0, return_inverse=True)
    cluster_of_point = cluster_of_point.reshape(-1).astype(np.int64)
    count = int(cluster_of_point.max()) + 1
    centre = np.zeros((count, 3))
    np.add.at(centre, cluster_of_point, points)
    centre /= np.bincount(cluster_of_point, minlength=count)[:, None]
    radius = np.zeros(count)
    np.maximum.at(radius, cluster_of_point, np.linalg.norm(points - centre[cluster_of_point], axis=1))
    radius += 1e-9  # so that rounding in the refresh's distances cannot cull a part it must keep
    cluster_reach = np.zeros(count)
    np.maximum.at(cluster_reach, cluster_of_point, reach)
    return cluster_of_point, centre, radius, cluster_reach


@dataclasses.dataclass
class _CandidatePairs:
    """Candidate (contact point, hand part) pairs of :meth:`ContactTask.nearest`, valid
    while no part has moved by more than the margin from the reference poses."""

    point: np.ndarray
    column: np.ndarray
    reference_pos: np.ndarray
    reference_mat: np.ndarray
    pairs: GeomPairs | None = None
    segment_start: np.ndarray | None = None
    segment_id: np.ndarray | None = None


class ContactTask(_ResidualTask):
    """The paper's contact term L_grasp: one weighted residual per active contact point.

    For point p_i with normal n_i and nearest hand part k (signed distance SDF_k, outward
    unit gradient g):

    - attractive: ``e = sqrt(w_a) * (SDF_k(p) - clip(SDF_k(p), 0, tol))`` with
      tol = ``attract_tolerance_m`` (a part within tol of the point touches it: zero
      residual, e.g. the 5 mm that defines contact in a demo map; tol = 0 is the paper's
      SDF^2); active (pulling) while SDF_k(p) < d_a, beyond that a constant
      ``w_a (d_a - tol)^2`` (an unreached point costs as
      much as one at the activation distance, so L does not jump when a point activates);
    - repulsive, active when SDF_k(p) < d_r and the part is directly above the point
      (the paper's cylindrical activation |g . n| > tau_n, and the authors' condition that
      the part's closest point lies within ``repulse_line_radius_m`` of the line through p
      along n): ``e = sqrt(w_r) * s * (d_r - SDF_k(p))``. The gate ``s`` in [0, 1] ramps
      from 0 at the thresholds to 1 a band inside them (``gate_band_cos`` in |g . n|,
      a quarter of the radius off the line), so a point enters with a zero residual.

    ``w_a = lambda_a / N_a`` and ``w_r = lambda_r / N_a`` (N_a attractive points) as in the
    authors' code, or the plain lambdas with ``normalize_by_attractive=False``.
    Jacobian: the part moves rigidly, p stays, so ``dSDF_k/dq = -g . J_p`` with J_p the
    point Jacobian of the part's body at p; the gates count as constants, exactly so while
    they are frozen (:meth:`freeze`), which the optimizer does for every step.
    """

    def __init__(self, hand: HandGeometry, kinematics: Kinematics, contact: ContactPoints,
                 params: OptimizeParams, reach_m: float | None = None):
        super().__init__(kinematics)
        self.hand = hand
        self.contact = contact
        self.params = params
        n_attractive = max(int(contact.attractive.sum()), 1)
        scale = n_attractive if params.normalize_by_attractive else 1.0
        self.sqrt_w_a = np.sqrt(params.lambda_a / scale)
        self.sqrt_w_r = np.sqrt(params.lambda_r / scale)
        # A point matters only within its own label's activation distance: attractive
        # points pull from d_a, repulsive ones push from d_r (often much shorter), so
        # each point gets its own reach and most repulsive pairs are culled.
        self.reach = (np.where(contact.attractive, hand.attract_distance_m, params.repulse_distance_m)
                      if reach_m is None else np.full(len(contact.points), float(reach_m)))
        self.margin = params.candidate_margin_m
        self._seg_axis, self._seg_half, self._seg_radius = geom_segment_bounds(hand.model, hand.geom_ids)
        self._geom_types = hand.model.geom_type[hand.geom_ids].astype(np.int64)
        self._geom_sizes = np.ascontiguousarray(hand.model.geom_size[hand.geom_ids])
        # Static clusters of the contact points (they lie on the object, which does not move)
        # whose balls let the compiled refresh cull parts for a whole cluster at once.
        self._clusters = point_clusters(contact.points, self.reach, CLUSTER_EDGE_M)
        self._candidates: list[_CandidatePairs] = []
        self._frozen: np.ndarray | None = None
        self.n_attractive = int(contact.attractive.sum())
        self._nearest_key: bytes | None = None
        self._nearest_value: tuple | None = None

    def nearest(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Nearest hand part of every contact point within its reach of the hand (``d_a``
        for attractive points, ``d_r`` for repulsive ones): a function of the configuration
        alone, whatever was evaluated before.

        Only candidate (point, part) pairs are evaluated. Candidates come from segment
        bounds (``dist_seg - radius <= SDF <= dist_seg``, see
        :func:`pipeline.geometry.geom_segment_bounds`) and exact distances at a reference
        configuration, and serve every configuration where no part has moved by more than
        ``candidate_margin_m`` m from it: a pair that can be a point's nearest part within
        reach there is kept (see :meth:`_refresh_candidates`), so the culling changes no
        result. The two latest candidate sets are kept: an LM step refused at a trial point
        goes back to the previous one, and the next trial lies between them. At a zero
        margin (the default) the candidates are those of this configuration alone.

        Returns:
            index: (P,) contact points whose nearest part is within reach (SDF < reach).
            dist: (P,) signed distance to the nearest part, metres.
            column: (P,) index into ``hand.geom_ids`` of that part.
            grad: (P, 3) its outward unit gradient at the point.
        """
        if kernels.AVAILABLE and self.margin == 0.0:
            # At a zero margin every configuration refreshes and the kept pairs are each
            # point's nearest part: no candidate set to keep or evaluate again.
            point, column, values = self._compiled_pairs(data)
            return kernels.nearest_of_pairs(values, point, column, self.reach)
        candidates = next((c for c in self._candidates if not self._moved_since(c, data)), None)
        if candidates is None:
            # The refresh evaluates the kept pairs at this configuration already.
            candidates, values = self._refresh_candidates(data)
            self._candidates = [candidates, *self._candidates[:1]]
        elif candidates.point.size:
            values = candidates.pairs.evaluate_values(data)
        point, column = candidates.point, candidates.column
        if point.size == 0:
            return np.zeros(0, dtype=int), np.zeros(0), np.zeros(0, dtype=int), np.zeros((0, 3))
        if kernels.AVAILABLE:
            return kernels.nearest_of_pairs(values, point, column, self.reach)
        dist, grad = values[:, 0], values[:, 1:]
        # Pairs are listed point-major (np.nonzero order): a segmented min, then the first
        # pair of each point that attains it, if within that point's reach.
        least = np.minimum.reduceat(dist, candidates.segment_start)
        hits = np.flatnonzero(dist == least[candidates.segment_id])
        hit_segment = candidates.segment_id[hits]
        first = hits[np.concatenate([[True], hit_segment[1:] != hit_segment[:-1]])]
        first = first[np.take(dist, first) < np.take(self.reach, np.take(point, first))]
        return point[first], dist[first], column[first], grad[first]

    def _moved_since(self, candidates: "_CandidatePairs", data: mujoco.MjData) -> bool:
        """True if some part has moved by more than the margin since ``candidates`` were made."""
        hand = self.hand
        if kernels.AVAILABLE:
            return kernels.moved_beyond(data.geom_xpos, data.geom_xmat, hand.geom_ids, candidates.reference_pos,
                                        candidates.reference_mat, hand.bound_radius, self.margin)
        shift = np.linalg.norm(data.geom_xpos[hand.geom_ids] - candidates.reference_pos, axis=1)
        rot = data.geom_xmat[hand.geom_ids].reshape(-1, 3, 3)
        cos = (np.einsum("gij,gij->g", rot, candidates.reference_mat) - 1.0) / 2.0
        turn = np.arccos(clip_values(cos, -1.0, 1.0))
        # No surface point of a geom moves more than its centre's shift plus radius x angle.
        return bool(np.any(shift + hand.bound_radius * turn > self.margin))

    def _refresh_candidates(self, data: mujoco.MjData) -> tuple["_CandidatePairs", np.ndarray]:
        """New candidate pairs at this configuration, with their distances and gradients
        (P, 4) there.

        With m = ``candidate_margin_m`` and every part moving by at most m, a pair's SDF
        and a point's nearest SDF B each change by at most m. A pair that is a point's
        nearest part within reach there (SDF = B < reach) therefore has, here,
        ``SDF <= min(B + 2 m, reach + m)``: those pairs are kept. The segment bounds
        (lower <= SDF, B <= upper) first drop pairs with ``lower > min(upper + 2 m,
        reach + m)``, which keeps all of them and every point's nearest part where it can
        matter (B <= reach + m).
        """
        hand = self.hand
        margin = self.margin
        if kernels.AVAILABLE:
            # The same culling as below, one compiled pass per point.
            point, column, values = self._compiled_pairs(data)
            geoms = np.take(hand.geom_ids, column)
            candidates = _CandidatePairs(
                point=point, column=column, reference_pos=data.geom_xpos[hand.geom_ids].copy(),
                reference_mat=data.geom_xmat[hand.geom_ids].reshape(-1, 3, 3).copy(),
                pairs=GeomPairs(hand.model, geoms, np.take(self.contact.points, point, axis=0)))
            return candidates, values  # nearest() needs no segment index on this path
        seg = segment_distances(data, hand.geom_ids, self._seg_axis, self._seg_half, self.contact.points)
        bound = np.minimum(seg.min(axis=1) + 2.0 * margin, self.reach + margin)
        seg -= self._seg_radius[None]  # now the lower bounds
        point, column = np.nonzero(seg <= bound[:, None])
        # Second pass on the survivors with exact distances.
        geoms = np.take(hand.geom_ids, column)
        points = np.take(self.contact.points, point, axis=0)
        dist, grad = pair_signed_distance(hand.model, data, geoms, points)
        if point.size:
            # np.nonzero lists the pairs point-major: each point's best is a segmented min.
            starts = np.flatnonzero(np.concatenate([[True], point[1:] != point[:-1]]))
            best = np.repeat(np.minimum.reduceat(dist, starts), np.diff(np.append(starts, point.size)))
            keep = dist <= np.minimum(best + 2.0 * margin, np.take(self.reach, point) + margin)
        else:
            keep = np.zeros(0, dtype=bool)
        candidates = _CandidatePairs(
            point=point[keep], column=column[keep],
            reference_pos=data.geom_xpos[hand.geom_ids].copy(),
            reference_mat=data.geom_xmat[hand.geom_ids].reshape(-1, 3, 3).copy())
        candidates.pairs = GeomPairs(hand.model, geoms[keep], points[keep])
        self._segment_points(candidates)
        return candidates, np.column_stack([dist[keep], grad[keep]])

    def _compiled_pairs(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``kernels.candidate_pairs`` at this configuration: point (K,), column (K,), values (K, 4)."""
        hand = self.hand
        return kernels.candidate_pairs(
            data.geom_xpos, data.geom_xmat, hand.geom_ids, self._geom_types, self._geom_sizes,
            self._seg_axis, self._seg_half, self._seg_radius, *self._clusters, self.contact.points,
            self.reach, self.margin)

    @staticmethod
    def _segment_points(candidates: "_CandidatePairs") -> None:
        """Start (one per point) and point segment (one per pair) of point-major pairs."""
        new_point = (np.concatenate([[True], candidates.point[1:] != candidates.point[:-1]])
                     if candidates.point.size else np.zeros(0, bool))
        candidates.segment_start = np.flatnonzero(new_point)
        candidates.segment_id = np.cumsum(new_point) - 1

    def _geometry(self, configuration) -> dict[str, Any]:
        """What the contact term needs at this configuration apart from frozen gates: the
        nearest parts, the true gates, the attractive rows and the true L_grasp. Computed
        once per configuration; the LM loop evaluates every point under two sets of gates
        (those of the previous point, then its own after refreezing)."""
        key = configuration.data.qpos.tobytes()
        if self._nearest_key != key:
            self._nearest_value = self._terms(*self.nearest(configuration.data))
            self._nearest_key = key
        return self._nearest_value

    def _terms(self, index, dist, column, grad) -> dict[str, Any]:
        """The geometry dict of :meth:`_geometry` from the nearest parts (:meth:`nearest`)."""
        params = self.params
        attractive = np.take(self.contact.attractive, index)
        d_a, d_r = self.hand.attract_distance_m, params.repulse_distance_m
        tol = params.attract_tolerance_m
        d_park = d_a - tol
        if kernels.AVAILABLE:
            # The same terms in one compiled pass (the sums of squares in point order).
            true_gate, pulling, attract, reached, attract_sq, push_sq = kernels.contact_terms(
                index, dist, grad, self.contact.attractive, self.contact.normals, params.tau_n,
                params.gate_band_cos, params.repulse_line_radius_m, d_r, d_a, tol)
            parked = self.n_attractive - reached
            return {
                "index": index, "dist": dist, "column": column, "grad": grad, "repulsive": ~attractive,
                "true_gate": true_gate, "pulling": pulling, "attract": attract, "reached": int(reached),
                "constant": float(self.sqrt_w_a**2 * parked * d_park**2),
                "true_value": float(self.sqrt_w_a**2 * (attract_sq + parked * d_park**2) + self.sqrt_w_r**2 * push_sq)}
        true_gate = self._gates(index, dist, grad, attractive)
        reached = attractive & (dist < d_a)
        # A point touched within the tolerance band [0, tol] is satisfied (no row).
        satisfied = reached & (dist >= 0.0) & (dist <= tol)
        pulling = np.flatnonzero(reached & ~satisfied)
        # Attractive residual: SDF - tol above the band, SDF below zero (inside the part).
        pulled = np.take(dist, pulling)
        attract = pulled - clip_values(pulled, 0.0, tol)
        # Attractive points farther than d_a (or out of every part's reach) add
        # w_a (d_a - tol)^2, the residual's value at d_a, so L does not jump there.
        parked = self.n_attractive - int(np.count_nonzero(reached))
        repulsive = ~attractive
        true_push = repulsive & (true_gate > 0.0)
        true_value = float(self.sqrt_w_a**2 * (np.sum(attract ** 2) + parked * d_park**2)
                           + self.sqrt_w_r**2 * np.sum((true_gate[true_push] * (d_r - dist[true_push])) ** 2))
        return {
            "index": index, "dist": dist, "column": column, "grad": grad, "repulsive": repulsive,
            "true_gate": true_gate, "pulling": pulling, "attract": attract,
            "reached": int(np.count_nonzero(reached)),
            "constant": float(self.sqrt_w_a**2 * parked * d_park**2), "true_value": true_value}

    def _evaluate(self, configuration):
        geometry = self._geometry(configuration)
        index, dist, pulling = geometry["index"], geometry["dist"], geometry["pulling"]
        gate = geometry["true_gate"] if self._frozen is None else np.take(self._frozen, index)
        if kernels.AVAILABLE:
            sel, error, sign = kernels.contact_residuals(
                pulling, geometry["attract"], gate, geometry["repulsive"], dist, self.sqrt_w_a, self.sqrt_w_r,
                self.params.repulse_distance_m)
            return {"error": error, "constant": geometry["constant"], "reached": geometry["reached"],
                    "true_value": geometry["true_value"], "index": index, "dist": dist,
                    "column": geometry["column"], "grad": geometry["grad"], "selected": sel,
                    "n_attractive": pulling.size, "sign": sign}
        pushing = np.flatnonzero(geometry["repulsive"] & (gate > 0.0))
        sel = np.concatenate([pulling, pushing])
        scale = np.concatenate([np.full(pulling.size, self.sqrt_w_a), self.sqrt_w_r * gate[pushing]])
        value = np.concatenate([geometry["attract"], self.params.repulse_distance_m - dist[pushing]])
        error = scale * value
        return {"error": error, "constant": geometry["constant"], "reached": geometry["reached"],
                "true_value": geometry["true_value"], "index": index, "dist": dist,
                "column": geometry["column"], "grad": geometry["grad"], "selected": sel,
                "n_attractive": pulling.size,
                # attractive: d(sqrt(w) SDF)/dq = -sqrt(w) g.J; repulsive: +sqrt(w) s g.J
                "sign": np.concatenate([-scale[:pulling.size], scale[pulling.size:]])}

    def _gates(self, index, dist, grad, attractive=None):
        """Repulsive gate s (P,) in [0, 1] of the points ``index`` (0 for attractive ones)."""
        params = self.params
        if attractive is None:
            attractive = np.take(self.contact.attractive, index)
        normals = np.take(self.contact.normals, index, axis=0)
        cos = np.abs(np.einsum("pi,pi->p", grad, normals))
        off_line = np.abs(dist) * np.sqrt(clip_values(1.0 - cos * cos, 0.0, 1.0))
        radius = params.repulse_line_radius_m
        s_cos = clip_values((cos - params.tau_n) / params.gate_band_cos, 0.0, 1.0)
        s_line = clip_values((radius - off_line) / (0.25 * radius), 0.0, 1.0)
        inside = dist < params.repulse_distance_m
        return np.where(~attractive & inside, s_cos * s_line, 0.0)

    def freeze(self, configuration):
        self.unfreeze()
        geometry = self._geometry(configuration)
        frozen = np.zeros(len(self.contact.points))
        frozen[geometry["index"]] = geometry["true_gate"]
        self._frozen = frozen
        self._new_gates()

    def unfreeze(self):
        if self._frozen is not None:
            self._frozen = None
            self._new_gates()

    def value(self, configuration: mink.Configuration) -> float:
        state = self.state(configuration)
        return float(state["error"] @ state["error"] + state["constant"])

    def _jacobian(self, configuration, state):
        # The rows g . J_p of the selected points and of those PenetrationLimit bounds
        # (within the penetration margin) come from one pass over their union.
        sel = state["selected"]
        margin = self.params.penetration_margin_m
        if kernels.AVAILABLE:
            kinematics = self.kinematics
            selected_rows, near_rows = kernels.contact_rows(
                kinematics._jac_pos, kinematics._jac_rot, kinematics._row_of_body, configuration.data.xpos,
                self.hand.geom_body, state["column"], self.contact.points, state["index"], state["grad"],
                state["dist"], sel, state["sign"], margin)
            state["near_rows"] = (margin, near_rows)
            return selected_rows
        near_mask = state["dist"] < margin
        # The sorted union and each member's row in it, by mask and running count
        # (np.union1d sorts and hashes: several times the cost here).
        in_union = near_mask.copy()
        in_union[sel] = True
        union = np.flatnonzero(in_union)
        row_of = np.cumsum(in_union) - 1
        rows = self.kinematics.projected_rows(
            configuration.data, self.hand.geom_body[state["column"][union]],
            self.contact.points[state["index"][union]], state["grad"][union])
        state["near_rows"] = (margin, rows[row_of[near_mask]])
        return state["sign"][:, None] * rows[row_of[sel]]

    def l_grasp(self, configuration: mink.Configuration) -> float:
        """The paper's L_grasp at this configuration (the contact terms only)."""
        return self.value(configuration)

    def attractive_reached(self, configuration: mink.Configuration) -> int:
        """Attractive points within the attraction distance of a hand part at this
        configuration: the points L_grasp can pull. Where none is, the term's attraction is
        its constant and only repulsion can change L_grasp."""
        return int(self.state(configuration)["reached"])


class SurfaceInsideTask(ContactTask):
    """The object surface inside the hand: ``sqrt(lambda_i) * SDF_k(p)`` for every
    surface point p (the guard points of ``contact.surface_guard_points``, or the
    contact-map points of either label) inside its nearest part k (SDF_k(p) < 0).

    The counterpart of :class:`PenetrationTask` (hand samples inside the object): the
    hand's samples are about 1.4 cm apart, so a thin wall can cut through a finger or the
    palm between them with the hand samples barely inside, while the wall's surface points
    lie up to ~15 mm deep in the part. Its state also keeps the points within
    ``reach_m`` of a part, which :class:`PenetrationLimit` turns into QP inequalities.
    Jacobian: ``-sqrt(lambda_i) g . J_p``, the contact term's rows (the part moves, p stays).

    Args:
        reach_m: points farther than this from every part are skipped, metres; None: the
            contact term's reach of each point's label.
    """

    def __init__(self, hand: HandGeometry, kinematics: Kinematics, contact: ContactPoints,
                 params: OptimizeParams, reach_m: float | None = None):
        super().__init__(hand, kinematics, contact, params, reach_m=reach_m)
        self.sqrt_w_i = float(np.sqrt(params.lambda_i))

    def _terms(self, index, dist, column, grad) -> dict[str, Any]:
        # No gates or attraction here: the nearest parts are all this term needs.
        return {"index": index, "dist": dist, "column": column, "grad": grad}

    def _evaluate(self, configuration):
        geometry = self._geometry(configuration)
        dist = geometry["dist"]
        inside = np.flatnonzero(dist < 0.0)
        return {"error": self.sqrt_w_i * dist[inside], "constant": 0.0, "index": geometry["index"],
                "dist": dist, "column": geometry["column"], "grad": geometry["grad"], "selected": inside,
                "n_attractive": 0, "reached": 0, "sign": np.full(inside.size, -self.sqrt_w_i)}

    def freeze(self, configuration):
        del configuration  # no activation gates: the term is smooth where it is on

    def unfreeze(self):
        pass


# --------------------------------------------------------------------------------------
# Thumb term


class ThumbContactTask(_ResidualTask):
    """``sqrt(lambda_t) * SDF_object(p_thumb)``: keeps the card's thumb point on the surface
    (with ``attract_tolerance_m`` = t: ``SDF - clip(SDF, 0, t)``, zero within t above it,
    the same contact band as the attractive points).

    Active while |SDF_object(p_thumb)| is below the hand's attraction distance, as in the
    authors' code. Jacobian: ``sqrt(lambda_t) * grad SDF_object . J_thumb``.
    """

    def __init__(self, hand: HandGeometry, kinematics: Kinematics, object_sdf: SignedDistanceField,
                 params: OptimizeParams):
        super().__init__(kinematics)
        self.hand = hand
        self.object_sdf = object_sdf
        self.sqrt_w = np.sqrt(params.lambda_t)
        self.body = int(hand.model.site_bodyid[hand.thumb_site_id])
        self.tolerance = params.attract_tolerance_m
        self._frozen: bool | None = None
        self.exact_sdf = True
        self._query_key: bytes | None = None
        self._query_value: tuple[np.ndarray, np.ndarray] | None = None

    def _evaluate(self, configuration):
        point = configuration.data.site_xpos[self.hand.thumb_site_id][None].copy()
        if not object_near(self.object_sdf, point)[0] and not self._frozen:
            return {"error": np.zeros(0), "point": point[:0], "grad": np.zeros((0, 3))}
        # One SDF query per configuration, whatever the activation (refreezing re-evaluates);
        # a penetration task on the same kinematics and object answers it with its samples.
        key = point.tobytes() + bytes([self.exact_sdf])
        if key != self._query_key:
            shared = self.kinematics.shared.get(PenetrationTask.SHARED_KEY)
            answer = None
            if (shared is not None and shared.object_sdf is self.object_sdf
                    and shared.exact_sdf == self.exact_sdf
                    and shared.hand.thumb_site_id == self.hand.thumb_site_id):
                answer = shared.object_queries(configuration)["thumb"]
            self._query_value = answer or object_query(self.object_sdf, point, self.exact_sdf)
            self._query_key = key
        dist, grad = self._query_value
        # One point: plain floats (numpy's per-call cost would dominate), the same arithmetic.
        # Within the attraction tolerance band [0, tol] above the surface the thumb touches.
        d = float(dist[0])
        residual = d - min(max(d, 0.0), self.tolerance)
        true_active = abs(d) < self.hand.attract_distance_m
        active = true_active if self._frozen is None else self._frozen
        count = 1 if active else 0
        return {"error": np.full(count, self.sqrt_w * residual), "point": point[:count], "grad": grad[:count],
                "true_value": float(self.sqrt_w**2 * residual**2) if true_active else 0.0}

    def freeze(self, configuration):
        self.unfreeze()
        self._frozen = bool(self.state(configuration)["error"].size)
        self._new_gates()

    def unfreeze(self):
        if self._frozen is not None:
            self._frozen = None
            self._new_gates()

    def _jacobian(self, configuration, state):
        bodies = np.full(len(state["point"]), self.body)
        return self.sqrt_w * self.kinematics.projected_rows(configuration.data, bodies, state["point"],
                                                            state["grad"])


# --------------------------------------------------------------------------------------
# Intersection terms


class PenetrationTask(_ResidualTask):
    """Hand-object intersection: ``sqrt(lambda_i) * SDF_object(s)`` for every hand surface
    sample s inside the object (SDF < 0), and ``sqrt(lambda_i) * (SDF_object(a) - r)`` for
    every axis probe a of a capsule or sphere of radius r that lies within r of the object
    (``HandGeometry.probe_*``): the depth of the swept ball around a. Jacobian:
    ``sqrt(lambda_i) grad SDF . J_s`` (J_a for a probe).

    Its state also keeps the samples and probes near the surface, which
    :class:`PenetrationLimit` turns into QP inequalities. Probe indices follow the S
    samples' (S + probe index).
    """

    SHARED_KEY = "penetration"
    """Under this key in ``Kinematics.shared`` the task offers :meth:`object_queries`."""

    def __init__(self, hand: HandGeometry, kinematics: Kinematics, object_sdf: SignedDistanceField,
                 params: OptimizeParams):
        super().__init__(kinematics)
        self.hand = hand
        self.object_sdf = object_sdf
        self.sqrt_w = np.sqrt(params.lambda_i)
        self.margin = max(params.penetration_margin_m, 0.0)
        self.reach = self.margin + 0.002
        """Metres: samples and probes are queried where their distance may be below this,
        the margin plus 2 mm of slack for the grid's error against the exact distance."""
        self.cell_floor = self.reach + 1e-9
        """Metres: a sample whose grid cell's least node distance (``ObjectSDF.cell_minima``)
        exceeds this cannot be within reach (a grid distance is at least that least node, up
        to the interpolation's rounding) and is not queried."""
        self.exact_sdf = True
        self._queries_key: bytes | None = None
        self._queries: dict[str, Any] | None = None
        self._point_body = np.concatenate([hand.geom_body[hand.sample_geom],
                                           hand.geom_body[hand.probe_geom]]).astype(np.int64)
        kinematics.shared.setdefault(self.SHARED_KEY, self)

    def object_queries(self, configuration: mink.Configuration) -> dict[str, Any]:
        """The object SDF at this configuration's hand samples near the object and at the
        thumb point, from one query (cached per configuration and SDF mode).

        Returns:
            dict with ``samples_idx`` (S,), ``samples`` (S, 3), ``dist`` (S,), ``grad``
            (S, 3) for the samples that can be within the margin, and ``thumb``: the
            thumb point's (dist (1,), grad (1, 3)), or None when it lies off the grid.
        """
        key = configuration.data.qpos.tobytes() + bytes([self.exact_sdf])
        if key == self._queries_key:
            return self._queries
        data = configuration.data
        compiled = self._compiled_queries(data) if kernels.AVAILABLE else None
        self._queries = compiled or self._with_probes(data, self._sample_queries(data))
        self._queries_key = key
        return self._queries

    def _sample_queries(self, data: mujoco.MjData) -> dict[str, Any]:
        """:meth:`object_queries` for the surface samples and the thumb, numpy code."""
        hand = self.hand
        sdf = self.object_sdf
        # A geom whose bounding sphere is clear of the object (centre SDF > radius + margin)
        # has no sample within the margin: skip its samples (the SDF is 1-Lipschitz).
        centres = data.geom_xpos[hand.geom_ids]
        reach = hand.bound_radius + self.reach
        candidate = object_near(sdf, centres)
        centre_dist, _ = object_query(sdf, centres[candidate], self.exact_sdf, in_grid=True)
        close = np.zeros(len(centres), dtype=bool)
        close[np.flatnonzero(candidate)] = centre_dist < reach[candidate]
        # A large part (a palm) reaches the object from a centre off the grid; the grid's
        # box holds the object, so the centre's distance to it bounds its SDF from below.
        box_distance = getattr(sdf, "grid_box_distance", None)
        if box_distance is not None and not candidate.all():
            off = np.flatnonzero(~candidate)
            close[off] = box_distance(centres[off]) < reach[off]
        samples_idx = np.flatnonzero(close[hand.sample_geom])
        samples = hand.sample_world(data, samples_idx)
        keep = object_near(sdf, samples)
        lower_bound = getattr(sdf, "grid_lower_bound", None)
        if lower_bound is not None and keep.any():
            inside = np.flatnonzero(keep)
            keep[inside] = lower_bound(samples[inside]) <= self.cell_floor
        samples_idx, samples = samples_idx[keep], samples[keep]
        thumb = data.site_xpos[hand.thumb_site_id][None]
        thumb_near = bool(object_near(sdf, thumb)[0])
        # Every point's answer depends on that point alone, so the thumb rides along.
        points = np.concatenate([samples, thumb]) if thumb_near else samples
        dist, grad = object_query(sdf, points, self.exact_sdf, in_grid=True)
        count = len(samples)
        return {"samples_idx": samples_idx, "samples": samples, "dist": dist[:count], "grad": grad[:count],
                "thumb": (dist[count:], grad[count:]) if thumb_near else None}

    def _with_probes(self, data: mujoco.MjData, queries: dict[str, Any]) -> dict[str, Any]:
        """``queries`` with the axis probes within the margin appended (their distance
        less the radius).

        Where the SDF has an exact query and ``exact_sdf`` is set, a probe is asked exactly
        when its ball lies within the grid's exact band of the object (grid distance less
        radius below ``exact_band_cells`` cells), as a surface sample is when it lies
        within that band itself: the probe's own distance is a radius larger, outside the
        band, where the grid alone would answer. The depth and the penalty therefore come
        from exact distances; the rows of the balls farther out (up to the margin) keep the
        grid's, which differ from the exact ones by 0.3 mm at the 99th percentile (1.1 mm
        at most, human20's probes on the mug and the bottle), far less than the band.
        """
        hand = self.hand
        if len(hand.probe_geom) == 0:
            return queries
        sdf = self.object_sdf
        reach = self.reach
        probes = hand.probe_world(data)
        index = np.flatnonzero(object_near(sdf, probes))
        dist, grad = object_query(sdf, probes[index], exact=False, in_grid=True)
        dist = dist - hand.probe_radius[index]
        keep = dist < reach
        index, dist, grad = index[keep], dist[keep], grad[keep]
        exact = getattr(sdf, "exact", None) if self.exact_sdf else None
        band = getattr(sdf, "exact_band_cells", 0.0) * getattr(sdf, "spacing", 0.0)
        ask = np.flatnonzero(dist < band) if exact is not None else np.zeros(0, dtype=int)
        if ask.size:
            exact_dist, _, direction = exact.query(probes[index[ask]])
            dist[ask] = np.asarray(exact_dist) - hand.probe_radius[index[ask]]
            grad[ask] = np.asarray(direction)
        keep = dist < reach
        index = index[keep]
        return {**queries,
                "samples_idx": np.concatenate([queries["samples_idx"], len(hand.sample_geom) + index]),
                "samples": np.concatenate([queries["samples"], probes[index]]),
                "dist": np.concatenate([queries["dist"], dist[keep]]),
                "grad": np.concatenate([queries["grad"], grad[keep]])}

    def _compiled_queries(self, data: mujoco.MjData) -> dict[str, Any] | None:
        """:meth:`object_queries` with its grid part in one compiled pass
        (:func:`pipeline.kernels.hand_object_queries`), the axis probes included, and its
        exact part in one mesh query, for an ``ObjectSDF``; None where the general path
        must answer (another SDF, a geom centre within the exact band)."""
        sdf = self.object_sdf
        grid_arrays = getattr(sdf, "grid_arrays", None)
        if grid_arrays is None:
            return None
        hand = self.hand
        table, shape, origin, spacing, band = grid_arrays(self.exact_sdf)
        view = hand.compiled_view()  # starts, counts and local samples in geom order
        thumb = data.site_xpos[hand.thumb_site_id]
        reach = self.reach
        exact_centres, samples_idx, samples, probes_idx, probes, thumb_near, values, flags = \
            kernels.hand_object_queries(data.geom_xpos, data.geom_xmat, view[0], view[3], reach, view[6], view[7],
                                        view[8], *hand.compiled_probes, thumb, table, shape, origin, spacing, band,
                                        sdf.cell_minima(), self.cell_floor)
        if exact_centres:
            return None
        count, probe_end = len(samples), len(samples) + len(probes)
        points = np.concatenate([samples, probes, thumb[None]] if thumb_near else [samples, probes])
        offset = np.zeros(len(points))
        offset[count:probe_end] = hand.probe_radius[probes_idx]
        dist, grad = sdf.finish_grid_query(points, values, flags, offset)
        # A probe is kept while its ball lies within reach (as in _with_probes).
        keep = np.flatnonzero(dist[count:probe_end] < reach)
        return {"samples_idx": np.concatenate([samples_idx, len(hand.sample_geom) + probes_idx[keep]]),
                "samples": np.concatenate([samples, probes[keep]]),
                "dist": np.concatenate([dist[:count], dist[count + keep]]),
                "grad": np.concatenate([grad[:count], grad[count + keep]]),
                "thumb": (dist[probe_end:], grad[probe_end:]) if thumb_near else None}

    def _evaluate(self, configuration):
        queries = self.object_queries(configuration)
        samples_idx, samples = queries["samples_idx"], queries["samples"]
        dist, grad = queries["dist"], queries["grad"]
        if kernels.AVAILABLE:
            near_points, near_dist, near_grad, near_bodies, inside_of_near, depth = kernels.penetration_terms(
                samples_idx, samples, dist, grad, self._point_body, self.margin)
            return {"error": self.sqrt_w * near_dist[inside_of_near], "points": near_points[inside_of_near],
                    "grad": near_grad[inside_of_near], "bodies": near_bodies[inside_of_near],
                    "near_points": near_points, "near_dist": near_dist, "near_grad": near_grad,
                    "near_bodies": near_bodies, "inside_of_near": inside_of_near, "depth": depth}
        near = dist < self.margin
        inside = dist < 0.0
        return {"error": self.sqrt_w * dist[inside], "points": samples[inside], "grad": grad[inside],
                "bodies": self._point_body[samples_idx[inside]],
                "near_points": samples[near], "near_dist": dist[near], "near_grad": grad[near],
                "near_bodies": self._point_body[samples_idx[near]],
                # margin >= 0, so the samples inside are among the near ones
                "inside_of_near": np.flatnonzero(inside[near]),
                "depth": float(-dist.min(initial=0.0))}

    def near_rows(self, configuration: mink.Configuration, state: dict[str, Any]) -> np.ndarray:
        """(K, nv) rows ``grad SDF . J_s`` of the samples within the margin (cached in the
        state): the limit's rows, and the task's Jacobian for the samples inside."""
        if "near_rows" not in state:
            self.kinematics.update(configuration.data)
            state["near_rows"] = self.kinematics.projected_rows(
                configuration.data, state["near_bodies"], state["near_points"], state["near_grad"])
        return state["near_rows"]

    def _jacobian(self, configuration, state):
        return self.sqrt_w * self.near_rows(configuration, state)[state["inside_of_near"]]


class PenetrationLimit(mink.Limit):
    """Hand-object non-penetration as linearized QP inequalities.

    For every hand sample s within ``penetration_margin_m`` of the object:
    ``SDF(s) + grad SDF . J_s dq >= -allowance``; for every object-surface point p of
    ``contact`` (the guard points' :class:`SurfaceInsideTask`, or the contact term) that
    its state holds within that margin of its nearest part k:
    ``SDF_k(p) - g . J_p dq >= -allowance``. Together they bound the penetration of the
    linearized step in both directions (hand samples into the object, object surface into
    the parts between samples). The penalty task alone trades penetration against
    attraction; this limit makes the bound hard, as mink's CollisionAvoidanceLimit does for
    geom pairs.
    """

    def __init__(self, penetration: PenetrationTask, contact: ContactTask, params: OptimizeParams,
                 step_bound: np.ndarray | None = None):
        self.penetration = penetration
        self.contact = contact
        self.allowance = params.penetration_allowance_m
        self.margin = params.penetration_margin_m
        self.bound = max(params.max_penetration_m, params.penetration_allowance_m)
        self.step_bound = None if step_bound is None else np.asarray(step_bound, dtype=float)
        """(nv,) box |dq_i| <= step_bound_i that the QP also holds (:class:`StepLimit`), or
        None. A row that no step inside the box can violate is left out: it cannot change
        the QP's solution, and most rows of points near the margin are such rows."""

    def compute_qp_inequalities(self, configuration: mink.Configuration, dt: float) -> mink.Constraint:
        del dt  # a position-level limit
        kinematics = self.penetration.kinematics
        kinematics.update(configuration.data)
        data = configuration.data
        hand_state = self.penetration.state(configuration)
        contact_state = self.contact.state(configuration)
        near = contact_state["dist"] < self.margin
        rows_hand = self.penetration.near_rows(configuration, hand_state)
        # The contact task's Jacobian pass computed these rows too when its margin is ours.
        margin, rows_object = contact_state.get("near_rows", (None, None))
        if margin != self.margin:
            rows_object = kinematics.projected_rows(
                data, self.contact.hand.geom_body[contact_state["column"][near]],
                self.contact.contact.points[contact_state["index"][near]], contact_state["grad"][near])
        if len(rows_hand) + len(rows_object) == 0:
            return mink.Constraint()
        # A point between the allowance and the acceptance bound deep may not go deeper
        # (h = 0): without a row the step pushed it past the bound and was refused, which
        # was how most refused steps ended (bench_optimize.md). Points deeper than the
        # bound get no row: deep inside, the object's field has opposing gradients across
        # its medial axis and rows there would freeze the step; the penalty task pulls
        # them out. dq = 0 stays feasible (h >= 0).
        if kernels.AVAILABLE:
            G, h = kernels.penetration_rows(
                rows_hand, hand_state["near_dist"], rows_object, contact_state["dist"], self.margin, self.bound,
                self.allowance, np.zeros(0) if self.step_bound is None else self.step_bound)
            return mink.Constraint(G=G, h=h) if len(h) else mink.Constraint()
        G = np.concatenate([-rows_hand, rows_object])
        dist = np.concatenate([hand_state["near_dist"], contact_state["dist"][near]])
        keep = dist >= -self.bound
        h = np.maximum(dist + self.allowance, 0.0)
        if self.step_bound is not None:
            # max over the box of G dq is |G| @ step_bound: rows with h above it (with a
            # relative slack for rounding) hold for every step the box allows.
            keep &= h <= 1.001 * (np.abs(G) @ self.step_bound)
        if not keep.any():
            return mink.Constraint()
        return mink.Constraint(G=G[keep], h=h[keep])


def self_collision_pairs(hand: HandGeometry, data: mujoco.MjData):
    """Surface samples of one finger against parts of other fingers, culled by bounds.

    Geom pairs whose bounding spheres are apart are skipped first; then each sample of a
    remaining pair is tested against the other geom's bounding sphere.

    Returns:
        None if no pair is within reach, else (sample (P,), column (P,), dist (P,),
        grad (P, 3)): sample index, geom column, signed distance of the sample to that
        part and the part's outward gradient there.
    """
    if kernels.AVAILABLE:
        sample, column, values = kernels.self_collision_pairs(data.geom_xpos, data.geom_xmat, *hand.compiled_view())
        return (sample, column, values[:, 0], values[:, 1:]) if sample.size else None
    centres = data.geom_xpos[hand.geom_ids]
    finger = hand.geom_finger
    apart = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
    close = ((apart < hand.bound_radius[:, None] + hand.bound_radius[None])
             & (finger[:, None] >= 0) & (finger[None, :] >= 0) & (finger[:, None] != finger[None, :])
             & ~hand.self_pairs_excluded)
    own, other = np.nonzero(close)
    if own.size == 0:
        return None
    starts, counts = _geom_runs(hand.sample_geom, len(hand.geom_ids))
    # Samples are stored geom by geom, so the samples of geom g are starts[g] + range(counts[g]):
    # the concatenated ranges are a running count restarted at every pair.
    repeats = counts[own]
    first = np.cumsum(repeats) - repeats
    sample = np.arange(repeats.sum()) + np.repeat(starts[own] - first, repeats)
    column = np.repeat(other, repeats)
    points = hand.sample_world(data, sample)
    inside_bound = np.linalg.norm(points - centres[column], axis=1) < hand.bound_radius[column]
    sample, column, points = sample[inside_bound], column[inside_bound], points[inside_bound]
    if sample.size == 0:
        return None
    dist, grad = pair_signed_distance(hand.model, data, hand.geom_ids[column], points)
    return sample, column, dist, grad


class SelfCollisionTask(_ResidualTask):
    """Hand self-intersection between fingers: ``sqrt(lambda_self) * SDF_part(s)`` for a
    sample s of one finger inside a part of another finger. Pairs that overlap in the open
    hand are structural and left out. Jacobian:
    ``sqrt(lambda_self) * g . (J_s(finger of s) - J_s(body of the part))``."""

    def __init__(self, hand: HandGeometry, kinematics: Kinematics, params: OptimizeParams):
        super().__init__(kinematics)
        self.hand = hand
        self.sqrt_w = np.sqrt(params.lambda_self)

    def _evaluate(self, configuration):
        pairs = self_collision_pairs(self.hand, configuration.data)
        if pairs is None:
            return {"error": np.zeros(0), "sample": np.zeros(0, dtype=int),
                    "column": np.zeros(0, dtype=int), "grad": np.zeros((0, 3))}
        sample, column, dist, grad = pairs
        hit = dist < 0.0
        return {"error": self.sqrt_w * dist[hit], "sample": sample[hit], "column": column[hit],
                "grad": grad[hit]}

    def _jacobian(self, configuration, state):
        data = configuration.data
        hand = self.hand
        points = hand.sample_world(data, state["sample"])
        own = hand.geom_body[hand.sample_geom[state["sample"]]]
        other = hand.geom_body[state["column"]]
        count = len(points)
        both = self.kinematics.projected_rows(data, np.concatenate([own, other]), np.concatenate([points, points]),
                                              np.concatenate([state["grad"], state["grad"]]))
        return self.sqrt_w * (both[:count] - both[count:])


class PalmPositionTask(_ResidualTask):
    """``sqrt(weight) * (x_palm - target)``: holds the palm body's origin at a target
    (world frame, metres); not a term of L. ``pipeline.recovery.equivalent_pose`` adds it
    to the optimizer's tasks to move the palm off a demonstration while the other tasks
    keep the map satisfied. Jacobian: the body's translational Jacobian (3, nv).

    Args:
        kinematics: the problem's shared kinematics cache.
        body: MuJoCo id of the palm body.
        target: (3,) the position to hold, metres.
        weight: the residual's weight (1 / m^2).
    """

    def __init__(self, kinematics: Kinematics, body: int, target: np.ndarray, weight: float):
        super().__init__(kinematics)
        self.body = int(body)
        self.target = np.asarray(target, dtype=float).copy()
        self.sqrt_w = np.sqrt(weight)

    def _evaluate(self, configuration):
        return {"error": self.sqrt_w * (configuration.data.xpos[self.body] - self.target)}

    def _jacobian(self, configuration, state):
        jacp = np.zeros((3, configuration.model.nv))
        mujoco.mj_jacBody(configuration.model, configuration.data, jacp, None, self.body)
        return self.sqrt_w * jacp


class StepLimit(mink.Limit):
    """A box on the step: |dq_i| <= bound_i (a trust region for the linearized limits).

    The non-penetration rows are linearizations at the current q and only cover points
    within the margin; bounding the step keeps every hand point's motion per iteration
    below that margin, so no part jumps into the object between iterations.

    Args:
        model: the hand model with its palm free joint first.
        palm_translation_m: bound of the palm's translation per step, metres.
        palm_rotation_rad: bound of each palm rotation component per step, radians.
        joint_rad: bound of each joint's change per step, radians (metres for slides).
    """

    def __init__(self, model: mujoco.MjModel, palm_translation_m: float, palm_rotation_rad: float,
                 joint_rad: float):
        bound = np.full(model.nv, joint_rad)
        free = np.flatnonzero(model.jnt_type == mujoco.mjtJoint.mjJNT_FREE)
        for joint in free:
            adr = model.jnt_dofadr[joint]
            bound[adr:adr + 3] = palm_translation_m
            bound[adr + 3:adr + 6] = palm_rotation_rad
        self.bound = bound
        """(nv,) the box's half-widths."""
        eye = np.eye(model.nv)
        self._constraint = mink.Constraint(G=np.vstack([eye, -eye]), h=np.concatenate([bound, bound]))

    def compute_qp_inequalities(self, configuration: mink.Configuration, dt: float) -> mink.Constraint:
        del configuration, dt  # the same box every step
        return self._constraint
