"""Signed distances from points to the primitive collision geoms of a hand, in world frame.

Every hand part is a MuJoCo primitive (sphere, capsule, box, ellipsoid, cylinder), so the
signed distance of a point to a part and its outward gradient have closed forms. They are
evaluated for N points against G geoms at once: the points are moved into every geom's
frame with one ``einsum`` and each primitive type is handled on its own column block.

Sign convention (MuJoCo's): positive outside, negative inside; gradients point outward and
have unit length. Sphere, capsule, box and cylinder distances are exact; the ellipsoid uses
the first-order approximation ``f / |grad f|`` of its implicit function, which is exact on the
surface and within a few per cent of the true distance near it.

The derivative of a part's signed distance at a fixed world point ``p`` with respect to the
joint velocities is ``-grad . J_p``, where ``J_p`` is the translational Jacobian (from
``mujoco.mj_jac``) of the part's body point that coincides with ``p``; see
:func:`point_jacobians`.
"""

from __future__ import annotations

import mujoco
import numpy as np

from pipeline import kernels
from pipeline.errors import InputError, name_list

SPHERE = int(mujoco.mjtGeom.mjGEOM_SPHERE)
CAPSULE = int(mujoco.mjtGeom.mjGEOM_CAPSULE)
ELLIPSOID = int(mujoco.mjtGeom.mjGEOM_ELLIPSOID)
CYLINDER = int(mujoco.mjtGeom.mjGEOM_CYLINDER)
BOX = int(mujoco.mjtGeom.mjGEOM_BOX)
PRIMITIVE_TYPES = {SPHERE: "sphere", CAPSULE: "capsule", ELLIPSOID: "ellipsoid",
                   CYLINDER: "cylinder", BOX: "box"}

# np.clip's Python wrapper costs several times the arithmetic for the arrays clipped per
# optimizer iteration; the ufunc underneath is the same operation.
clip_values = getattr(getattr(np, "_core", np).umath, "clip", np.clip)

# Below this length (metres) a direction is undefined (a point on a sphere's centre, a
# capsule's axis...); any unit vector is then a valid subgradient, local +z is used.
_TINY = 1e-12


def update_kinematics(model: mujoco.MjModel, data: mujoco.MjData) -> None:
    """Brings geom poses and what ``mj_jac`` reads (``cdof``, ``subtree_com``) up to date."""
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)


def check_primitive_geoms(model: mujoco.MjModel, geom_ids: np.ndarray) -> np.ndarray:
    """Returns ``geom_ids`` as an int array; raises InputError if one is not a primitive.

    Args:
        model: the MuJoCo model.
        geom_ids: (G,) geom indices.

    Raises:
        InputError: a geom index is out of range or names a mesh/plane/hfield geom.
    """
    geom_ids = np.asarray(geom_ids, dtype=int).reshape(-1)
    bad_range = geom_ids[(geom_ids < 0) | (geom_ids >= model.ngeom)]
    if bad_range.size:
        raise InputError(f"geom ids {bad_range.tolist()} are out of range: the model has {model.ngeom} geoms")
    types = model.geom_type[geom_ids]
    bad = [int(g) for g, t in zip(geom_ids, types) if int(t) not in PRIMITIVE_TYPES]
    if bad:
        names = [model.geom(g).name or f"#{g}" for g in bad]
        raise InputError(
            f"geoms {', '.join(names)} are not primitives (type "
            f"{', '.join(mujoco.mjtGeom(int(model.geom_type[g])).name for g in bad)}); hand collision "
            f"geoms must be one of {name_list(PRIMITIVE_TYPES.values())}: replace them in the hand MJCF"
        )
    return geom_ids


def geom_signed_distance(
    model: mujoco.MjModel, data: mujoco.MjData, geom_ids: np.ndarray, points: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Signed distances and outward unit gradients of points against primitive geoms.

    Uses the geom poses in ``data.geom_xpos`` / ``data.geom_xmat``: call
    :func:`update_kinematics` (or ``mujoco.mj_forward``) first.

    Args:
        model: the MuJoCo model.
        data: its data, kinematics up to date.
        geom_ids: (G,) primitive geom indices.
        points: (N, 3) world points, metres.

    Returns:
        dist: (N, G) signed distances, metres (positive outside).
        grad: (N, G, 3) outward unit gradients in world frame.
    """
    geom_ids = check_primitive_geoms(model, geom_ids)
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    rot = data.geom_xmat[geom_ids].reshape(-1, 3, 3)  # (G,3,3) local -> world
    local = np.einsum("gji,ngj->ngi", rot, points[:, None, :] - data.geom_xpos[geom_ids][None])
    dist = np.empty(local.shape[:2])
    grad_local = np.empty(local.shape)
    types = model.geom_type[geom_ids]
    sizes = model.geom_size[geom_ids]
    for geom_type, function in _LOCAL_SDF.items():
        cols = np.flatnonzero(types == geom_type)
        if cols.size:
            dist[:, cols], grad_local[:, cols] = function(local[:, cols], sizes[cols])
    grad = np.einsum("gij,ngj->ngi", rot, grad_local)
    return dist, grad


def pair_signed_distance(
    model: mujoco.MjModel, data: mujoco.MjData, geom_ids: np.ndarray, points: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance of point ``i`` to geom ``geom_ids[i]``, for P (point, geom) pairs.

    The sparse twin of :func:`geom_signed_distance`: the optimizer culls pairs that cannot
    matter (see :func:`geom_bounding_radius`) and evaluates only the rest. A pair list
    evaluated at many configurations is faster as a :class:`GeomPairs`.

    Args:
        model: the MuJoCo model.
        data: its data, kinematics up to date.
        geom_ids: (P,) primitive geom index of every pair (validated by the caller with
            :func:`check_primitive_geoms`; not re-checked here, this runs every iteration).
        points: (P, 3) world points, metres.

    Returns:
        dist: (P,) signed distances, metres.
        grad: (P, 3) outward unit gradients in world frame.
    """
    return GeomPairs(model, geom_ids, points).evaluate(data)


class GeomPairs:
    """P fixed (world point, primitive geom) pairs, evaluated at many configurations.

    With numba (:mod:`pipeline.kernels`) every evaluation is one compiled loop over the
    pairs. Without it the pairs are grouped by geom type once, here, so that every
    evaluation handles each type on one contiguous block (no per-call masks or scatters)
    with the pairwise form of that type's distance. The values are those of
    :func:`geom_signed_distance` for the same point and geom (the same arithmetic, term by
    term; the compiled loop sums the rotations in another order, ~1e-16 apart).

    Args:
        model: the MuJoCo model.
        geom_ids: (P,) primitive geom index of every pair (validated by the caller).
        points: (P, 3) world points, metres (fixed while the geoms move).
    """

    def __init__(self, model: mujoco.MjModel, geom_ids: np.ndarray, points: np.ndarray):
        geom_ids = np.asarray(geom_ids, dtype=int).reshape(-1)
        points = np.asarray(points, dtype=float).reshape(-1, 3)
        types = np.take(model.geom_type, geom_ids)
        self.size = len(geom_ids)
        if kernels.AVAILABLE:
            # One compiled loop over the pairs in the caller's order: no grouping needed.
            self._compiled = (geom_ids, types.astype(np.int64), np.take(model.geom_size, geom_ids, axis=0),
                              np.ascontiguousarray(points))
            return
        self._compiled = None
        present = np.flatnonzero(np.bincount(types, minlength=_MAX_TYPE + 1))
        self._unsort = None
        if len(present) > 1:
            # Rows grouped by type, in the caller's order inside each group; ``_unsort``
            # puts the results back in the caller's order.
            groups = [np.flatnonzero(types == t) for t in present]
            order = np.concatenate(groups)
            self._unsort = np.empty_like(order)
            self._unsort[order] = np.arange(len(order))
            geom_ids, points = np.take(geom_ids, order), np.take(points, order, axis=0)
            bounds = np.cumsum([0] + [len(g) for g in groups])
        else:
            bounds = np.array([0, self.size])
        self._geoms = geom_ids
        self._points = points
        sizes = np.take(model.geom_size, geom_ids, axis=0)
        self._blocks = [(_PAIR_SDF[int(t)], slice(int(lo), int(hi)), sizes[lo:hi])
                        for t, lo, hi in zip(present, bounds[:-1], bounds[1:])]

    def evaluate_values(self, data: mujoco.MjData) -> np.ndarray:
        """(P, 4): distance and gradient of every pair side by side (see :meth:`evaluate`)."""
        if self._compiled is not None:
            return kernels.pair_distances(data.geom_xpos, data.geom_xmat, *self._compiled)
        dist, grad = self.evaluate(data)
        return np.column_stack([dist, grad])

    def evaluate(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """(dist (P,), grad (P, 3)) at the geom poses in ``data`` (kinematics up to date)."""
        if self.size == 0:
            return np.zeros(0), np.zeros((0, 3))
        if self._compiled is not None:
            values = kernels.pair_distances(data.geom_xpos, data.geom_xmat, *self._compiled)
            return values[:, 0], values[:, 1:]
        # np.take: a row gather several times faster than fancy indexing here.
        rot = np.take(data.geom_xmat, self._geoms, axis=0).reshape(-1, 3, 3)
        local = np.einsum("pji,pj->pi", rot, self._points - np.take(data.geom_xpos, self._geoms, axis=0))
        if len(self._blocks) == 1:
            function, _, sizes = self._blocks[0]
            dist, grad_local = function(local, sizes)
        else:
            dist = np.empty(self.size)
            grad_local = np.empty_like(local)
            for function, block, sizes in self._blocks:
                dist[block], grad_local[block] = function(local[block], sizes)
        grad = np.einsum("pij,pj->pi", rot, grad_local)
        if self._unsort is not None:
            dist, grad = np.take(dist, self._unsort), np.take(grad, self._unsort, axis=0)
        return dist, grad


def geom_bounding_radius(model: mujoco.MjModel, geom_ids: np.ndarray) -> np.ndarray:
    """Radius of a sphere about each geom's centre that contains the geom, metres (G,).

    A point farther than ``radius + d`` from a geom's centre is farther than ``d`` from the
    geom, which lets the optimizer skip (point, geom) pairs without evaluating them.
    """
    geom_ids = check_primitive_geoms(model, geom_ids)
    size = model.geom_size[geom_ids]
    types = model.geom_type[geom_ids]
    radius = np.empty(len(geom_ids))
    radius[types == SPHERE] = size[types == SPHERE, 0]
    radius[types == CAPSULE] = size[types == CAPSULE, 0] + size[types == CAPSULE, 1]
    radius[types == CYLINDER] = np.hypot(size[types == CYLINDER, 0], size[types == CYLINDER, 1])
    radius[types == BOX] = np.linalg.norm(size[types == BOX], axis=1)
    radius[types == ELLIPSOID] = size[types == ELLIPSOID].max(axis=1)
    return radius


def geom_segment_bounds(model: mujoco.MjModel, geom_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A segment inside each geom and a capsule around it, for cheap distance bounds.

    For every geom, the segment ``centre + t * axis``, ``|t| <= half_length``, lies inside
    the geom and the capsule of that segment with ``radius`` contains it, so for any point
    ``dist_to_segment - radius <= SDF <= dist_to_segment``.

    Returns:
        axis: (G,) index of the local axis the segment runs along.
        half_length: (G,) metres.
        radius: (G,) metres.
    """
    geom_ids = check_primitive_geoms(model, geom_ids)
    size = model.geom_size[geom_ids]
    types = model.geom_type[geom_ids]
    axis = np.full(len(geom_ids), 2)
    half = np.zeros(len(geom_ids))
    radius = size[:, 0].copy()
    round_ = (types == CAPSULE) | (types == CYLINDER)
    half[round_] = size[round_, 1]
    for kind in (BOX, ELLIPSOID):
        rows = np.flatnonzero(types == kind)
        longest = np.argmax(size[rows, :3], axis=1)
        axis[rows] = longest
        half[rows] = size[rows, longest]
        others = np.where(np.arange(3)[None] == longest[:, None], 0.0, size[rows, :3])
        radius[rows] = (np.linalg.norm(others, axis=1) if kind == BOX else others.max(axis=1))
    return axis, half, radius


def segment_distances(data: mujoco.MjData, geom_ids: np.ndarray, axis: np.ndarray,
                      half_length: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N, G) distances from points to the geoms' inner segments (see geom_segment_bounds)."""
    rot = data.geom_xmat[geom_ids].reshape(-1, 3, 3)
    direction = rot[np.arange(len(geom_ids)), :, axis]  # (G, 3) world axis of each segment
    centres = data.geom_xpos[geom_ids]
    along = points @ direction.T
    along -= np.einsum("gi,gi->g", centres, direction)[None]
    # |p - c|^2 - 2 t along + t^2, in place: this dense (N, G) pass runs at every refresh.
    squared = points @ centres.T
    squared *= -2.0
    squared += np.einsum("ni,ni->n", points, points)[:, None]
    squared += np.einsum("gi,gi->g", centres, centres)[None]
    t = clip_values(along, -half_length[None], half_length[None])
    along *= t
    along *= 2.0
    squared -= along
    t *= t
    squared += t
    return np.sqrt(np.maximum(squared, 0.0, out=squared), out=squared)


def nearest_part(
    model: mujoco.MjModel, data: mujoco.MjData, geom_ids: np.ndarray, points: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The nearest hand part (smallest signed distance) of every point.

    Args:
        model: the MuJoCo model.
        data: its data, kinematics up to date.
        geom_ids: (G,) primitive geom indices (e.g. ``Hand.collision_geom_ids``).
        points: (N, 3) world points, metres.

    Returns:
        dist: (N,) signed distance to the nearest part, metres.
        geom_index: (N,) index into ``geom_ids`` of that part (not a model geom id).
        grad: (N, 3) outward unit gradient of that part's distance at the point.
        closest: (N, 3) the point projected onto that part's surface, ``p - dist * grad``.
    """
    dist_all, grad_all = geom_signed_distance(model, data, geom_ids, points)
    rows = np.arange(dist_all.shape[0])
    index = np.argmin(dist_all, axis=1)
    dist = dist_all[rows, index]
    grad = grad_all[rows, index]
    closest = np.asarray(points, dtype=float).reshape(-1, 3) - dist[:, None] * grad
    return dist, index, grad, closest


def point_jacobians(
    model: mujoco.MjModel, data: mujoco.MjData, body_ids: np.ndarray, points: np.ndarray
) -> np.ndarray:
    """Translational Jacobians of body-fixed points that coincide with ``points`` now.

    Needs :func:`update_kinematics` (``mj_jac`` reads ``cdof`` and ``subtree_com``).

    Args:
        model: the MuJoCo model.
        data: its data, kinematics up to date.
        body_ids: (N,) body of every point.
        points: (N, 3) world points, metres.

    Returns:
        (N, 3, nv) d(point velocity)/d(qvel).
    """
    body_ids = np.asarray(body_ids, dtype=int).reshape(-1)
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    jac = np.empty((len(points), 3, model.nv))
    # mj_jac works one point at a time; points on the same body share nothing useful
    # except the rotational part, so the loop stays over points.
    for i, (body, point) in enumerate(zip(body_ids, points)):
        mujoco.mj_jac(model, data, jac[i], None, point, int(body))
    return jac


def distance_jacobian(
    model: mujoco.MjModel, data: mujoco.MjData, geom_ids: np.ndarray, points: np.ndarray,
    grad: np.ndarray,
) -> np.ndarray:
    """Derivative of each part's signed distance at fixed world points w.r.t. qvel.

    The part moves rigidly with its body; the point stays put, so
    ``d SDF / dq = -grad . J`` with ``J`` the Jacobian of the body point at ``p``.

    Args:
        model: the MuJoCo model.
        data: its data, kinematics up to date.
        geom_ids: (N,) model geom id of the part used for every point.
        points: (N, 3) world points, metres.
        grad: (N, 3) outward unit gradient of that part's distance at each point.

    Returns:
        (N, nv) Jacobian rows, metres per unit of qvel.
    """
    bodies = model.geom_bodyid[np.asarray(geom_ids, dtype=int)]
    jac = point_jacobians(model, data, bodies, points)
    return -np.einsum("ni,nij->nj", grad, jac)


def _unit(vectors: np.ndarray, fallback: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Vectors divided by their norms; ``fallback`` (default +z) where a norm is ~0."""
    norm = np.linalg.norm(vectors, axis=-1)
    safe = norm > _TINY
    out = np.where(safe[..., None], vectors / np.where(safe, norm, 1.0)[..., None], 0.0)
    if fallback is None:
        fallback = np.array([0.0, 0.0, 1.0])
    out = np.where(safe[..., None], out, fallback)
    return out, norm


def _sphere(local: np.ndarray, size: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    grad, norm = _unit(local)
    return norm - size[:, 0], grad


def _capsule(local: np.ndarray, size: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    radius, half_length = size[:, 0], size[:, 1]
    axis_point = np.zeros_like(local)
    axis_point[..., 2] = np.clip(local[..., 2], -half_length, half_length)
    grad, norm = _unit(local - axis_point, np.array([1.0, 0.0, 0.0]))
    return norm - radius, grad


def _box(local: np.ndarray, size: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    half = size[None, :, :3]
    excess = np.abs(local) - half  # per axis, positive outside that slab
    sign = np.where(local >= 0, 1.0, -1.0)
    outside = np.maximum(excess, 0.0)
    out_norm = np.linalg.norm(outside, axis=-1)
    inside_axis = np.argmax(excess, axis=-1)
    inside_value = np.take_along_axis(excess, inside_axis[..., None], axis=-1)[..., 0]
    is_outside = out_norm > 0.0
    dist = np.where(is_outside, out_norm, inside_value)
    grad_out = sign * outside / np.where(is_outside, out_norm, 1.0)[..., None]
    grad_in = np.zeros_like(local)
    np.put_along_axis(grad_in, inside_axis[..., None], np.take_along_axis(sign, inside_axis[..., None], -1), -1)
    grad = np.where(is_outside[..., None], grad_out, grad_in)
    return dist, grad


def _cylinder(local: np.ndarray, size: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    radius, half_length = size[None, :, 0], size[None, :, 1]
    radial_dir, radial = _unit(np.concatenate([local[..., :2], np.zeros_like(local[..., :1])], -1),
                               np.array([1.0, 0.0, 0.0]))
    excess = np.stack([radial - radius, np.abs(local[..., 2]) - half_length], -1)  # (N,G,2)
    axial_dir = np.zeros_like(local)
    axial_dir[..., 2] = np.where(local[..., 2] >= 0, 1.0, -1.0)
    outside = np.maximum(excess, 0.0)
    out_norm = np.linalg.norm(outside, axis=-1)
    is_outside = out_norm > 0.0
    grad_out = (outside[..., :1] * radial_dir + outside[..., 1:] * axial_dir) / np.where(
        is_outside, out_norm, 1.0)[..., None]
    radial_wins = excess[..., 0] >= excess[..., 1]
    grad_in = np.where(radial_wins[..., None], radial_dir, axial_dir)
    dist = np.where(is_outside, out_norm, np.max(excess, axis=-1))
    grad = np.where(is_outside[..., None], grad_out, grad_in)
    return dist, grad


def _ellipsoid(local: np.ndarray, size: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    radii = size[None, :, :3]
    # f(x) = |x / r| - 1 has the ellipsoid as its zero set; f / |grad f| is its
    # first-order distance, and grad f (proportional to x / r^2) its outward normal.
    scaled = np.linalg.norm(local / radii, axis=-1)
    grad_f = local / radii**2 / np.where(scaled > _TINY, scaled, 1.0)[..., None]
    grad, grad_norm = _unit(grad_f)
    dist = np.where(grad_norm > _TINY, (scaled - 1.0) / np.where(grad_norm > _TINY, grad_norm, 1.0),
                    -np.min(radii, axis=-1))
    return dist, grad


_LOCAL_SDF = {SPHERE: _sphere, CAPSULE: _capsule, BOX: _box, CYLINDER: _cylinder, ELLIPSOID: _ellipsoid}


# Pairwise forms of the local distances: local (P, 3) against one geom per row, sizes (P, 3).
# Each repeats its dense twin's arithmetic on (P,) columns, so the values are the same.


def _norm3(v: np.ndarray) -> np.ndarray:
    """|v| of (P, 3) rows, summed in the same order as np.linalg.norm(axis=-1)."""
    return np.sqrt(v[:, 0] * v[:, 0] + v[:, 1] * v[:, 1] + v[:, 2] * v[:, 2])


def _unit_pairs(v: np.ndarray, fallback: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    norm = _norm3(v)
    safe = norm > _TINY
    out = v / np.where(safe, norm, 1.0)[:, None]
    if not safe.all():
        out[~safe] = fallback
    return out, norm


def _sphere_pairs(local: np.ndarray, size: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    grad, norm = _unit_pairs(local, np.array([0.0, 0.0, 1.0]))
    return norm - size[:, 0], grad


def _capsule_pairs(local: np.ndarray, size: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    offset = local.copy()
    offset[:, 2] = local[:, 2] - clip_values(local[:, 2], -size[:, 1], size[:, 1])
    grad, norm = _unit_pairs(offset, np.array([1.0, 0.0, 0.0]))
    return norm - size[:, 0], grad


def _box_pairs(local: np.ndarray, size: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    excess = np.abs(local) - size[:, :3]
    sign = np.where(local >= 0, 1.0, -1.0)
    outside = np.maximum(excess, 0.0)
    out_norm = _norm3(outside)
    is_outside = out_norm > 0.0
    rows = np.arange(len(local))
    inside_axis = np.argmax(excess, axis=1)
    dist = np.where(is_outside, out_norm, excess[rows, inside_axis])
    grad = sign * outside / np.where(is_outside, out_norm, 1.0)[:, None]
    inner = np.flatnonzero(~is_outside)
    if inner.size:
        # Inside: the unit normal of the nearest face (the axis of largest excess).
        axis = inside_axis[inner]
        grad[inner] = 0.0
        grad[inner, axis] = sign[inner, axis]
    return dist, grad


def _dense_as_pairs(function):
    """A dense local SDF applied to pairs: one row of P geom columns."""
    def pairs(local: np.ndarray, size: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        dist, grad = function(local[None], size)
        return dist[0], grad[0]
    return pairs


_MAX_TYPE = max(PRIMITIVE_TYPES)
_PAIR_SDF = {SPHERE: _sphere_pairs, CAPSULE: _capsule_pairs, BOX: _box_pairs,
             CYLINDER: _dense_as_pairs(_cylinder), ELLIPSOID: _dense_as_pairs(_ellipsoid)}
