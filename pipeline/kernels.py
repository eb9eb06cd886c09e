"""Compiled (numba) kernels of the optimizer's inner loop, with the numpy code as reference.

Every optimizer iteration evaluates a few thousand (contact point, hand part) distances,
a few hundred object-SDF lookups and a few dozen exact point-triangle queries. In numpy
each of these is a chain of small array operations whose per-call overhead costs more
than the arithmetic; here each is one loop over its points, compiled once per machine
(``cache=True`` keeps the machine code in ``__pycache__``, so spawned workers load it in
a fraction of a second instead of compiling again, ~1 min on a 2-core machine).

The kernels repeat the arithmetic of their numpy twins
(:mod:`pipeline.geometry`'s primitive distances, ``pipeline.sdf.ObjectSDF``'s trilinear
lookup, ``pipeline.sdf.closest_point_on_triangles``): the results agree to floating-point
rounding (sums are taken in a different order), which the tests check. Without numba
(``AVAILABLE`` False) callers keep using the numpy code.

No ``parallel=True``: the optimize stage already runs one worker process per core.
"""

from __future__ import annotations

import numpy as np

try:
    from numba import njit
except ImportError:  # pragma: no cover - numba is a dependency; the numpy path remains
    njit = None

AVAILABLE = njit is not None

# MuJoCo geom type codes (mjtGeom), repeated here so the kernels need no mujoco import.
_SPHERE, _CAPSULE, _ELLIPSOID, _CYLINDER, _BOX = 2, 3, 4, 5, 6
_TINY = 1e-12  # as pipeline.geometry: below it a direction is undefined


def _compile(function):
    """Compiled once per machine (cached); plain Python without numba (callers then take
    the numpy path, see AVAILABLE)."""
    return njit(cache=True, nogil=True)(function) if AVAILABLE else function


def _compile_inline(function):
    """:func:`_compile` for a small function that other kernels call per pair: compiled
    into each caller (numba's IR inlining) instead of called through its own entry."""
    return njit(cache=True, nogil=True, inline="always")(function) if AVAILABLE else function


# --------------------------------------------------------------------------------------
# Primitive signed distances (pipeline.geometry's local SDFs)


@_compile_inline
def local_sdf(geom_type, size, x, y, z, out, row):
    """Signed distance and local outward unit gradient of point (x, y, z) in a geom's
    frame; writes out[row] = (dist, gx, gy, gz)."""
    if geom_type == _SPHERE:
        norm = np.sqrt(x * x + y * y + z * z)
        if norm > _TINY:
            out[row, 1], out[row, 2], out[row, 3] = x / norm, y / norm, z / norm
        else:
            out[row, 1], out[row, 2], out[row, 3] = 0.0, 0.0, 1.0
        out[row, 0] = norm - size[0]
    elif geom_type == _CAPSULE:
        h = size[1]
        oz = z - min(max(z, -h), h)
        norm = np.sqrt(x * x + y * y + oz * oz)
        if norm > _TINY:
            out[row, 1], out[row, 2], out[row, 3] = x / norm, y / norm, oz / norm
        else:
            out[row, 1], out[row, 2], out[row, 3] = 1.0, 0.0, 0.0
        out[row, 0] = norm - size[0]
    elif geom_type == _BOX:
        ex, ey, ez = abs(x) - size[0], abs(y) - size[1], abs(z) - size[2]
        sx = 1.0 if x >= 0 else -1.0
        sy = 1.0 if y >= 0 else -1.0
        sz = 1.0 if z >= 0 else -1.0
        ox, oy, oz = max(ex, 0.0), max(ey, 0.0), max(ez, 0.0)
        norm = np.sqrt(ox * ox + oy * oy + oz * oz)
        if norm > 0.0:
            out[row, 0] = norm
            out[row, 1], out[row, 2], out[row, 3] = sx * ox / norm, sy * oy / norm, sz * oz / norm
        else:
            # Inside: the nearest face, the first axis of largest excess (np.argmax's tie rule).
            out[row, 1], out[row, 2], out[row, 3] = 0.0, 0.0, 0.0
            if ex >= ey and ex >= ez:
                out[row, 0], out[row, 1] = ex, sx
            elif ey >= ez:
                out[row, 0], out[row, 2] = ey, sy
            else:
                out[row, 0], out[row, 3] = ez, sz
    elif geom_type == _CYLINDER:
        radial = np.sqrt(x * x + y * y)
        if radial > _TINY:
            rx, ry = x / radial, y / radial
        else:
            rx, ry = 1.0, 0.0
        e0, e1 = radial - size[0], abs(z) - size[1]
        az = 1.0 if z >= 0 else -1.0
        o0, o1 = max(e0, 0.0), max(e1, 0.0)
        norm = np.sqrt(o0 * o0 + o1 * o1)
        if norm > 0.0:
            out[row, 0] = norm
            out[row, 1], out[row, 2], out[row, 3] = o0 * rx / norm, o0 * ry / norm, o1 * az / norm
        else:
            out[row, 0] = max(e0, e1)
            if e0 >= e1:
                out[row, 1], out[row, 2], out[row, 3] = rx, ry, 0.0
            else:
                out[row, 1], out[row, 2], out[row, 3] = 0.0, 0.0, az
    else:  # ellipsoid: first-order distance f / |grad f| of f = |x / r| - 1
        a, b, c = size[0], size[1], size[2]
        scaled = np.sqrt((x / a) ** 2 + (y / b) ** 2 + (z / c) ** 2)
        div = scaled if scaled > _TINY else 1.0
        fx, fy, fz = x / a**2 / div, y / b**2 / div, z / c**2 / div
        norm = np.sqrt(fx * fx + fy * fy + fz * fz)
        if norm > _TINY:
            out[row, 0] = (scaled - 1.0) / norm
            out[row, 1], out[row, 2], out[row, 3] = fx / norm, fy / norm, fz / norm
        else:
            out[row, 0] = -min(a, min(b, c))
            out[row, 1], out[row, 2], out[row, 3] = 0.0, 0.0, 1.0


@_compile_inline
def pair_world(geom_xpos, geom_xmat, geom, geom_type, size, px, py, pz, out, row):
    """out[row] = (dist, world gradient) of world point p against one geom."""
    cx, cy, cz = px - geom_xpos[geom, 0], py - geom_xpos[geom, 1], pz - geom_xpos[geom, 2]
    m = geom_xmat[geom]  # row-major local -> world rotation
    # local = R^T (p - c)
    lx = m[0] * cx + m[3] * cy + m[6] * cz
    ly = m[1] * cx + m[4] * cy + m[7] * cz
    lz = m[2] * cx + m[5] * cy + m[8] * cz
    local_sdf(geom_type, size, lx, ly, lz, out, row)
    gx, gy, gz = out[row, 1], out[row, 2], out[row, 3]
    out[row, 1] = m[0] * gx + m[1] * gy + m[2] * gz
    out[row, 2] = m[3] * gx + m[4] * gy + m[5] * gz
    out[row, 3] = m[6] * gx + m[7] * gy + m[8] * gz


@_compile
def pair_distances(geom_xpos, geom_xmat, geoms, types, sizes, points):
    """(P, 4): signed distance and world gradient of points[i] against geoms[i].

    Args:
        geom_xpos: (ngeom, 3) ``data.geom_xpos``.
        geom_xmat: (ngeom, 9) ``data.geom_xmat``.
        geoms: (P,) model geom ids; types: (P,) their types; sizes: (P, 3) sizes.
        points: (P, 3) world points.
    """
    out = np.empty((len(geoms), 4))
    for i in range(len(geoms)):
        pair_world(geom_xpos, geom_xmat, geoms[i], types[i], sizes[i],
                   points[i, 0], points[i, 1], points[i, 2], out, i)
    return out


@_compile
def _grown_int(array, count, capacity):
    grown = np.empty(capacity, dtype=np.int64)
    grown[:count] = array[:count]
    return grown


@_compile
def _segment_distance(px, py, pz, centre, direction, seg_half, j):
    """Distance of point p to part j's inner segment (centre (G, 3), unit axis (G, 3),
    half length (G,))."""
    dx, dy, dz = px - centre[j, 0], py - centre[j, 1], pz - centre[j, 2]
    t = dx * direction[j, 0] + dy * direction[j, 1] + dz * direction[j, 2]
    t = min(max(t, -seg_half[j]), seg_half[j])
    ex, ey, ez = dx - t * direction[j, 0], dy - t * direction[j, 1], dz - t * direction[j, 2]
    return np.sqrt(ex * ex + ey * ey + ez * ez)


@_compile
def candidate_pairs(geom_xpos, geom_xmat, geom_ids, types, sizes, seg_axis, seg_half, seg_radius,
                    cluster_of_point, cluster_centre, cluster_radius, cluster_reach, points, reach, margin):
    """The (point, part) pairs of ``tasks.ContactTask._refresh_candidates``, point-major.

    For every point: inner-segment distances to the G parts give bounds
    ``seg - radius <= SDF <= seg``; parts whose lower bound exceeds
    ``min(min seg + 2 margin, reach + margin)`` are dropped, the rest get exact
    distances, and a pair is kept if its distance is at most
    ``min(best + 2 margin, reach + margin)`` (best: the point's least exact distance).

    The points come in clusters (``cluster_of_point`` (N,), each cluster a ball of
    ``cluster_centre`` (C, 3) and ``cluster_radius`` (C,) holding its points, whose largest
    reach is ``cluster_reach`` (C,)). A part's exact signed distance moves by at most r
    within a ball of radius r, so a part whose distance from the cluster's centre minus r,
    ``SDF_c - r``, exceeds ``min(min_k (SDF_ck + r) + 2 margin, reach_c + margin)``
    exceeds every member's drop threshold (an ellipsoid, whose distance is an estimate,
    is bounded by its segment instead: ``seg_c - r - radius`` and ``seg_c + r``): it is
    left out of the cluster's list and its
    members measure only the parts on the list. That changes nothing: the kept pairs are
    those within ``min(best + 2 margin, reach + margin)`` of exact distance, whichever
    parts the bounds let through, and a point's best part is always let through where
    it is within reach.

    Returns:
        point (K,), column (K,) index into geom_ids, values (K, 4) distance + gradient.
    """
    n, g = len(points), len(geom_ids)
    # Output buffers grow as needed: n * g rows up front would be megabytes per call for a
    # few thousand kept pairs.
    capacity = max(4 * n, g)
    point_out = np.empty(capacity, dtype=np.int64)
    column_out = np.empty(capacity, dtype=np.int64)
    values = np.empty((capacity, 4))
    centre = np.empty((g, 3))
    direction = np.empty((g, 3))
    for j in range(g):
        geom = geom_ids[j]
        a = seg_axis[j]
        for k in range(3):
            centre[j, k] = geom_xpos[geom, k]
            direction[j, k] = geom_xmat[geom, 3 * k + a]  # column a of R: the segment's axis
    seg = np.empty(g)
    centre_values = np.empty((g, 4))
    lower = np.empty(g)
    n_clusters = len(cluster_centre)
    listed = np.empty((n_clusters, g), dtype=np.int64)  # each cluster's parts, ascending
    n_listed = np.zeros(n_clusters, dtype=np.int64)
    for c in range(n_clusters):
        r = cluster_radius[c]
        cx, cy, cz = cluster_centre[c, 0], cluster_centre[c, 1], cluster_centre[c, 2]
        least = np.inf
        for j in range(g):
            if types[j] == _ELLIPSOID:
                # Its distance is a first-order estimate, not 1-Lipschitz: segment bounds.
                seg[j] = _segment_distance(cx, cy, cz, centre, direction, seg_half, j)
                lower[j] = seg[j] - r - seg_radius[j]
                least = min(least, seg[j] + r)
            else:
                # An exact signed distance is 1-Lipschitz: within the ball it stays within
                # r of its value at the centre (much tighter than the segment bounds for a box).
                pair_world(geom_xpos, geom_xmat, geom_ids[j], types[j], sizes[j], cx, cy, cz, centre_values, j)
                lower[j] = centre_values[j, 0] - r
                least = min(least, centre_values[j, 0] + r)
        limit = min(least + 2.0 * margin, cluster_reach[c] + margin)
        for j in range(g):
            if lower[j] <= limit:
                listed[c, n_listed[c]] = j
                n_listed[c] += 1
    first_values = np.empty((1, 4))
    count = 0
    for i in range(n):
        c = cluster_of_point[i]
        parts = n_listed[c]
        if parts == 0:
            continue
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        upper = np.inf
        for q in range(parts):  # seg[q]: the q-th listed part
            seg[q] = _segment_distance(px, py, pz, centre, direction, seg_half, listed[c, q])
            upper = min(upper, seg[q])
        bound = min(upper + 2.0 * margin, reach[i] + margin)
        # The part of least segment distance first: its exact distance bounds the point's
        # best, so parts whose lower bound exceeds best + 2 margin (never kept) are skipped
        # without their exact distance. The kept pairs and their order do not change.
        nearest_q = -1
        for q in range(parts):
            if seg[q] == upper and seg[q] - seg_radius[listed[c, q]] <= bound:
                nearest_q = q
                break
        if nearest_q >= 0:
            j = listed[c, nearest_q]
            pair_world(geom_xpos, geom_xmat, geom_ids[j], types[j], sizes[j], px, py, pz, first_values, 0)
            bound = min(bound, first_values[0, 0] + 2.0 * margin)
        if count + g > capacity:
            capacity = 2 * capacity + g
            point_out = _grown_int(point_out, count, capacity)
            column_out = _grown_int(column_out, count, capacity)
            grown = np.empty((capacity, 4))
            grown[:count] = values[:count]
            values = grown
        first = count
        best = np.inf
        for q in range(parts):
            j = listed[c, q]
            if q == nearest_q:
                for k in range(4):
                    values[count, k] = first_values[0, k]
            elif seg[q] - seg_radius[j] <= bound:
                pair_world(geom_xpos, geom_xmat, geom_ids[j], types[j], sizes[j], px, py, pz,
                           values, count)
            else:
                continue
            best = min(best, values[count, 0])
            point_out[count] = i
            column_out[count] = j
            count += 1
        keep_below = min(best + 2.0 * margin, reach[i] + margin)
        kept = first
        for r in range(first, count):
            if values[r, 0] <= keep_below:
                if kept != r:
                    point_out[kept] = point_out[r]
                    column_out[kept] = column_out[r]
                    for k in range(4):
                        values[kept, k] = values[r, k]
                kept += 1
        count = kept
    return point_out[:count].copy(), column_out[:count].copy(), values[:count].copy()


# --------------------------------------------------------------------------------------
# Object SDF: trilinear grid lookup, exact point-triangle candidates


@_compile
def trilinear(table, shape, origin, spacing, points):
    """(N, 4) trilinear interpolation of the (nx * ny * nz, 4) node table at points,
    clamped into the grid (``ObjectSDF._interpolate``)."""
    n = len(points)
    out = np.zeros((n, 4))
    s1, s2 = shape[1] * shape[2], shape[2]
    for i in range(n):
        base = 0
        f0 = f1 = f2 = 0.0
        for k in range(3):
            u = (points[i, k] - origin[k]) / spacing
            u = min(max(u, 0.0), shape[k] - 1.0)
            c = min(np.int64(u), shape[k] - 2)
            if k == 0:
                base += c * s1
                f0 = u - c
            elif k == 1:
                base += c * s2
                f1 = u - c
            else:
                base += c
                f2 = u - c
        g0, g1, g2 = 1.0 - f0, 1.0 - f1, 1.0 - f2
        for bit in range(8):
            i0, i1, i2 = bit >> 2 & 1, bit >> 1 & 1, bit & 1
            w = (f0 if i0 else g0) * (f1 if i1 else g1) * (f2 if i2 else g2)
            node = base + i0 * s1 + i1 * s2 + i2
            for k in range(4):
                out[i, k] += w * table[node, k]
    return out


@_compile
def closest_on_corners(px, py, pz, a0, a1, a2, b0, b1, b2, c0, c1, c2):
    """Closest point of triangle (a, b, c) to p (Ericson 5.1.5).

    Returns:
        (x, y, z, feature): the point and its feature code (0 face, 1-3 vertex a/b/c,
        4 edge ab, 5 edge bc, 6 edge ca).
    """
    abx, aby, abz = b0 - a0, b1 - a1, b2 - a2
    acx, acy, acz = c0 - a0, c1 - a1, c2 - a2
    apx, apy, apz = px - a0, py - a1, pz - a2
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    if d1 <= 0 and d2 <= 0:
        return a0, a1, a2, 1
    bpx, bpy, bpz = px - b0, py - b1, pz - b2
    d3 = abx * bpx + aby * bpy + abz * bpz
    d4 = acx * bpx + acy * bpy + acz * bpz
    if d3 >= 0 and d4 <= d3:
        return b0, b1, b2, 2
    vc = d1 * d4 - d3 * d2
    if vc <= 0 and d1 >= 0 and d3 <= 0:
        t = d1 / (d1 - d3) if d1 - d3 != 0 else 0.0
        t = min(max(t, 0.0), 1.0)
        return a0 + abx * t, a1 + aby * t, a2 + abz * t, 4
    cpx, cpy, cpz = px - c0, py - c1, pz - c2
    d5 = abx * cpx + aby * cpy + abz * cpz
    d6 = acx * cpx + acy * cpy + acz * cpz
    if d6 >= 0 and d5 <= d6:
        return c0, c1, c2, 3
    vb = d5 * d2 - d1 * d6
    if vb <= 0 and d2 >= 0 and d6 <= 0:
        t = d2 / (d2 - d6) if d2 - d6 != 0 else 0.0
        t = min(max(t, 0.0), 1.0)
        return a0 + acx * t, a1 + acy * t, a2 + acz * t, 6
    va = d3 * d6 - d5 * d4
    e43, e56 = d4 - d3, d5 - d6
    if va <= 0 and e43 >= 0 and e56 >= 0:
        t = e43 / (e43 + e56) if e43 + e56 != 0 else 0.0
        t = min(max(t, 0.0), 1.0)
        return b0 + (c0 - b0) * t, b1 + (c1 - b1) * t, b2 + (c2 - b2) * t, 5
    denom = va + vb + vc
    v = vb / denom if denom != 0 else 0.0
    w = vc / denom if denom != 0 else 0.0
    return a0 + abx * v + acx * w, a1 + aby * v + acy * w, a2 + abz * v + acz * w, 0


@_compile
def closest_on_triangle(px, py, pz, vertices, ia, ib, ic, out):
    """:func:`closest_on_corners` of triangle vertices[ia, ib, ic]; out[:3] = the point,
    returns the feature code."""
    x, y, z, feature = closest_on_corners(
        px, py, pz, vertices[ia, 0], vertices[ia, 1], vertices[ia, 2], vertices[ib, 0], vertices[ib, 1],
        vertices[ib, 2], vertices[ic, 0], vertices[ic, 1], vertices[ic, 2])
    out[0], out[1], out[2] = x, y, z
    return feature


BVH_LEAF_FACES = 4
"""Faces per leaf of :func:`build_bvh`'s tree (4 and 8 measure the same; 2 and 16 slower)."""


@_compile
def build_bvh(vertices, faces, leaf_faces):
    """A bounding-volume hierarchy over a triangle mesh for exact nearest-triangle search.

    Nodes are split at the median centroid along the longest side of their centroid box,
    down to ``leaf_faces`` faces. Nodes are stored depth first: a node's left child is the
    next node, ``right[node]`` its right child.

    Args:
        vertices: (V, 3), faces: (F, 3) the mesh.
        leaf_faces: most faces in a leaf.

    Returns:
        boxes: (M, 6) node boxes (lower corner, upper corner); right: (M,) right child
        (-1 at leaves); start, count: (M,) a leaf holds slots ``start:start + count``
        (count 0 at inner nodes); order: (F,) the face in every slot; corners: (F, 9) the
        corners a, b, c of every slot's face (leaf order, so a leaf's triangles are
        contiguous in memory: twice as fast as gathering them through ``faces``).
    """
    f = len(faces)
    box_lo = np.empty((f, 3))
    box_hi = np.empty((f, 3))
    centroid = np.empty((f, 3))
    for i in range(f):
        for k in range(3):
            a, b, c = vertices[faces[i, 0], k], vertices[faces[i, 1], k], vertices[faces[i, 2], k]
            box_lo[i, k] = min(a, min(b, c))
            box_hi[i, k] = max(a, max(b, c))
            centroid[i, k] = (a + b + c) / 3.0
    order = np.arange(f)
    capacity = max(2 * f, 1)
    boxes = np.empty((capacity, 6))
    right = np.full(capacity, -1, dtype=np.int64)
    start = np.zeros(capacity, dtype=np.int64)
    count = np.zeros(capacity, dtype=np.int64)
    # Work items (first, end, parent, is_right); popping the left child right after its
    # parent gives it the next node index.
    stack = np.empty((128, 4), dtype=np.int64)
    stack[0, 0], stack[0, 1], stack[0, 2], stack[0, 3] = 0, f, -1, 0
    depth = 1
    nodes = 0
    c_lo = np.empty(3)
    c_hi = np.empty(3)
    while depth > 0:
        depth -= 1
        first, end, parent, is_right = stack[depth, 0], stack[depth, 1], stack[depth, 2], stack[depth, 3]
        node = nodes
        nodes += 1
        if is_right:
            right[parent] = node
        for k in range(3):
            boxes[node, k], boxes[node, 3 + k] = np.inf, -np.inf
            c_lo[k], c_hi[k] = np.inf, -np.inf
        for j in range(first, end):
            face = order[j]
            for k in range(3):
                boxes[node, k] = min(boxes[node, k], box_lo[face, k])
                boxes[node, 3 + k] = max(boxes[node, 3 + k], box_hi[face, k])
                c_lo[k] = min(c_lo[k], centroid[face, k])
                c_hi[k] = max(c_hi[k], centroid[face, k])
        if end - first <= leaf_faces:
            start[node], count[node] = first, end - first
            continue
        axis = 0
        for k in range(1, 3):
            if c_hi[k] - c_lo[k] > c_hi[axis] - c_lo[axis]:
                axis = k
        members = order[first:end].copy()
        ranked = np.argsort(centroid[members, axis], kind="mergesort")
        for j in range(end - first):
            order[first + j] = members[ranked[j]]
        middle = first + (end - first) // 2
        stack[depth, 0], stack[depth, 1], stack[depth, 2], stack[depth, 3] = middle, end, node, 1
        stack[depth + 1, 0], stack[depth + 1, 1], stack[depth + 1, 2], stack[depth + 1, 3] = first, middle, node, 0
        depth += 2
    corners = np.empty((f, 9))
    for j in range(f):
        for corner in range(3):
            for k in range(3):
                corners[j, 3 * corner + k] = vertices[faces[order[j], corner], k]
    return boxes[:nodes].copy(), right[:nodes].copy(), start[:nodes].copy(), count[:nodes].copy(), order, corners


@_compile
def _box_distance2(px, py, pz, boxes, node):
    dx = max(boxes[node, 0] - px, max(0.0, px - boxes[node, 3]))
    dy = max(boxes[node, 1] - py, max(0.0, py - boxes[node, 4]))
    dz = max(boxes[node, 2] - pz, max(0.0, pz - boxes[node, 5]))
    return dx * dx + dy * dy + dz * dz


@_compile
def bvh_nearest_triangles(points, boxes, right, start, count, order, corners, feature_normals):
    """Exact signed distance to the mesh (``MeshDistance.query`` with a :func:`build_bvh` tree).

    Branch and bound: a node is opened only if its box is nearer than the best triangle
    so far, the nearer child first, so the nearest triangle of the whole mesh is found
    (of equally near ones, the first reached). Answers as :func:`nearest_triangles` does
    with every face a candidate.

    Returns:
        dist (N,), closest (N, 3), direction (N, 3) outward unit, face (N,).
    """
    n = len(points)
    dist = np.empty(n)
    closest = np.empty((n, 3))
    direction = np.empty((n, 3))
    face_out = np.empty(n, dtype=np.int64)
    best_point = np.empty(3)
    stack = np.empty(256, dtype=np.int64)
    for i in range(n):
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        best = np.inf
        best_slot, best_feature = 0, 0
        stack[0] = 0
        depth = 1
        while depth > 0:
            depth -= 1
            node = stack[depth]
            if _box_distance2(px, py, pz, boxes, node) >= best:
                continue
            if count[node] > 0:
                for j in range(start[node], start[node] + count[node]):
                    x, y, z, feature = closest_on_corners(
                        px, py, pz, corners[j, 0], corners[j, 1], corners[j, 2], corners[j, 3], corners[j, 4],
                        corners[j, 5], corners[j, 6], corners[j, 7], corners[j, 8])
                    d2 = (px - x) ** 2 + (py - y) ** 2 + (pz - z) ** 2
                    if d2 < best:
                        best, best_slot, best_feature = d2, j, feature
                        best_point[0], best_point[1], best_point[2] = x, y, z
                continue
            left_child, right_child = node + 1, right[node]
            d_left = _box_distance2(px, py, pz, boxes, left_child)
            d_right = _box_distance2(px, py, pz, boxes, right_child)
            # The nearer child goes on top of the stack: it is opened first.
            near_child, far_child, d_near, d_far = left_child, right_child, d_left, d_right
            if d_right < d_left:
                near_child, far_child, d_near, d_far = right_child, left_child, d_right, d_left
            if d_far < best:
                stack[depth] = far_child
                depth += 1
            if d_near < best:
                stack[depth] = near_child
                depth += 1
        _signed_answer(px, py, pz, best, order[best_slot], best_feature, best_point, feature_normals, i, dist,
                       closest, direction, face_out)
    return dist, closest, direction, face_out


@_compile
def _signed_answer(px, py, pz, best, best_face, best_feature, best_point, feature_normals, i, dist, closest,
                   direction, face_out):
    """Row i of a nearest-triangle answer from the closest point found (squared distance
    ``best``): the sign from the closest feature's pseudo-normal, the outward direction."""
    nx = feature_normals[best_face, best_feature, 0]
    ny = feature_normals[best_face, best_feature, 1]
    nz = feature_normals[best_face, best_feature, 2]
    ox, oy, oz = px - best_point[0], py - best_point[1], pz - best_point[2]
    unsigned = np.sqrt(best)
    sign = -1.0 if ox * nx + oy * ny + oz * nz < 0 else 1.0
    if unsigned > 1e-9:
        direction[i, 0] = ox / unsigned * sign
        direction[i, 1] = oy / unsigned * sign
        direction[i, 2] = oz / unsigned * sign
    else:
        norm = max(np.sqrt(nx * nx + ny * ny + nz * nz), 1e-300)
        direction[i, 0], direction[i, 1], direction[i, 2] = nx / norm, ny / norm, nz / norm
    dist[i] = sign * unsigned
    closest[i, 0], closest[i, 1], closest[i, 2] = best_point[0], best_point[1], best_point[2]
    face_out[i] = best_face


@_compile
def nearest_triangles(points, candidates, vertices, faces, feature_normals):
    """Exact signed distance over candidate triangles (``MeshDistance._query_chunk``).

    Args:
        points: (N, 3) query points.
        candidates: (N, C) face indices to test; entries < 0 are skipped.
        vertices: (V, 3), faces: (F, 3) the mesh.
        feature_normals: (F, 7, 3) pseudo-normal of every (face, feature).

    Returns:
        dist (N,), closest (N, 3), direction (N, 3) outward unit, face (N,).
    """
    n, k = candidates.shape
    dist = np.empty(n)
    closest = np.empty((n, 3))
    direction = np.empty((n, 3))
    face_out = np.empty(n, dtype=np.int64)
    cp = np.empty(3)
    best_point = np.empty(3)
    for i in range(n):
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        best = np.inf
        best_face, best_feature = 0, 0
        for j in range(k):
            f = candidates[i, j]
            if f < 0:
                continue
            feature = closest_on_triangle(px, py, pz, vertices, faces[f, 0], faces[f, 1], faces[f, 2], cp)
            d2 = (px - cp[0]) ** 2 + (py - cp[1]) ** 2 + (pz - cp[2]) ** 2
            if d2 < best:  # strict: the first of equal candidates wins, as argmin
                best, best_face, best_feature = d2, f, feature
                best_point[0], best_point[1], best_point[2] = cp[0], cp[1], cp[2]
        _signed_answer(px, py, pz, best, best_face, best_feature, best_point, feature_normals, i, dist, closest,
                       direction, face_out)
    return dist, closest, direction, face_out


@_compile
def nearest_of_pairs(values, point, column, reach):
    """Every point's nearest part among its candidate pairs (``ContactTask.nearest``).

    Args:
        values: (P, 4) distance and gradient of every pair; point: (P,) its contact point,
            point-major (a point's pairs are consecutive); column: (P,) its part.
        reach: (N,) per-point reach: a point whose nearest distance is not below it is left out.

    Returns:
        index (K,), dist (K,), column (K,), grad (K, 3): the first pair of least distance
        of every point within reach.
    """
    p = len(point)
    rows = np.empty(p, dtype=np.int64)
    count = 0
    start = 0
    while start < p:
        end = start + 1
        best = start
        while end < p and point[end] == point[start]:
            if values[end, 0] < values[best, 0]:
                best = end
            end += 1
        if values[best, 0] < reach[point[start]]:
            rows[count] = best
            count += 1
        start = end
    index = np.empty(count, dtype=np.int64)
    dist = np.empty(count)
    col = np.empty(count, dtype=np.int64)
    grad = np.empty((count, 3))
    for r in range(count):
        b = rows[r]
        index[r], dist[r], col[r] = point[b], values[b, 0], column[b]
        grad[r, 0], grad[r, 1], grad[r, 2] = values[b, 1], values[b, 2], values[b, 3]
    return index, dist, col, grad


@_compile
def in_grid(shape, origin, spacing, points):
    """(N,) True where a point lies inside the grid's node box (``ObjectSDF.in_grid``)."""
    n = len(points)
    out = np.empty(n, dtype=np.bool_)
    for i in range(n):
        inside = True
        for k in range(3):
            u = (points[i, k] - origin[k]) / spacing
            if not (u >= 0 and u <= shape[k] - 1):
                inside = False
        out[i] = inside
    return out


OUTSIDE, IN_BAND, FLAT = 1, 2, 4
"""Flags of :func:`grid_query`: outside the grid, within the exact band, no gradient."""


@_compile
def grid_query(table, shape, origin, spacing, points, band):
    """Grid answer of ``ObjectSDF.query`` and which points need the exact mesh.

    Returns:
        values (N, 4): interpolated distance and unit gradient (``grad / max(|grad|, 1e-12)``);
        flags (N,) uint8: OUTSIDE the grid, IN_BAND (|dist| < band, inside the grid),
        FLAT (inside the grid, |grad| < 1e-9).
    """
    values = trilinear(table, shape, origin, spacing, points)
    inside = in_grid(shape, origin, spacing, points)
    flags = np.zeros(len(points), dtype=np.uint8)
    for i in range(len(points)):
        norm = np.sqrt(values[i, 1] ** 2 + values[i, 2] ** 2 + values[i, 3] ** 2)
        div = max(norm, 1e-12)
        values[i, 1], values[i, 2], values[i, 3] = values[i, 1] / div, values[i, 2] / div, values[i, 3] / div
        if not inside[i]:
            flags[i] = OUTSIDE
        else:
            if abs(values[i, 0]) < band:
                flags[i] |= IN_BAND
            if norm < 1e-9:
                flags[i] |= FLAT
    return values, flags


@_compile
def projected_rows(jac_pos, jac_rot, row_of_body, body_pos, bodies, points, directions):
    """``d . (Jp[b] + [(p - x_b) x] Jr[b])`` rows of ``tasks.Kinematics.projected_rows``.

    Args:
        jac_pos, jac_rot: (B, 3, nv) translational / rotational body Jacobians.
        row_of_body: (nbody,) row of every body in them.
        body_pos: (nbody, 3) ``data.xpos``.
        bodies: (N,) body of every point; points, directions: (N, 3).

    Returns:
        (N, nv) rows.
    """
    n, nv = len(bodies), jac_pos.shape[2]
    out = np.empty((n, nv))
    for i in range(n):
        b = bodies[i]
        r = row_of_body[b]
        dx, dy, dz = directions[i, 0], directions[i, 1], directions[i, 2]
        lx, ly, lz = points[i, 0] - body_pos[b, 0], points[i, 1] - body_pos[b, 1], points[i, 2] - body_pos[b, 2]
        cx, cy, cz = ly * dz - lz * dy, lz * dx - lx * dz, lx * dy - ly * dx
        for j in range(nv):
            out[i, j] = (dx * jac_pos[r, 0, j] + dy * jac_pos[r, 1, j] + dz * jac_pos[r, 2, j]
                         + cx * jac_rot[r, 0, j] + cy * jac_rot[r, 1, j] + cz * jac_rot[r, 2, j])
    return out


@_compile
def self_collision_pairs(geom_xpos, geom_xmat, geom_ids, types, sizes, bound_radius, finger, excluded,
                         sample_start, sample_count, sample_local):
    """Samples of one finger against parts of other fingers (``tasks.self_collision_pairs``).

    Geom pairs (a, b) of different fingers (both >= 0, not ``excluded``) whose bounding
    spheres overlap, in row-major (a, b) order; every sample of a (stored geom by geom:
    ``sample_start[a] + range(sample_count[a])``) inside b's bounding sphere gets b's
    signed distance and gradient.

    Returns:
        sample (P,), column (P,) index of b, values (P, 4) distance + world gradient.
    """
    g = len(geom_ids)
    capacity = 256
    sample_out = np.empty(capacity, dtype=np.int64)
    column_out = np.empty(capacity, dtype=np.int64)
    values = np.empty((capacity, 4))
    count = 0
    for a in range(g):
        if finger[a] < 0:
            continue
        ga = geom_ids[a]
        m = geom_xmat[ga]
        for b in range(g):
            if finger[b] < 0 or finger[b] == finger[a] or excluded[a, b]:
                continue
            gb = geom_ids[b]
            apart = np.sqrt((geom_xpos[ga, 0] - geom_xpos[gb, 0]) ** 2 + (geom_xpos[ga, 1] - geom_xpos[gb, 1]) ** 2
                            + (geom_xpos[ga, 2] - geom_xpos[gb, 2]) ** 2)
            if not apart < bound_radius[a] + bound_radius[b]:
                continue
            for s in range(sample_start[a], sample_start[a] + sample_count[a]):
                lx, ly, lz = sample_local[s, 0], sample_local[s, 1], sample_local[s, 2]
                px = geom_xpos[ga, 0] + m[0] * lx + m[1] * ly + m[2] * lz
                py = geom_xpos[ga, 1] + m[3] * lx + m[4] * ly + m[5] * lz
                pz = geom_xpos[ga, 2] + m[6] * lx + m[7] * ly + m[8] * lz
                gap = np.sqrt((px - geom_xpos[gb, 0]) ** 2 + (py - geom_xpos[gb, 1]) ** 2
                              + (pz - geom_xpos[gb, 2]) ** 2)
                if not gap < bound_radius[b]:
                    continue
                if count == capacity:
                    capacity *= 2
                    sample_out = _grown_int(sample_out, count, capacity)
                    column_out = _grown_int(column_out, count, capacity)
                    grown = np.empty((capacity, 4))
                    grown[:count] = values[:count]
                    values = grown
                pair_world(geom_xpos, geom_xmat, gb, types[b], sizes[b], px, py, pz, values, count)
                sample_out[count] = s
                column_out[count] = b
                count += 1
    return sample_out[:count].copy(), column_out[:count].copy(), values[:count].copy()


@_compile
def _hand_points(geom_xpos, geom_xmat, geom_ids, close, start, count, local, shape, origin, spacing, cell_minima,
                 floor):
    """World positions of the points fixed in the ``close`` geoms (stored geom by geom:
    ``start[g] + range(count[g])``, at ``local``) that lie inside the grid, and their
    indices; a point whose cell's least node distance (``cell_minima``, see
    ``ObjectSDF.cell_minima``) exceeds ``floor`` is left out (its grid distance does)."""
    total = 0
    for j in range(len(geom_ids)):
        if close[j]:
            total += count[j]
    points = np.empty((total, 3))
    index = np.empty(total, dtype=np.int64)
    kept = 0
    for j in range(len(geom_ids)):
        if not close[j]:
            continue
        geom = geom_ids[j]
        m = geom_xmat[geom]
        for s in range(start[j], start[j] + count[j]):
            lx, ly, lz = local[s, 0], local[s, 1], local[s, 2]
            # The same products and sums, in the same order, as tasks.geom_points_world.
            points[kept, 0] = geom_xpos[geom, 0] + (m[0] * lx + m[1] * ly + m[2] * lz)
            points[kept, 1] = geom_xpos[geom, 1] + (m[3] * lx + m[4] * ly + m[5] * lz)
            points[kept, 2] = geom_xpos[geom, 2] + (m[6] * lx + m[7] * ly + m[8] * lz)
            keep = True
            cell = 0
            for k in range(3):
                u = (points[kept, k] - origin[k]) / spacing
                if not (u >= 0 and u <= shape[k] - 1):
                    keep = False
                    break
                # The cell trilinear() interpolates the point in, its index in C order.
                cell = cell * (shape[k] - 1) + min(np.int64(u), shape[k] - 2)
            if keep and cell_minima[cell] > floor:
                keep = False
            if keep:
                index[kept] = s
                kept += 1
    return index[:kept].copy(), points[:kept].copy()


@_compile
def hand_object_queries(geom_xpos, geom_xmat, geom_ids, bound_radius, reach, sample_start, sample_count,
                        sample_local, probe_start, probe_count, probe_local, probe_radius, thumb, table, shape,
                        origin, spacing, band, cell_minima, sample_floor):
    """The grid part of ``tasks.PenetrationTask.object_queries`` in one pass.

    Geom centres inside the grid get the grid distance; a geom whose centre is farther
    than its bounding radius + ``reach`` keeps no sample and no axis probe. Off the grid,
    the centre's distance to the grid's box (which holds the object) stands in for it: a
    palm can reach the object from a centre beyond the grid's padding. The samples of
    the other geoms (stored geom by geom: ``sample_start[g] + range(sample_count[g])``),
    then their axis probes (``probe_start``, ``probe_count``, ``probe_local``), that lie
    inside the grid, then the thumb point if inside, are looked up with :func:`grid_query`;
    a sample whose cell's least node distance (``cell_minima``) exceeds ``sample_floor`` is
    left out, as its grid distance does (no caller needs a sample beyond the margin).
    A probe's answer is that of its ball: the distance less ``probe_radius``, flagged
    IN_BAND when that is below ``band`` (inside the object included).

    Returns:
        exact_centres: True if a centre inside the grid lies within ``band`` of the
            surface (its distance needs the exact mesh): the caller then takes the
            general path and the other outputs are empty.
        samples_idx (S,), samples (S, 3): kept sample indices and world positions;
        probes_idx (Q,), probes (Q, 3): kept probe indices and world positions;
        thumb_near: the thumb point is inside the grid;
        values (S + Q [+1], 4), flags (S + Q [+1],): :func:`grid_query`'s answer for the
            samples, the probes (their balls) and the thumb point last.
    """
    g = len(geom_ids)
    centres = np.empty((g, 3))
    for j in range(g):
        for k in range(3):
            centres[j, k] = geom_xpos[geom_ids[j], k]
    inside = in_grid(shape, origin, spacing, centres)
    centre_values = trilinear(table, shape, origin, spacing, centres)
    close = np.zeros(g, dtype=np.bool_)
    for j in range(g):
        if not inside[j]:
            off = 0.0
            for k in range(3):
                upper = origin[k] + (shape[k] - 1) * spacing
                gap = max(origin[k] - centres[j, k], centres[j, k] - upper, 0.0)
                off += gap * gap
            if np.sqrt(off) < bound_radius[j] + reach:
                close[j] = True
            continue
        if abs(centre_values[j, 0]) < band:
            return True, np.empty(0, dtype=np.int64), np.empty((0, 3)), np.empty(0, dtype=np.int64), \
                np.empty((0, 3)), False, np.empty((0, 4)), np.empty(0, dtype=np.uint8)
        if centre_values[j, 0] < bound_radius[j] + reach:
            close[j] = True
    samples_idx, samples = _hand_points(geom_xpos, geom_xmat, geom_ids, close, sample_start, sample_count,
                                        sample_local, shape, origin, spacing, cell_minima, sample_floor)
    probes_idx, probes = _hand_points(geom_xpos, geom_xmat, geom_ids, close, probe_start, probe_count,
                                      probe_local, shape, origin, spacing, cell_minima, np.inf)
    thumb_near = True
    for k in range(3):
        u = (thumb[k] - origin[k]) / spacing
        if not (u >= 0 and u <= shape[k] - 1):
            thumb_near = False
    n_samples, n_probes = len(samples_idx), len(probes_idx)
    points = np.empty((n_samples + n_probes + (1 if thumb_near else 0), 3))
    points[:n_samples] = samples
    points[n_samples:n_samples + n_probes] = probes
    if thumb_near:
        points[-1] = thumb
    values, flags = grid_query(table, shape, origin, spacing, points, band)
    for q in range(n_probes):
        row = n_samples + q
        values[row, 0] -= probe_radius[probes_idx[q]]
        flag = flags[row] & (255 - IN_BAND)
        if band > 0.0 and values[row, 0] < band:
            flag |= IN_BAND
        flags[row] = flag
    return False, samples_idx, samples, probes_idx, probes, thumb_near, values, flags


@_compile
def moved_beyond(geom_xpos, geom_xmat, geom_ids, reference_pos, reference_mat, bound_radius, margin):
    """True if some geom has moved by more than ``margin`` since the reference poses
    (``tasks.ContactTask._moved_since``): centre shift + bounding radius x rotation angle.

    Args:
        reference_pos: (G, 3) geom centres then; reference_mat: (G, 3, 3) their rotations.
    """
    for j in range(len(geom_ids)):
        geom = geom_ids[j]
        shift = np.sqrt((geom_xpos[geom, 0] - reference_pos[j, 0]) ** 2
                        + (geom_xpos[geom, 1] - reference_pos[j, 1]) ** 2
                        + (geom_xpos[geom, 2] - reference_pos[j, 2]) ** 2)
        trace = 0.0
        for a in range(3):
            for b in range(3):
                trace += geom_xmat[geom, 3 * a + b] * reference_mat[j, a, b]
        cos = min(max((trace - 1.0) / 2.0, -1.0), 1.0)
        if shift + bound_radius[j] * np.arccos(cos) > margin:
            return True
    return False


@_compile
def contact_terms(index, dist, grad, attractive, normals, tau_n, gate_band_cos, line_radius, repulse_distance,
                  attract_distance, tolerance):
    """The per-point part of ``tasks.ContactTask._geometry`` (the gates of ``_gates``).

    Args:
        index, dist, grad: (P,), (P,), (P, 3) points in reach, their nearest part's
            distance and gradient.
        attractive, normals: (N,), (N, 3) labels and normals of all contact points.
        The rest: the parameters of the same names (metres; tau_n and gate_band_cos in |cos|).

    Returns:
        true_gate (P,): repulsive gate s in [0, 1] (0 for attractive points);
        pulling (A,): rows (into index) of attractive points with a residual;
        attract (A,): their residual SDF - clip(SDF, 0, tolerance);
        reached: attractive points within attract_distance;
        attract_sq, push_sq: sum of attract**2 and of (s (d_r - SDF))**2 over pushing points.
    """
    p = len(index)
    true_gate = np.zeros(p)
    pulling = np.empty(p, dtype=np.int64)
    attract = np.empty(p)
    count = 0
    reached = 0
    attract_sq = 0.0
    push_sq = 0.0
    for r in range(p):
        i = index[r]
        d = dist[r]
        if attractive[i]:
            if d < attract_distance:
                reached += 1
                if not (d >= 0.0 and d <= tolerance):
                    residual = d - min(max(d, 0.0), tolerance)
                    pulling[count] = r
                    attract[count] = residual
                    attract_sq += residual * residual
                    count += 1
            continue
        if not d < repulse_distance:
            continue
        cos = abs(grad[r, 0] * normals[i, 0] + grad[r, 1] * normals[i, 1] + grad[r, 2] * normals[i, 2])
        off_line = abs(d) * np.sqrt(min(max(1.0 - cos * cos, 0.0), 1.0))
        s_cos = min(max((cos - tau_n) / gate_band_cos, 0.0), 1.0)
        s_line = min(max((line_radius - off_line) / (0.25 * line_radius), 0.0), 1.0)
        gate = s_cos * s_line
        true_gate[r] = gate
        if gate > 0.0:
            push = gate * (repulse_distance - d)
            push_sq += push * push
    return true_gate, pulling[:count].copy(), attract[:count].copy(), reached, attract_sq, push_sq


@_compile
def contact_residuals(pulling, attract, gate, repulsive, dist, sqrt_w_a, sqrt_w_r, repulse_distance):
    """Residual rows of ``tasks.ContactTask._evaluate`` under the gates ``gate`` (P,).

    Returns:
        selected (K,): the pulling rows, then the pushing ones (repulsive, gate > 0);
        error (K,): sqrt(w_a) * attract, then sqrt(w_r) s (d_r - SDF);
        sign (K,): the factor of g . J_p in each row's Jacobian (-scale, then +scale).
    """
    a = len(pulling)
    pushing = 0
    for r in range(len(dist)):
        if repulsive[r] and gate[r] > 0.0:
            pushing += 1
    selected = np.empty(a + pushing, dtype=np.int64)
    error = np.empty(a + pushing)
    sign = np.empty(a + pushing)
    for k in range(a):
        selected[k] = pulling[k]
        error[k] = sqrt_w_a * attract[k]
        sign[k] = -sqrt_w_a
    k = a
    for r in range(len(dist)):
        if repulsive[r] and gate[r] > 0.0:
            scale = sqrt_w_r * gate[r]
            selected[k] = r
            error[k] = scale * (repulse_distance - dist[r])
            sign[k] = scale
            k += 1
    return selected, error, sign


@_compile
def contact_rows(jac_pos, jac_rot, row_of_body, body_pos, geom_body, column, contact_points, index, grad, dist,
                 selected, sign, margin):
    """Jacobian rows of ``tasks.ContactTask._jacobian``: ``sign * g . J_p`` of the selected
    points, and the unsigned rows of the points within ``margin`` (PenetrationLimit's),
    each point's row computed once.

    Returns:
        selected_rows (K, nv), near_rows (M, nv) in point order.
    """
    p, nv = len(dist), jac_pos.shape[2]
    wanted = np.zeros(p, dtype=np.bool_)
    near = 0
    for r in range(p):
        if dist[r] < margin:
            wanted[r] = True
            near += 1
    for k in range(len(selected)):
        wanted[selected[k]] = True
    row_of = np.full(p, -1, dtype=np.int64)
    count = 0
    for r in range(p):
        if wanted[r]:
            row_of[r] = count
            count += 1
    bodies = np.empty(count, dtype=np.int64)
    points = np.empty((count, 3))
    directions = np.empty((count, 3))
    for r in range(p):
        u = row_of[r]
        if u >= 0:
            bodies[u] = geom_body[column[r]]
            for c in range(3):
                points[u, c] = contact_points[index[r], c]
                directions[u, c] = grad[r, c]
    rows = projected_rows(jac_pos, jac_rot, row_of_body, body_pos, bodies, points, directions)
    selected_rows = np.empty((len(selected), nv))
    for k in range(len(selected)):
        u = row_of[selected[k]]
        for j in range(nv):
            selected_rows[k, j] = sign[k] * rows[u, j]
    near_rows = np.empty((near, nv))
    m = 0
    for r in range(p):
        if dist[r] < margin:
            u = row_of[r]
            for j in range(nv):
                near_rows[m, j] = rows[u, j]
            m += 1
    return selected_rows, near_rows


@_compile
def penetration_rows(rows_hand, dist_hand, rows_object, dist_object, margin, bound, allowance, step_bound):
    """Rows ``G dq <= h`` of ``tasks.PenetrationLimit``: ``-rows_hand`` (hand samples) and
    ``rows_object`` (contact points within ``margin``, of the (P,) ``dist_object``), each with
    ``h = max(SDF + allowance, 0)``; rows deeper than ``bound`` are left out, and so are rows
    that no step in the box |dq_i| <= step_bound_i can violate (h > 1.001 |G| @ step_bound;
    no box test if step_bound is empty).

    Returns:
        G (K, nv), h (K,).
    """
    nh, nv = len(dist_hand), rows_hand.shape[1]
    no = 0
    for r in range(len(dist_object)):
        if dist_object[r] < margin:
            no += 1
    G = np.empty((nh + no, nv))
    h = np.empty(nh + no)
    count = 0
    o = 0
    for r in range(nh + len(dist_object)):
        if r < nh:
            d = dist_hand[r]
        else:
            d = dist_object[r - nh]
            if not d < margin:
                continue
        src = r if r < nh else o
        if r >= nh:
            o += 1
        if not d >= -bound:
            continue
        limit = max(d + allowance, 0.0)
        reach = 0.0
        for j in range(nv):
            value = -rows_hand[src, j] if r < nh else rows_object[src, j]
            G[count, j] = value
            if len(step_bound):
                reach += abs(value) * step_bound[j]
        if len(step_bound) and limit > 1.001 * reach:
            continue
        h[count] = limit
        count += 1
    return G[:count].copy(), h[:count].copy()


@_compile
def penetration_terms(samples_idx, samples, dist, grad, sample_body, margin):
    """The per-sample part of ``tasks.PenetrationTask._evaluate``: the samples within
    ``margin`` of the object (the limit's rows) and, among them, those inside it.

    Returns:
        near_points (M, 3), near_dist (M,), near_grad (M, 3), near_bodies (M,),
        inside_of_near (K,) rows of the near samples inside (SDF < 0), depth (the deepest
        penetration, >= 0), metres.
    """
    n = len(dist)
    m = 0
    k = 0
    depth = 0.0
    for r in range(n):
        if dist[r] < margin:
            m += 1
            if dist[r] < 0.0:
                k += 1
        depth = max(depth, -dist[r])
    near_points = np.empty((m, 3))
    near_dist = np.empty(m)
    near_grad = np.empty((m, 3))
    near_bodies = np.empty(m, dtype=np.int64)
    inside_of_near = np.empty(k, dtype=np.int64)
    m = 0
    k = 0
    for r in range(n):
        if dist[r] < margin:
            for c in range(3):
                near_points[m, c] = samples[r, c]
                near_grad[m, c] = grad[r, c]
            near_dist[m] = dist[r]
            near_bodies[m] = sample_body[samples_idx[r]]
            if dist[r] < 0.0:
                inside_of_near[k] = m
                k += 1
            m += 1
    return near_points, near_dist, near_grad, near_bodies, inside_of_near, depth
