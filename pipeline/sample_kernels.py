"""Compiled (numba) kernels of the sample stage's hot loops, with numpy/scipy as reference.

The sampler reads the object's distance grid tens of millions of times per run. scipy's
``ndimage.map_coordinates`` (order 1) is general (any order, mode and rank) and pays for it
per point; :func:`grid_channels` evaluates the same trilinear interpolation for the points
well inside the grid with the same arithmetic in the same order -- weights ``1 - f`` and
``1 - (1 - f)`` (scipy's spline weights for order 1), each corner's value multiplied by its
x, y, z weights in turn and summed from 0.0 in scipy's corner order -- so the answers are
bitwise scipy's (tests/test_sample.py compares them), on the grid's faces and beyond it in
scipy's 'constant' mode too. Other points beyond the grid are flagged for the caller to pass
to scipy.
"""

from __future__ import annotations

import math

import numpy as np

from pipeline.kernels import AVAILABLE, _compile, closest_on_corners

__all__ = ["AVAILABLE", "ball_box_hits", "cell_lists", "cell_slack", "closest_points_of_pairs", "forward_kinematics",
           "grid_channels", "posed_group_points",
           "scatter_extreme"]


@_compile
def cell_slack(coords):
    """sum_c w_c |f - c| over the 8 corners c of each point's grid cell, in cell units.

    f is the point's position in its cell (``coords - floor(coords)``), w_c the corner's
    trilinear weight: ``GridQuery.proven_distance``'s Lipschitz slack, with its numpy
    arithmetic in the same order (corners in ``_CELL_CORNERS`` order, each weight the product
    of its x, y, z factors in turn, the squared offsets summed x, y, z), so the answers are
    bitwise the same (tests/test_sample.py compares them).

    Args:
        coords: (N, 3) grid coordinates ((point - origin) / spacing).

    Returns:
        (N,) slack in cell units.
    """
    n = coords.shape[0]
    slack = np.zeros(n)
    for i in range(n):
        fx = coords[i, 0] - math.floor(coords[i, 0])
        fy = coords[i, 1] - math.floor(coords[i, 1])
        fz = coords[i, 2] - math.floor(coords[i, 2])
        total = 0.0
        for corner in range(8):
            a, b, c = corner >> 2 & 1, corner >> 1 & 1, corner & 1
            wx = fx if a else 1.0 - fx
            wy = fy if b else 1.0 - fy
            wz = fz if c else 1.0 - fz
            dx, dy, dz = fx - a, fy - b, fz - c
            total += wx * wy * wz * math.sqrt(dx * dx + dy * dy + dz * dz)
        slack[i] = total
    return slack


@_compile
def closest_points_of_pairs(points, a, b, c):
    """(N, 3): the closest point of triangle (a[i], b[i], c[i]) to points[i], each (N, 3).

    ``pipeline.sdf.closest_point_on_triangles`` of row-wise pairs in one loop
    (``kernels.closest_on_corners``: Ericson's regions in the same precedence, dot products
    summed x, y, z), which :func:`pipeline.sample.mesh_lattice_points` runs on the ~0.5
    million grid-cell centres of the certificate's finest object cover (0.74 of its 1.25 s
    build on the mug in numpy). Agrees with numpy to rounding (tests/test_sample.py).
    """
    out = np.empty((len(points), 3))
    for i in range(len(points)):
        x, y, z, _ = closest_on_corners(points[i, 0], points[i, 1], points[i, 2], a[i, 0], a[i, 1], a[i, 2],
                                        b[i, 0], b[i, 1], b[i, 2], c[i, 0], c[i, 1], c[i, 2])
        out[i, 0], out[i, 1], out[i, 2] = x, y, z
    return out


@_compile
def grid_channels(grid, coords, beyond_is_cval, cval):
    """Trilinear interpolation of a grid of C channels at grid coordinates, scipy's order-1
    arithmetic for each channel. The cell's weights are found once per point for all channels,
    and a node's channels lie side by side in memory: the sampler's energy reads the distance
    and its three gradient channels at every annealing step.

    On the grid's upper faces (a coordinate equal to n - 1) the point is taken in the last
    cell with weight 1 on its far corner: scipy's terms for the cell beyond carry weight 0, so
    the sum is the same.

    Args:
        grid: (nx, ny, nz, C) float64, C-contiguous; nx, ny, nz >= 2.
        coords: (N, 3) grid coordinates ((point - origin) / spacing).
        beyond_is_cval: scipy's 'constant' mode: a point beyond the grid (a coordinate below 0
            or above n - 1) gets ``cval`` in every channel.
        cval: that value.

    Returns:
        values (N, C) interpolated, and edge (N,) bool: True where a point lies beyond the grid
        in another mode, or has a NaN coordinate; there ``values`` is not set and the caller
        asks scipy.
    """
    n = coords.shape[0]
    nx, ny, nz, channels = grid.shape
    out = np.empty((n, channels))
    edge = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        cx, cy, cz = coords[i, 0], coords[i, 1], coords[i, 2]
        if not (cx >= 0.0 and cy >= 0.0 and cz >= 0.0 and cx <= nx - 1 and cy <= ny - 1 and cz <= nz - 1):
            if beyond_is_cval and not (math.isnan(cx) or math.isnan(cy) or math.isnan(cz)):
                for channel in range(channels):
                    out[i, channel] = cval
            else:
                edge[i] = True
            continue
        fx, fy, fz = min(math.floor(cx), nx - 2.0), min(math.floor(cy), ny - 2.0), min(math.floor(cz), nz - 2.0)
        ix, iy, iz = int(fx), int(fy), int(fz)
        tx, ty, tz = cx - fx, cy - fy, cz - fz
        wx0, wy0, wz0 = 1.0 - tx, 1.0 - ty, 1.0 - tz
        wx1, wy1, wz1 = 1.0 - wx0, 1.0 - wy0, 1.0 - wz0
        for channel in range(channels):
            total = 0.0
            for a in range(2):
                wx = wx0 if a == 0 else wx1
                for b in range(2):
                    wy = wy0 if b == 0 else wy1
                    for c in range(2):
                        wz = wz0 if c == 0 else wz1
                        total += grid[ix + a, iy + b, iz + c, channel] * wx * wy * wz
            out[i, channel] = total
    return out, edge


@_compile
def forward_kinematics(palm_pos, palm_mat, joints, parent, offset_pos, offset_mat, joint_start, joint_column,
                       joint_is_hinge, joint_axis, joint_anchor, joint_cross, joint_cross2):
    """``HandKinematics.forward`` in one compiled pass: body poses of B configurations.

    Args:
        palm_pos (B, 3), palm_mat (B, 3, 3), joints (B, J): palm poses and joint values.
        parent (nb,): index of each body's parent (-1 for the palm, body 0).
        offset_pos (nb, 3), offset_mat (nb, 3, 3): each body's fixed pose in its parent.
        joint_start (nb + 1,): body i's joints are rows joint_start[i]:joint_start[i + 1] of
            joint_column (K,) (column in ``joints``), joint_is_hinge (K,) (else slide),
            joint_axis (K, 3), joint_anchor (K, 3), joint_cross and joint_cross2 (K, 3, 3)
            (the axis' cross-product matrix K and K @ K).

    Returns:
        xpos (B, nb, 3), xmat (B, nb, 3, 3).
    """
    batch, nb = palm_pos.shape[0], parent.shape[0]
    xpos = np.empty((batch, nb, 3))
    xmat = np.empty((batch, nb, 3, 3))
    mat = np.empty((3, 3))
    rot = np.empty((3, 3))
    turned = np.empty((3, 3))
    pos = np.empty(3)
    for b in range(batch):
        for r in range(3):
            xpos[b, 0, r] = palm_pos[b, r]
            for c in range(3):
                xmat[b, 0, r, c] = palm_mat[b, r, c]
        for i in range(1, nb):
            p = parent[i]
            for r in range(3):
                pos[r] = xpos[b, p, r] + (xmat[b, p, r, 0] * offset_pos[i, 0] + xmat[b, p, r, 1] * offset_pos[i, 1]
                                          + xmat[b, p, r, 2] * offset_pos[i, 2])
                for c in range(3):
                    mat[r, c] = (xmat[b, p, r, 0] * offset_mat[i, 0, c] + xmat[b, p, r, 1] * offset_mat[i, 1, c]
                                 + xmat[b, p, r, 2] * offset_mat[i, 2, c])
            for k in range(joint_start[i], joint_start[i + 1]):
                q = joints[b, joint_column[k]]
                if joint_is_hinge[k]:
                    # Rodrigues: R = I + sin q K + (1 - cos q) K^2, about the axis through the anchor.
                    s, v = math.sin(q), 1.0 - math.cos(q)
                    for r in range(3):
                        for c in range(3):
                            rot[r, c] = (1.0 if r == c else 0.0) + s * joint_cross[k, r, c] + v * joint_cross2[k, r, c]
                    a0, a1, a2 = joint_anchor[k, 0], joint_anchor[k, 1], joint_anchor[k, 2]
                    d0 = a0 - (rot[0, 0] * a0 + rot[0, 1] * a1 + rot[0, 2] * a2)
                    d1 = a1 - (rot[1, 0] * a0 + rot[1, 1] * a1 + rot[1, 2] * a2)
                    d2 = a2 - (rot[2, 0] * a0 + rot[2, 1] * a1 + rot[2, 2] * a2)
                    for r in range(3):
                        pos[r] += mat[r, 0] * d0 + mat[r, 1] * d1 + mat[r, 2] * d2
                    for r in range(3):
                        for c in range(3):
                            turned[r, c] = mat[r, 0] * rot[0, c] + mat[r, 1] * rot[1, c] + mat[r, 2] * rot[2, c]
                    for r in range(3):
                        for c in range(3):
                            mat[r, c] = turned[r, c]
                else:
                    for r in range(3):
                        pos[r] += (mat[r, 0] * joint_axis[k, 0] + mat[r, 1] * joint_axis[k, 1]
                                   + mat[r, 2] * joint_axis[k, 2]) * q
            for r in range(3):
                xpos[b, i, r] = pos[r]
                for c in range(3):
                    xmat[b, i, r, c] = mat[r, c]
    return xpos, xmat


@_compile
def posed_group_points(xpos, xmat, close, body_index, local, local_start):
    """World positions of the hand's point groups for every close (configuration, group) pair.

    The compiled form of ``GraspSampler.body_clearance``'s per-group transforms: a list of
    (rows, P_g, 3) products per call cost more than the distances they feed on the knife.

    Args:
        xpos (B, nb, 3), xmat (B, nb, 3, 3): body poses of B configurations.
        close: (B, G) bool, the (configuration, group) pairs to pose.
        body_index: (G,) each group's body.
        local: (P, 3) every group's body-frame points, group after group; group g holds rows
            ``local_start[g]:local_start[g + 1]``.

    Returns:
        world (K, 3): the points of every close pair, group-major and then by configuration
        (the numpy path's order); pair_row (Q,) and pair_group (Q,): the pairs in that order;
        pair_start (Q + 1,): pair q's points are rows ``pair_start[q]:pair_start[q + 1]``.
    """
    batch, groups = close.shape
    pairs = 0
    total = 0
    for g in range(groups):
        size = local_start[g + 1] - local_start[g]
        for b in range(batch):
            if close[b, g]:
                pairs += 1
                total += size
    world = np.empty((total, 3))
    pair_row = np.empty(pairs, dtype=np.int64)
    pair_group = np.empty(pairs, dtype=np.int64)
    pair_start = np.empty(pairs + 1, dtype=np.int64)
    q = 0
    k = 0
    for g in range(groups):
        body = body_index[g]
        for b in range(batch):
            if not close[b, g]:
                continue
            pair_row[q], pair_group[q], pair_start[q] = b, g, k
            q += 1
            for p in range(local_start[g], local_start[g + 1]):
                l0, l1, l2 = local[p, 0], local[p, 1], local[p, 2]
                for r in range(3):
                    world[k, r] = xpos[b, body, r] + (xmat[b, body, r, 0] * l0 + xmat[b, body, r, 1] * l1
                                                      + xmat[b, body, r, 2] * l2)
                k += 1
    pair_start[pairs] = k
    return world, pair_row, pair_group, pair_start


@_compile
def scatter_extreme(target, rows, cols, values, largest):
    """``np.maximum.at(target, (rows, cols), values)`` (``largest``) or ``np.minimum.at``, in
    place: numpy's unbuffered ``ufunc.at`` cost the penetration check ~5 % of its time."""
    for i in range(len(rows)):
        r, c, v = rows[i], cols[i], values[i]
        if largest:
            target[r, c] = max(target[r, c], v)
        else:
            target[r, c] = min(target[r, c], v)


@_compile
def _ball_box_scan(i, centres, reach, rows, half, flat_pos, flat_mat, points, order, cell_start, origin, cell,
                   shape, out_rows, out_index, at, fill):
    """The points of ball i that lie in its geom's grown box (see :func:`ball_box_hits`):
    counted, and written from ``at`` on when ``fill``; returns the count."""
    cx, cy, cz, r = centres[i, 0], centres[i, 1], centres[i, 2], reach[i]
    lo0 = max(math.floor((cx - r - origin[0]) / cell), 0)
    lo1 = max(math.floor((cy - r - origin[1]) / cell), 0)
    lo2 = max(math.floor((cz - r - origin[2]) / cell), 0)
    hi0 = min(math.floor((cx + r - origin[0]) / cell), shape[0] - 1)
    hi1 = min(math.floor((cy + r - origin[1]) / cell), shape[1] - 1)
    hi2 = min(math.floor((cz + r - origin[2]) / cell), shape[2] - 1)
    row = rows[i]
    px, py, pz = flat_pos[row, 0], flat_pos[row, 1], flat_pos[row, 2]
    found = 0
    for a in range(lo0, hi0 + 1):
        for b in range(lo1, hi1 + 1):
            for c in range(lo2, hi2 + 1):
                flat = (a * shape[1] + b) * shape[2] + c
                for slot in range(cell_start[flat], cell_start[flat + 1]):
                    j = order[slot]
                    x, y, z = points[j, 0], points[j, 1], points[j, 2]
                    if (x - cx) ** 2 + (y - cy) ** 2 + (z - cz) ** 2 > r * r:
                        continue
                    inside = True
                    for k in range(3):
                        local = (flat_mat[row, 0, k] * (x - px) + flat_mat[row, 1, k] * (y - py)
                                 + flat_mat[row, 2, k] * (z - pz))
                        if abs(local) > half[i, k]:
                            inside = False
                            break
                    if inside:
                        if fill:
                            out_rows[at + found] = row
                            out_index[at + found] = j
                        found += 1
    return found


@_compile
def ball_box_hits(centres, reach, rows, half, flat_pos, flat_mat, points, order, cell_start, origin, cell, shape):
    """The (row, point) pairs of ``points`` within a ball and within its geom's box.

    The compiled form of ``GraspSampler.object_certificate``'s search for the object points
    near each geom: a KD-tree's ball query, then the test against the geom's local bounding
    box grown by the margin, per hit (together 60 % of that check's time on the wine glass).
    The points are found through a uniform grid of cells (:func:`cell_lists`).

    Args:
        centres: (Q, 3) ball centres, metres; reach: (Q,) their radii.
        rows: (Q,) each ball's row into ``flat_pos`` / ``flat_mat`` (grasp x geom).
        half: (Q, 3) half extents of each ball's geom box, grown by the margin.
        flat_pos: (R, 3) and flat_mat: (R, 3, 3) geom poses.
        points: (P, 3) the object points; order, cell_start, origin, cell, shape: their cell
            lists from :func:`cell_lists`.

    Returns:
        hit_rows (H,) and hit_index (H,): one pair per (ball, point) hit, repeats included.
    """
    q = len(centres)
    counts = np.zeros(q, dtype=np.int64)
    empty = np.zeros(0, dtype=np.int64)
    for i in range(q):
        counts[i] = _ball_box_scan(i, centres, reach, rows, half, flat_pos, flat_mat, points, order, cell_start,
                                   origin, cell, shape, empty, empty, 0, False)
    total = 0
    for i in range(q):
        total += counts[i]
    hit_rows = np.empty(total, dtype=np.int64)
    hit_index = np.empty(total, dtype=np.int64)
    at = 0
    for i in range(q):
        if counts[i]:
            _ball_box_scan(i, centres, reach, rows, half, flat_pos, flat_mat, points, order, cell_start, origin,
                           cell, shape, hit_rows, hit_index, at, True)
            at += counts[i]
    return hit_rows, hit_index


def cell_lists(points: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(P, 3) points sorted into a uniform grid of cubes of side ``cell`` (metres) over their
    bounding box: order (P,) point indices cell by cell, cell_start (C + 1,) each cell's first
    slot in ``order``, origin (3,) and shape (3,) of the grid (for :func:`ball_box_hits`)."""
    origin = points.min(axis=0)
    shape = np.floor((points.max(axis=0) - origin) / cell).astype(np.int64) + 1
    index = np.minimum(np.floor((points - origin) / cell).astype(np.int64), shape - 1)
    flat = (index[:, 0] * shape[1] + index[:, 1]) * shape[2] + index[:, 2]
    order = np.argsort(flat, kind="stable").astype(np.int64)
    cell_start = np.zeros(int(np.prod(shape)) + 1, dtype=np.int64)
    np.cumsum(np.bincount(flat, minlength=int(np.prod(shape))), out=cell_start[1:])
    return order, cell_start, origin, shape
