"""Signed distances of primitive hand geoms: values against MuJoCo, gradients and Jacobians
against finite differences, and the nearest-part choice."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from pipeline import kernels
from pipeline.errors import InputError
from pipeline.geometry import (
    GeomPairs,
    distance_jacobian,
    geom_bounding_radius,
    geom_segment_bounds,
    geom_signed_distance,
    nearest_part,
    pair_signed_distance,
    segment_distances,
    update_kinematics,
)
from shared_data import MENAGERIE_ALLEGRO_XML

ALLEGRO = str(MENAGERIE_ALLEGRO_XML)

# One body per primitive, rotated off-axis so that the world->local transform is exercised,
# plus a tiny probe sphere on a mocap body for MuJoCo's own distance query.
SHAPES_XML = """
<mujoco>
  <worldbody>
    <body name="b" pos="0.01 -0.02 0.03" quat="0.9 0.2 -0.3 0.25">
      <joint name="hx" type="hinge" axis="1 0 0"/>
      <joint name="sy" type="slide" axis="0 1 0"/>
      <geom name="sphere" type="sphere" size="0.02" pos="0.1 0 0"/>
      <geom name="capsule" type="capsule" size="0.015 0.03" pos="0 0.1 0" euler="0.3 0.2 0.1"/>
      <geom name="box" type="box" size="0.02 0.03 0.01" pos="0 0 0.1" euler="-0.4 0.1 0.7"/>
      <geom name="cylinder" type="cylinder" size="0.02 0.025" pos="-0.1 0 0" euler="0.2 0.5 0"/>
      <geom name="ellipsoid" type="ellipsoid" size="0.02 0.025 0.03" pos="0 -0.1 0"/>
    </body>
    <body name="probe" mocap="true">
      <geom name="probe" type="sphere" size="0.00001" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
</mujoco>
"""
EXACT = ["sphere", "capsule", "box", "cylinder"]


@pytest.fixture(scope="module")
def shapes():
    model = mujoco.MjModel.from_xml_string(SHAPES_XML)
    data = mujoco.MjData(model)
    data.qpos[:] = [0.3, 0.01]
    mujoco.mj_kinematics(model, data)
    return model, data


def _points_around(model, data, geom, rng, n):
    """Points within 3 cm of the geom centre, inside and outside."""
    centre = data.geom_xpos[geom]
    return centre + rng.uniform(-0.04, 0.04, size=(n, 3))


@pytest.mark.parametrize("name", EXACT)
def test_exact_distance_matches_mujoco(shapes, name):
    """Sphere, capsule, box, cylinder: our distance equals MuJoCo's to a tiny probe (0.1 mm)."""
    model, data = shapes
    geom = model.geom(name).id
    probe = model.geom("probe").id
    rng = np.random.default_rng(0)
    points = _points_around(model, data, geom, rng, 200)
    dist, _ = geom_signed_distance(model, data, [geom], points)
    probe_radius = model.geom_size[probe, 0]
    reference = []
    for p in points:
        data.mocap_pos[0] = p
        mujoco.mj_kinematics(model, data)
        reference.append(mujoco.mj_geomDistance(model, data, geom, probe, 1.0, None) + probe_radius)
    reference = np.array(reference)
    # MuJoCo's convex solver (and its cylinder collider) is iterative; outside points agree
    # to 1e-4 m, penetrating ones are checked only where MuJoCo reports a depth.
    assert np.abs(dist[:, 0] - reference).max() < 1e-4


@pytest.mark.parametrize("name", EXACT + ["ellipsoid"])
def test_gradient_is_unit_and_matches_finite_differences(shapes, name):
    """grad is the unit outward gradient: central differences (h = 1e-6 m) agree to 1e-4."""
    model, data = shapes
    geom = model.geom(name).id
    rng = np.random.default_rng(1)
    points = _points_around(model, data, geom, rng, 200)
    dist, grad = geom_signed_distance(model, data, [geom], points)
    assert np.allclose(np.linalg.norm(grad, axis=-1), 1.0)
    h = 1e-6
    numeric = np.stack([
        (geom_signed_distance(model, data, [geom], points + h * e)[0]
         - geom_signed_distance(model, data, [geom], points - h * e)[0])[:, 0] / (2 * h)
        for e in np.eye(3)], axis=-1)
    if name == "ellipsoid":
        # The ellipsoid distance is first-order; its gradient is the implicit surface's
        # normal, which the approximate distance's derivative follows only near the surface.
        near = np.abs(dist[:, 0]) < 0.003
        cosine = np.einsum("ni,ni->n", numeric[near], grad[near, 0]) / np.linalg.norm(numeric[near], axis=-1)
        assert near.sum() > 5 and cosine.min() > 0.95
        return
    # Skip points on the ridges where the distance has a kink (box edges inside, capsule axis).
    smooth = np.linalg.norm(numeric, axis=-1) > 0.999
    assert smooth.mean() > 0.9
    assert np.abs(numeric[smooth] - grad[smooth, 0]).max() < 1e-4


@pytest.mark.parametrize("name", EXACT + ["ellipsoid"])
def test_projection_lands_on_surface(shapes, name):
    """p - dist * grad lies on the surface (to 1e-7 m for exact shapes; for the first-order
    ellipsoid distance, to 10 % of the distance)."""
    model, data = shapes
    geom = model.geom(name).id
    points = _points_around(model, data, geom, np.random.default_rng(2), 200)
    dist, grad = geom_signed_distance(model, data, [geom], points)
    on_surface = points - dist * grad[:, 0]
    residual, _ = geom_signed_distance(model, data, [geom], on_surface)
    bound = 0.1 * np.abs(dist) + 1e-7 if name == "ellipsoid" else 1e-7
    assert np.all(np.abs(residual) < bound)


def test_vectorized_over_geoms_equals_one_by_one(shapes):
    model, data = shapes
    geoms = [model.geom(n).id for n in EXACT + ["ellipsoid"]]
    points = np.random.default_rng(3).uniform(-0.15, 0.15, size=(300, 3))
    dist, grad = geom_signed_distance(model, data, geoms, points)
    assert dist.shape == (300, 5) and grad.shape == (300, 5, 3)
    for j, g in enumerate(geoms):
        d1, g1 = geom_signed_distance(model, data, [g], points)
        assert np.array_equal(d1[:, 0], dist[:, j]) and np.array_equal(g1[:, 0], grad[:, j])


def test_nearest_part_picks_smallest_distance(shapes):
    model, data = shapes
    geoms = [model.geom(n).id for n in EXACT + ["ellipsoid"]]
    points = np.random.default_rng(4).uniform(-0.15, 0.15, size=(300, 3))
    dist_all, _ = geom_signed_distance(model, data, geoms, points)
    dist, index, grad, closest = nearest_part(model, data, geoms, points)
    assert np.array_equal(dist, dist_all.min(axis=1))
    assert np.array_equal(dist_all[np.arange(300), index], dist)
    assert np.allclose(np.linalg.norm(closest - points, axis=1), np.abs(dist))


@pytest.mark.skipif(not MENAGERIE_ALLEGRO_XML.is_file(), reason="Menagerie Allegro not present")
def test_distance_jacobian_matches_finite_differences_on_allegro():
    """d SDF(p)/dq at fixed world points on a free-floating Allegro: analytic vs central
    differences (h = 1e-6 in qvel, integrated through mj_integratePos), tolerance 1e-5 m."""
    spec = mujoco.MjSpec.from_file(ALLEGRO)
    spec.body("palm").add_freejoint(name="palm_free")
    model = spec.compile()
    data = mujoco.MjData(model)
    rng = np.random.default_rng(5)
    data.qpos[7:] = rng.uniform(model.jnt_range[1:, 0], model.jnt_range[1:, 1]) * 0.5
    data.qpos[:3] = [0.01, 0.02, -0.01]
    data.qpos[3:7] = [0.9, 0.1, 0.3, -0.2] / np.linalg.norm([0.9, 0.1, 0.3, -0.2])
    update_kinematics(model, data)
    geoms = np.flatnonzero(model.geom_group == 3)
    assert len(geoms) > 10
    points = data.geom_xpos[geoms][rng.integers(0, len(geoms), 60)] + rng.normal(0, 0.015, (60, 3))
    dist, index, grad, _ = nearest_part(model, data, geoms, points)
    jac = distance_jacobian(model, data, geoms[index], points, grad)
    qpos0 = data.qpos.copy()
    h = 1e-6
    numeric = np.zeros_like(jac)
    for k in range(model.nv):
        values = []
        for step in (h, -h):
            qvel = np.zeros(model.nv)
            qvel[k] = step
            data.qpos[:] = qpos0
            mujoco.mj_integratePos(model, data.qpos, qvel, 1.0)
            update_kinematics(model, data)
            d_all, _ = geom_signed_distance(model, data, geoms, points)
            values.append(d_all[np.arange(len(points)), index])
        numeric[:, k] = (values[0] - values[1]) / (2 * h)
    assert np.abs(numeric - jac).max() < 1e-5


def test_non_primitive_geom_is_refused():
    model = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><geom name="floor" type="plane" size="1 1 0.1"/></worldbody></mujoco>')
    data = mujoco.MjData(model)
    with pytest.raises(InputError, match="floor.*not primitives"):
        geom_signed_distance(model, data, [0], np.zeros((1, 3)))


def test_pairwise_equals_dense(shapes):
    model, data = shapes
    geoms = np.array([model.geom(n).id for n in EXACT + ["ellipsoid"]])
    rng = np.random.default_rng(6)
    points = rng.uniform(-0.15, 0.15, size=(300, 3))
    dist, grad = geom_signed_distance(model, data, geoms, points)
    column = rng.integers(0, len(geoms), 300)
    d_pair, g_pair = pair_signed_distance(model, data, geoms[column], points)
    assert np.allclose(d_pair, dist[np.arange(300), column])
    assert np.allclose(g_pair, grad[np.arange(300), column])


def test_fixed_pair_list_follows_the_geoms_and_keeps_the_callers_order(shapes):
    """GeomPairs (pairs grouped by type once, evaluated at many configurations) gives,
    in the caller's order, the dense distances of each pair's geom at every pose."""
    model, data = shapes
    geoms = np.array([model.geom(n).id for n in EXACT + ["ellipsoid"]])
    rng = np.random.default_rng(11)
    points = rng.uniform(-0.15, 0.15, size=(400, 3))
    column = rng.integers(0, len(geoms), 400)  # all types, interleaved
    pairs = GeomPairs(model, geoms[column], points)
    moved = mujoco.MjData(model)
    for qpos in ([0.3, 0.01], [-0.7, 0.04]):
        moved.qpos[:] = qpos
        mujoco.mj_kinematics(model, moved)
        dist, grad = geom_signed_distance(model, moved, geoms, points)
        d_pair, g_pair = pairs.evaluate(moved)
        assert np.allclose(d_pair, dist[np.arange(400), column], rtol=0, atol=1e-12)
        assert np.allclose(g_pair, grad[np.arange(400), column], rtol=0, atol=1e-12)
    one_type = GeomPairs(model, np.full(5, geoms[0]), points[:5])
    assert np.allclose(one_type.evaluate(moved)[0], dist[:5, 0], rtol=0, atol=1e-12)
    empty = GeomPairs(model, np.zeros(0, dtype=int), np.zeros((0, 3)))
    assert empty.evaluate(moved)[0].shape == (0,) and empty.evaluate(moved)[1].shape == (0, 3)


def test_bounding_radius_contains_every_geom(shapes):
    """No point of a geom's surface lies outside its bounding sphere."""
    model, data = shapes
    geoms = np.array([model.geom(n).id for n in EXACT + ["ellipsoid"]])
    radius = geom_bounding_radius(model, geoms)
    directions = np.random.default_rng(7).normal(size=(2000, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    for g, r in zip(geoms, radius):
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
            # Its distance is first-order only: take the surface from its parametrization.
            local = model.geom_size[g] * directions
            assert np.linalg.norm(local, axis=1).max() <= r + 1e-12
            continue
        far = data.geom_xpos[g] + 1.0 * directions  # 1 m out, then project onto the surface
        d, n = geom_signed_distance(model, data, [g], far)
        surface = far - d * n[:, 0]
        assert np.linalg.norm(surface - data.geom_xpos[g], axis=1).max() <= r + 1e-9


def test_segment_bounds_bracket_the_signed_distance(shapes):
    """dist_to_segment - radius <= SDF <= dist_to_segment for every primitive."""
    model, data = shapes
    geoms = np.array([model.geom(n).id for n in EXACT + ["ellipsoid"]])
    axis, half, radius = geom_segment_bounds(model, geoms)
    points = np.random.default_rng(8).uniform(-0.2, 0.2, size=(3000, 3))
    seg = segment_distances(data, geoms, axis, half, points)
    dist, _ = geom_signed_distance(model, data, geoms, points)
    exact = model.geom_type[geoms] != mujoco.mjtGeom.mjGEOM_ELLIPSOID
    assert np.all(dist[:, exact] <= seg[:, exact] + 1e-12)
    assert np.all(dist[:, exact] >= seg[:, exact] - radius[exact] - 1e-12)


@pytest.mark.skipif(not kernels.AVAILABLE, reason="numba is not installed")
def test_compiled_pairs_equal_the_numpy_distances(shapes, monkeypatch):
    """The compiled pair loop (pipeline.kernels) gives numpy's distances and gradients for
    every primitive type, inside and outside, to rounding."""
    model, data = shapes
    geoms = np.array([model.geom(n).id for n in EXACT + ["ellipsoid"]])
    rng = np.random.default_rng(12)
    column = rng.integers(0, len(geoms), 2000)
    points = data.geom_xpos[geoms[column]] + rng.uniform(-0.04, 0.04, size=(2000, 3))
    compiled = GeomPairs(model, geoms[column], points).evaluate(data)
    monkeypatch.setattr(kernels, "AVAILABLE", False)
    reference = GeomPairs(model, geoms[column], points).evaluate(data)
    assert (reference[0] < 0).sum() > 100 and (reference[0] > 0).sum() > 100
    assert np.allclose(compiled[0], reference[0], rtol=0, atol=1e-14)
    assert np.allclose(compiled[1], reference[1], rtol=0, atol=1e-12)
