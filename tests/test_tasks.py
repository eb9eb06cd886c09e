"""The mink tasks of the contact optimization: analytic Jacobians against finite
differences for every bundled hand, activation rules, subsampling."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import mink
import mujoco
import numpy as np
import pytest

from pipeline import kernels
from pipeline.errors import ContactMapError
from pipeline.geometry import nearest_part
from pipeline.hands import load_hand
from pipeline.optimize import palm_pose_facing
from pipeline.params.optimize import OptimizeParams
from pipeline.tasks import (
    ContactPoints,
    ContactTask,
    HandGeometry,
    Kinematics,
    PalmPositionTask,
    PenetrationLimit,
    PenetrationTask,
    SelfCollisionTask,
    StepLimit,
    ThumbContactTask,
    self_collision_pairs,
)

HANDS = ["human20", "allegro", "barrett"]
RADIUS = 0.04  # the test object: a sphere of 4 cm radius at the origin


class SphereSDF:
    """Exact signed distance of a sphere at the origin (the object of these tests)."""

    def __init__(self, radius: float):
        self.radius = radius

    def signed_distance(self, points):
        return np.linalg.norm(points, axis=1) - self.radius

    def gradient(self, points):
        return points / np.linalg.norm(points, axis=1, keepdims=True)


def sphere_contact_map(n: int, rng: np.random.Generator, attractive_fraction: float = 0.3):
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    labels = np.where(rng.random(n) < attractive_fraction, 1, -1).astype(np.int8)
    return SimpleNamespace(points=RADIUS * normals, normals=normals, labels=labels, intent="use",
                           source="test sphere")


@pytest.fixture(scope="module", params=HANDS)
def hand(request):
    return load_hand(request.param)


def hand_near_sphere(hand, gap: float, rng: np.random.Generator) -> np.ndarray:
    """qpos with the palm centre ``gap`` outside the sphere, facing it, joints mid-range."""
    joints = hand.joints_from_dofs(0.5 * (hand.dof_lower + hand.dof_upper))
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    return palm_pose_facing(hand, (RADIUS + gap) * direction, -direction, joints,
                            roll=rng.uniform(0, 2 * np.pi))


def finite_difference(task, configuration, qpos, h=1e-7):
    """Central differences of task.compute_error in MuJoCo's tangent space (nv columns)."""
    model = configuration.model
    base = task.compute_error(configuration)
    columns = []
    for k in range(model.nv):
        values = []
        for step in (h, -h):
            qvel = np.zeros(model.nv)
            qvel[k] = step
            q = qpos.copy()
            mujoco.mj_integratePos(model, q, qvel, 1.0)
            configuration.update(q)
            values.append(task.compute_error(configuration))
        if values[0].shape != base.shape or values[1].shape != base.shape:
            configuration.update(qpos)
            return None  # a term sits on an activation boundary: not differentiable here
        columns.append((values[0] - values[1]) / (2 * h))
    configuration.update(qpos)
    return np.stack(columns, axis=1)


def setup(hand, params, gap, seed, object_sdf=None):
    rng = np.random.default_rng(seed)
    geometry = HandGeometry.from_hand(hand, params)
    kinematics = Kinematics(hand.model, np.concatenate(
        [geometry.geom_body, [hand.model.site_bodyid[hand.thumb_site_id]]]))
    configuration = mink.Configuration(hand.model)
    qpos = hand_near_sphere(hand, gap, rng)
    configuration.update(qpos)
    return rng, geometry, kinematics, configuration, qpos, object_sdf or SphereSDF(RADIUS)


@pytest.mark.parametrize("tolerance", [0.0, 0.003])
def test_contact_task_jacobian_matches_finite_differences(hand, tolerance):
    """ContactTask with its activations frozen (as the optimizer uses it in every step):
    analytic rows vs central differences, |error| < 1e-6 (residuals are sqrt(weight) x
    metres; exact primitive SDFs make the difference round-off only), with and without an
    attraction tolerance band."""
    params = OptimizeParams(attract_tolerance_m=tolerance)
    checked = 0
    for seed in range(6):
        rng, geometry, kinematics, configuration, qpos, _ = setup(hand, params, 0.005, seed)
        contact = ContactPoints.select(sphere_contact_map(2048, rng), params, seed)
        task = ContactTask(geometry, kinematics, contact, params)
        task.freeze(configuration)  # the gates count as constants in the Jacobian
        state = task.state(configuration, jacobian=True)
        numeric = finite_difference(task, configuration, qpos)
        if state["error"].size == 0 or numeric is None:
            continue
        assert np.abs(task.compute_jacobian(configuration) - numeric).max() < 1e-6
        checked += state["error"].size
    assert checked > 50, "too few active contact terms to test the Jacobian"


def test_thumb_task_jacobian_matches_finite_differences(hand):
    """ThumbContactTask against an exact sphere SDF: tolerance 1e-6."""
    params = OptimizeParams()
    for seed in range(20):
        rng, geometry, kinematics, configuration, qpos, sdf = setup(hand, params, 0.0, seed)
        task = ThumbContactTask(geometry, kinematics, sdf, params)
        if task.compute_error(configuration).size:
            numeric = finite_difference(task, configuration, qpos)
            assert numeric is not None
            assert np.abs(task.compute_jacobian(configuration) - numeric).max() < 1e-6
            return
    pytest.fail("the thumb point never came within reach of the object")


def test_penetration_task_and_limit_rows_match_finite_differences(hand):
    """PenetrationTask residuals (exact sphere SDF, tolerance 1e-6) and the limit's rows:
    G dq is the first-order change of -SDF at the near samples."""
    params = OptimizeParams()
    rng, geometry, kinematics, configuration, qpos, sdf = setup(hand, params, -0.01, 0)
    task = PenetrationTask(geometry, kinematics, sdf, params)
    assert task.compute_error(configuration).size > 0, "the hand should penetrate the sphere here"
    numeric = finite_difference(task, configuration, qpos)
    assert numeric is not None
    assert np.abs(task.compute_jacobian(configuration) - numeric).max() < 1e-6

    contact = ContactPoints.select(sphere_contact_map(2048, rng), params, 0)
    limit = PenetrationLimit(task, ContactTask(geometry, kinematics, contact, params), params)
    constraint = limit.compute_qp_inequalities(configuration, 1.0)
    state = task.state(configuration)
    # Hand rows: G = -dSDF(s)/dqvel for near samples not deeper than the 2 mm bound; those
    # deeper than the allowance may not go deeper (h = 0), the others down to the allowance.
    keep = state["near_dist"] >= -params.max_penetration_m
    n_hand = int(keep.sum())
    assert n_hand > 0
    expected = -kinematics.projected_rows(configuration.data, state["near_bodies"][keep],
                                          state["near_points"][keep], state["near_grad"][keep])
    assert np.allclose(constraint.G[:n_hand], expected)
    allowed = np.maximum(state["near_dist"][keep] + params.penetration_allowance_m, 0.0)
    assert np.allclose(constraint.h[:n_hand], allowed)
    assert np.all(constraint.h >= 0)  # dq = 0 is always feasible


def test_palm_position_task_jacobian_matches_finite_differences(hand):
    """PalmPositionTask: the palm body's translational Jacobian against central
    differences, tolerance 1e-6 (weight 1e4, so residuals are 100 x metres), and a zero
    residual at its own target."""
    params = OptimizeParams()
    rng, _, kinematics, configuration, qpos, _ = setup(hand, params, 0.01, 0)
    palm = int(hand.model.jnt_bodyid[0])
    task = PalmPositionTask(kinematics, palm, configuration.data.xpos[palm] + rng.normal(size=3) * 0.01, 1e4)
    numeric = finite_difference(task, configuration, qpos)
    assert np.abs(task.compute_jacobian(configuration) - numeric).max() < 1e-6
    assert np.abs(task.compute_error(configuration)).max() > 1e-3
    at_target = PalmPositionTask(kinematics, palm, configuration.data.xpos[palm], 1e4)
    assert np.abs(at_target.compute_error(configuration)).max() == 0.0


def test_self_collision_task_jacobian_matches_finite_differences(hand):
    """SelfCollisionTask between fingers: tolerance 1e-6 (exact primitive SDFs)."""
    params = OptimizeParams()
    geometry = HandGeometry.from_hand(hand, params)
    kinematics = Kinematics(hand.model, geometry.geom_body)
    configuration = mink.Configuration(hand.model)
    task = SelfCollisionTask(geometry, kinematics, params)
    rng = np.random.default_rng(0)
    for _ in range(300):
        dofs = rng.uniform(hand.dof_lower, hand.dof_upper)
        qpos = hand.qpos(np.zeros(3), np.array([1.0, 0, 0, 0]), hand.joints_from_dofs(dofs))
        configuration.update(qpos)
        if task.compute_error(configuration).size >= 3:
            numeric = finite_difference(task, configuration, qpos)
            if numeric is None:
                continue
            assert np.abs(task.compute_jacobian(configuration) - numeric).max() < 1e-6
            return
    pytest.skip(f"{hand.name}: no inter-finger overlap found in 300 random poses")


def test_jacobians_with_the_grid_sdf_of_a_prepared_object(hand, grid_sphere):
    """With the real ObjectSDF (trilinear grid): thumb and penetration rows agree with
    finite differences to 10 % of their norm at 32 cells (the grid's gradient is a central difference,
    not the interpolant's exact derivative)."""
    params = OptimizeParams()
    rng, geometry, kinematics, configuration, qpos, sdf = setup(hand, params, -0.008, 1, grid_sphere)
    task = PenetrationTask(geometry, kinematics, sdf, params)
    assert task.compute_error(configuration).size > 0
    numeric = finite_difference(task, configuration, qpos, h=1e-6)
    assert numeric is not None
    analytic = task.compute_jacobian(configuration)
    assert np.linalg.norm(analytic - numeric) <= 0.10 * np.linalg.norm(numeric)


@pytest.fixture(scope="module")
def grid_sphere():
    import trimesh

    from pipeline.sdf import ObjectSDF

    return ObjectSDF.build(trimesh.creation.icosphere(subdivisions=3, radius=RADIUS), resolution=32)


def test_repulsion_needs_the_part_directly_above():
    """A repulsive point pushes only when its nearest part lies along its normal
    (|g . n| > tau_n and within 1 cm of the normal line) and within d_r; its gate rises
    continuously from 0 at those thresholds, so L does not jump."""
    hand = load_hand("allegro")
    params = OptimizeParams()
    geometry = HandGeometry.from_hand(hand, params)
    kinematics = Kinematics(hand.model, geometry.geom_body)
    configuration = mink.Configuration(hand.model)
    configuration.update(hand_near_sphere(hand, 0.005, np.random.default_rng(3)))
    contact = ContactPoints.select(sphere_contact_map(2048, np.random.default_rng(4), 0.3), params, 0)
    task = ContactTask(geometry, kinematics, contact, params)
    state = task.state(configuration)
    index, dist, grad = state["index"], state["dist"], state["grad"]
    gate = task._gates(index, dist, grad)
    repulsive = ~contact.attractive[index]
    cos = np.abs(np.einsum("pi,pi->p", grad, contact.normals[index]))
    above = ((cos > params.tau_n) & (np.abs(dist) * np.sqrt(1 - cos**2) <= params.repulse_line_radius_m)
             & (dist < params.repulse_distance_m))
    assert np.any(repulsive & (gate > 0)) and np.any(repulsive & ~above & (dist < params.repulse_distance_m))
    assert np.all(gate[repulsive & ~above] == 0.0)
    assert np.all((gate >= 0) & (gate <= 1)) and np.all(gate[~repulsive] == 0)
    pushing = state["selected"][state["n_attractive"]:]
    assert set(index[pushing]) == set(index[repulsive & (gate > 0)])


def test_allegro_card_sets_the_five_centimetre_attraction():
    """The hand card, not a name check, sets Allegro's 5 cm attraction (authors' code)."""
    params = OptimizeParams()
    assert HandGeometry.from_hand(load_hand("allegro"), params).attract_distance_m == pytest.approx(0.05)
    assert HandGeometry.from_hand(load_hand("barrett"), params).attract_distance_m == params.attract_distance_m


def test_subsampling_is_deterministic_and_bounded():
    params = OptimizeParams(max_attractive_points=100, max_repulsive_points=300)
    contact_map = sphere_contact_map(2048, np.random.default_rng(0), 0.5)
    a = ContactPoints.select(contact_map, params, seed=7)
    b = ContactPoints.select(contact_map, params, seed=7)
    assert a.attractive.sum() == 100 and (~a.attractive).sum() == 300
    assert np.array_equal(a.points, b.points)
    c = ContactPoints.select(contact_map, params, seed=8)
    assert not np.array_equal(a.points, c.points)


def test_contact_map_without_attractive_points_is_refused():
    contact_map = sphere_contact_map(100, np.random.default_rng(0), 0.0)
    with pytest.raises(ContactMapError, match="test sphere.*no attractive point"):
        ContactPoints.select(contact_map, OptimizeParams(), seed=0)


def test_grid_sdf_interpolation_is_trilinear():
    """The SDF's one-gather trilinear grid equals scipy's per-channel map_coordinates
    (order 1), distance and gradient, for points anywhere in the grid and on its faces."""
    import trimesh
    from scipy import ndimage

    from pipeline.sdf import ObjectSDF

    rng = np.random.default_rng(3)
    values = rng.normal(size=(9, 7, 8)).astype(np.float32)
    sdf = ObjectSDF(origin=np.array([-0.01, 0.02, -0.03]), spacing=0.004, values=values,
                    mesh=trimesh.creation.box(), exact_band_cells=0.0)
    upper = sdf.origin + sdf.spacing * (np.array(values.shape) - 1)
    points = rng.uniform(sdf.origin, upper, size=(500, 3))
    points[:2] = sdf.origin, upper  # the grid's corner nodes
    coords = ((points - sdf.origin) / sdf.spacing).T
    channels = [values.astype(np.float64), *np.gradient(values.astype(np.float64), sdf.spacing)]
    expected = np.stack([ndimage.map_coordinates(c, coords, order=1) for c in channels], axis=1)
    np.testing.assert_allclose(sdf._interpolate(points), expected, atol=1e-12)
    dist, grad = sdf.query(points, exact_band=False)
    np.testing.assert_allclose(dist, expected[:, 0], atol=1e-12)
    np.testing.assert_allclose(grad, expected[:, 1:] / np.linalg.norm(expected[:, 1:], axis=1, keepdims=True),
                               atol=1e-9)


def test_attraction_tolerance_band_is_satisfied_contact():
    """With attract_tolerance_m = t, an attractive point whose nearest part lies within
    [0, t] adds nothing to L; farther points cost w_a (SDF - t)^2, points inside a part
    w_a SDF^2, and L_grasp with the band is never above the paper's (t = 0)."""
    tolerance = 0.004
    paper, banded = OptimizeParams(), OptimizeParams(attract_tolerance_m=tolerance)
    allegro = load_hand("allegro")
    checked_band = checked_out = 0
    for seed in range(4):
        rng, geometry, kinematics, configuration, _, _ = setup(allegro, paper, 0.003, seed)
        contact = ContactPoints.select(sphere_contact_map(2048, rng), paper, seed)
        task = ContactTask(geometry, kinematics, contact, banded)
        state = task.state(configuration)
        pulled = state["index"][state["selected"][:state["n_attractive"]]]
        index, dist = state["index"], state["dist"]
        attractive = contact.attractive[index] & (dist < geometry.attract_distance_m)
        in_band = attractive & (dist >= 0) & (dist <= tolerance)
        assert not np.isin(index[in_band], pulled).any()
        out = attractive & ~in_band
        assert set(index[out]) == set(pulled)
        expected = task.sqrt_w_a * (dist[out] - np.clip(dist[out], 0.0, tolerance))
        np.testing.assert_allclose(np.sort(state["error"][:state["n_attractive"]]), np.sort(expected))
        paper_task = ContactTask(geometry, kinematics, contact, paper)
        assert task.l_grasp(configuration) <= paper_task.l_grasp(configuration) + 1e-12
        checked_band += int(in_band.sum())
        checked_out += int(out.sum())
    assert checked_band > 5 and checked_out > 5, (checked_band, checked_out)


@pytest.mark.parametrize("margin_m", [0.0, 0.01])
@pytest.mark.parametrize("hand_name", HANDS)
def test_nearest_parts_are_exact_and_independent_of_history(hand_name, margin_m):
    """The culled nearest-part search equals the dense one (every part against every
    point, first part on ties) for the points within reach, lists no other point, and
    gives the same answer, bitwise, at a configuration whatever was evaluated before:
    found afresh at every configuration (margin 0, the default) or from candidate pairs
    (refreshes, reuse, two cached candidate sets)."""
    hand = load_hand(hand_name)
    params = dataclasses.replace(OptimizeParams(), candidate_margin_m=margin_m)
    rng, geometry, kinematics, configuration, qpos, _ = setup(hand, params, 0.01, 7)
    contact = ContactPoints.select(sphere_contact_map(2048, np.random.default_rng(8)), params, 0)

    def dense_nearest(q):
        data = mujoco.MjData(hand.model)
        data.qpos[:] = q
        mujoco.mj_kinematics(hand.model, data)
        dist, column, grad, _ = nearest_part(hand.model, data, geometry.geom_ids, contact.points)
        reach = np.where(contact.attractive, geometry.attract_distance_m, params.repulse_distance_m)
        index = np.flatnonzero(dist < reach)
        return index, dist[index], column[index], grad[index]

    # A walk of small and large moves (some within the candidate margin, some beyond it),
    # then back to its start: the answer at every point must match the dense search.
    path = [qpos]
    for scale in (0.002, 0.002, 0.015, 0.001, 0.02, 0.002):
        q = path[-1].copy()
        mujoco.mj_integratePos(hand.model, q, scale * rng.normal(size=hand.model.nv), 1.0)
        path.append(q)
    path += [path[2], path[0]]
    task = ContactTask(geometry, kinematics, contact, params)
    answers = []
    for q in path:
        configuration.update(q)
        got = task.nearest(configuration.data)
        want = dense_nearest(q)
        # The same points and parts; distances and gradients to rounding (the compiled
        # kernels of pipeline.kernels sum the rotations in another order than numpy).
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[2], want[2])
        np.testing.assert_allclose(got[1], want[1], rtol=0, atol=1e-12)
        np.testing.assert_allclose(got[3], want[3], rtol=0, atol=1e-12)
        answers.append(got)
    assert min(len(a[0]) for a in answers) > 0  # every configuration had points in reach
    for first, again in ((answers[2], answers[-2]), (answers[0], answers[-1])):
        for a, b in zip(first, again):
            np.testing.assert_array_equal(a, b)


def refresh_against_numpy(task, configuration, monkeypatch):
    """The compiled candidate refresh at this configuration, checked against the numpy one
    (same pairs in the same order, values to rounding); returns the numpy candidates."""
    compiled, compiled_values = task._refresh_candidates(configuration.data)
    with monkeypatch.context() as patch:
        patch.setattr(kernels, "AVAILABLE", False)
        reference, reference_values = task._refresh_candidates(configuration.data)
    np.testing.assert_array_equal(compiled.point, reference.point)
    np.testing.assert_array_equal(compiled.column, reference.column)
    np.testing.assert_allclose(compiled_values, reference_values, rtol=0, atol=1e-12)
    return reference


@pytest.mark.skipif(not kernels.AVAILABLE, reason="numba is not installed")
@pytest.mark.parametrize("hand_name", HANDS)
def test_compiled_candidate_refresh_keeps_the_numpy_pairs(hand_name, monkeypatch):
    """The compiled refresh, which culls parts per cluster of contact points, keeps the same
    (point, part) pairs in the same order as the numpy refresh, which bounds every pair,
    with its distances and gradients to rounding: hands near, touching and 3 cm off the
    sphere, contact points of both labels (their own reaches)."""
    hand = load_hand(hand_name)
    params = dataclasses.replace(OptimizeParams(), candidate_margin_m=0.01)
    contact = ContactPoints.select(sphere_contact_map(2048, np.random.default_rng(2)), params, 0)
    kept = 0
    for seed, gap in enumerate((-0.004, 0.0, 0.004, 0.012, 0.03)):
        _, geometry, kinematics, configuration, _, _ = setup(hand, params, gap, seed)
        reference = refresh_against_numpy(ContactTask(geometry, kinematics, contact, params), configuration,
                                          monkeypatch)
        kept += len(reference.point)
    assert kept > 1000


@pytest.mark.skipif(not kernels.AVAILABLE, reason="numba is not installed")
def test_compiled_candidate_refresh_keeps_the_numpy_pairs_with_ellipsoids(monkeypatch):
    """The compiled refresh bounds exact primitives by their distance from each cluster's
    centre and an ellipsoid (a first-order distance estimate) by its segment: with half of
    the human hand's finger capsules made ellipsoids, the same pairs as the numpy refresh."""
    import copy

    hand = copy.deepcopy(load_hand("human20"))
    model = hand.model
    capsules = [g for g in hand.collision_geom_ids if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE]
    for geom in capsules[::2]:
        radius, half = model.geom_size[geom, :2]
        model.geom_type[geom] = mujoco.mjtGeom.mjGEOM_ELLIPSOID
        model.geom_size[geom] = (radius, 1.2 * radius, half + radius)
    params = OptimizeParams()
    contact = ContactPoints.select(sphere_contact_map(2048, np.random.default_rng(5)), params, 0)
    kept = 0
    for seed, gap in enumerate((-0.004, 0.0, 0.01)):
        _, geometry, kinematics, configuration, _, _ = setup(hand, params, gap, seed)
        reference = refresh_against_numpy(ContactTask(geometry, kinematics, contact, params), configuration,
                                          monkeypatch)
        kept += int(np.isin(geometry.geom_ids[reference.column], capsules[::2]).sum())
    assert kept > 100


def test_thumb_query_shared_with_the_penetration_task_gives_the_same_state(grid_sphere):
    """The thumb term rides on the penetration task's object query when they share the
    kinematics; its residual and Jacobian equal those of a thumb task on its own."""
    hand = load_hand("allegro")
    params = OptimizeParams()
    _, geometry, kinematics, configuration, _, sdf = setup(hand, params, 0.004, 9, grid_sphere)
    thumb_point = configuration.data.site_xpos[hand.thumb_site_id]
    # Put the thumb point 1 mm off the surface so that the term is active.
    shift = (RADIUS + 0.001) * thumb_point / np.linalg.norm(thumb_point) - thumb_point
    qpos = configuration.q.copy()
    qpos[hand.palm_qpos_adr:hand.palm_qpos_adr + 3] += shift
    configuration.update(qpos)
    shared = ThumbContactTask(geometry, kinematics, sdf, params)
    PenetrationTask(geometry, kinematics, sdf, params)
    alone = ThumbContactTask(geometry, Kinematics(hand.model, geometry.geom_body[:0].tolist()
                                                  + [hand.model.site_bodyid[hand.thumb_site_id]]),
                             sdf, params)
    assert PenetrationTask.SHARED_KEY in kinematics.shared
    a, b = shared.state(configuration, jacobian=True), alone.state(configuration, jacobian=True)
    assert a["error"].size == 1
    np.testing.assert_array_equal(a["error"], b["error"])
    np.testing.assert_array_equal(a["jacobian"], b["jacobian"])


@pytest.mark.skipif(not kernels.AVAILABLE, reason="numba is not installed")
@pytest.mark.parametrize("hand_name", HANDS)
def test_compiled_self_collision_pairs_equal_the_numpy_ones(hand_name, monkeypatch):
    """The compiled self-collision pass lists the same (sample, part) pairs in the same
    order as the numpy one, with its distances to rounding, on closed-up hands."""
    hand = load_hand(hand_name)
    geometry = HandGeometry.from_hand(hand, OptimizeParams())
    data = mujoco.MjData(hand.model)
    rng = np.random.default_rng(4)
    found = 0
    for _ in range(12):
        data.qpos[:] = hand.model.qpos0
        data.qpos[hand.joint_qpos_adr] = rng.uniform(hand.joint_lower, hand.joint_upper)
        mujoco.mj_kinematics(hand.model, data)
        compiled = self_collision_pairs(geometry, data)
        with monkeypatch.context() as patch:
            patch.setattr(kernels, "AVAILABLE", False)
            reference = self_collision_pairs(geometry, data)
        assert (compiled is None) == (reference is None)
        if reference is None:
            continue
        found += len(reference[0])
        np.testing.assert_array_equal(compiled[0], reference[0])
        np.testing.assert_array_equal(compiled[1], reference[1])
        np.testing.assert_allclose(compiled[2], reference[2], rtol=0, atol=1e-12)
        np.testing.assert_allclose(compiled[3], reference[3], rtol=0, atol=1e-12)
    assert found > 0


@pytest.mark.skipif(not kernels.AVAILABLE, reason="numba is not installed")
@pytest.mark.parametrize("gap", [-0.002, 0.004, 0.02])
@pytest.mark.parametrize("hand_name", ["allegro", "human20"])
def test_compiled_object_queries_equal_the_numpy_ones(grid_sphere, gap, hand_name, monkeypatch):
    """The penetration task's object query in one compiled pass keeps the same samples and
    axis probes, in the same order, with the numpy path's distances, gradients and thumb
    answer to rounding, whether the hand presses into the grid sphere, touches it or
    hovers; so do the task's near and inside samples."""
    hand = load_hand(hand_name)
    params = OptimizeParams()
    found = inside = probes = 0
    for seed in range(4):
        _, geometry, kinematics, configuration, _, sdf = setup(hand, params, gap, 20 + seed, grid_sphere)
        answers = []
        for compiled in (True, False):
            with monkeypatch.context() as patch:
                patch.setattr(kernels, "AVAILABLE", compiled)
                task = PenetrationTask(geometry, kinematics, sdf, params)
                answers.append((task.object_queries(configuration), task.state(configuration)))
        (got, got_state), (want, want_state) = answers
        for name in ("error", "near_points", "near_dist", "near_grad", "near_bodies", "inside_of_near", "bodies"):
            np.testing.assert_allclose(got_state[name], want_state[name], rtol=0, atol=1e-12)
        assert got_state["depth"] == pytest.approx(want_state["depth"], abs=1e-12)
        inside += len(want_state["inside_of_near"])
        np.testing.assert_array_equal(got["samples_idx"], want["samples_idx"])
        for name in ("samples", "dist", "grad"):
            np.testing.assert_allclose(got[name], want[name], rtol=0, atol=1e-12)
        assert (got["thumb"] is None) == (want["thumb"] is None)
        if want["thumb"] is not None:
            for a, b in zip(got["thumb"], want["thumb"]):
                np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
        found += len(want["samples_idx"])
        probes += int(np.count_nonzero(want["samples_idx"] >= len(geometry.sample_geom)))
    assert found > 0
    assert probes > 0 or hand_name != "human20"  # its finger capsules reach the sphere
    assert inside > 0 or gap > 0  # pressed in, some samples are inside


@pytest.mark.parametrize("compiled", [True, False] if kernels.AVAILABLE else [False])
def test_samples_left_out_by_their_cells_change_no_term(grid_sphere, compiled, monkeypatch):
    """The penetration task skips hand samples whose grid cell lies beyond its margin
    (``ObjectSDF.cell_minima``): fewer samples are queried, and the task's rows, depth and
    thumb answer are those with every sample of the near geoms queried."""
    hand = load_hand("allegro")
    params = OptimizeParams()
    queried = {True: 0, False: 0}
    near = 0
    for gap, seed in ((-0.002, 30), (0.004, 31), (0.02, 32), (0.01, 33)):
        _, geometry, kinematics, configuration, _, sdf = setup(hand, params, gap, seed, grid_sphere)
        answers = {}
        for cull in (True, False):
            with monkeypatch.context() as patch:
                patch.setattr(kernels, "AVAILABLE", compiled)
                if not cull:
                    never = np.full(len(grid_sphere.cell_minima()), -np.inf)
                    patch.setattr(grid_sphere, "cell_minima", lambda: never)
                    patch.setattr(grid_sphere, "grid_lower_bound", lambda points: np.full(len(points), -np.inf))
                task = PenetrationTask(geometry, kinematics, sdf, params)
                answers[cull] = (task.object_queries(configuration), task.state(configuration))
                queried[cull] += len(answers[cull][0]["samples_idx"])
        (got, got_state), (want, want_state) = answers[True], answers[False]
        for name in ("error", "near_points", "near_dist", "near_grad", "near_bodies", "inside_of_near", "bodies"):
            np.testing.assert_array_equal(got_state[name], want_state[name])
        assert got_state["depth"] == want_state["depth"]
        assert (got["thumb"] is None) == (want["thumb"] is None)
        if want["thumb"] is not None:
            np.testing.assert_array_equal(got["thumb"][0], want["thumb"][0])
        near += len(want_state["near_dist"])
    assert near > 0
    assert queried[True] < queried[False]


def test_rows_the_step_box_implies_are_left_out_without_changing_the_step(hand):
    """PenetrationLimit with the trust region's box drops only rows that no step inside
    the box can violate: fewer rows, and the QP step is the one with every row."""
    params = OptimizeParams()
    rng, geometry, kinematics, configuration, qpos, sdf = setup(hand, params, -0.002, 3)
    task = PenetrationTask(geometry, kinematics, sdf, params)
    contact_task = ContactTask(geometry, kinematics, ContactPoints.select(sphere_contact_map(2048, rng), params, 0),
                               params)
    box = StepLimit(hand.model, params.step_translation_m, params.step_rotation_rad, params.step_joint_rad)
    full = PenetrationLimit(task, contact_task, params)
    culled = PenetrationLimit(task, contact_task, params, step_bound=box.bound)
    rows_full = full.compute_qp_inequalities(configuration, 1.0)
    rows_culled = culled.compute_qp_inequalities(configuration, 1.0)
    assert 0 < len(rows_culled.h) < len(rows_full.h)
    steps = [mink.solve_ik(configuration, [task, contact_task], 1.0, "daqp", damping=1e-3,
                           limits=[box, limit]) for limit in (full, culled)]
    np.testing.assert_allclose(steps[1], steps[0], rtol=0, atol=1e-10)
    # The left-out rows hold at the step found.
    assert np.all(rows_full.G @ steps[1] <= rows_full.h + 1e-9)


@pytest.mark.skipif(not kernels.AVAILABLE, reason="numba is not installed")
@pytest.mark.parametrize("tolerance", [0.0, 0.003])
def test_compiled_contact_terms_equal_the_numpy_ones(hand, tolerance, monkeypatch):
    """The contact term's gates, pulling rows and true L_grasp from the compiled pass
    equal the numpy code's (the same rows; values to rounding), near and far from the
    object, with and without the attraction tolerance band."""
    params = OptimizeParams(attract_tolerance_m=tolerance)
    pushing = 0
    for seed, gap in enumerate((-0.003, 0.002, 0.01)):
        rng, geometry, kinematics, configuration, _, _ = setup(hand, params, gap, 30 + seed)
        contact = ContactPoints.select(sphere_contact_map(2048, rng), params, 0)
        states = []
        for compiled in (True, False):
            with monkeypatch.context() as patch:
                patch.setattr(kernels, "AVAILABLE", compiled)
                states.append(ContactTask(geometry, kinematics, contact, params).state(configuration))
        got, want = states
        np.testing.assert_array_equal(got["selected"], want["selected"])
        np.testing.assert_allclose(got["error"], want["error"], rtol=0, atol=1e-12)
        assert got["constant"] == pytest.approx(want["constant"], rel=1e-12)
        assert got["true_value"] == pytest.approx(want["true_value"], rel=1e-12)
        pushing += got["selected"].size - got["n_attractive"]
    assert pushing > 0  # repulsive gates were exercised


@pytest.mark.skipif(not kernels.AVAILABLE, reason="numba is not installed")
def test_compiled_jacobian_and_limit_rows_equal_the_numpy_ones(hand, monkeypatch):
    """Contact Jacobian rows and PenetrationLimit's rows (with and without the step box)
    from the compiled passes equal the numpy code's, row for row."""
    params = OptimizeParams()
    rows = 0
    for seed, gap in enumerate((-0.002, 0.004)):
        rng, geometry, kinematics, configuration, _, sdf = setup(hand, params, gap, 40 + seed)
        contact = ContactPoints.select(sphere_contact_map(2048, rng), params, 0)
        box = StepLimit(hand.model, params.step_translation_m, params.step_rotation_rad, params.step_joint_rad)
        answers = []
        for compiled in (True, False):
            with monkeypatch.context() as patch:
                patch.setattr(kernels, "AVAILABLE", compiled)
                penetration = PenetrationTask(geometry, Kinematics(hand.model, geometry.geom_body), sdf, params)
                contact_task = ContactTask(geometry, penetration.kinematics, contact, params)
                jacobian = contact_task.compute_jacobian(configuration)
                limits = [PenetrationLimit(penetration, contact_task, params, step_bound=bound)
                          .compute_qp_inequalities(configuration, 1.0) for bound in (None, box.bound)]
                answers.append((jacobian, [(c.G, c.h) for c in limits]))
        (jac, limits), (jac_ref, limits_ref) = answers
        np.testing.assert_allclose(jac, jac_ref, rtol=0, atol=1e-12)
        for (G, h), (G_ref, h_ref) in zip(limits, limits_ref):
            assert (G is None) == (G_ref is None)
            if G_ref is not None:
                np.testing.assert_allclose(G, G_ref, rtol=0, atol=1e-12)
                np.testing.assert_array_equal(h, h_ref)
                rows += len(h_ref)
    assert rows > 0


class PlaneSDF:
    """Exact signed distance of the half-space below a plane (point ``origin``, unit ``normal``)."""

    def __init__(self, origin: np.ndarray, normal: np.ndarray):
        self.origin, self.normal = origin, normal

    def signed_distance(self, points):
        return (points - self.origin) @ self.normal

    def gradient(self, points):
        return np.broadcast_to(self.normal, points.shape).copy()


def test_capsule_probes_measure_a_fingertip_pressed_into_a_flat_face():
    """A fingertip capsule sunk 1.5 mm into a plane, along its whole length: the axis probes
    give that depth exactly, and their rows match finite differences; the surface samples
    alone, 1.4 cm apart, see less of it."""
    hand = load_hand("human20")
    tip = mujoco.mj_name2id(hand.model, mujoco.mjtObj.mjOBJ_GEOM, "index_distal_collision")
    assert hand.model.geom_type[tip] == mujoco.mjtGeom.mjGEOM_CAPSULE
    radius = float(hand.model.geom_size[tip, 0])
    configuration = mink.Configuration(hand.model)
    qpos = hand_near_sphere(hand, 0.05, np.random.default_rng(0))
    configuration.update(qpos)
    centre = configuration.data.geom_xpos[tip].copy()
    axis = configuration.data.geom_xmat[tip].reshape(3, 3)[:, 2]
    depth = 0.0015
    params = OptimizeParams()

    def measured(spacing_m: float, normal: np.ndarray) -> tuple[float, PenetrationTask]:
        geometry = HandGeometry.build(hand.model, np.array([tip]), hand.thumb_site_id, {},
                                      dataclasses.replace(params, capsule_axis_spacing_m=spacing_m))
        kinematics = Kinematics(hand.model, np.concatenate(
            [geometry.geom_body, [hand.model.site_bodyid[hand.thumb_site_id]]]))
        plane = PlaneSDF(centre - (radius - depth) * normal, normal)
        task = PenetrationTask(geometry, kinematics, plane, params)
        return 1e3 * task.state(configuration)["depth"], task

    # Planes along the axis, facing around it; the one the surface samples see least of.
    side = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    side /= np.linalg.norm(side)
    normals = [np.cos(t) * side + np.sin(t) * np.cross(axis, side) for t in np.linspace(0, 2 * np.pi, 24, endpoint=False)]
    samples_only = [measured(0.0, n)[0] for n in normals]
    normal = normals[int(np.argmin(samples_only))]
    assert min(samples_only) < 1e3 * depth - 0.3
    with_probes, task = measured(params.capsule_axis_spacing_m, normal)
    assert abs(with_probes - 1e3 * depth) < 1e-9
    assert task.compute_error(configuration).size > len(task.hand.probe_geom) // 2
    numeric = finite_difference(task, configuration, qpos)
    assert numeric is not None
    assert np.abs(task.compute_jacobian(configuration) - numeric).max() < 1e-6


def test_cylinder_rim_samples_measure_a_palm_rim_pressed_into_a_tilted_plane():
    """Barrett's palm cylinder with one point of its rim 1.5 mm into a plane at 45 deg to
    its axis (only a corner of the cylinder inside): with the rims sampled every
    ``hand_edge_spacing_m`` the depth is that to within 0.01 mm wherever around the rim the
    plane presses; the face samples alone, ~1.4 cm apart on the rim, miss 0.3 mm or more of it
    at the worst place. Before, a cylinder's rims had only those (the wine glass sank 2.43 mm
    into the palm while the optimizer measured 1.00 mm)."""
    hand = load_hand("barrett")
    palm = mujoco.mj_name2id(hand.model, mujoco.mjtObj.mjOBJ_GEOM, "palm_base")
    assert hand.model.geom_type[palm] == mujoco.mjtGeom.mjGEOM_CYLINDER
    radius, half = (float(v) for v in hand.model.geom_size[palm, :2])
    configuration = mink.Configuration(hand.model)
    configuration.update(hand.model.qpos0)
    centre = configuration.data.geom_xpos[palm].copy()
    rotation = configuration.data.geom_xmat[palm].reshape(3, 3)
    depth = 0.0015
    params = OptimizeParams()
    assert params.hand_edge_spacing_m > 0.0

    def measured(edge_spacing_m: float, angle: float) -> float:
        geometry = HandGeometry.build(hand.model, np.array([palm]), hand.thumb_site_id, {},
                                      dataclasses.replace(params, hand_edge_spacing_m=edge_spacing_m))
        kinematics = Kinematics(hand.model, np.concatenate(
            [geometry.geom_body, [hand.model.site_bodyid[hand.thumb_site_id]]]))
        radial = np.cos(angle) * rotation[:, 0] + np.sin(angle) * rotation[:, 1]
        rim_point = centre + half * rotation[:, 2] + radius * radial
        normal = -(rotation[:, 2] + radial) / np.sqrt(2.0)  # out of the object, into the palm
        task = PenetrationTask(geometry, kinematics, PlaneSDF(rim_point + depth * normal, normal), params)
        return 1e3 * task.state(configuration)["depth"]

    angles = np.linspace(0.0, 2 * np.pi, 48, endpoint=False)
    faces_only = np.array([measured(0.0, a) for a in angles])
    with_rims = np.array([measured(params.hand_edge_spacing_m, a) for a in angles])
    assert faces_only.min() < 1e3 * depth - 0.3
    assert np.abs(with_rims - 1e3 * depth).max() < 0.01


@pytest.mark.parametrize("compiled", [True, False] if kernels.AVAILABLE else [False])
def test_a_palm_centred_off_the_grid_still_measures_its_corner_in_the_object(compiled, monkeypatch):
    """human20's palm box (7 cm bounding radius) with one corner 1.5 mm inside a 1 cm ball
    whose grid reaches 1 cm past it: the palm's centre lies off the grid, yet the corner's
    depth counts, as the deepest of all the palm's samples; before, a part centred off the
    grid was taken for far from the object and its samples went unasked."""
    import trimesh

    from pipeline.sdf import ObjectSDF

    hand = load_hand("human20")
    palm = mujoco.mj_name2id(hand.model, mujoco.mjtObj.mjOBJ_GEOM, "palm_collision")
    params = OptimizeParams()
    geometry = HandGeometry.build(hand.model, np.array([palm]), hand.thumb_site_id, {}, params)
    kinematics = Kinematics(hand.model, np.concatenate(
        [geometry.geom_body, [hand.model.site_bodyid[hand.thumb_site_id]]]))
    configuration = mink.Configuration(hand.model)
    configuration.update(hand.model.qpos0)
    data = configuration.data
    rotation = data.geom_xmat[palm].reshape(3, 3)
    corner = data.geom_xpos[palm] + rotation @ hand.model.geom_size[palm]
    outward = rotation @ (hand.model.geom_size[palm] / np.linalg.norm(hand.model.geom_size[palm]))
    radius, depth = 0.01, 0.0015
    ball = trimesh.creation.icosphere(subdivisions=4, radius=radius)
    ball.apply_translation(corner + (radius - depth) * outward)
    sdf = ObjectSDF.build(ball, resolution=32, padding_m=0.01)
    assert not sdf.in_grid(data.geom_xpos[palm][None])[0]
    deepest = -float(sdf.signed_distance(geometry.sample_world(data)).min())  # every sample asked
    assert deepest > 0.001
    monkeypatch.setattr(kernels, "AVAILABLE", compiled)
    task = PenetrationTask(geometry, kinematics, sdf, params)
    assert task.state(configuration)["depth"] == pytest.approx(deepest, abs=1e-9)


def test_axis_probes_near_the_object_are_exact_and_the_rest_close_to_it(grid_sphere):
    """With a prepared object's grid SDF, the probes whose balls lie within the grid's exact
    band (or inside the object) carry the exact mesh distance less the radius, so depth and
    penalty are exact; those farther out, which only bound steps, keep the grid's value, within
    1.5 mm of the exact one; and every probe whose exact ball distance is within the margin
    is listed."""
    hand = load_hand("human20")
    params = OptimizeParams()
    geometry = HandGeometry.from_hand(hand, params)
    kinematics = Kinematics(hand.model, np.concatenate(
        [geometry.geom_body, [hand.model.site_bodyid[hand.thumb_site_id]]]))
    task = PenetrationTask(geometry, kinematics, grid_sphere, params)
    band = grid_sphere.exact_band_cells * grid_sphere.spacing
    reach = task.reach
    configuration = mink.Configuration(hand.model)
    samples = len(geometry.sample_geom)
    tip = mujoco.mj_name2id(hand.model, mujoco.mjtObj.mjOBJ_GEOM, "index_distal_collision")
    radius = float(hand.model.geom_size[tip, 0])
    counted = {"exact": 0, "grid": 0}
    rng = np.random.default_rng(3)
    # The fingertip's centre put at a ball distance from the sphere (the palm shifted along
    # the line through it): sunk in, in the band, and beyond it.
    for ball_distance in (-0.001, 0.001, 0.0025, 0.004, 0.008, 0.012):
        qpos = hand_near_sphere(hand, 0.03, rng)
        configuration.update(qpos)
        centre = configuration.data.geom_xpos[tip]
        qpos[:3] += (RADIUS + radius + ball_distance - np.linalg.norm(centre)) * centre / np.linalg.norm(centre)
        configuration.update(qpos)
        queries = task.object_queries(configuration)
        listed = queries["samples_idx"] >= samples
        probe = queries["samples_idx"][listed] - samples
        every = np.asarray(grid_sphere.exact.query(geometry.probe_world(configuration.data))[0]) \
            - geometry.probe_radius
        found = queries["dist"][listed]
        near = found < band
        assert np.allclose(found[near], every[probe][near], rtol=0.0, atol=1e-12)
        assert np.all(np.abs(found[~near] - every[probe][~near]) < 0.0015)
        assert np.all(every[probe][~near] > 0.0)
        counted["exact"] += int(near.sum())
        counted["grid"] += int((~near).sum())
        assert set(np.flatnonzero(every < reach - 0.0015)) <= set(probe)
    assert counted["exact"] > 0 and counted["grid"] > 0


def test_axis_probes_cover_every_capsule_axis_at_the_spacing():
    hand = load_hand("human20")
    geometry = HandGeometry.from_hand(hand, OptimizeParams())
    spacing = OptimizeParams().capsule_axis_spacing_m
    capsules = [k for k, g in enumerate(geometry.geom_ids) if hand.model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE]
    assert capsules and set(np.unique(geometry.probe_geom)) == set(capsules)
    for k in capsules:
        size = hand.model.geom_size[geometry.geom_ids[k]]
        z = np.sort(geometry.probe_local[geometry.probe_geom == k, 2])
        assert np.allclose(geometry.probe_local[geometry.probe_geom == k, :2], 0.0)
        assert np.isclose(z[0], -size[1]) and np.isclose(z[-1], size[1])
        assert np.diff(z).max() <= spacing + 1e-12
        assert np.allclose(geometry.probe_radius[geometry.probe_geom == k], size[0])
    assert len(HandGeometry.from_hand(hand, dataclasses.replace(OptimizeParams(), capsule_axis_spacing_m=0.0)).probe_geom) == 0
