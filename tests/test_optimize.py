"""The optimize stage: grasps end inside the joint limits and couplings, do not penetrate
the object, lower L_grasp, and do not depend on the number of worker processes."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import multiprocessing
from pathlib import Path
from types import SimpleNamespace
from unittest import mock

import numpy as np
import pytest
from test_threads import START_METHODS

import pipeline.optimize as optimize_module
from pipeline.errors import InputError, StageError
from pipeline.grasps import GraspSet
from pipeline.hands import load_hand
from pipeline.objects import PreparedObject, prepare_object
from pipeline.optimize import (
    GraspOptimizer,
    grasp_qpos,
    l_grasp,
    optimize_grasps,
    palm_pose_facing,
)
from pipeline.params import PrepareParams
from pipeline.params.optimize import OptimizeParams
from pipeline.tasks import ContactPoints, HandGeometry

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def mug(tmp_path_factory):
    out = tmp_path_factory.mktemp("mug") / "prepare"
    prepare_object(ROOT / "objects" / "mug" / "mesh.obj", "mug", out, PrepareParams())
    return PreparedObject.load(out)


def region_contact_map(obj, lo, hi, n=2048, seed=0):
    """Surface points; attractive inside the box [lo, hi] (the spec format's box region)."""
    import trimesh

    points, faces = trimesh.sample.sample_surface(obj.mesh, n, seed=seed)
    inside = np.all((points >= lo) & (points <= hi), axis=1)
    return SimpleNamespace(points=points, normals=obj.mesh.face_normals[faces],
                           labels=np.where(inside, 1, -1).astype(np.int8), intent="use",
                           source="test box region")


def grasps_around(obj, hand, count, seed=0):
    """Grasp-like starts as D has them: the palm facing the surface from 1-3 cm, fingers
    partly closed, penetration at most 2 mm (the sampler rejects deeper ones)."""
    rng = np.random.default_rng(seed)
    centre = obj.mesh.bounds.mean(axis=0)
    params = OptimizeParams()
    probe = GraspOptimizer(HandGeometry.from_hand(hand, params),
                           ContactPoints.select(region_contact_map(obj, centre, centre + 1), params, 0),
                           obj.sdf, params)
    qpos = []
    while len(qpos) < count:
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        # The surface point along the ray from the centre, then out by the gap.
        far = centre + 0.5 * direction
        hit = far - obj.sdf.signed_distance(far[None])[0] * direction
        dofs = rng.uniform(0.1, 0.4) * (hand.dof_upper - hand.dof_lower) + hand.dof_lower
        q = palm_pose_facing(hand, hit + rng.uniform(0.01, 0.03) * direction, -direction,
                             hand.joints_from_dofs(dofs), roll=rng.uniform(0, 2 * np.pi))
        probe.evaluate(q)
        if probe.penetration_mm() <= 2.0:
            qpos.append(q)
    qpos = np.array(qpos)
    adr = hand.joint_qpos_adr
    return GraspSet(hand=hand.name, object=obj.name, intent="", joint_names=list(hand.joint_names),
                    dof_names=list(hand.dof_names), palm_pos=qpos[:, :3], palm_quat=qpos[:, 3:7],
                    joints=qpos[:, adr], dofs=hand.dofs_from_joints(qpos[:, adr]),
                    scores={"contact_energy": np.arange(count, dtype=float)})


@pytest.fixture(scope="module", params=["allegro", "barrett", "human20"])
def optimized(request, mug, tmp_path_factory):
    hand = load_hand(request.param)
    contact_map = region_contact_map(mug, np.array([0.03, -0.05, -0.01]), np.array([0.09, 0.05, 0.1]))
    grasps = grasps_around(mug, hand, 20)
    out = tmp_path_factory.mktemp(f"opt_{hand.name}")
    result = optimize_grasps(mug, contact_map, grasps, hand, out, OptimizeParams(), seed=0, workers=1)
    return SimpleNamespace(hand=hand, grasps=grasps, result=result, out=out, contact_map=contact_map, mug=mug)


def test_writes_the_grasp_set_with_scores(optimized):
    loaded = GraspSet.load(optimized.out / "grasps.npz")
    assert len(loaded) == len(optimized.grasps)
    for name in ("residual", "l_grasp", "iterations", "penetration_mm", "penetration_certified", "contact_energy"):
        assert name in loaded.scores
    assert np.array_equal(loaded.scores["contact_energy"], optimized.grasps.scores["contact_energy"])
    assert np.all(loaded.scores["iterations"] <= OptimizeParams().max_iterations)
    assert (optimized.out / "optimize.json").is_file()


def test_penetration_at_most_two_millimetres(optimized):
    """The bound holds on the optimizer's own measure (hand samples, box edges, guard points),
    is proven by the certificate, and holds on the dense measure, which agrees with MuJoCo's
    contact depth (the test below): without the guard points most of these grasps sank 2-6
    mm into the mug between samples."""
    from pipeline.optimize import dense_penetration_mm

    assert optimized.result.scores["penetration_mm"].max() <= 2.0
    assert np.all(optimized.result.scores["penetration_certified"] == 1.0)
    summary = json.loads((optimized.out / "optimize.json").read_text())
    assert summary["penetration_reruns"] == int(optimized.result.scores["penetration_rerun"].sum())
    dense = dense_penetration_mm(optimized.hand, optimized.mug, grasp_qpos(optimized.hand, optimized.result))
    assert dense.max() <= 2.0, np.sort(dense)[-5:]


def test_joint_limits_and_couplings_hold(optimized):
    hand, result = optimized.hand, optimized.result
    assert np.all(result.joints >= hand.joint_lower - 1e-6)
    assert np.all(result.joints <= hand.joint_upper + 1e-6)
    # joints = A @ dofs + b: the coupled joints follow their drivers (Barrett) to rounding.
    rebuilt = hand.joints_from_dofs(hand.dofs_from_joints(result.joints))
    assert np.abs(rebuilt - result.joints).max() < 1e-12
    assert np.allclose(np.linalg.norm(result.palm_quat, axis=1), 1.0)


def test_l_grasp_decreases_and_matches_the_reusable_function(optimized):
    """L never rises; L_grasp falls on most starts that have active contact terms (these
    starts are synthetic, 1-3 cm off the surface; the >= 95 % rate on a sampled D is
    measured by benchmarks/bench_optimize.py)."""
    result = optimized.result
    # Some starts have no attractive point within reach: the attraction is parked at
    # lambda_a * d_a^2 and nothing pulls; the others must improve.
    engaged = result.scores["reached_initial"] > 0
    decreased = result.scores["l_grasp"] < result.scores["l_grasp_initial"]
    assert engaged.sum() >= 10
    assert decreased[engaged].mean() >= 0.9
    # Not by a hair: a descent runs until its steps stop lowering the part of L they can
    # change. Measured against all of L, parked constant included, Barrett and human20
    # stopped after a few steps at a median 0.86 and 0.92 of their start's L_grasp.
    ratio = result.scores["l_grasp"][engaged] / result.scores["l_grasp_initial"][engaged]
    assert np.median(ratio) <= 0.7, np.median(ratio)
    recomputed = l_grasp(optimized.hand, optimized.contact_map, result, OptimizeParams(), seed=0)
    assert np.allclose(recomputed, result.scores["l_grasp"], rtol=1e-9, atol=1e-12)
    before = l_grasp(optimized.hand, optimized.contact_map, optimized.grasps, OptimizeParams(), seed=0)
    assert np.allclose(before, result.scores["l_grasp_initial"], rtol=1e-9, atol=1e-12)


def test_reached_initial_counts_the_attractive_points_within_reach(optimized):
    """``reached_initial`` is the number of the map's attractive points (those in use)
    nearer than the attraction distance to some hand part at the input grasp, measured
    against every part (no culling); a start with none has its whole attraction parked."""
    import mujoco

    from pipeline.geometry import nearest_part

    params = OptimizeParams()
    hand = optimized.hand
    geometry = HandGeometry.from_hand(hand, params)
    contact = ContactPoints.select(optimized.contact_map, params, 0)
    attractive = contact.points[contact.attractive]
    data = mujoco.MjData(geometry.model)
    reached = []
    for q in grasp_qpos(hand, optimized.grasps):
        data.qpos[:] = q
        mujoco.mj_kinematics(geometry.model, data)
        distance = nearest_part(geometry.model, data, geometry.geom_ids, attractive)[0]
        reached.append(np.count_nonzero(distance < geometry.attract_distance_m))
    assert np.array_equal(optimized.result.scores["reached_initial"], reached)
    assert 0 < np.count_nonzero(reached) < len(reached)  # these starts have both kinds
    parked = params.lambda_a * geometry.attract_distance_m**2
    none = np.asarray(reached) == 0
    assert np.all(optimized.result.scores["l_grasp_initial"][none] >= parked - 1e-12)
    # The stage's summary splits the decrease by it.
    summary = json.loads((optimized.out / "optimize.json").read_text())
    scores = optimized.result.scores
    assert summary["starts_out_of_reach"] == np.count_nonzero(none)
    lowered = scores["l_grasp"] < scores["l_grasp_initial"]
    assert summary["l_grasp_decreased_fraction_in_reach"] == pytest.approx(lowered[~none].mean())


def test_objective_never_increases(mug):
    """A step is accepted only if it lowers L: the final L is at most the input's."""
    hand = load_hand("allegro")
    params = OptimizeParams()
    contact_map = region_contact_map(mug, np.array([0.03, -0.05, -0.01]), np.array([0.09, 0.05, 0.1]))
    optimizer = GraspOptimizer(HandGeometry.from_hand(hand, params),
                               ContactPoints.select(contact_map, params, 0), mug.sdf, params)
    for qpos in grasp_qpos(hand, grasps_around(mug, hand, 4, seed=3)):
        before, _ = optimizer.evaluate(optimizer.clip_to_limits(qpos))
        assert optimizer.optimize(qpos).residual <= before


@pytest.mark.parametrize("hand_name", ["allegro", "barrett"])
def test_direct_qp_step_is_the_step_of_mink_solve_ik(mug, hand_name):
    """GraspOptimizer.step assembles mink's QP itself and calls daqp: at D-like starts,
    with the damping large and small, its step equals mink.solve_ik's with the same tasks,
    limits and constraints. For Barrett ours is the QP in the independent DOFs and mink's
    the one with the couplings as equality rows: the same problem, so the same step."""
    import mink

    hand = load_hand(hand_name)
    params = OptimizeParams()
    contact_map = region_contact_map(mug, np.array([0.03, -0.05, -0.01]), np.array([0.09, 0.05, 0.1]))
    optimizer = GraspOptimizer(HandGeometry.from_hand(hand, params),
                               ContactPoints.select(contact_map, params, 0), mug.sdf, params)
    assert bool(optimizer.constraints) == (hand_name == "barrett")
    assert (optimizer._couplings is not None) == (hand_name == "barrett")
    compared = 0
    for qpos in grasp_qpos(hand, grasps_around(mug, hand, 4, seed=5)):
        optimizer.configuration.update(optimizer.clip_to_limits(qpos))
        optimizer._freeze()
        if optimizer.objective() - optimizer.parked_cost() <= 0.0:
            continue  # nothing within reach pulls: both steps are zero
        for damping in (25.0, 1e-3):
            ours = optimizer.step(damping)
            theirs = mink.solve_ik(optimizer.configuration, optimizer.tasks, 1.0, "daqp", damping=damping,
                                   limits=optimizer.limits, constraints=optimizer.constraints)
            assert ours is not None
            np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-12)
            assert np.abs(ours).max() > 1e-4  # a real step, not the trivial one
            compared += 1
    assert compared >= 4


@pytest.mark.parametrize("hand_name", ["allegro", "barrett"])
def test_another_qp_backend_takes_the_same_step(mug, hand_name):
    """``OptimizeParams.solver`` hands the step's QP to another backend through
    mink.solve_ik (for Barrett with the couplings as equality rows): quadprog, an exact
    active-set method like daqp, finds the same step as the optimizer's direct daqp call."""
    pytest.importorskip("quadprog")
    hand = load_hand(hand_name)
    contact_map = region_contact_map(mug, np.array([0.03, -0.05, -0.01]), np.array([0.09, 0.05, 0.1]))
    optimizers = {}
    for solver in ("daqp", "quadprog"):
        params = dataclasses.replace(OptimizeParams(), solver=solver)
        optimizers[solver] = GraspOptimizer(HandGeometry.from_hand(hand, params),
                                            ContactPoints.select(contact_map, params, 0), mug.sdf, params)
    compared = 0
    for qpos in grasp_qpos(hand, grasps_around(mug, hand, 4, seed=5)):
        steps = {}
        for damping in (25.0, 1e-3):
            for solver, optimizer in optimizers.items():
                optimizer.configuration.update(optimizer.clip_to_limits(qpos))
                optimizer._freeze()
                # daqp must not answer for the other backend: its step is that backend's.
                with mock.patch("daqp.solve", side_effect=AssertionError("daqp called")) if solver != "daqp" \
                        else contextlib.nullcontext():
                    steps[solver] = optimizer.step(damping)
            if np.abs(steps["daqp"]).max() < 1e-4:
                continue  # nothing within reach pulls: both steps are zero
            np.testing.assert_allclose(steps["quadprog"], steps["daqp"], rtol=0,
                                       atol=1e-6 * np.abs(steps["daqp"]).max())
            compared += 1
    assert compared >= 4


def test_coupled_hand_steps_keep_the_couplings_exactly(mug):
    """Barrett's steps live in its independent DOFs: every coupled joint moves with its
    driver by the coupling's ratio, so the couplings hold to rounding after any step
    (with equality rows they held to the QP solver's tolerance), and a start off the
    couplings is put on them."""
    hand = load_hand("barrett")
    params = OptimizeParams()
    contact_map = region_contact_map(mug, np.array([0.03, -0.05, -0.01]), np.array([0.09, 0.05, 0.1]))
    optimizer = GraspOptimizer(HandGeometry.from_hand(hand, params),
                               ContactPoints.select(contact_map, params, 0), mug.sdf, params)
    couplings = optimizer._couplings
    assert couplings.basis.shape == (hand.model.nv, 6 + hand.num_dofs)
    joint_dof = hand.model.jnt_dofadr[hand.joint_ids]
    for qpos in grasp_qpos(hand, grasps_around(mug, hand, 3, seed=5)):
        optimizer.configuration.update(optimizer.clip_to_limits(qpos))
        optimizer._freeze()
        step = optimizer.step(1e-3)
        # dq of the joints = A dq of the DOFs, A the card's coupling matrix.
        joint_step = step[joint_dof]
        dof_step = joint_step[[hand.joint_names.index(n) for n in hand.dof_names]]
        np.testing.assert_allclose(joint_step, hand.coupling_matrix @ dof_step, rtol=0, atol=1e-15)
    off = grasp_qpos(hand, grasps_around(mug, hand, 1, seed=5))[0]
    off[hand.joint_qpos_adr] += np.linspace(-0.2, 0.2, hand.num_joints)
    joints = optimizer.clip_to_limits(off)[hand.joint_qpos_adr]
    np.testing.assert_allclose(hand.joints_from_dofs(hand.dofs_from_joints(joints)), joints, rtol=0, atol=1e-12)
    assert np.all((joints >= hand.joint_lower) & (joints <= hand.joint_upper))


CHAIN_MJCF = """
<mujoco>
  <compiler angle="radian"/>
  <worldbody>
    <body name="palm"><freejoint/><geom size="0.01"/>
      <body><joint name="a" range="-1 1"/><geom size="0.01"/>
        <body><joint name="b" range="-0.5 0.5"/><geom size="0.01"/>
          <body><joint name="c" range="-2 2"/><geom size="0.01"/></body>
        </body>
      </body>
    </body>
  </worldbody>
  <equality>
    <joint joint1="b" joint2="a" polycoef="0.1 0.5 {quadratic} 0 0"/>
    <joint joint1="c" joint2="b" polycoef="0.2 2 0 0 0"/>
  </equality>
</mujoco>
"""


def test_coupling_basis_resolves_chains_and_refuses_nonlinear_couplings():
    """c follows b follows a: c = 0.2 + 2 (0.1 + 0.5 a) = 0.4 + a, so a's column of T holds
    (1, 0.5, 1); b's range [-0.5, 0.5] narrows a to [-1, 0.8]. A quadratic term is no
    linear coupling: no basis (the QP keeps equality rows)."""
    import mujoco

    from pipeline.optimize import coupling_basis

    model = mujoco.MjModel.from_xml_string(CHAIN_MJCF.format(quadratic=0))
    couplings = coupling_basis(model)
    assert couplings.basis.shape == (9, 7)
    np.testing.assert_allclose(couplings.basis[6:, 6], [1.0, 0.5, 1.0])
    np.testing.assert_allclose(couplings.basis[:6, :6], np.eye(6))
    qpos = model.qpos0.copy()
    qpos[7:] = [0.95, 0.0, 0.0]
    coupled = couplings.couple(qpos)
    np.testing.assert_allclose(coupled[7:], [0.8, 0.5, 1.2])
    data = mujoco.MjData(model)
    data.qpos[:] = coupled
    mujoco.mj_forward(model, data)
    np.testing.assert_allclose(data.efc_pos[data.efc_type == mujoco.mjtConstraint.mjCNSTR_EQUALITY], 0.0, atol=1e-12)
    assert coupling_basis(mujoco.MjModel.from_xml_string(CHAIN_MJCF.format(quadratic=0.3))) is None


@pytest.mark.parametrize("method", START_METHODS)
def test_workers_do_not_change_results(mug, tmp_path, method, monkeypatch):
    """Two workers, forked or spawned (pipeline.workers.worker_context), give one process's
    results bitwise."""
    monkeypatch.setattr(optimize_module, "worker_context", lambda: multiprocessing.get_context(method))
    hand = load_hand("allegro")
    contact_map = region_contact_map(mug, np.array([0.03, -0.05, -0.01]), np.array([0.09, 0.05, 0.1]))
    grasps = grasps_around(mug, hand, 24, seed=1)  # two chunks of 16: both workers get work
    params = OptimizeParams(max_iterations=5)
    one = optimize_grasps(mug, contact_map, grasps, hand, tmp_path / "one", params, seed=0, workers=1)
    two = optimize_grasps(mug, contact_map, grasps, hand, tmp_path / "two", params, seed=0, workers=2)
    assert np.array_equal(one.palm_pos, two.palm_pos) and np.array_equal(one.joints, two.joints)
    assert np.array_equal(one.scores["residual"], two.scores["residual"])
    assert np.array_equal(one.scores["penetration_certified"], two.scores["penetration_certified"])


def test_grasps_of_another_hand_are_refused(mug, tmp_path):
    allegro, barrett = load_hand("allegro"), load_hand("barrett")
    contact_map = region_contact_map(mug, np.array([0.03, -0.05, -0.01]), np.array([0.09, 0.05, 0.1]))
    with pytest.raises(InputError, match="hand 'barrett'.*its own hand"):
        optimize_grasps(mug, contact_map, grasps_around(mug, allegro, 2), barrett, tmp_path, OptimizeParams(), 0)
    empty = grasps_around(mug, allegro, 1).subset(np.zeros(0, dtype=int))
    with pytest.raises(StageError, match="empty"):
        optimize_grasps(mug, contact_map, empty, allegro, tmp_path, OptimizeParams(), 0)
    assert not (tmp_path / "grasps.npz").exists()


@pytest.mark.slow
@pytest.mark.parametrize("hand_name", ["allegro", "barrett"])
def test_recovers_a_demonstration_from_a_nearby_start(mug, hand_name, tmp_path):
    """A grasp's own contact map (the real --demo source) brings a nearby start back to it.

    Starts a quarter of the issue's perturbation away (palm up to 5 mm and 5 deg, joint
    noise 0.025 rad); the objective uses the demo map's own 5 mm contact band. The issue's
    full perturbation recovers far less often: benchmarks/bench_optimize_recovery.py.
    """
    import dataclasses

    from pipeline.params import SampleParams
    from pipeline.recovery import (
        Perturbation, RecoveryCriterion, demo_contact_map, perturb, run_trial, thumb_touching_demos)
    from pipeline.sample import sample_grasps

    hand = load_hand(hand_name)
    sample_params = dataclasses.replace(SampleParams(), n_approach_points=8, min_grasps=1, max_approach_points=8)
    demos = thumb_touching_demos(mug, hand, grasp_qpos(hand, sample_grasps(mug, hand, tmp_path, sample_params, 0)), 10)
    params = dataclasses.replace(OptimizeParams(), attract_tolerance_m=0.005, repulse_distance_m=0.005)
    geometry = HandGeometry.from_hand(hand, params)
    rng = np.random.default_rng(0)
    criterion = RecoveryCriterion()
    outcomes = []
    for demo in demos:
        optimizer = GraspOptimizer(geometry, ContactPoints.select(demo_contact_map(mug, hand, demo), params, 0),
                                   mug.sdf, params)
        start = perturb(hand, demo, rng, Perturbation().scaled(0.25, 0.25, 0.25))
        outcomes.append(run_trial(optimizer, hand, demo, start).outcome(criterion))
    assert len(demos) == 10
    assert outcomes.count("recovered") >= 8, outcomes


def test_dense_penetration_is_mujocos_contact_depth_on_a_convex_object(tmp_path):
    """On a box (its convex pieces are the box itself) the dense surface measure equals the
    depth MuJoCo's collision finds between the hand's geoms and the object, to 0.2 mm, over
    poses from clear of the box to a few millimetres into it (the depths a grasp has; deeper,
    MuJoCo's depth is the distance that separates the two, no longer a point's). The
    optimizer's own sparse measure is off by up to ~2 mm on such poses."""
    import trimesh

    from pipeline import shake
    from pipeline.optimize import dense_penetration_mm
    from pipeline.params import ShakeParams

    mesh = tmp_path / "box.obj"
    trimesh.creation.box((0.06, 0.04, 0.12)).export(mesh)
    prepare_object(mesh, "box", tmp_path / "prepare", PrepareParams())
    box = PreparedObject.load(tmp_path / "prepare")
    rng = np.random.default_rng(3)
    for name in ("allegro", "human20"):  # open, their fingers lie along the palm
        hand = load_hand(name)
        qpos = []
        for _ in range(12):
            direction = rng.normal(size=3)
            direction /= np.linalg.norm(direction)
            hit = 0.5 * direction - box.sdf.signed_distance((0.5 * direction)[None])[0] * direction
            qpos.append(palm_pose_facing(hand, hit + rng.uniform(-0.004, 0.004) * direction, -direction,
                                         hand.joints_from_dofs(hand.open_dofs()), roll=rng.uniform(0, 2 * np.pi)))
        qpos = np.array(qpos)
        dense = dense_penetration_mm(hand, box, qpos)
        scene = shake.build_scene(hand, box, ShakeParams())
        adr = hand.palm_qpos_adr
        states = shake.placement_states(scene, qpos[:, adr:adr + 3], qpos[:, adr + 3:adr + 7],
                                        qpos[:, hand.joint_qpos_adr])
        mujoco_mm = 1e3 * shake.penetration_depth(scene, states)
        shallow = mujoco_mm < 5.0
        assert shallow.sum() >= 8 and (dense[shallow] > 1.0).sum() >= 3 and (dense == 0).any(), (dense, mujoco_mm)
        gap = dense[shallow] - mujoco_mm[shallow]
        # MuJoCo's box-box depth is the distance that separates the boxes, which can exceed
        # every point's depth where a part overhangs the object's edge: never below it by
        # much, and equal to 0.2 mm on at least 80 % of the poses.
        assert np.all(gap <= 0.2) and np.mean(np.abs(gap) <= 0.2) >= 0.8, (dense, mujoco_mm)


def plate_through_palm_corner(peak_depth: float, peak_from_middle: float) -> SimpleNamespace:
    """A 1 mm plate, 80 x 30 mm, whose long edge cuts the x-y corner off Allegro's palm box
    (the hand at qpos0): the edge's depth in the box rises and falls along it with slope
    1/sqrt 2, peaking at ``peak_depth`` (m) ``peak_from_middle`` (m) from the edge's middle,
    where one of its guard points lies (they are ``guard_edge_spacing_m`` apart from there).
    Returns the hand, its model and data, the palm geom, the plate as a PreparedObject, the
    edge's direction and middle, and the palm geom's frame."""
    import mujoco
    import trimesh

    from pipeline.sdf import ObjectSDF

    hand = load_hand("allegro")
    model = hand.model
    palm = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "palm_collision")
    data = mujoco.MjData(model)
    data.qpos[:] = model.qpos0
    mujoco.mj_kinematics(model, data)
    # Copies: the plate stays where the palm is now when the data moves on.
    rotation, centre = data.geom_xmat[palm].reshape(3, 3).copy(), data.geom_xpos[palm].copy()
    a, b, _ = model.geom_size[palm]
    length, height, thickness = 0.08, 0.03, 0.001
    along = np.array([-1.0, 1.0, 0.0]) / np.sqrt(2)  # the edge, across the box's x-y corner
    away = np.array([1.0, 1.0, 0.0]) / np.sqrt(2)  # the plate's side, out of the box
    peak = np.array([a - peak_depth, b - peak_depth, 0.0])
    middle = peak + peak_from_middle * along
    plate = trimesh.creation.box((length, height, thickness))
    local, world = np.eye(4), np.eye(4)
    local[:3, :3], local[:3, 3] = np.column_stack([along, away, [0.0, 0.0, 1.0]]), middle + 0.5 * height * away
    world[:3, :3], world[:3, 3] = rotation, centre
    plate.apply_transform(world @ local)
    sdf = ObjectSDF.build(plate, resolution=64, padding_m=0.05)
    obj = PreparedObject(name="plate", path=Path("."), mesh=plate, parts=[], mjcf_path=Path("."), info={}, sdf=sdf)
    return SimpleNamespace(hand=hand, model=model, data=data, palm=palm, obj=obj, along=along, away=away,
                           middle=middle, length=length, thickness=thickness, rotation=rotation, centre=centre,
                           corner=np.array([a, b, 0.0]))


def test_an_object_edge_through_the_palm_is_measured_between_its_guard_points():
    """A 1 mm plate whose long edge cuts a corner off Allegro's palm box: the edge's depth in
    the box rises and falls along it (slope 1/sqrt 2), peaking at 2.3 mm 2 mm from the
    nearest 4 mm guard point. With the guard points along sharp edges every
    ``guard_edge_spacing_m`` (2 mm) the optimizer's penetration measure is within 0.71 mm
    (half the spacing times the slope) of the true depth; at 4 mm, the spacing of the
    guard points elsewhere, it read 0.89 mm, as it did on a long edge of the knife's blade
    in the palm (2.30 mm deep, benchmarks/bench_optimize_sweep.py)."""
    import dataclasses

    peak_depth = 0.0023
    # 80 mm edges: the 4 mm points lie 2 mm either side of the peak.
    scene = plate_through_palm_corner(peak_depth, 0.002)
    true_mm = plate_edge_depth_mm(scene)
    assert true_mm == pytest.approx(1e3 * peak_depth, abs=1e-6)

    def measured_mm(params: OptimizeParams) -> float:
        return sampled_depth_mm(scene, params)

    params = OptimizeParams()
    assert true_mm - measured_mm(params) <= 1e3 * params.guard_edge_spacing_m / 2 / np.sqrt(2) + 1e-6
    assert true_mm - measured_mm(dataclasses.replace(params, guard_edge_spacing_m=params.guard_spacing_m)) > 1.0


def plate_edge_depth_mm(scene: SimpleNamespace, qpos: np.ndarray | None = None) -> float:
    """Depth of the plate's long edge in the palm box at ``qpos`` (default the scene's),
    measured every 0.02 mm along both of its near corners, millimetres."""
    import mujoco

    from pipeline.geometry import nearest_part

    data = scene.data
    data.qpos[:] = scene.model.qpos0 if qpos is None else qpos
    mujoco.mj_kinematics(scene.model, data)
    edge = np.linspace(-0.5 * scene.length, 0.5 * scene.length, 4001)[:, None] * scene.along + scene.middle
    world = [(edge + [0.0, 0.0, z]) @ scene.rotation.T + scene.centre for z in (-0.5, 0.5) * np.array(scene.thickness)]
    return max(-1e3 * nearest_part(scene.model, data, np.array([scene.palm]), w)[0].min() for w in world)


def sampled_depth_mm(scene: SimpleNamespace, params: OptimizeParams) -> float:
    """The optimizer's own penetration measure of the plate scene at qpos0."""
    contact = ContactPoints(np.array([[0.3, 0.3, 0.3]]), np.array([[0.0, 0.0, 1.0]]), np.array([True]))
    optimizer = GraspOptimizer(HandGeometry.from_hand(scene.hand, params), contact, scene.obj.sdf, params)
    optimizer.configuration.update(scene.model.qpos0)
    return optimizer.penetration_mm()


def test_the_certificate_proves_what_the_samples_cannot():
    """The plate's edge peaks 2.3 mm deep in the palm 1 mm from its nearest guard points, which
    read 1.59 mm: the optimizer's samples see a grasp within the 2 mm bound, the certificate
    refuses it. At 1.5 mm deep it proves the same placement, also after a round trip through
    pickle (how it reaches a worker process)."""
    import pickle

    from pipeline.optimize import PenetrationCertificate

    params = OptimizeParams()
    verdicts = {}
    for peak_depth in (0.0023, 0.0015):
        scene = plate_through_palm_corner(peak_depth, 0.001)
        assert plate_edge_depth_mm(scene) == pytest.approx(1e3 * peak_depth, abs=1e-6)
        certificate = PenetrationCertificate(scene.hand, scene.obj, params.max_penetration_m,
                                             params.certificate_object_spacing_m)
        shipped = pickle.loads(pickle.dumps(certificate))
        verdicts[peak_depth] = (sampled_depth_mm(scene, params), certificate.holds(scene.model.qpos0),
                                shipped.holds(scene.model.qpos0))
    sampled, holds, shipped_holds = verdicts[0.0023]
    assert sampled < 2.0 and not holds and not shipped_holds, verdicts
    assert verdicts[0.0015][1:] == (True, True), verdicts


def test_a_descent_the_samples_let_too_deep_is_run_again_under_the_certificate():
    """An attractive point beyond the palm's corner pulls the palm onto the plate's edge, which
    starts 1 mm deep. With a per-step allowance of the whole 2 mm bound the samples stop the
    palm where the edge is 2.04 mm deep between them; with the certificate the result is
    proven, no deeper than the bound along the edge nor on the dense measure, and still
    closer to the point than the start."""
    import dataclasses

    from pipeline.optimize import PenetrationCertificate, dense_penetration_mm

    scene = plate_through_palm_corner(0.001, 0.001)
    normal = scene.rotation @ np.array([0.0, 0.0, 1.0])
    point = (scene.corner + [0.0, 0.0, 0.5 * scene.thickness] + 0.004 * scene.away) @ scene.rotation.T + scene.centre
    contact = ContactPoints(point[None], normal[None], np.array([True]))
    params = dataclasses.replace(OptimizeParams(), penetration_allowance_m=OptimizeParams().max_penetration_m)
    geometry = HandGeometry.from_hand(scene.hand, params)
    certificate = PenetrationCertificate(scene.hand, scene.obj, params.max_penetration_m,
                                         params.certificate_object_spacing_m)
    assert certificate.holds(scene.model.qpos0)
    sampled = GraspOptimizer(geometry, contact, scene.obj.sdf, params).optimize_all(scene.model.qpos0[None])[0]
    proven = GraspOptimizer(geometry, contact, scene.obj.sdf, params, certificate=certificate).optimize_all(
        scene.model.qpos0[None])[0]
    assert sampled.penetration_certified is None and sampled.penetration_mm <= 2.0
    assert plate_edge_depth_mm(scene, sampled.qpos) > 2.0
    assert proven.penetration_certified and proven.penetration_rerun
    assert plate_edge_depth_mm(scene, proven.qpos) <= 2.0
    assert dense_penetration_mm(scene.hand, scene.obj, proven.qpos[None], samples_per_cm2=400.0)[0] <= 2.0
    assert proven.l_grasp < proven.l_grasp_initial
    assert proven.iterations > sampled.iterations  # both runs' QP solves
