"""Signed distance to an object's surface: positive outside, negative inside (MuJoCo's sign).

Two layers, chosen by measurement (``benchmarks/bench_prepare.py``):

* :class:`MeshDistance` is exact. Compiled (numba), a bounding-volume hierarchy over the
  triangles finds the nearest triangle of the whole mesh by branch and bound (2.6-6.7x the
  KD-tree candidates below on the optimizer's 45-point calls, 10-22x on points spread
  around the object: bench_prepare.md). Without numba, candidate triangles come from a
  KD-tree over dense surface samples (the centroid and a point near each corner of every
  triangle of the surface split to edges of at most 5 mm, each naming the mesh triangle it
  lies on); they usually hold the nearest triangle but not always (misses of up to 0.6 mm
  near the surface of the bundled objects, a sign flip in 100,000 points). Both test the
  mesh's own triangles. The sign
  comes from the angle-weighted pseudo-normal of the closest feature (face, edge or
  vertex), which is exact for a closed, consistently wound mesh (Baerentzen and Aanaes
  2005) and needs no ray casting.
* :class:`ObjectSDF` samples :class:`MeshDistance` once on a regular grid around the object
  and answers queries inside the grid by trilinear interpolation (of the distance and of its
  central-difference gradient, ~1 M points/s); points outside the grid, and points within one
  cell of the surface (where thin walls and contacts need the exact answer), go to the exact
  query (~0.1 M points/s).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from pipeline import kernels
from pipeline.errors import StageError
from pipeline.io import load_npz, save_npz

# np.clip's Python wrapper costs more than the arithmetic on the few hundred points
# the optimizer queries per call; the ufunc underneath is the same operation.
_clip = getattr(getattr(np, "_core", np).umath, "clip", np.clip)

# Feature codes of the closest point on a triangle (a, b, c) = face vertices (0, 1, 2).
_FACE, _VERT_A, _VERT_B, _VERT_C, _EDGE_AB, _EDGE_BC, _EDGE_CA = range(7)


def closest_point_on_triangles(
    points: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Closest point on each triangle to each point (Ericson, Real-Time Collision Detection 5.1.5).

    Args:
        points, a, b, c: (..., 3) query points and triangle corners, broadcast together.

    Returns:
        closest (..., 3) and feature (...,) int8: 0 face interior, 1-3 vertex a/b/c,
        4 edge ab, 5 edge bc, 6 edge ca.
    """
    ab, ac = b - a, c - a
    ap, bp, cp = points - a, points - b, points - c
    d1, d2 = np.einsum("...i,...i", ab, ap), np.einsum("...i,...i", ac, ap)
    d3, d4 = np.einsum("...i,...i", ab, bp), np.einsum("...i,...i", ac, bp)
    d5, d6 = np.einsum("...i,...i", ab, cp), np.einsum("...i,...i", ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2

    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v_face = np.where(denom != 0, vb / denom, 0.0)
        w_face = np.where(denom != 0, vc / denom, 0.0)
        t_ab = _clip(np.where(d1 - d3 != 0, d1 / (d1 - d3), 0.0), 0, 1)
        t_ca = _clip(np.where(d2 - d6 != 0, d2 / (d2 - d6), 0.0), 0, 1)
        e43, e56 = d4 - d3, d5 - d6
        t_bc = _clip(np.where(e43 + e56 != 0, e43 / (e43 + e56), 0.0), 0, 1)

    closest = a + ab * v_face[..., None] + ac * w_face[..., None]
    feature = np.full(d1.shape, _FACE, dtype=np.int8)
    # Ericson's tests in reverse order of precedence, so the earlier (higher-priority) test wins.
    regions = [
        ((va <= 0) & (e43 >= 0) & (e56 >= 0), _EDGE_BC, b + (c - b) * t_bc[..., None]),
        ((vb <= 0) & (d2 >= 0) & (d6 <= 0), _EDGE_CA, a + ac * t_ca[..., None]),
        ((d6 >= 0) & (d5 <= d6), _VERT_C, c),
        ((vc <= 0) & (d1 >= 0) & (d3 <= 0), _EDGE_AB, a + ab * t_ab[..., None]),
        ((d3 >= 0) & (d4 <= d3), _VERT_B, b),
        ((d1 <= 0) & (d2 <= 0), _VERT_A, a),
    ]
    for mask, code, point in regions:
        np.copyto(closest, point, where=mask[..., None])
        feature[mask] = code
    return closest, feature


SLIVER_HEIGHT_M = 1e-6
"""Triangles lower than this (their area over their longest edge; a micrometre) weigh in
the pseudo-normals of their edges and corners in proportion to their height, and a point
closest to the inside of one takes the sign of its longest edge: a cross product of edges
whose height rounds away carries no direction. Measured by height, not area: a sliver 80 mm
long and 7 nm high (ContactDB's water bottle) has a large area and a normal that a 5 nm
rounding of its corners (an OBJ round trip) turned over, with the sign of every point
closest to it, up to 69 mm away."""


class MeshDistance:
    """Exact signed distance, closest point and outward direction for a triangle mesh.

    Args:
        mesh: the surface (metres). Closed and consistently wound for a meaningful sign.
        max_edge_m: edges longer than this are split before sampling, metres.
        candidates: nearest samples whose triangles are tested exactly per query (the
            numpy path, and the grid build's reuse of its neighbours' triangles).
    """

    def __init__(self, mesh: trimesh.Trimesh, max_edge_m: float = 0.005, candidates: int = 8):
        surface = trimesh.Trimesh(np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces), process=False)
        # The edge and corner pseudo-normals need the triangles joined at shared corners: a
        # triangle soup (an STL read without merging) gets its coincident corners merged. The
        # faces keep their order, so the face index of an answer is the mesh's.
        surface.merge_vertices()
        self.vertices = np.asarray(surface.vertices, dtype=np.float64)
        self.faces = np.asarray(surface.faces, dtype=np.int64)
        self.candidates = candidates
        face_normals = np.asarray(surface.face_normals, dtype=np.float64)

        # Pseudo-normals (Baerentzen and Aanaes 2005): faces as is; edges the sum of their two
        # faces; vertices the sum of their faces weighted by the face's angle there. Only
        # those weights make the sign exact: weighting by area as well gave 162 sign errors
        # in 6000 points around the knife, whose vertices join triangles of very different
        # sizes. A sliver lower than SLIVER_HEIGHT_M, whose normal is rounding noise, counts less.
        edge_lengths = np.asarray(surface.edges_unique_length)[surface.faces_unique_edges]  # (F, 3)
        height = 2.0 * np.asarray(surface.area_faces) / np.maximum(edge_lengths.max(axis=1), 1e-300)
        trust = np.minimum(height / SLIVER_HEIGHT_M, 1.0)[:, None]
        edge_normals = np.zeros((len(surface.edges_unique), 3))
        np.add.at(edge_normals, surface.faces_unique_edges.reshape(-1), np.repeat(face_normals * trust, 3, axis=0))
        vertex_normals = np.zeros_like(self.vertices)
        weights = np.asarray(surface.face_angles) * trust  # (F,3)
        np.add.at(vertex_normals, self.faces.reshape(-1), (face_normals[:, None, :] * weights[:, :, None]).reshape(-1, 3))
        own = face_normals.copy()
        sliver = trust[:, 0] < 1.0
        longest = surface.faces_unique_edges[np.arange(len(self.faces)), np.argmax(edge_lengths, axis=1)]
        own[sliver] = edge_normals[longest[sliver]]
        # Pseudo-normal of every (face, closest feature) in feature-code order, so a query
        # picks its normal with one gather: face, vertices a b c, edges ab bc ca.
        self._feature_normals = np.concatenate(
            [own[:, None], vertex_normals[self.faces], edge_normals[surface.faces_unique_edges]],
            axis=1)  # (F, 7, 3)

        # Samples: the centroid and a point near each corner of every triangle of the surface
        # split to edges of at most max_edge_m, each naming the mesh face it lies on. Long,
        # skinny triangles (revolved profiles, caps) would otherwise hide behind the samples
        # of their neighbours. Only the samples come from the split: the queries test the
        # mesh's own faces (5-80x fewer for the bundled objects: a shallower tree).
        split_vertices, split_faces, parent = trimesh.remesh.subdivide_to_size(
            self.vertices, self.faces, max_edge_m, return_index=True)
        tri = split_vertices[split_faces]  # (S,3,3)
        bary = np.array([[1 / 3, 1 / 3, 1 / 3], [0.8, 0.1, 0.1], [0.1, 0.8, 0.1], [0.1, 0.1, 0.8]])
        self._samples = np.einsum("sk,fkd->fsd", bary, tri).reshape(-1, 3)
        self._sample_faces = np.repeat(np.asarray(parent, dtype=np.int64), len(bary))
        self._kd_tree: cKDTree | None = None
        self._bvh: tuple | None = None

    @property
    def _tree(self) -> cKDTree:
        """KD-tree over the surface samples (the numpy path's candidates; the grid build's
        band test), built on first use."""
        if self._kd_tree is None:
            self._kd_tree = cKDTree(self._samples)
        return self._kd_tree

    def _hierarchy(self) -> tuple:
        """The compiled path's bounding-volume hierarchy (:func:`pipeline.kernels.build_bvh`),
        built on first use."""
        if self._bvh is None:
            self._bvh = kernels.build_bvh(self.vertices, self.faces, kernels.BVH_LEAF_FACES)
        return self._bvh

    def sample_candidates(self, points: np.ndarray) -> np.ndarray:
        """(N, k) the triangles of the ``candidates`` surface samples nearest to each point
        (N, 3): the numpy path's candidates, which :meth:`query_with_faces` also takes."""
        k = min(self.candidates, self._tree.n)
        _, nearest = self._tree.query(points, k=k)
        return np.take(self._sample_faces, np.asarray(nearest).reshape(len(points), k))

    def query(self, points: np.ndarray, chunk: int = 16384) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Signed distance (N,), closest surface point (N,3) and outward unit direction (N,3).

        The direction is (point - closest) / distance away from the surface and the feature's
        pseudo-normal on it; both point outward.
        """
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if len(points) <= chunk:  # the optimizer's few dozen points: no chunk buffers
            return self._query_chunk(points, None)[:3]
        return self.query_with_faces(points, chunk)[:3]

    def query_with_faces(self, points: np.ndarray, chunk: int = 16384, candidate_faces: np.ndarray | None = None):
        """Like :meth:`query`, plus the index (N,) of the closest triangle of the split mesh.

        Args:
            candidate_faces: (N, C) triangles to test instead of the KD-tree's candidates
                (-1 entries are ignored); used by the grid build to reuse its neighbours'.
        """
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        dist = np.empty(len(points))
        closest = np.empty((len(points), 3))
        normal = np.empty((len(points), 3))
        face = np.empty(len(points), dtype=np.int64)
        for start in range(0, len(points), chunk):
            sl = slice(start, start + chunk)
            given = None if candidate_faces is None else candidate_faces[sl]
            dist[sl], closest[sl], normal[sl], face[sl] = self._query_chunk(points[sl], given)
        return dist, closest, normal, face

    def _query_chunk(self, p: np.ndarray, cand: np.ndarray | None):
        if cand is None and kernels.AVAILABLE:
            # Every face a candidate: the nearest triangle of the mesh, by branch and bound.
            return kernels.bvh_nearest_triangles(np.ascontiguousarray(p), *self._hierarchy(), self._feature_normals)
        if cand is None:
            cand = self.sample_candidates(p)  # all valid
            valid = None
        else:
            valid = cand >= 0
            cand = np.where(valid, cand, 0)
        if kernels.AVAILABLE:
            # The same Ericson regions and pseudo-normal sign, one compiled loop per point.
            return kernels.nearest_triangles(p, np.ascontiguousarray(cand) if valid is None
                                             else np.where(valid, cand, -1),
                                             self.vertices, self.faces, self._feature_normals)
        tri = np.take(self.vertices, np.take(self.faces, cand, axis=0), axis=0)  # (N,k,3,3)
        cp, feat = closest_point_on_triangles(p[:, None, :], tri[..., 0, :], tri[..., 1, :], tri[..., 2, :])
        d2 = ((p[:, None, :] - cp) ** 2).sum(-1)
        if valid is not None:
            d2 = np.where(valid, d2, np.inf)
        best = d2.argmin(1)
        rows = np.arange(len(p))
        face = cand[rows, best]
        closest = cp[rows, best]
        feature = feat[rows, best]
        pseudo = self._feature_normals[face, feature]

        offset = p - closest
        unsigned = np.sqrt(d2[rows, best])
        sign = np.where(np.einsum("ij,ij->i", offset, pseudo) < 0, -1.0, 1.0)
        pseudo_unit = pseudo / np.maximum(np.linalg.norm(pseudo, axis=1, keepdims=True), 1e-300)
        with np.errstate(invalid="ignore", divide="ignore"):
            direction = np.where(unsigned[:, None] > 1e-9, offset / unsigned[:, None] * sign[:, None], pseudo_unit)
        return sign * unsigned, closest, direction, face


def grid_signed_distance(exact: MeshDistance, nodes: np.ndarray, spacing: float) -> np.ndarray:
    """Signed distance at every node of a regular grid (nx, ny, nz, 3) -> (nx, ny, nz).

    A nearest-neighbour query is slow far from the surface (many samples lie at nearly the
    same distance), so only the band of nodes within three cells of the surface is queried
    exactly. Every other node measures its distance to the closest surface points found for
    the band nodes around the band node nearest to it (a Euclidean distance transform finds
    that one), and takes its sign: the segment to it does not cross the surface. Those
    distances are upper bounds, tight to a small fraction of a cell (see test_sdf.py).
    """
    from scipy import ndimage

    shape = nodes.shape[:3]
    reach = 3.0 * spacing
    gap, _ = exact._tree.query(nodes.reshape(-1, 3), k=1, distance_upper_bound=reach)
    band = (gap < reach).reshape(shape)
    values = np.empty(shape)
    closest = np.zeros(shape + (3,))
    values[band], closest[band], _ = exact.query(nodes[band])
    if band.all():
        return values
    far = ~band
    anchor = ndimage.distance_transform_edt(far, return_distances=False, return_indices=True)[:, far].T
    offsets = np.array(np.meshgrid(*[[-2, 0, 2]] * 3, indexing="ij")).reshape(3, -1).T  # (27,3)
    points = nodes[far]
    best = np.full(len(points), np.inf)
    for offset in offsets:
        q = np.clip(anchor + offset, 0, np.array(shape) - 1)
        usable = band[q[:, 0], q[:, 1], q[:, 2]]
        d = np.linalg.norm(points - closest[q[:, 0], q[:, 1], q[:, 2]], axis=1)
        best = np.where(usable, np.minimum(best, d), best)
    values[far] = best * np.sign(values[anchor[:, 0], anchor[:, 1], anchor[:, 2]])
    return values


# The 8 corners of a grid cell as (i, j, k) offsets in {0, 1}.
_CORNERS = np.array([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)])


@dataclass
class ObjectSDF:
    """Signed distance to the object surface from a precomputed grid, exact outside it.

    Attributes:
        origin: (3,) position of grid node (0, 0, 0), metres.
        spacing: grid step, metres (the same along x, y, z).
        values: (nx, ny, nz) float32 signed distances at the nodes, metres.
        mesh: the surface, for exact queries outside the grid.
    """

    origin: np.ndarray
    spacing: float
    values: np.ndarray
    mesh: trimesh.Trimesh
    exact_band_cells: float = 1.0
    """Points whose interpolated distance is within this many cells of the surface are answered
    exactly: trilinear interpolation cannot see walls thinner than a cell (a knife blade, a
    glass), and contacts need sub-millimetre distances. 0 turns it off (grid only)."""
    _exact: MeshDistance | None = field(default=None, repr=False)
    _table: np.ndarray | None = field(default=None, repr=False)
    _grid: tuple | None = field(default=None, repr=False)
    _cell_minima: np.ndarray | None = field(default=None, repr=False)

    @classmethod
    def build(cls, mesh: trimesh.Trimesh, resolution: int = 64, padding_m: float = 0.05,
              max_spacing_m: float = 0.003) -> "ObjectSDF":
        """Samples the exact signed distance on a grid covering the bounds plus ``padding_m``.

        Args:
            mesh: the object surface, metres.
            resolution: number of cells along the largest side of the padded box.
            padding_m: margin around the mesh bounds, metres.
            max_spacing_m: the cell size is never larger (long objects get more cells).
        """
        lo = mesh.bounds[0] - padding_m
        hi = mesh.bounds[1] + padding_m
        spacing = float(min((hi - lo).max() / resolution, max_spacing_m))
        shape = np.ceil((hi - lo) / spacing).astype(int) + 1
        axes = [lo[i] + spacing * np.arange(shape[i]) for i in range(3)]
        nodes = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
        exact = MeshDistance(mesh)
        values = grid_signed_distance(exact, nodes, spacing).astype(np.float32)
        return cls(origin=lo.astype(np.float64), spacing=spacing, values=values, mesh=mesh, _exact=exact)

    def save(self, path: Path) -> None:
        """Writes ``origin``, ``spacing`` and ``values`` to an npz file (atomically)."""
        save_npz(path, origin=self.origin, spacing=np.float64(self.spacing), values=self.values)

    @classmethod
    def load(cls, path: Path, mesh: trimesh.Trimesh) -> "ObjectSDF":
        """Reads a grid written by :meth:`save`; ``mesh`` serves queries outside it."""
        try:
            data = load_npz(path)
            return cls(origin=data["origin"], spacing=float(data["spacing"]), values=data["values"], mesh=mesh)
        except (OSError, KeyError, ValueError) as error:
            raise StageError(f"{path}: unreadable SDF grid ({error}); run prepare again") from None

    @property
    def exact(self) -> MeshDistance:
        """The exact query, built on first use (its KD-tree takes a fraction of a second)."""
        if self._exact is None:
            self._exact = MeshDistance(self.mesh)
        return self._exact

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.values.shape)  # type: ignore[return-value]

    def _interp_table(self) -> np.ndarray:
        # Distance and its central-difference gradient per node, interpolated the same way,
        # stacked as one (nx * ny * nz, 4) table so one gather fetches all four channels.
        if self._table is None:
            values = np.asarray(self.values, dtype=np.float64)
            channels = [values, *np.gradient(values, self.spacing)]
            self._table = np.ascontiguousarray(np.stack(channels, axis=-1).reshape(-1, 4))
        return self._table

    def _cells(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(u (N, 3), corner (N, 3)): points (N, 3) in grid coordinates clamped into the grid,
        and the node index of the cell that interpolates each (its lowest corner)."""
        shape = np.array(self.values.shape)
        u = _clip((points - self.origin) / self.spacing, 0.0, shape - 1)
        return u, np.minimum(u.astype(np.int64), shape - 2)

    def cell_minima(self) -> np.ndarray:
        """((nx - 1) * (ny - 1) * (nz - 1),) every cell's least node distance, metres, cells
        in C order. Trilinear interpolation weighs a cell's 8 nodes with weights >= 0 that
        sum to 1, so no point of the cell gets a grid distance below it: a cheap lower bound
        that lets a caller skip points that cannot be near the surface."""
        if self._cell_minima is None:
            values = np.asarray(self.values, dtype=np.float64)
            least = values[:-1, :-1, :-1]
            for i, j, k in _CORNERS[1:]:
                least = np.minimum(least, values[i:values.shape[0] - 1 + i, j:values.shape[1] - 1 + j,
                                                 k:values.shape[2] - 1 + k])
            self._cell_minima = np.ascontiguousarray(least.reshape(-1))
        return self._cell_minima

    def grid_lower_bound(self, points: np.ndarray) -> np.ndarray:
        """(N,) a lower bound, metres, on the grid distance of points (N, 3) inside the grid
        (:meth:`in_grid`): :meth:`cell_minima` of the cell that interpolates them."""
        _, cell = self._cells(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        _, ny, nz = self.values.shape
        return self.cell_minima()[cell @ np.array([(ny - 1) * (nz - 1), nz - 1, 1])]

    def in_grid(self, points: np.ndarray) -> np.ndarray:
        """(N,) True where a point lies inside the grid (interpolated), False where exact."""
        if kernels.AVAILABLE:
            return kernels.in_grid(np.array(self.values.shape), np.asarray(self.origin, dtype=np.float64),
                                   float(self.spacing), np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3))
        u = (np.asarray(points, dtype=np.float64).reshape(-1, 3) - self.origin) / self.spacing
        return np.all((u >= 0) & (u <= np.array(self.values.shape) - 1), axis=1)

    def grid_box_distance(self, points: np.ndarray) -> np.ndarray:
        """(N,) distance in metres from points (N, 3) to the grid's node box, 0 inside it.
        The object lies inside that box, so off the grid this bounds the object's distance
        from below."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        lower = np.asarray(self.origin, dtype=np.float64)
        upper = lower + (np.array(self.values.shape) - 1) * self.spacing
        return np.linalg.norm(np.maximum(0.0, np.maximum(lower - points, points - upper)), axis=1)

    def _interpolate(self, points: np.ndarray) -> np.ndarray:
        """(N, 4) trilinear distance and gradient at points inside the grid.

        One gather of the 8 cell corners from the stacked table, weighted in one einsum:
        the same trilinear interpolation as scipy's map_coordinates (order 1) per channel,
        without its per-call overhead (the optimizer queries a few hundred points at a time).
        """
        shape = np.array(self.values.shape)
        if kernels.AVAILABLE:
            return kernels.trilinear(self._interp_table(), shape, np.asarray(self.origin, dtype=np.float64),
                                     float(self.spacing), np.ascontiguousarray(points, dtype=np.float64))
        u, corner = self._cells(points)
        frac = u - corner
        strides = np.array([shape[1] * shape[2], shape[2], 1])
        index = (corner @ strides)[:, None] + _CORNERS @ strides  # (N, 8)
        # Per-axis weights (1 - f, f), multiplied out ((x * y) * z) in the corners' (x, y, z)
        # bit order, one column at a time (cheaper than broadcasting for a few hundred points).
        f0, f1, f2 = frac.T
        g0, g1, g2 = (1.0 - frac).T
        weight = np.empty((len(frac), 8))
        for i, xy in enumerate((g0 * g1, g0 * f1, f0 * g1, f0 * f1)):
            np.multiply(xy, g2, out=weight[:, 2 * i])
            np.multiply(xy, f2, out=weight[:, 2 * i + 1])
        return (weight[:, None, :] @ np.take(self._interp_table(), index, axis=0))[:, 0]

    def query(self, points: np.ndarray, exact_band: bool = True,
              all_in_grid: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Signed distance (N,) and outward unit gradient (N,3) for points (N,3).

        Args:
            points: (N, 3) query points, metres.
            exact_band: ask the mesh for points within ``exact_band_cells`` of the surface
                (thin walls keep their sign). False answers every in-grid point from the
                trilinear grid alone (p99 error < 0.5 mm near the surface, bench_prepare.md):
                for inner loops whose final answer is checked exactly.
            all_in_grid: the caller has checked :meth:`in_grid` for every point (skips it).
        """
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if kernels.AVAILABLE:
            return self._query_compiled(points, exact_band)
        dist = np.full(len(points), np.inf)
        grad = np.empty((len(points), 3))
        inside = np.ones(len(points), dtype=bool) if all_in_grid else self.in_grid(points)
        if all_in_grid or inside.all():
            # The optimizer's case: no masked copies.
            vals = self._interpolate(points)
            dist = vals[:, 0].copy()
            norm = np.linalg.norm(vals[:, 1:], axis=1, keepdims=True)
            grad = vals[:, 1:] / np.maximum(norm, 1e-12)
            flat = norm[:, 0] < 1e-9  # a gradient-free node (e.g. a medial plane): ask the mesh
            if flat.any():
                grad[flat] = self.exact.query(points[flat])[2]
        elif inside.any():
            vals = self._interpolate(points[inside])
            dist[inside] = vals[:, 0]
            norm = np.linalg.norm(vals[:, 1:], axis=1, keepdims=True)
            grad[inside] = vals[:, 1:] / np.maximum(norm, 1e-12)
            flat = norm[:, 0] < 1e-9
            if flat.any():
                grad[np.flatnonzero(inside)[flat]] = self.exact.query(points[inside][flat])[2]
        ask = ~inside
        if exact_band and self.exact_band_cells > 0:
            ask |= np.abs(dist) < self.exact_band_cells * self.spacing
        if ask.any():
            d, _, direction = self.exact.query(points[ask])
            dist[ask] = d
            grad[ask] = direction
        return dist, grad

    def grid_arrays(self, exact_band: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
        """What :func:`pipeline.kernels.grid_query` takes: (node table (n, 4), shape (3,),
        origin (3,), spacing m, exact band m (-1: none)); cached but for the band."""
        cached = self._grid
        if cached is None:
            cached = (self._interp_table(), np.array(self.values.shape, dtype=np.int64),
                      np.ascontiguousarray(self.origin, dtype=np.float64), float(self.spacing))
            self._grid = cached
        band = self.exact_band_cells * self.spacing if exact_band and self.exact_band_cells > 0 else -1.0
        return (*cached, float(band))

    def _query_compiled(self, points: np.ndarray, exact_band: bool) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`query` with the grid part in one compiled pass (same answers)."""
        table, shape, origin, spacing, band = self.grid_arrays(exact_band)
        values, flags = kernels.grid_query(table, shape, origin, spacing, points, band)
        return self.finish_grid_query(points, values, flags)

    def finish_grid_query(self, points: np.ndarray, values: np.ndarray, flags: np.ndarray,
                          offset: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(dist (N,), grad (N, 3)) from :func:`pipeline.kernels.grid_query`'s answer
        (values (N, 4), flags (N,)) for points (N, 3): flagged points asked exactly, in one
        query. ``offset`` (N,), if given, is subtracted from the exact distances, as the
        grid's values already carry it (balls of that radius around the points)."""
        dist, grad = values[:, 0], values[:, 1:]
        if not flags.any():
            return dist, grad
        ask = (flags & (kernels.OUTSIDE | kernels.IN_BAND)) != 0
        flat = ((flags & kernels.FLAT) != 0) & ~ask  # a gradient-free node (a medial plane)
        exact = ask | flat
        if exact.any():
            d, _, direction = self.exact.query(points[exact])
            asked = ask[exact]
            d = np.asarray(d)
            dist[ask] = d[asked] if offset is None else d[asked] - offset[ask]
            grad[exact] = direction
        return dist, grad

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """(N,) signed distance in metres of points (N,3): positive outside, negative inside."""
        return self.query(points)[0]

    def gradient(self, points: np.ndarray) -> np.ndarray:
        """(N,3) outward unit gradient of the signed distance at points (N,3)."""
        return self.query(points)[1]

    def closest(self, points: np.ndarray) -> np.ndarray:
        """(N,3) surface points nearest to points (N,3): point - distance * gradient."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        dist, grad = self.query(points)
        return points - dist[:, None] * grad


def portable_sdf(object_sdf: Any) -> Any:
    """A copy of an ``ObjectSDF`` without its lazily built caches (the exact mesh query, the
    grid tables), which a spawned worker rebuilds: what goes to a worker process is then the
    grid and the mesh alone. Any other signed-distance object comes back as it is."""
    if is_dataclass(object_sdf) and hasattr(object_sdf, "values"):
        kept = {f.name: getattr(object_sdf, f.name) for f in fields(object_sdf) if not f.name.startswith("_")}
        return type(object_sdf)(**kept)
    return object_sdf
