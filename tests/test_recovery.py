"""Recovery trials (pipeline.recovery): the start perturbation keeps to its sizes, the
object-surface penetration term has the right Jacobian, a start that penetrates the object
is driven out of it, and a start that does not is optimized exactly as the stage does."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import mink
import mujoco
import numpy as np
import pytest
from test_tasks import finite_difference, hand_near_sphere, sphere_contact_map

from pipeline.errors import UnknownNameError
from pipeline.geometry import nearest_part, update_kinematics
from pipeline.hands import load_hand
from pipeline.objects import PreparedObject, prepare_object
from pipeline.optimize import GraspOptimizer, GraspResult, grasp_qpos
from pipeline.params import OptimizeParams, Params, PrepareParams, SampleParams
from pipeline.recovery import (
    Perturbation,
    RecoveryCriterion,
    contact_rich_demos,
    demo_contact_map,
    equivalent_pose,
    joints_moving,
    links_touching,
    perturb,
    pose_error,
    run_trial,
    strict_demo_params,
    thumb_touching_demos,
    touched_links,
)
from pipeline.sample import sample_grasps
from pipeline.tasks import ContactPoints, HandGeometry, Kinematics, SurfaceInsideTask

ROOT = Path(__file__).resolve().parent.parent
BAND = OptimizeParams(attract_tolerance_m=0.005, repulse_distance_m=0.005)
"""The demo map's own contact definition (5 mm), as the recovery benchmark uses it."""
NO_DRIVE_OUT = dataclasses.replace(BAND, drive_out_penetrating_start=False)
"""The same objective without the drive-out phase (the optimizer before it)."""


@pytest.fixture(scope="module")
def mug(tmp_path_factory):
    out = tmp_path_factory.mktemp("mug") / "prepare"
    prepare_object(ROOT / "objects" / "mug" / "mesh.obj", "mug", out, PrepareParams())
    return PreparedObject.load(out)


@pytest.fixture(scope="module")
def barrett_demos(mug, tmp_path_factory):
    """Barrett grasps of the mug from the sample stage (within its 2 mm bound), (8, nq)."""
    hand = load_hand("barrett")
    params = dataclasses.replace(SampleParams(), n_approach_points=8, min_grasps=1, max_approach_points=8)
    grasps = sample_grasps(mug, hand, tmp_path_factory.mktemp("D"), params, seed=0)
    return hand, thumb_touching_demos(mug, hand, grasp_qpos(hand, grasps), 8)


def test_perturb_keeps_to_its_sizes():
    """Palm shift <= 2 cm, palm turn <= 20 deg, joints inside their limits, and the draws
    spread over the range (not all at zero)."""
    hand = load_hand("allegro")
    demo = hand.qpos(np.zeros(3), np.array([1.0, 0, 0, 0]),
                     hand.joints_from_dofs(0.5 * (hand.dof_lower + hand.dof_upper)))
    rng = np.random.default_rng(3)
    errors = np.array([pose_error(hand, perturb(hand, demo, rng), demo) for _ in range(200)])
    assert errors[:, 0].max() <= 20.0 + 1e-9 and errors[:, 1].max() <= 20.0 + 1e-6
    assert errors[:, 0].max() > 15.0 and errors[:, 1].max() > 15.0
    assert 0.05 < np.median(errors[:, 2]) < 0.15  # joint noise 0.1 rad per DOF, clipped
    start = perturb(hand, demo, rng)
    dofs = hand.dofs_from_joints(start[hand.joint_qpos_adr])
    assert np.all(dofs >= hand.dof_lower - 1e-12) and np.all(dofs <= hand.dof_upper + 1e-12)


@pytest.mark.parametrize("hand_name", ["barrett", "human20"])
def test_surface_inside_task_jacobian_matches_finite_differences(hand_name):
    """Hand pressed 1 cm into a sphere: object-surface points inside hand parts get the
    residual sqrt(lambda_i) SDF_k(p) < 0, and its analytic rows match central differences."""
    hand = load_hand(hand_name)
    params = OptimizeParams()
    geometry = HandGeometry.from_hand(hand, params)
    checked = 0
    for seed in range(4):
        rng = np.random.default_rng(seed)
        kinematics = Kinematics(hand.model, geometry.geom_body)
        configuration = mink.Configuration(hand.model)
        qpos = hand_near_sphere(hand, -0.01, rng)
        configuration.update(qpos)
        contact = ContactPoints.select(sphere_contact_map(2048, rng), params, seed)
        task = SurfaceInsideTask(geometry, kinematics, contact, params)
        error = task.compute_error(configuration)
        numeric = finite_difference(task, configuration, qpos)
        if error.size == 0 or numeric is None:
            continue
        assert np.all(error < 0.0)
        assert np.abs(task.compute_jacobian(configuration) - numeric).max() < 1e-6
        checked += error.size
    assert checked > 20, "too few contact points inside hand parts to test the Jacobian"


def _penetrating_starts(mug, hand, demos, count):
    """(demo, start, optimizer input) triples whose start is deeper than 2 mm."""
    rng = np.random.default_rng(0)
    geometry = HandGeometry.from_hand(hand, BAND)
    found = []
    for demo in demos:
        contact = ContactPoints.select(demo_contact_map(mug, hand, demo), BAND, 0)
        for _ in range(4):
            start = perturb(hand, demo, rng)
            probe = GraspOptimizer(geometry, contact, mug.sdf, BAND)
            probe.configuration.update(probe.clip_to_limits(start))
            if probe.penetration_mm() > 2.0:
                found.append((geometry, contact, start, probe.penetration_mm()))
                break
        if len(found) == count:
            break
    return found


def test_penetrating_start_is_driven_out_of_the_object(mug, barrett_demos):
    """Eight issue-size starts deeper than the 2 mm bound (mostly the mug's wall through a
    finger or the palm): with the drive-out phase at least half end within the bound, more
    than with the stage's optimizer alone, which leaves most of them in the object."""
    hand, demos = barrett_demos
    starts = _penetrating_starts(mug, hand, demos, 8)
    assert len(starts) == 8
    driven, stage_only = [], []
    for geometry, contact, start, depth in starts:
        driven.append(GraspOptimizer(geometry, contact, mug.sdf, BAND).optimize(start).penetration_mm)
        stage_only.append(GraspOptimizer(geometry, contact, mug.sdf, NO_DRIVE_OUT).optimize(start).penetration_mm)
    assert sum(d <= 2.0 for d in driven) >= 4, driven
    assert sum(d <= 2.0 for d in driven) > sum(d <= 2.0 for d in stage_only), (driven, stage_only)


def test_start_within_the_bound_is_optimized_as_the_stage_does(mug, barrett_demos):
    """A start within 2 mm (every grasp the sample stage emits) skips the drive-out phase:
    the same grasp, residual and iteration count as GraspOptimizer, bitwise."""
    hand, demos = barrett_demos
    geometry = HandGeometry.from_hand(hand, BAND)
    rng = np.random.default_rng(1)
    compared = 0
    for demo in demos:
        contact = ContactPoints.select(demo_contact_map(mug, hand, demo), BAND, 0)
        start = perturb(hand, demo, rng, Perturbation(0.002, 2.0, 0.01))
        stage = GraspOptimizer(geometry, contact, mug.sdf, NO_DRIVE_OUT)
        stage.configuration.update(stage.clip_to_limits(start))
        if stage.penetration_mm() > 2.0:
            continue
        expected = stage.optimize(start)
        got = GraspOptimizer(geometry, contact, mug.sdf, BAND).optimize(start)
        assert np.array_equal(got.qpos, expected.qpos)
        assert got.residual == expected.residual and got.iterations == expected.iterations
        compared += 1
    assert compared >= 3


def test_links_touching_counts_the_links_of_the_demo_maps_attractive_points(mug, barrett_demos):
    """links_touching gives the number of links that the real ``contact --demo`` map (through
    its grasp JSON) attracts, demo by demo; contact_rich_demos picks the largest counts, and a
    hand moved 10 cm off the object touches none."""
    hand, demos = barrett_demos
    geometry = HandGeometry.from_hand(hand, BAND)
    counts = links_touching(mug, hand, demos)
    for demo, count in zip(demos, counts):
        contact = ContactPoints.select(demo_contact_map(mug, hand, demo), BAND, 0)
        optimizer = GraspOptimizer(geometry, contact, mug.sdf, BAND)
        optimizer.evaluate(demo)
        state = optimizer.contact_task.state(optimizer.configuration)
        attracted = np.take(contact.attractive, state["index"])
        bodies = np.unique(geometry.geom_body[state["column"][attracted]])
        assert count == len(bodies) >= 1
    rich, rich_counts = contact_rich_demos(mug, hand, demos, 3)
    assert np.array_equal(rich_counts, np.sort(counts)[::-1][:3])
    assert np.array_equal(links_touching(mug, hand, rich), rich_counts)
    away = demos[:1].copy()
    away[0, hand.palm_qpos_adr + 2] += 0.1 + np.ptp(mug.mesh.bounds[:, 2])
    assert links_touching(mug, hand, away)[0] == 0


@pytest.mark.parametrize("hand_name", ["human20", "allegro", "barrett"])
def test_joints_moving_are_the_joints_that_move_the_touched_links(hand_name):
    """A joint is marked exactly when turning it alone moves one of the given links (checked
    with MuJoCo's kinematics, joint by joint, for random sets of one to three links)."""
    import mujoco

    hand = load_hand(hand_name)
    model, data = hand.model, mujoco.MjData(hand.model)
    rng = np.random.default_rng(0)
    links = np.unique(model.jnt_bodyid[[j for j in range(model.njnt)
                                        if model.jnt_qposadr[j] in set(hand.joint_qpos_adr)]])
    base = hand.qpos(np.zeros(3), np.array([1.0, 0, 0, 0]),
                     hand.joints_from_dofs(0.5 * (hand.dof_lower + hand.dof_upper)))
    data.qpos[:] = base
    mujoco.mj_kinematics(model, data)
    before = data.xpos.copy(), data.xmat.copy()
    for _ in range(5):
        touched = rng.choice(links, size=rng.integers(1, 4), replace=False)
        marked = joints_moving(hand, touched)
        for k, adr in enumerate(hand.joint_qpos_adr):
            data.qpos[:] = base
            data.qpos[adr] += 0.1
            mujoco.mj_kinematics(model, data)
            moved = any(not (np.allclose(data.xpos[b], before[0][b]) and np.allclose(data.xmat[b], before[1][b]))
                        for b in touched)
            assert marked[k] == moved, (hand_name, model.body(int(touched[0])).name, k)
        assert 0 < marked.sum() < len(marked) or hand_name == "barrett"


def test_touched_links_and_a_trials_touched_joint_error(mug, barrett_demos):
    """touched_links lists the links links_touching counts, and a trial reports the joint RMS
    over the joints it is given: over all joints it is the trial's joint RMS."""
    hand, demos = barrett_demos
    links = touched_links(mug, hand, demos)
    assert [len(b) for b in links] == list(links_touching(mug, hand, demos))
    contact = ContactPoints.select(demo_contact_map(mug, hand, demos[0]), BAND, 0)
    optimizer = GraspOptimizer(HandGeometry.from_hand(hand, BAND), contact, mug.sdf, BAND)
    start = perturb(hand, demos[0], np.random.default_rng(0), Perturbation().scaled(0.25, 0.25, 0.25))
    every = run_trial(optimizer, hand, demos[0], start, touched=np.ones(len(hand.joint_qpos_adr), dtype=bool))
    assert every.touched_joints == len(hand.joint_qpos_adr)
    assert every.touched_joint_rms_rad == pytest.approx(every.joint_rms_rad, rel=1e-12)
    assert every.cpu_seconds > 0.0
    unasked = run_trial(optimizer, hand, demos[0], start)
    assert unasked.touched_joints == 0 and np.isnan(unasked.touched_joint_rms_rad)
    assert unasked.joint_rms_rad == every.joint_rms_rad


def test_restarts_keep_the_lowest_residual_of_their_starts(mug, barrett_demos):
    """Restarts around an issue-size start: every start's result is reported, the first is
    the plain trial's, and the kept one is among them with the lowest L within the bound
    (never above the plain trial's L when that one is within the bound)."""
    hand, demos = barrett_demos
    geometry = HandGeometry.from_hand(hand, BAND)
    restarting = dataclasses.replace(BAND, restarts=4)
    rng = np.random.default_rng(3)
    for demo in demos[:3]:
        contact = ContactPoints.select(demo_contact_map(mug, hand, demo), BAND, 0)
        start = perturb(hand, demo, rng, Perturbation())
        plain = run_trial(GraspOptimizer(geometry, contact, mug.sdf, BAND), hand, demo, start)
        multi = run_trial(GraspOptimizer(geometry, contact, mug.sdf, restarting), hand, demo, start)
        plain_errors = (plain.palm_mm, plain.angle_deg, plain.joint_rms_rad)
        assert plain.start_errors == () and len(multi.start_errors) == 5
        assert multi.start_errors[0] == plain_errors
        assert (multi.palm_mm, multi.angle_deg, multi.joint_rms_rad) in multi.start_errors
        assert len(set(multi.start_errors)) > 1  # the restarts start elsewhere
        if plain.penetration_mm <= 2.0:
            assert multi.penetration_mm <= 2.0 and multi.residual <= plain.residual
        assert multi.any_start_met(RecoveryCriterion()) >= RecoveryCriterion().met(*plain_errors)
        # Either choice scored from the trial's records is the one the optimizer makes.
        assert len(multi.start_scores) == 5 and multi.start_scores[0][0] == plain.residual
        for choice in ("residual", "labels", "band"):
            trial = run_trial(GraspOptimizer(geometry, contact, mug.sdf,
                                             dataclasses.replace(restarting, restart_choice=choice)),
                              hand, demo, start)
            assert trial.start_scores == multi.start_scores and trial.start_errors == multi.start_errors
            kept = (trial.palm_mm, trial.angle_deg, trial.joint_rms_rad)
            assert kept in trial.start_errors
            for criterion in (RecoveryCriterion(), RecoveryCriterion(kept[0] + 1e-6, kept[1] + 1e-6, kept[2] + 1e-9)):
                assert multi.chosen_met(choice, criterion, 2.0) == criterion.met(*kept)


def test_map_fit_follows_the_demo_sources_rule(mug, barrett_demos):
    """The optimizer's label count is the demo source's own rule: none at the
    demonstration, and at another pose exactly the points whose label that pose's own
    ``contact --demo`` map gives differently (every point in use, no subsampling). The
    band violation is zero at the demonstration and, elsewhere, the squared distances by
    which points lie on the wrong side of 5 mm, from every part's exact distance."""
    hand, demos = barrett_demos
    params = dataclasses.replace(BAND, max_attractive_points=10**6, max_repulsive_points=10**6)
    demo_map = demo_contact_map(mug, hand, demos[0])
    contact = ContactPoints.select(demo_map, params, 0)
    optimizer = GraspOptimizer(HandGeometry.from_hand(hand, params), contact, mug.sdf, params)
    assert optimizer.map_fit(demos[0]) == (0, 0.0)
    # Far enough that some attractive points leave the contact task's 2 cm reach.
    moved = perturb(hand, demos[0], np.random.default_rng(5), Perturbation().scaled(0.25, 0.25, 0.0))
    rotation = np.zeros(9)
    mujoco.mju_quat2Mat(rotation, demos[0][3:7])
    far = demos[0].copy()
    far[:3] -= 0.04 * rotation.reshape(3, 3) @ np.asarray(hand.approach_axis, dtype=float)  # palm backed off
    own_map = demo_contact_map(mug, hand, moved)
    differing = int(np.count_nonzero(own_map.labels != demo_map.labels))
    data = mujoco.MjData(hand.model)
    for qpos in (moved, far):
        data.qpos[:] = qpos
        update_kinematics(hand.model, data)
        distance = nearest_part(hand.model, data, optimizer.hand.geom_ids, contact.points)[0]
        wrong_side = np.where(contact.attractive, distance - 0.005, 0.005 - distance)
        band = float(np.sum(np.maximum(wrong_side, 0.0) ** 2))
        disagreements, measured_band = optimizer.map_fit(qpos)
        assert disagreements == int(np.count_nonzero(wrong_side > 0)) and measured_band == pytest.approx(band, rel=1e-9)
    assert np.any(distance[contact.attractive] > params.attract_distance_m)  # the far pose tests the exact fallback
    assert optimizer.map_fit(moved)[0] == differing > 0
    # A repulsion reach shorter than the contact distance: every pair is measured instead.
    short = dataclasses.replace(params, repulse_distance_m=0.003)
    measured = GraspOptimizer(HandGeometry.from_hand(hand, short), ContactPoints.select(demo_map, short, 0),
                              mug.sdf, short)
    assert measured.map_fit(moved) == pytest.approx(optimizer.map_fit(moved), rel=1e-9)
    assert measured.map_fit(demos[0]) == (0, 0.0)


def test_map_choices_keep_the_result_that_reproduces_the_map(mug, barrett_demos):
    """Among results within the penetration bound, ``restart_choice = "labels"`` and
    ``"band"`` keep the one that reproduces the map even where another has a lower L,
    "residual" the lower L; a result deeper than the bound is passed over by all; an
    unknown choice is refused with the choices listed."""
    hand, demos = barrett_demos
    contact = ContactPoints.select(demo_contact_map(mug, hand, demos[0]), BAND, 0)
    geometry = HandGeometry.from_hand(hand, BAND)
    moved = perturb(hand, demos[0], np.random.default_rng(5), Perturbation().scaled(0.25, 0.25, 0.0))

    def result(qpos, residual, depth_mm):
        return GraspResult(qpos=qpos, residual=residual, l_grasp=residual, l_grasp_initial=1.0, reached_initial=4,
                           iterations=3, penetration_mm=depth_mm, converged=True)

    results = [result(moved, 0.01, 0.5), result(demos[0], 0.02, 0.5), result(moved, 0.001, 2.5)]
    by_residual = GraspOptimizer(geometry, contact, mug.sdf, BAND)
    assert min(by_residual.map_fit(moved)) > 0
    for choice in ("labels", "band"):
        kept = GraspOptimizer(geometry, contact, mug.sdf, dataclasses.replace(BAND, restart_choice=choice)
                              ).best_of(results)
        assert np.array_equal(kept.qpos, demos[0]) and kept.iterations == 9
    assert by_residual.best_of(results).residual == 0.01
    # A result the certificate proves within the bound goes before one within it on the
    # samples alone, whatever their L; with none proven the samples decide as above.
    proven = dataclasses.replace(results[1], penetration_certified=True)
    unproven = [dataclasses.replace(r, penetration_certified=False) for r in (results[0], results[2])]
    assert by_residual.best_of([unproven[0], proven, unproven[1]]).residual == 0.02
    assert by_residual.best_of(unproven).residual == 0.01
    with pytest.raises(UnknownNameError, match="restart choice 'contact'.*available: band, labels, residual"):
        Params().with_overrides({"optimize": {"restart_choice": "contact"}}, source="params.toml")


def test_restart_starts_move_the_palm_alone_and_depend_on_the_start_only(mug, barrett_demos):
    """The restarts' starts keep the given joints, keep to restart_translation_m and
    restart_rotation_deg, and are drawn from the start itself: two optimizers (one used
    before on another start) give bitwise the same result, a different start different
    draws."""
    hand, demos = barrett_demos
    geometry = HandGeometry.from_hand(hand, BAND)
    params = dataclasses.replace(BAND, restarts=3, restart_translation_m=0.01, restart_rotation_deg=10.0)
    contact = ContactPoints.select(demo_contact_map(mug, hand, demos[0]), BAND, 0)
    start = perturb(hand, demos[0], np.random.default_rng(7), Perturbation())
    starts = []
    optimizer = GraspOptimizer(geometry, contact, mug.sdf, params)
    original = optimizer._descend
    optimizer._descend = lambda q: (starts.append(np.array(q)), original(q))[1]
    first = optimizer.optimize(start)
    assert len(starts) == 4 and np.array_equal(starts[0], start)
    for q in starts[1:]:
        palm_mm, angle_deg, joint_rms = pose_error(hand, q, start)
        assert 0.0 < palm_mm <= 10.0 + 1e-9 and 0.0 < angle_deg <= 10.0 + 1e-9 and joint_rms == 0.0
    used = GraspOptimizer(geometry, contact, mug.sdf, params)
    used.optimize(perturb(hand, demos[0], np.random.default_rng(8), Perturbation()))
    again = used.optimize(start)
    assert np.array_equal(again.qpos, first.qpos) and again.iterations == first.iterations
    offsets = [q[:3] - start[:3] for q in starts[1:4]]
    other = start.copy()
    other[0] += 1e-4
    starts.clear()
    optimizer.optimize(other)
    assert not np.allclose(starts[1][:3] - other[:3], offsets[0])


def test_an_equivalent_pose_satisfies_the_map_where_it_says(mug, barrett_demos):
    """equivalent_pose: held at the demonstration's own palm position it returns the
    demonstration (no label differs); walking off it, every pose it returns has L_grasp
    within its bound on a fresh optimizer of the same map, its palm at one of the offsets
    (within 0.1 mm) and no more than the bound's penetration."""
    hand, demos = barrett_demos
    params = strict_demo_params()
    geometry = HandGeometry.from_hand(hand, params)
    walked = 0
    for demo in demos[:4]:
        demo_map = demo_contact_map(mug, hand, demo)
        contact = ContactPoints.select(demo_map, params, 0)
        optimizer = GraspOptimizer(geometry, contact, mug.sdf, params)
        if optimizer.evaluate(demo)[1] > 1e-9:
            continue  # the demonstration sinks into the object a little: L_grasp > 0 there
        still = equivalent_pose(optimizer, mug, hand, demo, demo_map, np.array([1.0, 0.0, 0.0]), (0.0,))
        assert still is not None and still.palm_mm < 1e-6 and still.labels_differing == 0
        assert still.attractive == int(demo_contact_map(mug, hand, demo).attractive.sum())
        for direction in np.eye(3):
            offsets = (0.0005, 0.001, 0.002)
            pose = equivalent_pose(optimizer, mug, hand, demo, demo_map, direction, offsets)
            if pose is None:
                continue
            fresh = GraspOptimizer(geometry, contact, mug.sdf, params)
            assert fresh.evaluate(pose.qpos)[1] <= 1e-9 and pose.l_grasp <= 1e-9
            assert pose.penetration_mm <= 2.0
            assert min(abs(pose.palm_mm - 1e3 * offset) for offset in offsets) < 0.1
            walked += 1
    assert walked > 0, "no demonstration allowed even a 0.5 mm walk"
