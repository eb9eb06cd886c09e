"""Tests of the `sample` stage: kinematics, SDF queries, the contact energy, and D itself.

The properties of D are measured independently of the sampler's own checks: penetration
with dense object surface samples against the hand's primitive geoms (pipeline.geometry) and
with hand surface points against the object's ObjectSDF; contact with the same object samples.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing

import mujoco
import numpy as np
import pytest
from test_threads import START_METHODS

from pipeline import sample_kernels
from pipeline.errors import InputError
from pipeline.geometry import geom_signed_distance, pair_signed_distance
from pipeline.grasps import GraspSet
from pipeline.hands import bundled_hands, load_hand
from pipeline.objects import PreparedObject, bundled_mesh, prepare_object
from pipeline.params import PrepareParams, SampleParams
from pipeline.sample import (_CELL_CORNERS, GridQuery, GraspSampler, HandKinematics, HandPoints, SurfaceCharts,
                             coverage_fraction, mesh_lattice_points, palm_centres,
                             primitive_surface_points, sample_grasps, sample_surface)

HANDS = sorted(bundled_hands())
SUITE_OBJECT = "bottle"
PENETRATION_M = SampleParams().max_penetration_m
CONTACT_M = 0.005
COVERAGE_BOUND = 0.7  # a D of >= 300 grasps; the default D (>= 2048) must reach DEFAULT_COVERAGE
DEFAULT_COVERAGE = 0.85


@pytest.fixture(scope="module")
def prepared(tmp_path_factory) -> PreparedObject:
    out = tmp_path_factory.mktemp("prepare") / SUITE_OBJECT
    prepare_object(bundled_mesh(SUITE_OBJECT), SUITE_OBJECT, out, PrepareParams())
    return PreparedObject.load(out)


@pytest.fixture(scope="module", params=HANDS)
def hand(request):
    return load_hand(request.param)


# A smaller D (same method, fewer seeds) keeps the suite fast; the default |D| >= 2048 runs are
# slow-marked below and swept over every bundled object in benchmarks/bench_sample.py.
SMALL = dataclasses.replace(SampleParams(), n_approach_points=12, min_grasps=300)


@pytest.fixture(scope="module")
def sampled(prepared, hand, tmp_path_factory) -> GraspSet:
    """A D of at least 300 grasps on the suite object, once per hand."""
    out = tmp_path_factory.mktemp(f"sample_{hand.name}")
    return sample_grasps(prepared, hand, out, SMALL, seed=0)


def _random_configs(hand, rng, count):
    palm_pos = rng.normal(scale=0.1, size=(count, 3))
    quat = rng.normal(size=(count, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    dofs = rng.uniform(hand.dof_lower, hand.dof_upper, size=(count, len(hand.dof_names)))
    return palm_pos, quat, hand.joints_from_dofs(dofs)


# ---------------------------------------------------------------------------- building blocks


@pytest.mark.parametrize("hand_name", HANDS)
def test_batched_kinematics_equals_mujoco(hand_name):
    hand = load_hand(hand_name)
    model, data = hand.model, mujoco.MjData(hand.model)
    rng = np.random.default_rng(1)
    palm_pos, palm_quat, joints = _random_configs(hand, rng, 16)
    mats = np.empty((16, 9))
    for i in range(16):
        mujoco.mju_quat2Mat(mats[i], palm_quat[i])
    kin = HandKinematics(model, hand.palm_body_id, hand.joint_qpos_adr)
    xpos, xmat = kin.forward(palm_pos, mats.reshape(-1, 3, 3), joints)
    sites = np.asarray(hand.virtual_contact_site_ids)
    site_pos = kin.frames(xpos, xmat, kin.body_index[model.site_bodyid[sites]], model.site_pos[sites])
    for i in range(16):
        data.qpos[:] = hand.qpos(palm_pos[i], palm_quat[i], joints[i])
        mujoco.mj_kinematics(model, data)
        np.testing.assert_allclose(xpos[i], data.xpos[kin.body_ids], atol=1e-12)
        np.testing.assert_allclose(xmat[i].reshape(-1, 9), data.xmat[kin.body_ids], atol=1e-12)
        np.testing.assert_allclose(site_pos[i], data.site_xpos[sites], atol=1e-12)


@pytest.mark.skipif(not sample_kernels.AVAILABLE, reason="numba is not installed")
@pytest.mark.parametrize("hand_name", HANDS)
def test_compiled_kinematics_equals_the_numpy_pass(hand_name, monkeypatch):
    """The compiled forward pass gives the numpy pass's body poses to rounding (hinge and
    slide joints, every body of the subtree)."""
    hand = load_hand(hand_name)
    palm_pos, palm_quat, joints = _random_configs(hand, np.random.default_rng(2), 64)
    mats = np.empty((64, 9))
    for i in range(64):
        mujoco.mju_quat2Mat(mats[i], palm_quat[i])
    kin = HandKinematics(hand.model, hand.palm_body_id, hand.joint_qpos_adr)
    xpos, xmat = kin.forward(palm_pos, mats.reshape(-1, 3, 3), joints)
    monkeypatch.setattr(sample_kernels, "AVAILABLE", False)
    ref_pos, ref_mat = kin.forward(palm_pos, mats.reshape(-1, 3, 3), joints)
    assert xpos.shape == ref_pos.shape and xmat.shape == ref_mat.shape
    np.testing.assert_allclose(xpos, ref_pos, rtol=0, atol=1e-14)
    np.testing.assert_allclose(xmat, ref_mat, rtol=0, atol=1e-14)


@pytest.mark.skipif(not sample_kernels.AVAILABLE, reason="numba is not installed")
def test_compiled_body_clearance_equals_the_numpy_pass(prepared, hand, monkeypatch):
    """Posing the hand's point groups and taking each body's least distance in compiled
    passes gives the numpy pass's clearances to rounding: both point sets, grid alone and
    exact band, with and without a body mask, for hands near, touching and inside the object."""
    sampler = GraspSampler(prepared, hand, SampleParams())
    rng = np.random.default_rng(3)
    count = 96
    surface = prepared.mesh.vertices[rng.integers(0, len(prepared.mesh.vertices), count)]
    palm_pos = surface + rng.normal(scale=0.03, size=(count, 3))
    quat = rng.normal(size=(count, 4))
    mats = np.empty((count, 9))
    for i in range(count):
        mujoco.mju_quat2Mat(mats[i], quat[i] / np.linalg.norm(quat[i]))
    dofs = rng.uniform(hand.dof_lower, hand.dof_upper, size=(count, len(hand.dof_names)))
    xpos, xmat = sampler.kin.forward(palm_pos, mats.reshape(-1, 3, 3), hand.joints_from_dofs(dofs))
    mask = rng.random((count, len(sampler.kin.body_ids))) < 0.5
    cases = [(points, exact, bodies) for points in (sampler.coarse, sampler.dense)
             for exact in (False, True) for bodies in (None, mask)]
    compiled = [sampler.body_clearance(xpos, xmat, points, exact, bodies) for points, exact, bodies in cases]
    monkeypatch.setattr(sample_kernels, "AVAILABLE", False)
    for (points, exact, bodies), clearance in zip(cases, compiled):
        reference = sampler.body_clearance(xpos, xmat, points, exact, bodies)
        np.testing.assert_allclose(clearance, reference, rtol=0, atol=1e-12)
    measured = compiled[2]  # the dense points, exact near the surface
    assert (measured < 0).any() and ((measured > 0) & (measured < sampler.clearance_cap)).any()


@pytest.mark.skipif(not sample_kernels.AVAILABLE, reason="numba is not installed")
def test_compiled_ball_box_search_finds_the_kd_tree_pairs(prepared, hand, monkeypatch):
    """The object points near each geom -- within a ball and within the geom's grown box --
    found through cell lists are the KD-tree's pairs, and the object certificate built on
    them gives the same verdicts and depths, for hands near, touching and inside the object."""
    from pipeline.sample import _ball_box_hits

    sampler = GraspSampler(prepared, hand, SampleParams())
    cover = sampler.object_covers[0]
    rng = np.random.default_rng(8)
    count = 400
    centres = cover.points[rng.integers(0, len(cover.points), count)] + rng.normal(scale=0.01, size=(count, 3))
    reach = rng.uniform(0.002, 0.03, count)
    quat = rng.normal(size=(count, 4))
    mats = np.empty((count, 9))
    for i in range(count):
        mujoco.mju_quat2Mat(mats[i], quat[i] / np.linalg.norm(quat[i]))
    poses = centres + rng.normal(scale=0.005, size=(count, 3))
    half = rng.uniform(0.002, 0.02, size=(count, 3))
    rows = rng.permutation(count)  # balls and geom rows in different orders
    args = (centres, reach, rows, half, poses, mats.reshape(-1, 3, 3))
    compiled = _ball_box_hits(cover, *args)
    monkeypatch.setattr(sample_kernels, "AVAILABLE", False)
    reference = _ball_box_hits(cover, *args)
    key = len(cover.points)
    assert np.array_equal(np.sort(compiled[0] * key + compiled[1]), np.sort(reference[0] * key + reference[1]))
    assert len(reference[0]) > count  # the balls find points, and the boxes drop some of them
    assert len(reference[0]) < sum(len(h) for h in cover.tree.query_ball_point(centres, reach))

    monkeypatch.setattr(sample_kernels, "AVAILABLE", True)
    palm = cover.points[rng.integers(0, len(cover.points), 64)] + rng.normal(scale=0.02, size=(64, 3))
    dofs = rng.uniform(hand.dof_lower, hand.dof_upper, size=(64, len(hand.dof_names)))
    xpos, xmat = sampler.kin.forward(palm, mats[:64].reshape(-1, 3, 3), hand.joints_from_dofs(dofs))
    deep, depth = sampler.object_certificate(xpos, xmat)
    monkeypatch.setattr(sample_kernels, "AVAILABLE", False)
    ref_deep, ref_depth = sampler.object_certificate(xpos, xmat)
    assert np.array_equal(deep, ref_deep) and np.array_equal(depth, ref_depth)
    assert deep.any() and (~deep & (depth > 0)).any()


@pytest.mark.skipif(not sample_kernels.AVAILABLE, reason="numba is not installed")
@pytest.mark.parametrize("largest", [True, False])
def test_compiled_scatter_equals_numpy_ufunc_at(largest):
    """The penetration check's per-(grasp, body) extremes: repeated indices keep the extreme."""
    rng = np.random.default_rng(6)
    rows, cols = rng.integers(0, 7, 500), rng.integers(0, 5, 500)  # many repeats
    values = rng.normal(size=500)
    target = rng.normal(size=(7, 5))
    expected = target.copy()
    (np.maximum if largest else np.minimum).at(expected, (rows, cols), values)
    sample_kernels.scatter_extreme(target, rows, cols, values, largest)
    np.testing.assert_array_equal(target, expected)


@pytest.mark.parametrize("hand_name", HANDS)
def test_surface_points_lie_on_every_collision_geom(hand_name):
    hand = load_hand(hand_name)
    model, data = hand.model, mujoco.MjData(hand.model)
    mujoco.mj_kinematics(model, data)
    for g in hand.collision_geom_ids:
        local = primitive_surface_points(int(model.geom_type[g]), model.geom_size[g], 0.004)
        world = data.geom_xpos[g] + local @ data.geom_xmat[g].reshape(3, 3).T
        dist, _ = geom_signed_distance(model, data, np.array([g]), world)
        assert np.abs(dist).max() < 1e-9, model.geom(g).name
        # Spread over the whole geom: every surface point is near a sample.
        assert len(local) >= 8


def test_grid_query_equals_object_sdf(prepared):
    rng = np.random.default_rng(2)
    lo, hi = prepared.mesh.bounds
    points = rng.uniform(lo - 0.02, hi + 0.02, size=(5000, 3))
    points = points[prepared.sdf.in_grid(points)]
    grid = GridQuery(prepared.sdf)
    dist, grad = grid.query(points)
    ref_dist, ref_grad = prepared.sdf.query(points)
    np.testing.assert_allclose(dist, ref_dist, atol=1e-9)
    np.testing.assert_allclose(grid.distance(points, far=1.0), ref_dist, atol=1e-9)
    np.testing.assert_allclose(grad, ref_grad, atol=1e-6)
    # Off the grid the distance is measured to a real surface point: never below the truth.
    far = hi + np.array([[0.3, 0.0, 0.0], [0.0, 0.4, 0.1]])
    exact = prepared.sdf.signed_distance(far)
    approx = grid.query(far)[0]
    assert np.all(approx >= exact - 1e-9) and np.all(approx <= exact + 0.02)


def test_proven_distance_never_passes_a_point_the_grid_overestimates(prepared):
    """Interpolated distances can exceed the truth (near convex edges); a penetration proof
    that settled cells on them could pass a hand deeper than the bound. ``proven_distance``
    returns, for every point, the exact distance or a value whose point provably reaches
    the asked distance: for any ask where the point's cell corners hold exact distances
    (the nodes within 3 cells of the surface), and for the check's own asks everywhere."""
    grid = GridQuery(prepared.sdf)
    rng = np.random.default_rng(4)
    surface = prepared.mesh.sample(50_000, seed=4)
    directions = rng.normal(size=surface.shape)
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    points = surface + directions * rng.uniform(0.0, 4 * grid.spacing, size=(len(surface), 1))
    interpolated = grid.distance(points, far=1.0, exact_band=False)
    exact = prepared.sdf.exact.query(points)[0]
    # Farther out the nodes hold upper bounds (pipeline.sdf.grid_signed_distance), which the
    # Lipschitz bound does not cover; the check never asks that close to such a distance.
    corners = np.floor((points - grid.origin) / grid.spacing).astype(int)[:, None] + _CELL_CORNERS.astype(int)
    nodes, node_of = np.unique(corners.reshape(-1, 3), axis=0, return_inverse=True)
    node_exact = prepared.sdf.exact.query(grid.origin + nodes * grid.spacing)[0]
    exact_node = np.abs(grid.values[tuple(nodes.T)] - node_exact) <= 1e-6  # float32 rounding
    exact_cell = exact_node[node_of.reshape(-1, 8)].all(axis=1)
    assert exact_cell.mean() > 0.5 and not exact_cell.all()
    # Ask each point for a little less than its interpolated distance: where the grid
    # overestimates by more, the grid alone would wrongly prove it.
    need = interpolated - 0.0002
    fooled = (interpolated >= need) & (exact < need)
    assert fooled[exact_cell].sum() >= 10, "no overestimated point: the case tests nothing"
    reported, proven = grid.proven_distance(points, need, far=1.0)
    np.testing.assert_array_equal(reported, grid.distance(points, far=1.0))
    measured = proven == exact
    assert np.all((measured | (exact >= need))[exact_cell])
    assert np.all(measured[fooled & exact_cell])
    # The check's own ask (cell radius minus the bound, ~1.4 mm; at most ~1.5 for the bundled
    # hands) holds for every point, and a cell beyond the exact band it is proven from the
    # grid alone: the proof does not fall back on exact queries there.
    ask = np.full(len(points), 0.0015)
    checked = grid.proven_distance(points, ask, far=1.0)[1]
    assert np.all((checked == exact) | (exact >= ask))
    beyond = interpolated > 2 * grid.spacing
    assert beyond.sum() > 1000 and np.array_equal(checked[beyond], interpolated[beyond])


def test_compiled_cell_slack_is_bitwise_the_numpy_pass(monkeypatch):
    """The proof's slack sum_c w_c |f - c|: the compiled pass gives the numpy pass's bits on
    random points, nodes and faces; it is 0 on a node, sqrt(3)/2 at a cell's centre, and
    its definition (the corner sum written out) to 1e-15 elsewhere."""
    from pipeline import sample_kernels
    from pipeline.sample import _cell_slack

    rng = np.random.default_rng(5)
    coords = rng.uniform(-3.0, 60.0, size=(200_000, 3))
    coords[:2000] = np.round(coords[:2000])
    compiled = _cell_slack(coords)
    monkeypatch.setattr(sample_kernels, "AVAILABLE", False)
    assert np.array_equal(_cell_slack(coords), compiled)
    assert np.all(compiled[:2000] == 0.0)
    assert _cell_slack(np.array([[3.5, 7.5, 0.5]]))[0] == pytest.approx(np.sqrt(3.0) / 2.0, abs=1e-15)
    f = coords[2000:2100] - np.floor(coords[2000:2100])
    corners = np.array([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)])
    weights = np.prod(np.where(corners[None], f[:, None], 1.0 - f[:, None]), axis=2)  # (100, 8)
    distances = np.linalg.norm(f[:, None] - corners[None], axis=2)
    assert np.allclose(compiled[2000:2100], (weights * distances).sum(axis=1), rtol=0, atol=1e-15)


@pytest.mark.parametrize("mode", ["constant", "nearest"])
def test_compiled_trilinear_is_bitwise_scipy(prepared, mode):
    """The sampler's compiled grid interpolation gives scipy's map_coordinates bits, inside the
    grid, on its nodes and faces, and beyond them (where scipy's mode decides)."""
    from scipy import ndimage

    from pipeline.sample import _trilinear

    values = np.ascontiguousarray(prepared.sdf.values, dtype=float)
    rng = np.random.default_rng(1)
    shape = np.array(values.shape)
    coords = rng.uniform(-1.5, shape + 0.5, size=(200_000, 3))
    coords[:2000] = np.round(coords[:2000])  # on nodes, faces and corners
    coords[2000:2100] = shape - 1.0
    expected = ndimage.map_coordinates(values, coords.T, order=1, mode=mode, cval=0.25)
    assert np.array_equal(_trilinear(values, coords, mode, 0.25), expected)


def test_compiled_distance_and_gradient_pass_is_bitwise_scipy(prepared, monkeypatch):
    """Value and gradient grids interpolated in one compiled pass: each channel gives scipy's
    bits (as four separate passes do), inside the grid, on nodes and faces and beyond them."""
    from scipy import ndimage

    from pipeline.sample import GridQuery, _trilinear_channels

    grid = GridQuery(prepared.sdf)
    rng = np.random.default_rng(9)
    shape = np.array(grid.values.shape)
    coords = rng.uniform(-1.5, shape + 0.5, size=(100_000, 3))
    coords[:2000] = np.round(coords[:2000])
    coords[2000:2100] = shape - 1.0
    channels = _trilinear_channels(grid.channels, coords, "nearest")
    dist, grad = channels[:, 0], channels[:, 1:]
    assert np.array_equal(dist, ndimage.map_coordinates(grid.values, coords.T, order=1, mode="nearest"))
    for axis, channel in enumerate(grid.gradients):
        assert np.array_equal(grad[:, axis], ndimage.map_coordinates(channel, coords.T, order=1, mode="nearest"))
    assert np.abs(grad).max() > 0.5  # real gradients, not an empty grid
    monkeypatch.setattr(sample_kernels, "AVAILABLE", False)
    numpy_channels = _trilinear_channels(grid.channels, coords, "nearest")
    assert np.array_equal(numpy_channels[:, 0], dist) and np.array_equal(numpy_channels[:, 1:], grad)


def test_contact_energy_is_graspit_definition(prepared):
    """Recomputed from MuJoCo site frames and ObjectSDF: mean(|d| mm + 50 (1 - cos))."""
    hand = load_hand("allegro")
    params = SampleParams()
    sampler = GraspSampler(prepared, hand, params)
    model, data = hand.model, mujoco.MjData(hand.model)
    rng = np.random.default_rng(3)
    count = 64
    palm_pos, palm_quat, joints = _random_configs(hand, rng, count)
    palm_pos = palm_pos * 0.3 + prepared.mesh.centroid
    mats = np.stack([_mat(q) for q in palm_quat])
    xpos, xmat = sampler.kin.forward(palm_pos, mats, joints)
    energy = sampler.contact_energy(xpos, xmat)
    sites = np.asarray(hand.virtual_contact_site_ids)
    compared = 0
    for i in range(count):
        data.qpos[:] = hand.qpos(palm_pos[i], palm_quat[i], joints[i])
        mujoco.mj_kinematics(model, data)
        p = data.site_xpos[sites]
        if not prepared.sdf.in_grid(p).all():
            continue  # off the grid the sampler measures far contacts approximately (by design)
        compared += 1
        normal = data.site_xmat[sites].reshape(-1, 3, 3)[:, :, 2]
        d, g = prepared.sdf.query(p)
        towards = -np.sign(d)[:, None] * g
        expected = np.mean(1000.0 * np.abs(d) + 50.0 * (1.0 - np.sum(normal * towards, axis=1)))
        assert energy[i] == pytest.approx(expected, rel=1e-6, abs=1e-6)
    assert compared >= 4


def _mat(quat):
    out = np.empty(9)
    mujoco.mju_quat2Mat(out, quat)
    return out.reshape(3, 3)


def test_surface_samples_are_uniform_and_on_the_mesh(prepared):
    points, normals = sample_surface(prepared.mesh, 4000, np.random.default_rng(4))
    dist = prepared.sdf.signed_distance(points)
    assert np.abs(dist).max() < 1e-3
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-9)
    # Uniform by area: the share of samples above the mid-height matches the share of area.
    mesh = prepared.mesh
    mid = np.median(mesh.vertices[:, 2])
    upper_area = mesh.area_faces[mesh.triangles_center[:, 2] > mid].sum() / mesh.area
    assert np.mean(points[:, 2] > mid) == pytest.approx(upper_area, abs=0.04)


# ---------------------------------------------------------------------------- properties of D


def _object_samples(obj, count=5000):
    return sample_surface(obj.mesh, count, np.random.default_rng(11))[0]


def _part_distances(hand, grasps, object_points):
    """(M, bodies) distance from each hand body to the object samples (exact where within 5 mm,
    else at least 5 mm); and (M,) deepest sample inside any hand geom."""
    from scipy.spatial import cKDTree

    from pipeline.geometry import geom_bounding_radius

    model, data = hand.model, mujoco.MjData(hand.model)
    geoms = np.asarray(hand.collision_geom_ids)
    reach = geom_bounding_radius(model, geoms) + CONTACT_M + 1e-6
    tree = cKDTree(object_points)
    bodies = np.unique(model.geom_bodyid[geoms])
    column = {b: i for i, b in enumerate(bodies)}
    dist = np.full((len(grasps), len(bodies)), np.inf)
    depth = np.zeros(len(grasps))
    for i in range(len(grasps)):
        data.qpos[:] = hand.qpos(grasps.palm_pos[i], grasps.palm_quat[i], grasps.joints[i])
        mujoco.mj_kinematics(model, data)
        # Samples farther than a geom's bounding radius + 5 mm from its centre can neither be
        # inside it nor within 5 mm of it: measured exactly are all the others.
        for g, near in zip(geoms, tree.query_ball_point(data.geom_xpos[geoms], reach)):
            if not near:
                continue
            d, _ = geom_signed_distance(model, data, np.array([g]), object_points[near])
            value = float(d.min())
            depth[i] = max(depth[i], -value)
            c = column[model.geom_bodyid[g]]
            dist[i, c] = min(dist[i, c], value)
    return dist, depth


def _hand_point_depth(hand, grasps, obj, spacing=0.004):
    """(M,) deepest point of the hand's collision geoms inside the object (ObjectSDF)."""
    model, data = hand.model, mujoco.MjData(hand.model)
    local = {g: primitive_surface_points(int(model.geom_type[g]), model.geom_size[g], spacing)
             for g in hand.collision_geom_ids}
    depth = np.zeros(len(grasps))
    for i in range(len(grasps)):
        data.qpos[:] = hand.qpos(grasps.palm_pos[i], grasps.palm_quat[i], grasps.joints[i])
        mujoco.mj_kinematics(model, data)
        world = np.concatenate([data.geom_xpos[g] + pts @ data.geom_xmat[g].reshape(3, 3).T
                                for g, pts in local.items()])
        depth[i] = max(0.0, -obj.sdf.signed_distance(world).min())
    return depth


def check_grasp_set(obj, hand, grasps: GraspSet, min_grasps: int, audit: int | None = None) -> dict[str, float]:
    """Asserts the issue's properties of D; returns the measured numbers.

    Args:
        min_grasps: the size D must reach.
        audit: measure penetration and contact on this many grasps spread over D (all if None).
    """
    assert len(grasps) >= min_grasps
    assert grasps.hand == hand.name and grasps.object == obj.name and grasps.intent == ""
    m = len(grasps)
    assert grasps.joints.shape == (m, len(hand.joint_names))
    assert grasps.dofs.shape == (m, len(hand.dof_names))
    assert grasps.extra["seed_point"].shape == (m, 3)
    assert grasps.extra["seed_theta"].shape == (m,) and grasps.extra["seed_distance"].shape == (m,)
    assert set(np.round(np.rad2deg(grasps.extra["seed_theta"]))) <= {0.0, 90.0, 180.0, 270.0}
    assert set(np.round(grasps.extra["seed_distance"], 6)) <= {0.0, 0.01, 0.02, 0.03}
    # Joint limits and couplings.
    assert np.all(grasps.joints >= hand.joint_lower - 1e-9) and np.all(grasps.joints <= hand.joint_upper + 1e-9)
    np.testing.assert_allclose(grasps.joints, hand.joints_from_dofs(grasps.dofs), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(grasps.palm_quat, axis=1), 1.0, atol=1e-9)
    # Ranks: 0 = lowest contact energy, a permutation.
    rank = grasps.scores["contact_energy_rank"].astype(int)
    assert sorted(rank) == list(range(m))
    assert np.all(np.diff(grasps.scores["contact_energy"][np.argsort(rank)]) >= 0)

    index = np.arange(m) if audit is None else np.linspace(0, m - 1, audit).astype(int)
    sub = grasps.subset(index)
    part_dist, object_depth = _part_distances(hand, sub, _object_samples(obj))
    hand_depth = _hand_point_depth(hand, sub, obj)
    penetration = np.maximum(object_depth, hand_depth)
    # The sampler proves the bound on the continuous surfaces, so no sampled audit may exceed it.
    assert penetration.max() <= PENETRATION_M + 1e-6, f"deepest penetration {penetration.max() * 1000:.3f} mm"
    parts_in_contact = np.sum(part_dist <= CONTACT_M, axis=1)
    share = float(np.mean(parts_in_contact >= 3))
    assert share >= 0.9, f"only {share:.1%} of grasps have 3 hand parts within 5 mm"
    coverage = coverage_fraction(obj.mesh, palm_centres(hand, grasps), 0.05, 2000, seed=5)
    return {"grasps": m, "max_penetration_mm": 1000 * penetration.max(), "share_3_parts": share,
            "coverage": coverage}


def test_D_on_one_object_per_hand(prepared, hand, sampled):
    numbers = check_grasp_set(prepared, hand, sampled, SMALL.min_grasps, audit=60)
    assert numbers["coverage"] >= COVERAGE_BOUND


@pytest.mark.slow
def test_default_D_has_2048_grasps_per_hand(prepared, hand, tmp_path):
    grasps = sample_grasps(prepared, hand, tmp_path, SampleParams(), seed=0)
    numbers = check_grasp_set(prepared, hand, grasps, 2048, audit=40)
    assert numbers["coverage"] >= DEFAULT_COVERAGE


@pytest.mark.slow
def test_default_D_reaches_2048_when_further_chunks_are_needed(tmp_path):
    """The mug with Barrett: its first 64 approach points yield ~1300 grasps, so further chunks
    are seeded until D holds 2048 (round-based top-ups once ended at 2034 grasps)."""
    prepare_object(bundled_mesh("mug"), "mug", tmp_path / "mug", PrepareParams())
    mug, hand = PreparedObject.load(tmp_path / "mug"), load_hand("barrett")
    grasps = sample_grasps(mug, hand, tmp_path / "sample", SampleParams(), seed=0, workers=2)
    summary = json.loads((tmp_path / "sample" / "sample.json").read_text())
    assert summary["approach_points"] > SampleParams().n_approach_points, "the case needs further chunks"
    check_grasp_set(mug, hand, grasps, SampleParams().min_grasps, audit=40)


def test_D_is_saved_and_loads_back(prepared, hand, sampled, tmp_path):
    out = tmp_path / "again"
    small = dataclasses.replace(SampleParams(), n_approach_points=2, min_grasps=1, n_steps=5)
    grasps = sample_grasps(prepared, hand, out, small, seed=3)
    loaded = GraspSet.load(out / "grasps.npz")
    np.testing.assert_array_equal(loaded.palm_pos, grasps.palm_pos)
    np.testing.assert_array_equal(loaded.extra["seed_point"], grasps.extra["seed_point"])
    assert (out / "sample.json").is_file()


def test_palm_centres_cover_the_object(prepared, sampled):
    """Diversity: most of the surface has a palm centre of D within 5 cm."""
    hand = load_hand(sampled.hand)
    assert coverage_fraction(prepared.mesh, palm_centres(hand, sampled), 0.05, 2000) >= COVERAGE_BOUND


def test_same_seed_gives_bitwise_the_same_D(prepared, tmp_path):
    hand = load_hand("barrett")
    params = dataclasses.replace(SampleParams(), n_approach_points=3, min_grasps=1, n_steps=15)
    first = sample_grasps(prepared, hand, tmp_path / "a", params, seed=7)
    second = sample_grasps(prepared, hand, tmp_path / "b", params, seed=7)
    other = sample_grasps(prepared, hand, tmp_path / "c", params, seed=8)
    for name in ("palm_pos", "palm_quat", "joints", "dofs"):
        assert np.array_equal(getattr(first, name), getattr(second, name)), name
    for key in first.scores:
        assert np.array_equal(first.scores[key], second.scores[key]), key
    for key in first.extra:
        assert np.array_equal(first.extra[key], second.extra[key]), key
    assert (tmp_path / "a" / "grasps.npz").read_bytes() == (tmp_path / "b" / "grasps.npz").read_bytes()
    assert not np.array_equal(first.extra["seed_point"][:1], other.extra["seed_point"][:1])


@pytest.mark.parametrize("method", START_METHODS)
def test_two_workers_give_bitwise_the_same_D_as_one(prepared, tmp_path, monkeypatch, method):
    """The seeds' chunks and their streams do not depend on who runs them: a worker process,
    forked or spawned (pipeline.workers.worker_context), running every chunk or sharing them,
    changes nothing in D or in the written file."""
    import pipeline.sample as sample_module

    monkeypatch.setattr(sample_module, "worker_context", lambda: multiprocessing.get_context(method))
    hand = load_hand("barrett")
    params = dataclasses.replace(SampleParams(), n_approach_points=8, chunk_points=4, min_grasps=40, n_steps=15)
    alone = sample_grasps(prepared, hand, tmp_path / "one", params, seed=5, workers=1)
    sample_module.release_workers()  # the first 2-worker call below starts its worker
    monkeypatch.setattr(sample_module, "_LEAD_TAKES_CHUNKS", False)
    in_worker = sample_grasps(prepared, hand, tmp_path / "worker", params, seed=5, workers=2)
    monkeypatch.setattr(sample_module, "_LEAD_TAKES_CHUNKS", True)
    shared = sample_grasps(prepared, hand, tmp_path / "shared", params, seed=5, workers=2)
    assert len(alone) >= 40
    once = json.loads((tmp_path / "one" / "sample.json").read_text())
    for other, folder in ((shared, "shared"), (in_worker, "worker")):
        for name in ("palm_pos", "palm_quat", "joints", "dofs"):
            assert np.array_equal(getattr(alone, name), getattr(other, name)), (folder, name)
        for key in alone.scores:
            assert np.array_equal(alone.scores[key], other.scores[key]), (folder, key)
        assert (tmp_path / "one" / "grasps.npz").read_bytes() == (tmp_path / folder / "grasps.npz").read_bytes()
        summary = json.loads((tmp_path / folder / "sample.json").read_text())
        assert summary["workers"] == 2
        for key in ("seeds", "candidates", "energy_evaluations", "rejected_penetration", "rejected_few_contacts"):
            assert summary[key] == once[key], (folder, key)
    summary = json.loads((tmp_path / "worker" / "sample.json").read_text())
    assert summary["worker_chunks"] == summary["chunks"] > 1  # the worker ran them all
    assert summary["worker_cpu_s"] > 0.0 and once["worker_chunks"] == 0 and once["worker_cpu_s"] == 0.0
    assert summary["worker_startup_s"] > 0.0 and not summary["workers_reused"]
    again = json.loads((tmp_path / "shared" / "sample.json").read_text())
    assert again["workers_reused"] and again["worker_startup_s"] == 0.0


def test_later_calls_reuse_the_workers_with_their_own_object_and_hand(prepared, tmp_path, monkeypatch):
    """A second stage call finds the worker process of the first running and sends it its own
    object and hand: the same worker process, and each D bitwise its one-process D."""
    import pipeline.sample as sample_module

    monkeypatch.setattr(sample_module, "_LEAD_TAKES_CHUNKS", False)
    params = dataclasses.replace(SampleParams(), n_approach_points=4, chunk_points=2, min_grasps=10, n_steps=10)
    pids = []
    for name in ("barrett", "allegro"):
        hand = load_hand(name)
        in_worker = sample_grasps(prepared, hand, tmp_path / f"{name}_2", params, seed=3, workers=2)
        pids.append(set(sample_module._POOL.started()))
        alone = sample_grasps(prepared, hand, tmp_path / f"{name}_1", params, seed=3, workers=1)
        assert in_worker.hand == name and np.array_equal(in_worker.joints, alone.joints)
        assert np.array_equal(in_worker.palm_pos, alone.palm_pos)
    assert pids[0] == pids[1] and len(pids[0]) == 1
    sample_module.release_workers()
    assert sample_module._POOL is None


def test_a_chunk_that_D_stops_needing_is_abandoned(prepared):
    """``needed`` turning False part-way abandons the chunk (None); asked and always True, it
    changes nothing in the chunk's grasps."""
    from pipeline.sample import _ChunkPlan, _run_chunk_with

    params = dataclasses.replace(SampleParams(), n_steps=10)
    sampler, plan = GraspSampler(prepared, load_hand("barrett"), params), _ChunkPlan.of(params)
    task = (3, 2, plan.stream(0, 3))
    plain, asked = _run_chunk_with(sampler, task), _run_chunk_with(sampler, task, lambda: True)
    assert len(plain.energy) > 0 and np.array_equal(plain.palm_pos, asked.palm_pos)
    assert np.array_equal(plain.energy, asked.energy) and plain.counts == asked.counts
    calls = []
    assert _run_chunk_with(sampler, task, lambda: calls.append(1) or len(calls) < 5) is None
    assert len(calls) == 5  # stopped at the first "no", during the annealing


def test_chunk_plan_seeds_the_first_points_then_chunks_until_D_is_complete():
    """The first n_approach_points run in any case, in even chunks of at most chunk_points; D
    is the shortest run of chunks from the first reaching min_grasps, whatever finished out
    of order; streams depend on the seed and the chunk only."""
    from pipeline.sample import _ChunkPlan

    params = dataclasses.replace(SampleParams(), n_approach_points=40, chunk_points=16, min_grasps=100,
                                 max_approach_points=90)
    plan = _ChunkPlan.of(params)
    assert plan.sizes == (14, 13, 13, 16, 16, 16, 2) and plan.first == 3 and sum(plan.sizes) == 90
    assert plan.bound({}) == len(plan.sizes)  # nothing known: every chunk may be needed
    assert plan.bound({0: 60, 1: 30}) == len(plan.sizes)  # chunk 2 may give too few
    assert plan.bound({0: 60, 1: 60}) == 3  # the first 3 run in any case, and they are enough
    assert plan.bound({0: 10, 1: 10, 2: 10, 4: 90}) == 5  # chunk 3 may still be needed, 5 not
    assert plan.bound({0: 10, 1: 10, 2: 10, 3: 0, 4: 90}) == 5
    assert plan.bound({0: 10, 1: 10, 2: 10, 3: 80, 4: 90}) == 4
    small = _ChunkPlan.of(dataclasses.replace(SampleParams(), n_approach_points=3, max_approach_points=3))
    assert small.sizes == (3,) and small.first == 1
    first = [np.random.default_rng(plan.stream(0, k)).random(3) for k in range(4)]
    again = [np.random.default_rng(plan.stream(0, k)).random(3) for k in range(4)]
    other_seed = [np.random.default_rng(plan.stream(1, k)).random(3) for k in range(4)]
    assert all(np.array_equal(a, b) for a, b in zip(first, again))
    assert not any(np.array_equal(a, b) for a, b in zip(first, other_seed))
    assert len({tuple(f) for f in first}) == 4


def test_auto_close_brings_fingers_to_the_surface(prepared):
    """From an open hand facing the object, auto-close stops at contact without penetrating."""
    hand = load_hand("allegro")
    sampler = GraspSampler(prepared, hand, SampleParams())
    points, normals = sample_surface(prepared.mesh, 40, np.random.default_rng(9))
    frame = sampler.seed_frames(points, normals, np.zeros(40))
    values = np.tile(np.concatenate([[0.0, 0.0, 0.0], sampler.amp_open]), (40, 1))
    palm_pos, palm_mat = sampler.palm_pose(points + 0.01 * normals, frame, values)
    start = sampler.dofs_from_amplitudes(values[:, 3:])
    xpos, xmat = sampler.kin.forward(palm_pos, palm_mat, hand.joints_from_dofs(start))
    free = sampler.body_clearance(xpos, xmat, sampler.closing_points).min(axis=1) >= 0
    assert free.sum() >= 5
    palm_pos, palm_mat, start = palm_pos[free], palm_mat[free], start[free]
    closed = sampler.auto_close(palm_pos, palm_mat, start)
    closing = sampler.closing_dofs != 0
    assert np.all(np.sign(closed - start)[:, closing] * sampler.closing_dofs[closing] >= 0)
    xpos, xmat = sampler.kin.forward(palm_pos, palm_mat, hand.joints_from_dofs(closed))
    clearance = sampler.body_clearance(xpos, xmat, sampler.closing_points)
    assert clearance.min() >= -1e-9  # closing never drives a link into the object
    # Every closing DOF ends touching (a link it drives within the contact distance) or at its limit.
    touching = (clearance < sampler.params.contact_distance_m).astype(int) @ sampler.body_drives > 0
    at_limit = np.isclose(closed, np.where(sampler.closing_dofs > 0, sampler.dof_upper, sampler.dof_lower))
    assert np.mean((touching | at_limit)[:, closing]) > 0.9
    assert np.all(np.abs(closed - start)[:, closing].max(axis=1) > 0.05)


def test_bad_parameters_are_refused_and_write_nothing(prepared, tmp_path):
    hand = load_hand("barrett")
    for change, word in [({"n_approach_points": 0}, "n_approach_points"),
                         ({"roll_angles_deg": ()}, "roll_angles_deg"),
                         ({"keep_per_seed": 0}, "keep_per_seed")]:
        params = dataclasses.replace(SampleParams(), **change)
        with pytest.raises(InputError, match=word):
            sample_grasps(prepared, hand, tmp_path / "out", params, seed=0)
    assert not (tmp_path / "out").exists()


def test_annealing_lowers_the_contact_energy(prepared):
    """The best state of each chain has a lower energy than its legal starting state."""
    hand = load_hand("allegro")
    params = dataclasses.replace(SampleParams(), n_steps=40)
    sampler = GraspSampler(prepared, hand, params)
    rng = np.random.default_rng(12)
    points, normals = sample_surface(prepared.mesh, 24, rng)
    frame = sampler.seed_frames(points, normals, np.zeros(24))
    centre = points + 0.02 * normals
    start = np.tile(np.concatenate([[0.0, 0.0, 0.0], sampler.amp_open]), (24, 1))
    xpos, xmat = sampler.configure(centre, frame, start)
    start_energy, legal = sampler.contact_energy(xpos, xmat), sampler.legal(xpos, xmat)
    values, energy = sampler.anneal(centre, frame, rng)
    assert legal.sum() >= 12
    assert np.all(energy[legal, 0] <= start_energy[legal])
    assert np.median(start_energy[legal] - energy[legal, 0]) > 5.0  # GraspIt! units (mm-like)
    # Every kept state is within the search ranges (the cone, the offset, the amplitudes).
    kept = values[np.isfinite(energy)]
    assert np.all(kept >= sampler.var_lower - 1e-12) and np.all(kept <= sampler.var_upper + 1e-12)


@pytest.mark.parametrize("hand_name", HANDS)
def test_patched_points_give_the_same_clearance(prepared, hand_name):
    """Patches only cull: the dense check's per-link clearance equals the one measured per geom."""
    hand = load_hand(hand_name)
    sampler = GraspSampler(prepared, hand, SampleParams())
    points, normals = sample_surface(prepared.mesh, 64, np.random.default_rng(3))
    frame = sampler.seed_frames(points, normals, np.zeros(64))
    values = np.random.default_rng(4).uniform(sampler.var_lower, sampler.var_upper, (64, len(sampler.var_lower)))
    values[:, 0] = np.random.default_rng(5).uniform(-0.02, 0.04, 64)
    xpos, xmat = sampler.configure(points + 0.01 * normals, frame, values)
    geom = sampler.charts.geom[sampler.hand_cells[0]]
    groups = [np.flatnonzero(geom == g) for g in range(len(hand.collision_geom_ids))]
    centres = np.array([sampler.hand_cell_points[i].mean(axis=0) for i in groups])
    per_geom = HandPoints(sampler.geom_body, centres,
                          np.array([np.linalg.norm(sampler.hand_cell_points[i] - c, axis=1).max()
                                    for i, c in zip(groups, centres)]),
                          tuple(sampler.hand_cell_points[i] for i in groups), tuple(groups))
    assert len(sampler.dense.local) > len(per_geom.local) == len(hand.collision_geom_ids)  # palm, long links split
    assert sampler.dense.count == per_geom.count == len(geom)
    patched = sampler.body_clearance(xpos, xmat, sampler.dense)
    whole = sampler.body_clearance(xpos, xmat, per_geom)
    assert np.any(whole < 0.005)  # some configurations touch or enter the object
    np.testing.assert_allclose(patched, whole, rtol=0, atol=1e-12)
    # The final check measures the same dense points first (its clearance is this one).
    np.testing.assert_allclose(sampler.penetration_check(xpos, xmat)[0], whole, rtol=0, atol=1e-12)


def test_penetration_back_off_keeps_more_grasps_within_the_bound(prepared, tmp_path):
    """Opening the fingers that end too deep rescues grasps; the rescued D still meets the bounds.
    (Without spare states: a chain would otherwise replace a lost grasp by its next state.)"""
    hand = load_hand("human20")
    one_round = dataclasses.replace(SampleParams(), n_approach_points=12, min_grasps=1, max_approach_points=12,
                                    spare_per_seed=0)
    without = sample_grasps(prepared, hand, tmp_path / "without",
                            dataclasses.replace(one_round, penetration_backoffs=0), seed=2)
    with_back_off = sample_grasps(prepared, hand, tmp_path / "with", one_round, seed=2)
    assert len(with_back_off) > len(without)
    check_grasp_set(prepared, hand, with_back_off, len(without) + 1, audit=40)


@pytest.mark.parametrize("hand_name", HANDS)
def test_palm_pre_check_rejects_only_what_the_final_check_rejects(prepared, hand_name):
    """States rejected before auto-close (palm sampled deeper than the bound) are rejected by the
    final check too, and the palm's depth there really exceeds the bound (an independent dense
    measure with MuJoCo's geom poses)."""
    hand = load_hand(hand_name)
    sampler = GraspSampler(prepared, hand, SampleParams())
    points, normals = sample_surface(prepared.mesh, 96, np.random.default_rng(6))
    frame = sampler.seed_frames(points, normals, np.zeros(96))
    values = np.tile(np.concatenate([[0.0, 0.0, 0.0], sampler.amp_open]), (96, 1))
    values[:, 0] = np.random.default_rng(7).uniform(-0.02, 0.04, 96)  # some palms sink in
    palm_pos, palm_mat = sampler.palm_pose(points + 0.02 * normals, frame, values)
    dofs = sampler.dofs_from_amplitudes(values[:, 3:])
    rejected = sampler.fixed_bodies_too_deep(palm_pos, palm_mat, dofs)
    assert 5 <= rejected.sum() <= 91  # both outcomes occur

    fixed = ~sampler.body_drives.any(axis=1)
    joints = hand.joints_from_dofs(dofs)
    xpos, xmat = sampler.kin.forward(palm_pos, palm_mat, joints)
    _, too_deep, _ = sampler.penetration_check(xpos, xmat)
    assert np.all(too_deep[rejected][:, fixed].any(axis=1))
    grasps = GraspSet(hand=hand.name, object=prepared.name, intent="", joint_names=list(hand.joint_names),
                      dof_names=list(hand.dof_names), palm_pos=palm_pos[rejected],
                      palm_quat=np.stack([_quat_of(m) for m in palm_mat[rejected]]), joints=joints[rejected],
                      dofs=dofs[rejected], scores={}, extra={})
    _, object_depth = _part_distances(hand, grasps, _object_samples(prepared, 20000))
    depth = np.maximum(object_depth, _hand_point_depth(hand, grasps, prepared, spacing=0.002))
    assert np.all(depth > PENETRATION_M - 1e-9)


@pytest.mark.parametrize("hand_name", HANDS)
def test_hand_cells_cover_every_collision_geom(hand_name):
    """Cell samples lie on their geom, every point of a cell is within the cell's radius of its
    sample (also after splits), and the cells together cover each geom's whole surface."""
    from scipy.spatial import cKDTree

    hand = load_hand(hand_name)
    model, data = hand.model, mujoco.MjData(hand.model)
    mujoco.mj_kinematics(model, data)
    geoms = np.asarray(hand.collision_geom_ids)
    charts = SurfaceCharts.from_geoms(model, geoms)
    kin = HandKinematics(model, hand.palm_body_id, hand.joint_qpos_adr)
    body_of = kin.body_ids[kin.body_index[model.geom_bodyid[geoms]]]

    def on_geom(chart, points):  # body-frame points -> distance to their own geom (MuJoCo's poses)
        body = body_of[charts.geom[chart]]
        world = data.xpos[body] + np.einsum("pij,pj->pi", data.xmat[body].reshape(-1, 3, 3), points)
        return pair_signed_distance(model, data, geoms[charts.geom[chart]], world)[0]

    cells = charts.initial_cells(0.005)
    for _ in range(3):  # and the cells' children, grandchildren
        chart, u0, u1, v0, v1 = cells
        rng = np.random.default_rng(len(chart))
        u, v = rng.uniform(u0, u1), rng.uniform(v0, v1)
        sample = charts.sample(chart, 0.5 * (u0 + u1), 0.5 * (v0 + v1))
        inside = charts.sample(chart, u, v)
        radius = charts.cell_radius(chart, u1 - u0, v1 - v0)
        assert np.all(np.linalg.norm(inside - sample, axis=1) <= radius + 1e-12)
        assert np.abs(on_geom(chart, sample)).max() < 1e-9 and np.abs(on_geom(chart, inside)).max() < 1e-9
        cells = charts.split(*cells)
    # Coverage: dense points of each geom's surface are within the largest radius of a sample.
    chart, u0, u1, v0, v1 = charts.initial_cells(0.005)
    sample = charts.sample(chart, 0.5 * (u0 + u1), 0.5 * (v0 + v1))
    radius = charts.cell_radius(chart, u1 - u0, v1 - v0)
    for column, g in enumerate(geoms):
        mine = charts.geom[chart] == column
        world = data.xpos[body_of[column]] + sample[mine] @ data.xmat[body_of[column]].reshape(3, 3).T
        dense = primitive_surface_points(int(model.geom_type[g]), model.geom_size[g], 0.0007)
        dense = data.geom_xpos[g] + dense @ data.geom_xmat[g].reshape(3, 3).T
        gap, _ = cKDTree(world).query(dense)
        assert gap.max() <= radius[mine].max() + 1e-12, model.geom(g).name


def test_mesh_lattice_covers_the_surface(prepared):
    """Every surface point is within the returned radius of a lattice point, on a real mesh with
    long thin triangles."""
    from scipy.spatial import cKDTree

    points, radius = mesh_lattice_points(prepared.mesh, 0.004)
    assert radius <= 0.004 / np.sqrt(2) + 1e-12
    _, gap, _ = prepared.mesh.nearest.on_surface(points[:: max(1, len(points) // 3000)])
    assert gap.max() < 1e-9  # on the surface
    probe, _ = sample_surface(prepared.mesh, 200_000, np.random.default_rng(8))
    gap, _ = cKDTree(points).query(probe)
    assert gap.max() <= radius + 1e-12


@pytest.mark.skipif(not sample_kernels.AVAILABLE, reason="numba is not installed")
def test_compiled_lattice_equals_the_numpy_pass(prepared, monkeypatch):
    """The compiled projection of the skinny triangles' cell centres gives numpy's closest
    points to rounding: on random (point, triangle) pairs with every Ericson region hit, and
    in the whole lattice of a real mesh at the certificate's finest spacing (same points,
    same radius)."""
    from pipeline.sdf import closest_point_on_triangles

    rng = np.random.default_rng(11)
    a, b, c = (rng.normal(size=(20_000, 3)) for _ in range(3))
    c[:500] = a[:500] + 1e-9 * rng.normal(size=(500, 3))  # slivers
    points = rng.normal(scale=2.0, size=(20_000, 3))
    reference, features = closest_point_on_triangles(points, a, b, c)
    assert set(np.unique(features)) == set(range(7))
    np.testing.assert_allclose(sample_kernels.closest_points_of_pairs(points, a, b, c), reference, rtol=0, atol=1e-12)

    compiled, radius = mesh_lattice_points(prepared.mesh, 0.0004)
    monkeypatch.setattr(sample_kernels, "AVAILABLE", False)
    numpy_points, numpy_radius = mesh_lattice_points(prepared.mesh, 0.0004)
    assert radius == numpy_radius and compiled.shape == numpy_points.shape
    np.testing.assert_allclose(compiled, numpy_points, rtol=0, atol=1e-13)  # 0.1 picometre


@pytest.mark.slow
@pytest.mark.parametrize("hand_name", HANDS)
def test_final_check_bounds_the_true_depth(prepared, hand_name):
    """A grasp the final check passes is within the bound under a much denser independent
    measure (hand points every 1 mm against ObjectSDF, 40k object samples against the exact geom
    distances); a grasp measured deeper than the bound is never passed."""
    hand = load_hand(hand_name)
    sampler = GraspSampler(prepared, hand, SampleParams())
    rng = np.random.default_rng(21)
    count = 32
    points, normals = sample_surface(prepared.mesh, count, rng)
    frame = sampler.seed_frames(points, normals, rng.uniform(0, 2 * np.pi, count))
    values = np.tile(np.concatenate([[0.0, 0.0, 0.0], sampler.amp_open]), (count, 1))
    values[:, 0] = rng.uniform(-0.02, 0.01, count)
    centre = points + 0.02 * normals
    palm_pos, palm_mat = sampler.palm_pose(centre, frame, values)
    dofs = sampler.auto_close(palm_pos, palm_mat, sampler.dofs_from_amplitudes(values[:, 3:]))
    # Close a little further than auto-close: depths around the bound.
    closing = np.sign(sampler.closing_dofs)
    dofs = np.clip(dofs + closing * rng.uniform(0.0, 0.05, (count, 1)), sampler.dof_lower, sampler.dof_upper)
    joints = hand.joints_from_dofs(dofs)
    xpos, xmat = sampler.kin.forward(palm_pos, palm_mat, joints)
    _, too_deep, depth = sampler.penetration_check(xpos, xmat)
    grasps = GraspSet(hand=hand.name, object=prepared.name, intent="", joint_names=list(hand.joint_names),
                      dof_names=list(hand.dof_names), palm_pos=palm_pos,
                      palm_quat=np.stack([_quat_of(m) for m in palm_mat]), joints=joints, dofs=dofs,
                      scores={}, extra={})
    _, object_depth = _part_distances(hand, grasps, _object_samples(prepared, 40_000))
    dense = np.maximum(object_depth, _hand_point_depth(hand, grasps, prepared, spacing=0.001))
    passed = ~too_deep.any(axis=1)
    assert passed.sum() >= 3 and (~passed).sum() >= 3, passed.sum()  # both outcomes occur
    assert np.all(dense[passed] <= PENETRATION_M + 1e-9), dense[passed].max()
    assert not np.any(passed & (dense > PENETRATION_M))
    # The reported depth is measured on surface points: the dense measure agrees to its spacing.
    assert np.all(np.abs(depth.max(axis=1) - dense) <= 0.002)


@pytest.mark.slow
def test_whole_default_D_is_within_the_bound(prepared, tmp_path):
    """The issue's audit on EVERY grasp of a default D (bottle x barrett), not a sample of it."""
    hand = load_hand("barrett")
    grasps = sample_grasps(prepared, hand, tmp_path, SampleParams(), seed=0)
    numbers = check_grasp_set(prepared, hand, grasps, 2048, audit=None)
    assert numbers["max_penetration_mm"] <= 1000 * PENETRATION_M


def _quat_of(mat):
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(mat).reshape(9))
    return quat
