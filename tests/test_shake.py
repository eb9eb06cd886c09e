"""The physics test: a real wrap holds, an open or one-fingertip grasp does not, divergence is
caught, and the results are bitwise reproducible.

The grasps are built here in the physics scene itself: the palm is pushed against the bottle
until it touches, then the fingers close until they touch (GraspIt!'s autograsp). Nothing
about the outcome is fixed in advance; MuJoCo decides.
"""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path

import mujoco
import numpy as np
import pytest

from pipeline import shake
from pipeline.errors import InputError, UnknownNameError
from pipeline.grasps import GraspSet
from pipeline.hands import load_hand
from pipeline.objects import PreparedObject, bundled_mesh, bundled_objects, prepare_object
from pipeline.params import PrepareParams, ShakeParams
from shared_data import CONTACTDB_MESHES

SHARED_BOTTLE = CONTACTDB_MESHES / "water_bottle.stl"
# The hand: HumanHand 20 DOF with its card's gains (kp 40 N m/rad, at most 4 N m).
HAND = "human20"


def _bottle_mesh() -> Path:
    for name in ("bottle", "flashlight"):
        if name in bundled_objects():
            return bundled_mesh(name)
    if SHARED_BOTTLE.exists():
        return SHARED_BOTTLE
    pytest.skip("no cylinder-like object: neither a bundled bottle/flashlight nor the shared mesh")


@pytest.fixture(scope="module")
def bottle(tmp_path_factory) -> PreparedObject:
    folder = tmp_path_factory.mktemp("prepare") / "bottle"
    prepare_object(_bottle_mesh(), "bottle", folder, PrepareParams())
    return PreparedObject.load(folder)


@pytest.fixture(scope="module")
def hand():
    return load_hand(HAND)


@pytest.fixture(scope="module")
def scene(hand, bottle) -> shake.ShakeScene:
    return shake.build_scene(hand, bottle, ShakeParams())


# --- grasp construction ------------------------------------------------------------------

@pytest.fixture(scope="module")
def power_grasp(scene, hand, bottle):
    """The wrap that touches the bottle with the most hand bodies, over 12 rolls of the palm
    (a kinematic choice: the physics has not run)."""
    return shake.best_side_wrap(scene, hand, np.asarray(bottle.info["com_m"], dtype=float))


def _evaluate(scene, grasps, threads: int = 0) -> shake.ShakeResults:
    pos, quat, joints = (np.stack(x) for x in zip(*grasps))
    with shake.Simulator(scene, threads) as simulator:
        return shake.evaluate(simulator, pos, quat, joints)


# --- the scene ------------------------------------------------------------------------

def test_scene_is_hand_mocap_weld_and_free_object(scene, hand, bottle):
    model = scene.force_model
    assert model.nq == 7 + len(hand.joint_names) + 7
    assert model.nmocap == 1 and model.neq >= 1
    assert model.eq_type[-1] == mujoco.mjtEq.mjEQ_WELD
    # the object collides through its CoACD parts and weighs volume x density
    assert scene.object_geom.sum() == len(bottle.parts)
    assert scene.object_mass == pytest.approx(bottle.info["volume_m3"] * 500.0)
    assert model.body_mass[scene.object_body_id] == pytest.approx(scene.object_mass)
    assert model.opt.timestep == 0.004
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert model.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    assert model.opt.impratio == 10 and model.opt.noslip_iterations == 2
    assert np.allclose(model.geom_friction[scene.object_geom, :2], [0.6, 0.02])
    assert (model.geom_condim[scene.hand_geom] == 4).all()
    # force6 runs without gravity (DexGraspBench), the shake with it
    assert model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_GRAVITY
    assert not scene.shake_model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_GRAVITY
    assert model.nu >= 1
    assert np.allclose(model.actuator_gainprm[:, 0], hand.model.actuator_gainprm[:, 0])  # the card's


def test_mass_option_scales_inertia(hand, bottle, scene):
    heavy = shake.build_scene(hand, bottle, ShakeParams(mass_kg=1.0))
    body = scene.object_body_id
    assert heavy.force_model.body_mass[body] == pytest.approx(1.0)
    ratio = 1.0 / scene.object_mass
    assert np.allclose(heavy.force_model.body_inertia[body], scene.force_model.body_inertia[body] * ratio)


def test_bad_parameters_are_named(hand, bottle):
    with pytest.raises(UnknownNameError, match="integrator 'verlet'.*implicitfast"):
        shake.build_scene(hand, bottle, ShakeParams(integrator="verlet"))
    with pytest.raises(InputError, match="check_steps"):
        shake.build_scene(hand, bottle, ShakeParams(check_steps=0))
    with pytest.raises(UnknownNameError, match="jacobian 'csr'.*sparse"):
        shake.build_scene(hand, bottle, ShakeParams(jacobian="csr"))


def _squeezed(scene, grasp) -> np.ndarray:
    """(nstate,) the state after the squeeze and settle of one grasp."""
    pos, quat, joints = (np.asarray(x)[None] for x in grasp)
    n = scene.params.squeeze_steps + scene.params.settle_steps
    sims = shake.Simulations(
        models=[scene.force_model], states=shake.placement_states(scene, pos, quat, joints),
        ctrl=shake.squeeze_targets(scene, joints) @ scene.ctrl_map.T, force=np.zeros((1, 3)),
        palm_pos=pos, palm_quat=quat, shaking=np.zeros(1, dtype=bool), pivot=scene.object_com,
        nsteps=np.array([n]), ctrl_start=joints @ scene.ctrl_map.T,
        ramp_steps=scene.params.squeeze_steps)
    with shake.Simulator(scene, 1) as simulator:
        return simulator.run(sims, reference=None, check_penetration=False).states[0]


def test_sparse_and_dense_jacobians_simulate_the_same_squeeze(hand, bottle, power_grasp):
    # The Jacobian storage is a speed choice (bench_shake.md), not a change of physics.
    sparse = shake.build_scene(hand, bottle, ShakeParams())  # the default
    dense = shake.build_scene(hand, bottle, ShakeParams(jacobian="dense"))
    assert sparse.force_model.opt.jacobian == mujoco.mjtJacobian.mjJAC_SPARSE
    assert dense.force_model.opt.jacobian == mujoco.mjtJacobian.mjJAC_DENSE
    sparse_state, dense_state = _squeezed(sparse, power_grasp), _squeezed(dense, power_grasp)
    # rounding apart (the sums run in another order), every body is where it was: positions
    # within 10 um, joint angles and quaternions within 1e-5 (measured: ~2e-6 after 125 steps)
    qpos = slice(1, 1 + sparse.force_model.nq)
    assert np.abs(sparse_state[qpos] - dense_state[qpos]).max() < 1e-5


def test_shake_motion_starts_and_ends_at_rest():
    params = ShakeParams()
    translation, rotation = shake.shake_motion(params)
    seconds = params.shake_cycles * (3 / params.shake_translation_hz + 3 / params.shake_rotation_hz)
    assert len(translation) == round(seconds / params.timestep_s)
    assert np.abs(translation).max() == pytest.approx(params.shake_translation_m, rel=1e-3)
    angle = np.degrees(2 * np.arccos(np.clip(rotation[:, 0], -1, 1)))
    assert angle.max() == pytest.approx(params.shake_rotation_deg, rel=1e-3)
    assert np.allclose(translation[-1], 0, atol=1e-9) and np.allclose(rotation[-1], [1, 0, 0, 0])
    # every motion uses each axis in turn: x, y, z translations, then x, y, z rotations
    assert (np.abs(translation).max(axis=0) > 0).all() and (np.abs(rotation[:, 1:]).max(axis=0) > 0).all()


# --- the protocol ---------------------------------------------------------------------

def test_power_grasp_holds_through_all_seven_tests(scene, power_grasp):
    results = _evaluate(scene, [power_grasp])
    assert not results.rejected[0]
    assert not results.unstable.any()
    assert results.passed[0].all(), dict(zip(shake.TEST_NAMES, results.translation_m[0]))
    assert results.tests_passed[0] == 7
    assert (results.translation_m[0] < 0.05).all() and (results.rotation_deg[0] < 15).all()


def _blocked_pushes(scene, pos, quat, joints, travel_m: float = 0.02) -> np.ndarray:
    """(6,) bool: force6 directions along which the object cannot slide ``travel_m`` without
    running into the hand as posed (a purely geometric check: no physics, no grip)."""
    blocked = np.zeros(len(shake.FORCE_DIRECTIONS), dtype=bool)
    for i, direction in enumerate(shake.FORCE_DIRECTIONS):
        for t in np.arange(0.001, travel_m + 1e-9, 0.001):  # the object moving by +t along d
            if shake.geom_clearance(scene, pos - t * direction, quat, joints, reach_m=0.01).min() < -0.001:
                blocked[i] = True
                break
    return blocked


def test_fingers_opened_1cm_fail_every_test_the_hand_does_not_block(scene, hand, power_grasp):
    """Opened 1 cm, the hand no longer grips: the shake and every force6 push that is free to
    move the object fail. A push along which the object runs into the opened hand within 2 cm
    may still hold, gripped or not, and is excused: without gravity (DexGraspBench's force6) a
    push straight into the palm is resisted by the palm, and a wrap opened by 1 cm still
    encircles the bottle (each joint opens only until its links clear the object by 1 cm, so the
    fingers and the thumb stay curled around it: a loose ring, Cutkosky's hook grasp when the
    thumb is off), which stops a push across the bottle after 1 cm of travel.
    """
    pos, quat, joints = power_grasp
    opened = shake.open_until_clear(scene, pos, quat, joints, gap_m=0.01)
    moved = shake._joint_subtree_geoms(scene)[scene.closing_joints != 0].any(axis=0)
    touched = moved & (shake.geom_clearance(scene, pos, quat, joints, reach_m=0.01) < 0.002)
    clearance = shake.geom_clearance(scene, pos, quat, opened, reach_m=0.02)[touched]
    assert touched.sum() >= 3 and (clearance >= 0.01).mean() >= 0.75  # the fingers let go
    results = _evaluate(scene, [(pos, quat, opened)])
    blocked = _blocked_pushes(scene, pos, quat, opened)
    assert (~blocked).sum() >= 2  # pushes the opened hand leaves free exist and are tested
    excused = np.append(blocked, False)  # the shake is never excused
    assert not results.passed[0, ~excused].any(), (blocked, dict(zip(shake.TEST_NAMES, results.translation_m[0])))
    assert results.tests_passed[0] <= blocked.sum()
    # the grip, not the cage, held the power grasp: squeezed, it also holds the free pushes
    assert _evaluate(scene, [power_grasp]).passed[0, ~excused].all()


def test_object_resting_on_one_fingertip_fails(scene, hand, bottle):
    # The open hand points its longest finger straight up under the bottle's base.
    joints = shake.open_pose(scene, hand)
    data = mujoco.MjData(hand.model)
    data.qpos[:] = hand.qpos(np.zeros(3), np.array([1.0, 0, 0, 0]), joints)
    mujoco.mj_kinematics(hand.model, data)
    tips = np.asarray(hand.fingertip_site_ids)
    palm = data.site_xpos[hand.palm_site_id]
    tip = tips[np.argmax(np.linalg.norm(data.site_xpos[tips] - palm, axis=1))]
    tip_local = data.site_xpos[tip]  # palm frame = world here
    rot = shake.rotation_between(tip_local - palm, np.array([0, 0, 1.0]))
    quat = shake.mat_to_quat(rot)
    base = np.asarray(bottle.info["bounds_m"])[0]
    centre = np.asarray(bottle.info["com_m"])
    for z in np.arange(0.05, -0.01, -0.0005):  # raise the hand until the tip touches the base
        pos = np.array([centre[0], centre[1], base[2] - z]) - rot @ tip_local
        clearance = shake.geom_clearance(scene, pos, quat, joints, reach_m=0.01)
        if clearance.min() < 0.0005:
            break
    touching = scene.force_model.geom_bodyid[clearance < 0.005]
    assert len(set(touching.tolist())) == 1  # one link, the fingertip, holds the bottle up
    results = _evaluate(scene, [(pos, quat, joints)])
    assert not results.rejected[0]
    assert results.tests_passed[0] < 7
    assert not results.passed[0, shake.TEST_NAMES.index("shake")]


def _absurd_scene(hand, bottle) -> shake.ShakeScene:
    """The scene with absurd finger gains (1e12 N m/rad) and no actuator force limits (a
    human20 joint is capped at 4 N m, which would tame any gain)."""
    wild = shake.build_scene(hand, bottle, ShakeParams(actuator_kp=1e12))
    for model in (wild.force_model, wild.shake_model):
        model.actuator_forcelimited[:] = 0
    return wild


def test_absurd_gains_diverge_and_are_unstable_not_passed(hand, bottle, power_grasp):
    wild = _absurd_scene(hand, bottle)
    results = _evaluate(wild, [power_grasp])
    assert results.unstable[0].all()
    assert not results.passed.any()
    assert (results.warnings[0] > 0).all()
    assert np.isnan(results.translation_m[0]).all()


def test_deep_penetration_is_rejected_without_simulation(scene, power_grasp):
    pos, quat, joints = power_grasp
    pushed = pos + np.array([0.02, 0, 0])  # 2 cm into the bottle
    results = _evaluate(scene, [(pushed, quat, joints)])
    assert results.rejected[0] and results.initial_penetration_m[0] > 0.01
    assert not results.passed.any() and np.isnan(results.translation_m[0]).all()


def test_same_inputs_same_results_bitwise(scene, power_grasp):
    pos, quat, joints = power_grasp
    rng = np.random.default_rng(0)
    grasps = [power_grasp] + [(pos + rng.normal(0, 0.004, 3), quat, joints + rng.normal(0, 0.05, len(joints)))
                              for _ in range(3)]
    one = _evaluate(scene, grasps, threads=1)
    two = _evaluate(scene, grasps, threads=2)
    for field in dataclasses.fields(shake.ShakeResults):
        a, b = getattr(one, field.name), getattr(two, field.name)
        assert np.array_equal(a, b, equal_nan=True), field.name
    assert shake.results_csv(one, 0.004) == shake.results_csv(two, 0.004)


# --- the stage ------------------------------------------------------------------------

def _grasp_set(hand, grasps) -> GraspSet:
    pos, quat, joints = (np.stack(x) for x in zip(*grasps))
    return GraspSet(hand=hand.name, object="bottle", intent="use", joint_names=list(hand.joint_names),
                    dof_names=list(hand.dof_names), palm_pos=pos, palm_quat=quat, joints=joints,
                    dofs=hand.dofs_from_joints(joints))


def test_stage_writes_per_test_and_summary_csv(tmp_path, hand, bottle, power_grasp):
    pos, quat, joints = power_grasp
    grasps = _grasp_set(hand, [power_grasp, (pos + np.array([0.02, 0, 0]), quat, joints)])
    info = shake.shake_grasps(bottle, hand, grasps, tmp_path, ShakeParams())
    rows = list(csv.DictReader((tmp_path / "shake.csv").open()))
    assert len(rows) == 2 * 7 and [r["test"] for r in rows[:7]] == list(shake.TEST_NAMES)
    assert {r["rejected"] for r in rows[7:]} == {"1"}
    summary = list(csv.DictReader((tmp_path / "summary.csv").open()))
    assert [int(r["tests_passed"]) for r in summary] == [7, 0]
    assert info["held_all"] == 1 and info["rejected"] == 1
    assert info["solver"]["integrator"] == "implicitfast" and (tmp_path / "scene.json").exists()


def test_stage_refuses_grasps_of_another_hand(tmp_path, hand, bottle, power_grasp):
    grasps = dataclasses.replace(_grasp_set(hand, [power_grasp]), hand="barrett")
    with pytest.raises(InputError, match="hand 'barrett'"):
        shake.shake_grasps(bottle, hand, grasps, tmp_path, ShakeParams())
    assert not (tmp_path / "shake.csv").exists()


# --- a second hand ---------------------------------------------------------------------

def test_allegro_power_grasp_holds_too(bottle):
    """The grasp builder and the protocol are not tuned to one hand: the Allegro hand (16
    joints, Menagerie gains) wraps the same bottle and holds through all seven tests."""
    allegro = load_hand("allegro")
    scene = shake.build_scene(allegro, bottle, ShakeParams())
    assert scene.force_model.nq == 7 + 16 + 7 and scene.ctrl_map.shape == (16, 16)
    grasp = shake.best_side_wrap(scene, allegro, np.asarray(bottle.info["com_m"], float))
    assert shake.palm_touches(scene, *grasp)
    results = _evaluate(scene, [grasp])
    assert not results.unstable.any() and results.tests_passed[0] == 7
