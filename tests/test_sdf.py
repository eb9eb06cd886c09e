"""ObjectSDF and MeshDistance: exactness against analytic shapes, trimesh, and brute force."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from pipeline import kernels
from pipeline.objects import bundled_mesh
from pipeline.sdf import MeshDistance, ObjectSDF, closest_point_on_triangles

BOX = np.array([0.08, 0.05, 0.03])


def box_sdf(points: np.ndarray) -> np.ndarray:
    """Exact signed distance of the axis-aligned box BOX centred at the origin."""
    q = np.abs(points) - BOX / 2
    outside = np.linalg.norm(np.maximum(q, 0), axis=1)
    inside = np.minimum(q.max(axis=1), 0)
    return outside + inside


@pytest.fixture(scope="module")
def box_sdf_grid() -> ObjectSDF:
    return ObjectSDF.build(trimesh.creation.box(BOX), resolution=48, padding_m=0.03)


@pytest.fixture(scope="module")
def knife() -> trimesh.Trimesh:
    return trimesh.load(bundled_mesh("knife"), force="mesh")


def test_closest_point_on_triangles_beats_dense_samples():
    rng = np.random.default_rng(0)
    a, b, c = rng.normal(size=(3, 500, 3))
    p = rng.normal(size=(500, 3)) * 2
    closest, _ = closest_point_on_triangles(p, a, b, c)
    # Barycentric coordinates of the result are inside the triangle.
    u = rng.random((4000, 2))
    u[u.sum(1) > 1] = 1 - u[u.sum(1) > 1]
    dense = a[:, None] + u[None, :, :1] * (b - a)[:, None] + u[None, :, 1:] * (c - a)[:, None]
    best_dense = np.linalg.norm(dense - p[:, None], axis=2).min(1)
    ours = np.linalg.norm(closest - p, axis=1)
    assert np.all(ours <= best_dense + 1e-12)
    normal = np.cross(b - a, c - a)
    assert np.allclose(np.einsum("ij,ij->i", closest - a, normal), 0, atol=1e-9)  # in the plane


def test_exact_distance_matches_analytic_box():
    mesh = trimesh.creation.box(BOX)
    points = np.random.default_rng(1).uniform(-0.1, 0.1, size=(3000, 3))
    dist, closest, direction = MeshDistance(mesh).query(points)
    assert np.allclose(dist, box_sdf(points), atol=1e-9)
    assert np.allclose(np.abs(box_sdf(closest)), 0, atol=1e-9)
    assert np.allclose(np.linalg.norm(direction, axis=1), 1)


def test_grid_sdf_accuracy_sign_and_gradient_on_box(box_sdf_grid):
    rng = np.random.default_rng(2)
    points = rng.uniform(-BOX / 2 - 0.025, BOX / 2 + 0.025, size=(5000, 3))
    assert box_sdf_grid.in_grid(points).all()
    d = box_sdf_grid.signed_distance(points)
    truth = box_sdf(points)
    near = np.abs(truth) < 0.01
    assert np.abs(d - truth)[near].max() < 1e-3  # sub-millimetre where contacts happen
    assert np.all(np.abs(d - truth)[~near] < 1e-3 + 0.05 * np.abs(truth[~near]))
    far = np.abs(box_sdf(points)) > 1e-3
    assert np.all(np.sign(d[far]) == np.sign(box_sdf(points)[far]))
    # Gradient against central differences of the analytic SDF, away from edges and the medial planes.
    q = np.abs(points) - BOX / 2
    clear = np.sort(q, axis=1)
    face_region = (clear[:, 2] > 0.004) & (clear[:, 1] < -0.004)
    h = 1e-5
    fd = np.stack([(box_sdf(points + h * e) - box_sdf(points - h * e)) / (2 * h) for e in np.eye(3)], axis=1)
    grad = box_sdf_grid.gradient(points)
    assert np.allclose(np.linalg.norm(grad, axis=1), 1)
    assert np.min(np.einsum("ij,ij->i", grad[face_region], fd[face_region])) > 0.99
    closest = box_sdf_grid.closest(points[face_region])
    assert np.abs(box_sdf(closest)).max() < 1e-3


def test_outside_grid_is_exact_and_positive(box_sdf_grid):
    points = np.array([[0.5, 0.0, 0.0], [0.0, -0.3, 0.2], [1.0, 1.0, 1.0]])
    assert not box_sdf_grid.in_grid(points).any()
    assert np.allclose(box_sdf_grid.signed_distance(points), box_sdf(points), atol=1e-9)
    assert np.allclose(box_sdf_grid.gradient(points)[0], [1, 0, 0])


def test_cell_lower_bound_is_below_the_grid_distance_and_attained(knife):
    """grid_lower_bound never exceeds the interpolated grid distance (what lets the
    optimizer skip hand samples beyond its margin unqueried), and it is the least node of
    the point's cell: at that node the two are equal."""
    sdf = ObjectSDF.build(knife, resolution=40)
    rng = np.random.default_rng(5)
    shape = np.array(sdf.shape)
    top = sdf.origin + (shape - 1) * sdf.spacing
    points = rng.uniform(sdf.origin, top, size=(20000, 3))
    # The far faces and edges of the grid too, where a cell index is clamped.
    points[:200, 0] = top[0]
    points[200:400, 1:] = top[1:]
    bound = sdf.grid_lower_bound(points)
    interpolated = sdf._interpolate(points)[:, 0]
    assert np.all(bound <= interpolated + 1e-12)
    assert np.mean(interpolated - bound) < 2 * sdf.spacing  # a useful bound, not -inf
    cell = np.minimum(((points - sdf.origin) / sdf.spacing).astype(int), shape - 2)
    values = sdf.values.astype(np.float64)
    for p, c in zip(points[::997], cell[::997]):
        corners = values[c[0]:c[0] + 2, c[1]:c[1] + 2, c[2]:c[2] + 2]
        least = np.unravel_index(np.argmin(corners), (2, 2, 2))
        node = sdf.origin + (c + np.array(least)) * sdf.spacing
        assert sdf.grid_lower_bound(p[None])[0] == corners.min()
        # Rounding of the node's coordinates may move it into the neighbouring cell.
        assert sdf._interpolate(node[None])[0, 0] == pytest.approx(corners.min(), abs=1e-7)


def test_matches_trimesh_on_random_points_near_a_bundled_mesh():
    mesh = trimesh.load(bundled_mesh("mug"), force="mesh")
    sdf = ObjectSDF.build(mesh)
    rng = np.random.default_rng(3)
    points = mesh.sample(600, seed=4) + rng.normal(scale=0.006, size=(600, 3))
    reference = -trimesh.proximity.signed_distance(mesh, points)  # trimesh: positive inside
    ours = sdf.signed_distance(points)
    assert np.abs(ours - reference).max() < 1e-3
    clear = np.abs(reference) > 2e-4
    assert np.all(np.sign(ours[clear]) == np.sign(reference[clear]))


def test_grid_nodes_match_brute_force(knife):
    sdf = ObjectSDF.build(knife)
    axes = [sdf.origin[i] + sdf.spacing * np.arange(sdf.shape[i]) for i in range(3)]
    nodes = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    pick = np.random.default_rng(5).choice(len(nodes), 1500, replace=False)
    tri = knife.triangles
    truth = np.concatenate([
        np.linalg.norm(closest_point_on_triangles(q[:, None], tri[None, :, 0], tri[None, :, 1], tri[None, :, 2])[0]
                       - q[:, None], axis=2).min(1) for q in np.array_split(nodes[pick], 30)])
    grid = np.abs(sdf.values.reshape(-1)[pick])
    near = truth < 3 * sdf.spacing
    assert np.abs(grid[near] - truth[near]).max() < 1e-5  # exact in the band around the surface
    # Farther nodes are upper bounds, tight to a few per cent of the distance.
    assert np.all(grid[~near] >= truth[~near] - 1e-7)  # float32 storage
    assert np.all(grid[~near] - truth[~near] <= 0.05 * truth[~near])


def test_thin_blade_is_inside(knife):
    """A 3 mm blade is thinner than two grid cells: the exact band must still see it."""
    sdf = ObjectSDF.build(knife)
    blade = np.column_stack([np.linspace(0.02, 0.08, 50), np.zeros(50), np.zeros(50)])
    assert np.all(sdf.signed_distance(blade) < 0)
    assert np.allclose(sdf.signed_distance(blade), -0.0015, atol=2e-4)


def test_save_and_load_round_trip(tmp_path, box_sdf_grid):
    path = tmp_path / "sdf.npz"
    box_sdf_grid.save(path)
    loaded = ObjectSDF.load(path, box_sdf_grid.mesh)
    points = np.random.default_rng(6).uniform(-0.2, 0.2, size=(500, 3))
    assert np.array_equal(loaded.signed_distance(points), box_sdf_grid.signed_distance(points))


@pytest.mark.skipif(not kernels.AVAILABLE, reason="numba is not installed")
def test_compiled_queries_equal_the_numpy_ones(monkeypatch):
    """The compiled grid lookup and exact triangle pass (pipeline.kernels) answer as the
    numpy code does: to rounding on the same candidate triangles and in the grid; the
    compiled exact query (every triangle, by branch and bound) and the numpy one (the
    triangles of the nearest surface samples) agree to a micrometre and in sign on
    these points (elsewhere the candidates can miss: bench_prepare.md)."""
    mesh = trimesh.load(bundled_mesh("mug"), force="mesh")
    sdf = ObjectSDF.build(mesh)
    rng = np.random.default_rng(7)
    points = np.concatenate([mesh.sample(400, seed=8) + rng.normal(scale=0.004, size=(400, 3)),
                             rng.uniform(mesh.bounds[0] - 0.08, mesh.bounds[1] + 0.08, size=(400, 3))])
    exact = sdf.exact
    candidates = exact.sample_candidates(points)
    compiled = [sdf.query(points), sdf.query(points, exact_band=False), exact.query(points),
                sdf.in_grid(points), exact.query_with_faces(points, candidate_faces=candidates)]
    monkeypatch.setattr(kernels, "AVAILABLE", False)
    reference = [sdf.query(points), sdf.query(points, exact_band=False), exact.query(points),
                 sdf.in_grid(points), exact.query_with_faces(points, candidate_faces=candidates)]
    inside = reference[3]
    assert 0 < inside.sum() < len(points)  # both inside and outside the grid
    assert np.array_equal(compiled[3], inside)
    # The triangle pass on the same candidates: distances and closest points to rounding;
    # the direction (point - closest) / distance to rounding over the distance; of two
    # triangles equally near (a shared edge or corner) either may be named.
    (dist, closest, direction, face), (want_dist, want_closest, want_direction, want_face) = compiled[4], reference[4]
    assert np.allclose(dist, want_dist, rtol=0, atol=1e-12)
    assert np.allclose(closest, want_closest, rtol=0, atol=1e-12)
    assert np.all(np.abs(direction - want_direction).max(axis=1) <= 1e-15 / np.maximum(np.abs(want_dist), 1e-9) + 1e-12)
    other = face != want_face
    corners = exact.vertices[exact.faces[face[other]]]  # (K, 3, 3)
    tied, _ = closest_point_on_triangles(points[other], corners[:, 0], corners[:, 1], corners[:, 2])
    assert np.allclose(np.linalg.norm(points[other] - tied, axis=1), np.abs(want_dist[other]), rtol=0, atol=1e-12)
    for a, b in zip(compiled[1], reference[1]):  # grid alone inside it
        assert np.allclose(a[inside], b[inside], rtol=0, atol=1e-12)
    for got, want in zip(compiled[:3], reference[:3]):
        assert np.allclose(got[0], want[0], rtol=0, atol=1e-6)
        clear = np.abs(want[0]) > 1e-6
        assert np.array_equal(np.sign(got[0][clear]), np.sign(want[0][clear]))


def test_a_triangle_soup_keeps_its_signs(knife):
    """The same knife as separate triangles (an STL read without merging its corners): the
    pseudo-normals join them again, so the sign is inside-negative wherever the merged mesh
    has it, and the answer names the same triangles."""
    soup = trimesh.Trimesh(knife.triangles.reshape(-1, 3), np.arange(3 * len(knife.faces)).reshape(-1, 3), process=False)
    rng = np.random.default_rng(13)
    points = np.concatenate([knife.sample(2000, seed=14) + rng.normal(scale=0.003, size=(2000, 3)),
                             rng.uniform(knife.bounds[0] - 0.1, knife.bounds[1] + 0.1, size=(2000, 3))])
    dist, _, _, face = MeshDistance(soup).query_with_faces(points)
    want_dist, _, _, want_face = MeshDistance(knife).query_with_faces(points)
    clear = np.abs(want_dist) > 1e-4
    assert np.array_equal(dist[clear] < 0, knife.contains(points[clear]))
    assert np.allclose(dist, want_dist, rtol=0, atol=1e-12)
    assert np.mean(face == want_face) > 0.99  # ties between equally near triangles aside


@pytest.mark.skipif(not kernels.AVAILABLE, reason="numba is not installed")
def test_compiled_exact_query_finds_the_nearest_triangle_of_the_whole_mesh(knife):
    """The bounding-volume hierarchy prunes no triangle that matters: near the blade, deep
    inside the handle and far outside the grid, the distance equals brute force over every
    triangle of the mesh, and the closest point returned lies at that distance."""
    distance = MeshDistance(knife)
    rng = np.random.default_rng(11)
    points = np.concatenate([knife.sample(300, seed=12) + rng.normal(scale=0.003, size=(300, 3)),
                             rng.uniform(knife.bounds[0] - 0.2, knife.bounds[1] + 0.2, size=(200, 3))])
    dist, closest, direction = distance.query(points)
    tri = knife.triangles
    truth = np.concatenate([
        np.linalg.norm(closest_point_on_triangles(q[:, None], tri[None, :, 0], tri[None, :, 1], tri[None, :, 2])[0]
                       - q[:, None], axis=2).min(1) for q in np.array_split(points, 25)])
    assert np.allclose(np.abs(dist), truth, rtol=0, atol=1e-12)
    assert np.allclose(np.linalg.norm(points - closest, axis=1), truth, rtol=0, atol=1e-12)
    assert np.allclose(np.linalg.norm(direction, axis=1), 1.0)
    clear = truth > 1e-4
    assert np.array_equal(dist[clear] < 0, knife.contains(points[clear]))  # the sign: inside is negative
