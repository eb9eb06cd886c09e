"""Hand models: DOF counts, physics sanity, couplings, published dimensions, card errors."""

from __future__ import annotations

import json
import logging
import re
import shutil
import warnings
from pathlib import Path

import mujoco
import numpy as np
import pytest

from pipeline.errors import HandCardError, UnknownNameError
from pipeline.hands import (
    BUNDLED_DIR,
    FREE_JOINT,
    Hand,
    bundled_hands,
    list_hands,
    load_hand,
    read_card,
    record_card,
    record_hand,
)
from shared_data import MENAGERIE_ALLEGRO_XML

FIXTURE_CARD = Path(__file__).parent / "fixtures" / "menagerie_allegro" / "card.toml"
MENAGERIE_XML = MENAGERIE_ALLEGRO_XML
has_menagerie = pytest.mark.skipif(not MENAGERIE_XML.is_file(), reason="Menagerie Allegro not present")

# The paper's table (ContactGrasp, IROS 2019, Table I): independent articulation DOFs K,
# plus the joints J they drive.
EXPECTED_DOFS = {"human20": (20, 20), "allegro": (16, 16), "barrett": (4, 8)}

HAND_NAMES = sorted(bundled_hands())
NESTED = "nested_allegro"
"""Stands for Menagerie's Allegro with its palm under a forearm and two wrist joints."""
CARDS = HAND_NAMES + ([str(FIXTURE_CARD), NESTED] if MENAGERIE_XML.is_file() else [])
WRIST_VALUES = {"wrist_flex": 0.3, "wrist_dev": -0.2}


def _write_nested_allegro(folder: Path) -> Path:
    """Writes ``folder/hand.xml`` (and its mesh assets): Menagerie's Allegro, unchanged, with its
    palm wrapped like Shadow's (forearm -> wrist body with hinge ``wrist_flex`` -> a frame ->
    the palm with hinge ``wrist_dev``), plus everything that refers to the wrist: actuators on
    both wrist joints and on a tendon through ``wrist_flex`` and ``ffj0``, a wrist sensor, an
    equality between the wrist joints, an exclude forearm-palm and a keyframe."""
    hinge = mujoco.mjtJoint.mjJNT_HINGE
    hand_spec = mujoco.MjSpec.from_file(str(MENAGERIE_XML))
    arm = mujoco.MjSpec()
    arm.modelname = NESTED
    arm.compiler.degree = False
    arm.meshdir = "assets"
    forearm = arm.worldbody.add_body(name="forearm", pos=[0.05, -0.02, 0.3], quat=[0.9, 0.1, 0.3, 0.2])
    forearm.add_geom(name="forearm_shell", type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.035, 0.1, 0],
                     pos=[0, 0, -0.14])
    forearm.add_site(name="forearm_marker")
    wrist = forearm.add_body(name="wrist", pos=[0, 0, 0.02], quat=[0.8, 0, 0, 0.6])
    wrist.add_joint(name="wrist_flex", type=hinge, axis=[0, 1, 0], range=[-0.5, 0.4])
    wrist.add_geom(name="wrist_knuckle", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.015, 0, 0], mass=0.05)
    frame = wrist.add_frame(pos=[0, 0, 0.03], quat=[0.9, 0.0, 0.1, 0.0])
    # MuJoCo warns that an empty prefix may clash on saving; names are unique here.
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(lambda message: None)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            palm = frame.attach_body(hand_spec.body("palm"), "", "")
            palm.add_joint(name="wrist_dev", type=hinge, axis=[1, 0, 0], range=[-0.3, 0.3])
            for joint in WRIST_VALUES:
                arm.add_actuator(name=f"{joint}_servo", target=joint, trntype=mujoco.mjtTrn.mjTRN_JOINT,
                                 ).set_to_position(kp=5.0)
            tendon = arm.add_tendon(name="wrist_ff_tendon")
            tendon.wrap_joint("wrist_flex", 1.0)
            tendon.wrap_joint("ffj0", 0.5)
            arm.add_actuator(name="tendon_motor", target="wrist_ff_tendon", trntype=mujoco.mjtTrn.mjTRN_TENDON)
            arm.add_sensor(name="wrist_angle", type=mujoco.mjtSensor.mjSENS_JOINTPOS,
                           objtype=mujoco.mjtObj.mjOBJ_JOINT, objname="wrist_flex")
            arm.add_equality(type=mujoco.mjtEq.mjEQ_JOINT, name1="wrist_dev", name2="wrist_flex")
            arm.add_exclude(bodyname1="forearm", bodyname2="palm")
            nq = arm.compile().nq
            arm.add_key(name="home", qpos=np.zeros(nq))
            xml = arm.to_xml()
    finally:
        mujoco.set_mju_user_warning(previous)
    (folder / "hand.xml").write_text(xml)
    shutil.copytree(MENAGERIE_XML.parent / "assets", folder / "assets", dirs_exist_ok=True)
    return folder / "hand.xml"


def _nested_card(folder: Path, wrist: dict[str, float] | None = WRIST_VALUES, replace: tuple[str, str] = ("", ""),
                 file_name: str = "card.toml") -> Path:
    """A card for the nested Allegro: the Menagerie fixture's, with ``[wrist]`` values."""
    if not (folder / "hand.xml").is_file():
        _write_nested_allegro(folder)
    text = FIXTURE_CARD.read_text()
    text = re.sub(r'(?m)^mjcf = .*$', 'mjcf = "hand.xml"', text)
    text = text.replace('name = "menagerie_allegro"', f'name = "{NESTED}"', 1).replace(*replace)
    if wrist is not None:
        text += "\n[wrist]\n" + "".join(f"{k} = {v}\n" for k, v in wrist.items())
    card = folder / file_name
    card.write_text(text)
    return card


@pytest.fixture(scope="module")
def nested_card(tmp_path_factory) -> Path:
    return _nested_card(tmp_path_factory.mktemp(NESTED))


@pytest.fixture(scope="module", params=CARDS, ids=lambda c: Path(c).parent.name if c.endswith(".toml") else c)
def hand(request) -> Hand:
    if request.param == NESTED:
        return load_hand(request.getfixturevalue("nested_card"))
    return load_hand(request.param)


def _kinematics(hand: Hand, dofs: np.ndarray, palm_pos=(0.0, 0.0, 0.0), palm_quat=(1.0, 0.0, 0.0, 0.0)) -> mujoco.MjData:
    data = mujoco.MjData(hand.model)
    data.qpos[:] = hand.qpos(np.asarray(palm_pos), np.asarray(palm_quat), hand.joints_from_dofs(dofs))
    mujoco.mj_kinematics(hand.model, data)
    return data


def test_a_grasp_record_finds_its_hand_by_name_or_by_its_card(tmp_path):
    """A bundled hand's record carries no card and loads by name; any other hand's record
    names its card, absolute or relative to the file; without one the error says to add it."""
    allegro = load_hand("allegro")
    assert record_card(allegro) is None
    assert record_hand({"hand": "allegro"}, tmp_path / "g.json") == "allegro"
    card = tmp_path / "hands" / "my_hand" / "card.toml"
    assert record_hand({"hand": "my_hand", "hand_card": "hands/my_hand/card.toml"},
                       tmp_path / "g.json") == str(card.resolve())
    assert record_hand({"hand": "my_hand", "hand_card": str(card)}, tmp_path / "sub" / "g.json") == str(card)
    assert record_hand({"hand": "cards/my_hand.toml"}, tmp_path / "g.json") == "cards/my_hand.toml"
    assert record_hand({"hand": "allegro", "hand_card": str(card)}, tmp_path / "g.json") == str(card)
    with pytest.raises(UnknownNameError, match=r"unknown hand 'my_hand' in grasp file .*g\.json .*hand_card"):
        record_hand({"hand": "my_hand"}, tmp_path / "g.json")


def test_every_bundled_hand_is_in_the_paper_table():
    assert set(HAND_NAMES) <= set(EXPECTED_DOFS), f"add the new hand to EXPECTED_DOFS: {HAND_NAMES}"
    assert "allegro" in HAND_NAMES


def test_dof_counts_match_the_paper(hand):
    name = "allegro" if hand.name in ("menagerie_allegro", NESTED) else hand.name
    dofs, joints = EXPECTED_DOFS[name]
    assert hand.num_dofs == dofs and len(hand.dof_names) == dofs
    assert hand.num_joints == joints
    # The loader adds the palm's 6 DOFs as one free joint.
    assert hand.model.nq == 7 + joints and hand.model.nv == 6 + joints
    assert mujoco.mj_name2id(hand.model, mujoco.mjtObj.mjOBJ_JOINT, FREE_JOINT) == hand.free_joint_id
    assert hand.model.jnt_type[hand.free_joint_id] == mujoco.mjtJoint.mjJNT_FREE
    assert hand.model.jnt_bodyid[hand.free_joint_id] == hand.palm_body_id
    assert hand.coupling_matrix.shape == (joints, dofs) and hand.coupling_offset.shape == (joints,)
    assert hand.eigengrasps.shape[1] == dofs and hand.eigengrasp_origin.shape == (dofs,)
    # One position actuator per independent DOF.
    assert len(hand.dof_actuator_ids) == dofs and np.all(hand.actuator_kp > 0)


def test_random_targets_for_one_second_raise_no_warning(hand):
    model = hand.model
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    data.qpos[:] = hand.qpos(np.zeros(3), np.array([1.0, 0, 0, 0]), hand.joints_from_dofs(hand.open_dofs()))
    mujoco.mj_forward(model, data)
    steps = int(round(1.0 / model.opt.timestep))
    for step in range(steps):
        if step % 100 == 0:  # a new random target inside the limits every 100 steps
            data.ctrl[hand.dof_actuator_ids] = rng.uniform(hand.dof_lower, hand.dof_upper)
        mujoco.mj_step(model, data)
    warnings = {mujoco.mjtWarning(i).name: int(data.warning[i].number) for i in range(mujoco.mjtWarning.mjNWARNING)}
    assert sum(warnings.values()) == 0, warnings
    assert np.all(np.isfinite(data.qpos))
    # The position servos follow their targets (loosely: gravity and contacts act too).
    reached = data.qpos[hand.joint_qpos_adr[[hand.joint_names.index(n) for n in hand.dof_names]]]
    assert np.median(np.abs(reached - data.ctrl[hand.dof_actuator_ids])) < 0.15


def test_coupling_round_trip_stays_in_limits(hand):
    rng = np.random.default_rng(1)
    dofs = rng.uniform(hand.dof_lower, hand.dof_upper, size=(64, hand.num_dofs))
    joints = hand.joints_from_dofs(dofs)
    assert joints.shape == (64, hand.num_joints)
    np.testing.assert_allclose(hand.dofs_from_joints(joints), dofs, atol=1e-12)
    assert np.all(joints >= hand.joint_lower - 1e-12) and np.all(joints <= hand.joint_upper + 1e-12)
    # Single vectors work the same as batches.
    np.testing.assert_allclose(hand.joints_from_dofs(dofs[0]), joints[0])


def test_open_and_closed_are_the_limits_along_the_closing_directions(hand):
    open_, closed = hand.open_dofs(), hand.closed_dofs()
    assert np.all(open_ >= hand.dof_lower) and np.all(closed <= hand.dof_upper)
    np.testing.assert_array_equal(np.sign(closed - open_).astype(int), hand.closing_dofs)
    assert np.count_nonzero(hand.closing_dofs) >= hand.num_dofs // 2
    # Closing moves every fingertip towards the grasping side of the palm (the approach axis).
    tips_open = _kinematics(hand, open_).site_xpos[hand.fingertip_site_ids]
    tips_closed = _kinematics(hand, closed).site_xpos[hand.fingertip_site_ids]
    data = _kinematics(hand, open_)
    approach = data.xmat[hand.palm_body_id].reshape(3, 3) @ hand.approach_axis
    centre = data.site_xpos[hand.palm_site_id] + 0.05 * approach
    assert np.all(np.linalg.norm(tips_closed - centre, axis=1) < np.linalg.norm(tips_open - centre, axis=1))


def test_virtual_contacts_sit_on_the_inner_surface_facing_out(hand):
    """Each virtual contact lies on its own link's collision surface, z axis = outward normal."""
    model = hand.model
    data = _kinematics(hand, hand.open_dofs())
    groups = np.zeros(6, dtype=np.uint8)
    groups[model.geom_group[hand.collision_geom_ids[0]]] = 1
    geom_id = np.zeros(1, dtype=np.int32)
    for site in list(hand.virtual_contact_site_ids) + [hand.thumb_site_id, hand.palm_site_id]:
        pos, z = data.site_xpos[site], data.site_xmat[site].reshape(3, 3)[:, 2]
        body = model.site_bodyid[site]
        # A ray from 5 mm outside, pointing back along -z, hits this body's surface at 5 mm.
        dist = mujoco.mj_ray(model, data, pos + 0.005 * z, -z, groups, 1, -1, geom_id)
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SITE, site)
        assert geom_id[0] >= 0 and model.geom_bodyid[geom_id[0]] == body, name
        assert abs(dist - 0.005) < 1e-4, (name, dist)
    # The palm centre faces along the approach axis.
    palm_z = data.site_xmat[hand.palm_site_id].reshape(3, 3)[:, 2]
    approach = data.xmat[hand.palm_body_id].reshape(3, 3) @ hand.approach_axis
    assert palm_z @ approach > 0.99


def test_every_finger_link_and_the_palm_has_a_virtual_contact(hand):
    bodies_with_contact = set(hand.model.site_bodyid[hand.virtual_contact_site_ids])
    assert hand.palm_body_id in bodies_with_contact
    colliding = set(hand.model.geom_bodyid[hand.collision_geom_ids])
    for finger, bodies in hand.finger_bodies.items():
        ids = [mujoco.mj_name2id(hand.model, mujoco.mjtObj.mjOBJ_BODY, b) for b in bodies]
        # The grasping links (the two outermost colliding links at least) carry contacts; bases
        # and knuckles hidden in or on the palm may not.
        with_contact = [b for b in ids if b in bodies_with_contact]
        assert len(with_contact) >= 2, f"finger {finger}: virtual contacts on {len(with_contact)} links"
        outermost = [b for b in ids if b in colliding][-1]
        assert outermost in bodies_with_contact, f"finger {finger}: no virtual contact on its last link"


def test_qpos_places_the_palm_and_spec_recompiles(hand):
    rng = np.random.default_rng(2)
    quat = rng.normal(size=4)
    quat /= np.linalg.norm(quat)
    pos = np.array([0.1, -0.2, 0.3])
    data = _kinematics(hand, hand.open_dofs(), pos, quat)
    np.testing.assert_allclose(data.xpos[hand.palm_body_id], pos, atol=1e-12)
    np.testing.assert_allclose(abs(data.xquat[hand.palm_body_id] @ quat), 1.0, atol=1e-12)
    model2 = hand.spec().compile()
    assert (model2.nq, model2.nv, model2.nsite, model2.nu, model2.neq) == (
        hand.model.nq, hand.model.nv, hand.model.nsite, hand.model.nu, hand.model.neq)


def test_collision_geoms_are_primitives_and_visuals_do_not_collide(hand):
    model = hand.model
    primitives = {mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_BOX,
                  mujoco.mjtGeom.mjGEOM_ELLIPSOID, mujoco.mjtGeom.mjGEOM_CYLINDER}
    assert {int(t) for t in model.geom_type[hand.collision_geom_ids]} <= {int(p) for p in primitives}
    visual = np.flatnonzero(model.geom_group == 2)
    assert visual.size > 0
    assert np.all(model.geom_contype[visual] == 0) and np.all(model.geom_conaffinity[visual] == 0)


# --------------------------------------------------------------------------- published facts


@has_menagerie
def test_allegro_matches_menagerie_forward_kinematics():
    """Our Allegro's links are where Menagerie's are, for random joint values (< 0.5 mm)."""
    ours = load_hand("allegro")
    theirs = load_hand(FIXTURE_CARD)
    assert ours.joint_names == theirs.joint_names
    np.testing.assert_allclose(ours.joint_lower, theirs.joint_lower)
    np.testing.assert_allclose(ours.joint_upper, theirs.joint_upper)
    rng = np.random.default_rng(3)
    bodies = [b for finger in ours.finger_bodies.values() for b in finger]
    for _ in range(5):
        dofs = rng.uniform(ours.dof_lower, ours.dof_upper)
        a, b = _kinematics(ours, dofs), _kinematics(theirs, dofs)
        for body in bodies:
            np.testing.assert_allclose(a.body(body).xpos, b.body(body).xpos, atol=5e-4, err_msg=body)
        np.testing.assert_allclose(a.site_xpos[ours.fingertip_site_ids], b.site_xpos[theirs.fingertip_site_ids], atol=5e-4)


@pytest.mark.parametrize("name", ["barrett", "human20"])
def test_derived_mjcf_is_what_its_derivation_prints(name):
    """hand.xml of the GraspIt!-derived hands is exactly the output of its derive script."""
    import contextlib
    import io
    import runpy

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        runpy.run_path(str(BUNDLED_DIR / f"derive_{name}.py"), run_name="__main__")
    assert out.getvalue() == (bundled_hands()[name].parent / "hand.xml").read_text()


def _finger_length(hand: Hand, first_body: str, tip_site: int) -> float:
    """Straight-finger distance from the first flexion joint to the tip site, metres."""
    data = _kinematics(hand, np.clip(np.zeros(hand.num_dofs), hand.dof_lower, hand.dof_upper))
    return float(np.linalg.norm(data.site_xpos[tip_site] - data.body(first_body).xpos))


def test_allegro_dimensions_match_the_published_model():
    """Menagerie wonik_allegro right_hand.xml (Allegro Hand V3): palm box 2 x 56.5 mm wide,
    finger = proximal 54.0 + medial 38.4 + distal with tip 41.0 mm (tip capsule end) = 133.4 mm,
    thumb = medial 51.4 + distal with tip 55.0 mm = 106.4 mm, finger spacing 43.5 mm."""
    hand = load_hand("allegro")
    geom = hand.model.geom("palm_collision")
    assert abs(2 * geom.size[1] - 0.113) / 0.113 < 0.05
    tips = dict(zip(["ff", "mf", "rf", "th"], hand.fingertip_site_ids))
    for finger in ("ff", "mf", "rf"):
        length = _finger_length(hand, f"{finger}_medial", tips[finger]) + 0.054
        assert abs(length - 0.1334) / 0.1334 < 0.05, (finger, length)
    thumb = _finger_length(hand, "th_medial", tips["th"])
    assert abs(thumb - 0.1064) / 0.1064 < 0.05, thumb
    data = _kinematics(hand, np.zeros(hand.num_dofs))
    spacing = np.linalg.norm(data.body("ff_base").xpos - data.body("mf_base").xpos)
    assert abs(spacing - 0.0435) / 0.0435 < 0.05


def test_barrett_couplings_hold_in_simulation_within_one_degree():
    """Spread of finger 2 = spread of finger 1; distal = proximal / 3 + 38.33 deg, under random targets."""
    hand = load_hand("barrett")
    model = hand.model
    data = mujoco.MjData(model)
    data.qpos[:] = hand.qpos(np.zeros(3), np.array([1.0, 0, 0, 0]), hand.joints_from_dofs(hand.open_dofs()))
    rng = np.random.default_rng(4)
    worst = 0.0
    for step in range(int(round(1.0 / model.opt.timestep))):
        if step % 100 == 0:
            data.ctrl[hand.dof_actuator_ids] = rng.uniform(hand.dof_lower, hand.dof_upper)
        mujoco.mj_step(model, data)
        joints = data.qpos[hand.joint_qpos_adr]
        implied = hand.joints_from_dofs(hand.dofs_from_joints(joints))
        worst = max(worst, float(np.max(np.abs(joints - implied))))
    assert np.rad2deg(worst) < 1.0, np.rad2deg(worst)
    # And the hand did move: each finger travelled.
    assert np.ptp(data.qpos[hand.joint_qpos_adr]) > 0.3


def test_barrett_dimensions_match_graspit():
    """GraspIt! Barrett.xml (BH8-280): spread axes 2 x 25 mm apart, knuckle a = 50 mm, proximal
    a = 70 mm, distal a = 55 mm, thumb joint 50 mm from the palm centre; palm.iv plate 2 x 44.3 mm."""
    hand = load_hand("barrett")
    data = _kinematics(hand, hand.open_dofs())
    pos = lambda body: data.body(body).xpos  # noqa: E731
    facts = {
        "spread axes": (np.linalg.norm(pos("f1_knuckle") - pos("f2_knuckle")), 0.050),
        "knuckle": (np.linalg.norm(pos("f1_proximal") - pos("f1_knuckle")), 0.050),
        "proximal": (np.linalg.norm(pos("f1_distal") - pos("f1_proximal")), 0.070),
        "distal": (np.linalg.norm(data.site_xpos[hand.fingertip_site_ids[0]] - pos("f1_distal")), 0.055),
        "thumb proximal": (np.linalg.norm(pos("f3_distal") - pos("f3_proximal")), 0.070),
        "thumb offset": (np.linalg.norm(pos("f3_proximal")[:2]), 0.050),
        "palm width": (2 * hand.model.geom("palm_plate").size[0], 0.0886),
    }
    for name, (measured, published) in facts.items():
        assert abs(measured - published) / published < 0.05, (name, measured, published)


def test_human20_dimensions_match_graspit():
    """GraspIt! HumanHand20DOF.xml: phalanx DH lengths (mm) proximal + middle + distal: index
    43.19 + 29.56 + 25.35, middle 46.20 + 30.99 + 29.20, ring 39.12 + 28.31 + 24.48, pinky
    29.91 + 21.10 + 23.16; thumb metacarpal 52.12, proximal 40.76; palm width = index MCP to
    pinky MCP = |(-140.06, 11.20, 36.42) - (-134.46, -8.40, -42.02)| = 81.2 mm."""
    hand = load_hand("human20")
    data = _kinematics(hand, np.clip(np.zeros(hand.num_dofs), hand.dof_lower, hand.dof_upper))
    tips = dict(zip(["index", "middle", "ring", "pinky", "thumb"], hand.fingertip_site_ids))
    published = {"index": 0.09810, "middle": 0.10639, "ring": 0.09191, "pinky": 0.07417}
    for finger, length in published.items():
        measured = np.linalg.norm(data.site_xpos[tips[finger]] - data.body(f"{finger}_proximal").xpos)
        assert abs(measured - length) / length < 0.05, (finger, measured, length)
    metacarpal = np.linalg.norm(data.body("thumb_proximal").xpos - data.body("thumb_metacarpal").xpos)
    proximal = np.linalg.norm(data.body("thumb_distal").xpos - data.body("thumb_proximal").xpos)
    assert abs(metacarpal - 0.05212) / 0.05212 < 0.05 and abs(proximal - 0.04076) / 0.04076 < 0.05
    width = np.linalg.norm(data.body("index_base").xpos - data.body("pinky_base").xpos)
    assert abs(width - 0.0812) / 0.0812 < 0.05, width


# --------------------------------------------------------------------------- cards and listing


def _renamed(text: str) -> str:
    """A bundled card's text under a name of its own (a card may not take a bundled hand's)."""
    return re.sub(r'^name = "([a-z0-9_]+)"', r'name = "\1_copy"', text, count=1, flags=re.MULTILINE)


def _write_card(tmp_path: Path, text: str, source: Path | None = None) -> Path:
    source = source or bundled_hands()["allegro"]
    card = tmp_path / "card.toml"
    mjcf = (source.parent / read_card(source).mjcf.name).resolve()
    card.write_text(_renamed(text).replace('mjcf = "hand.xml"', f'mjcf = "{mjcf}"'))
    return card


def test_a_card_may_not_take_a_bundled_hands_name(tmp_path):
    """Runs go to runs/<object>/<hand name>/: a copied card that kept the name would share the
    bundled hand's folders (and its report section) with a different hand."""
    source = bundled_hands()["allegro"]
    card = tmp_path / "card.toml"
    mjcf = (source.parent / read_card(source).mjcf.name).resolve()
    card.write_text(source.read_text().replace('mjcf = "hand.xml"', f'mjcf = "{mjcf}"'))
    with pytest.raises(HandCardError, match=r"card.toml: name 'allegro' is a bundled hand's; give the hand its own"):
        load_hand(card)
    assert load_hand(source).name == "allegro"  # the bundled card by its path is the bundled hand


def test_card_naming_a_missing_site_lists_the_sites(tmp_path):
    text = bundled_hands()["allegro"].read_text().replace('palm_site = "palm_centre"', 'palm_site = "palm_middle"')
    with pytest.raises(UnknownNameError) as err:
        load_hand(_write_card(tmp_path, text))
    message = str(err.value)
    assert "palm_middle" in message and "palm_centre" in message and "card.toml" in message


def test_card_naming_a_missing_body_lists_the_bodies(tmp_path):
    text = bundled_hands()["allegro"].read_text().replace('"ff_medial", "ff_distal"]', '"ff_middle", "ff_distal"]')
    with pytest.raises(UnknownNameError) as err:
        load_hand(_write_card(tmp_path, text))
    assert "ff_middle" in str(err.value) and "ff_medial" in str(err.value)


def test_card_missing_a_key_names_it(tmp_path):
    text = bundled_hands()["allegro"].read_text().replace('thumb_site = "thumb_contact"\n', "")
    with pytest.raises(HandCardError, match="thumb_site"):
        load_hand(_write_card(tmp_path, text))


def test_card_missing_a_closing_direction_names_the_dof(tmp_path):
    text = bundled_hands()["allegro"].read_text().replace("rfj2 = 1\n", "")
    with pytest.raises(HandCardError, match="rfj2"):
        load_hand(_write_card(tmp_path, text))


def test_card_with_wrong_eigengrasp_width_says_how_many_dofs(tmp_path):
    text = bundled_hands()["allegro"].read_text().replace("origin = [0.0, 0.2,", "origin = [0.2,")
    with pytest.raises(HandCardError, match="K = 16"):
        load_hand(_write_card(tmp_path, text))


def test_palm_under_a_jointless_body_or_with_its_own_joint_is_rerooted(tmp_path, caplog):
    """The bundled Allegro, its palm wrapped in a plain body or given a hinge, loads as before."""
    card, mjcf = tmp_path / "card.toml", tmp_path / "hand.xml"
    card.write_text(_renamed(bundled_hands()["allegro"].read_text()))
    xml = (bundled_hands()["allegro"].parent / "hand.xml").read_text()
    reference = load_hand("allegro")
    opening = '<body name="palm" childclass="allegro">'
    edits = {
        "forearm": xml.replace(opening, f'<body name="forearm" pos="0 0 0.2"><geom size="0.02"/>{opening}')
                      .replace("  </worldbody>", "  </body></worldbody>"),
        "wrist": xml.replace(opening, f'{opening}<joint name="wrist" range="-1 1"/>'),
    }
    for removed, text in edits.items():
        mjcf.write_text(text)
        with caplog.at_level(logging.INFO, logger="contactgrasp.hands"):
            hand = load_hand(card)
        assert (hand.model.nq, hand.model.nv, hand.model.nu) == (reference.model.nq, reference.model.nv,
                                                                 reference.model.nu)
        assert hand.joint_names == reference.joint_names
        assert hand.model.body_parentid[hand.palm_body_id] == 0
        assert removed in caplog.text and "re-rooted" in caplog.text
        caplog.clear()


# --------------------------------------------------------------------------- a palm nested like Shadow's


def _wrist_pose_as_written(mjcf: Path, values: dict[str, float]) -> tuple[np.ndarray, np.ndarray]:
    """Palm world position and quaternion of the nested MJCF, compiled as it is, at ``values``."""
    model = mujoco.MjModel.from_xml_path(str(mjcf))
    data = mujoco.MjData(model)
    for name, value in values.items():
        data.qpos[model.joint(name).qposadr[0]] = value
    mujoco.mj_kinematics(model, data)
    return data.body("palm").xpos.copy(), data.body("palm").xquat.copy()


@has_menagerie
def test_nested_palm_loses_the_forearm_the_wrist_and_what_refers_to_them(nested_card, caplog):
    with caplog.at_level(logging.INFO, logger="contactgrasp.hands"):
        hand = load_hand(nested_card)
    model = hand.model
    original = mujoco.MjModel.from_xml_path(str(MENAGERIE_XML))
    # 16 finger joints and the free palm: the two wrist hinges are gone.
    assert hand.num_dofs == 16 and (model.nq, model.nv) == (16 + 7, 16 + 6)
    assert model.body_parentid[hand.palm_body_id] == 0 and model.nbody == original.nbody
    names = {kind: {mujoco.mj_id2name(model, kind, i) for i in range(count)}
             for kind, count in [(mujoco.mjtObj.mjOBJ_BODY, model.nbody), (mujoco.mjtObj.mjOBJ_JOINT, model.njnt),
                                 (mujoco.mjtObj.mjOBJ_GEOM, model.ngeom), (mujoco.mjtObj.mjOBJ_SITE, model.nsite),
                                 (mujoco.mjtObj.mjOBJ_ACTUATOR, model.nu)]}
    assert not {"forearm", "wrist"} & names[mujoco.mjtObj.mjOBJ_BODY]
    assert not set(WRIST_VALUES) & names[mujoco.mjtObj.mjOBJ_JOINT]
    assert not {"forearm_shell", "wrist_knuckle"} & names[mujoco.mjtObj.mjOBJ_GEOM]
    assert "forearm_marker" not in names[mujoco.mjtObj.mjOBJ_SITE]
    assert model.ngeom == original.ngeom
    # Menagerie's own 16 servos and 5 excludes stay; everything on the wrist went.
    assert model.nu == original.nu == 16
    assert not {"wrist_flex_servo", "wrist_dev_servo", "tendon_motor"} & names[mujoco.mjtObj.mjOBJ_ACTUATOR]
    assert (model.ntendon, model.nsensor, model.neq) == (0, 0, 0)
    assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, "home") == -1
    assert model.nexclude == original.nexclude
    log = caplog.text
    for removed in ("forearm > wrist", "forearm_marker", "wrist_flex_servo", "wrist_dev_servo", "tendon_motor",
                    "wrist_ff_tendon", "wrist_angle", "forearm-palm", "(wrist_dev, wrist_flex)", "home"):
        assert removed in log, removed


@has_menagerie
def test_nested_palm_fingertips_are_where_the_original_hand_has_them(nested_card):
    nested, original = load_hand(nested_card), load_hand(FIXTURE_CARD)
    assert nested.joint_names == original.joint_names and nested.dof_names == original.dof_names
    np.testing.assert_array_equal(nested.dof_lower, original.dof_lower)
    rng = np.random.default_rng(5)
    for _ in range(5):
        quat = rng.normal(size=4)
        pos = rng.uniform(-0.3, 0.3, size=3)
        dofs = rng.uniform(original.dof_lower, original.dof_upper)
        a, b = _kinematics(nested, dofs, pos, quat), _kinematics(original, dofs, pos, quat)
        np.testing.assert_allclose(a.site_xpos[nested.fingertip_site_ids], b.site_xpos[original.fingertip_site_ids],
                                   rtol=0, atol=1e-9)
        np.testing.assert_allclose(a.site_xpos[nested.virtual_contact_site_ids],
                                   b.site_xpos[original.virtual_contact_site_ids], rtol=0, atol=1e-9)
        np.testing.assert_allclose(a.xpos[nested.palm_body_id], pos, rtol=0, atol=1e-12)


@has_menagerie
def test_nested_palm_starts_at_its_pose_for_the_wrist_values(nested_card):
    """qpos0 of palm_free is the palm's world pose in the MJCF at the card's wrist values
    (at the joints' references when the card gives none)."""
    mjcf = nested_card.parent / "hand.xml"
    at_reference = _nested_card(nested_card.parent, wrist=None, file_name="reference_card.toml")
    for values, card in [(WRIST_VALUES, nested_card), ({}, at_reference)]:
        hand = load_hand(card)
        start = hand.model.qpos0[hand.palm_qpos_adr : hand.palm_qpos_adr + 7]
        pos, quat = _wrist_pose_as_written(mjcf, values)
        np.testing.assert_allclose(start[:3], pos, rtol=0, atol=1e-9)
        np.testing.assert_allclose(abs(start[3:] @ quat), 1.0, rtol=0, atol=1e-9)
    moved, _ = _wrist_pose_as_written(mjcf, WRIST_VALUES)
    assert np.linalg.norm(moved - _wrist_pose_as_written(mjcf, {})[0]) > 1e-3  # the values matter


@has_menagerie
def test_nested_card_errors_name_what_exists(nested_card):
    folder = nested_card.parent / "errors"
    folder.mkdir(exist_ok=True)
    shutil.copy(nested_card.parent / "hand.xml", folder / "hand.xml")
    shutil.copytree(nested_card.parent / "assets", folder / "assets", dirs_exist_ok=True)
    # A finger body the MJCF lacks: the bodies are listed.
    card = _nested_card(folder, replace=('"ff_medial", "ff_distal"', '"ff_middle", "ff_distal"'))
    with pytest.raises(UnknownNameError) as err:
        load_hand(card)
    assert "ff_middle" in str(err.value) and "ff_medial" in str(err.value) and "card.toml" in str(err.value)
    # A palm body the MJCF lacks: the bodies, the forearm among them, are listed.
    card = _nested_card(folder, replace=('palm_body = "palm"', 'palm_body = "hand"'))
    with pytest.raises(UnknownNameError, match="'hand'.*forearm.*palm"):
        load_hand(card)
    # A wrist value for a joint that is not a wrist joint, or outside the range.
    with pytest.raises(UnknownNameError, match="wrist joint 'ffj0'.*wrist_dev, wrist_flex"):
        load_hand(_nested_card(folder, wrist={"ffj0": 0.1}))
    with pytest.raises(HandCardError, match=r"wrist.wrist_flex = 2.0 is outside the joint range"):
        load_hand(_nested_card(folder, wrist={"wrist_flex": 2.0}))
    with pytest.raises(HandCardError, match="wrist.wrist_flex = 'up' is not a finite number"):
        load_hand(_nested_card(folder, wrist={"wrist_flex": '"up"'}))


def test_wrist_values_for_a_palm_without_wrist_joints_are_refused(tmp_path):
    text = bundled_hands()["allegro"].read_text() + "\n[wrist]\nffj0 = 0.1\n"
    with pytest.raises(UnknownNameError, match=r"wrist joint 'ffj0'.*available: \(none\)"):
        load_hand(_write_card(tmp_path, text))


def test_dof_driven_by_a_motor_instead_of_a_servo_is_refused(tmp_path):
    card, mjcf = tmp_path / "card.toml", tmp_path / "hand.xml"
    card.write_text(_renamed(bundled_hands()["allegro"].read_text()))
    xml = (bundled_hands()["allegro"].parent / "hand.xml").read_text()
    mjcf.write_text(xml.replace('<position name="ffa0" joint="ffj0" class="allegro"/>', '<motor name="ffa0" joint="ffj0"/>'))
    with pytest.raises(HandCardError, match="'ffj0' is driven by actuator 'ffa0'.*not a position servo"):
        load_hand(card)


def test_card_gain_for_an_unknown_dof_lists_the_dofs(tmp_path):
    text = bundled_hands()["barrett"].read_text().replace("f3_proximal = 5.0 }", "f4_proximal = 5.0 }")
    with pytest.raises(UnknownNameError) as err:
        load_hand(_write_card(tmp_path, text, bundled_hands()["barrett"]))
    assert "f4_proximal" in str(err.value) and "f3_proximal" in str(err.value)


def test_card_coupling_a_joint_twice_is_refused(tmp_path):
    text = bundled_hands()["barrett"].read_text().replace('joint = "f2_distal"', 'joint = "f1_distal"')
    with pytest.raises(HandCardError, match="'f1_distal' is coupled twice"):
        load_hand(_write_card(tmp_path, text, bundled_hands()["barrett"]))


def test_unknown_hand_name_lists_the_bundled_hands():
    with pytest.raises(UnknownNameError) as err:
        load_hand("shadow")
    assert "shadow" in str(err.value) and "allegro" in str(err.value)


def test_missing_card_file_is_a_card_error(tmp_path):
    with pytest.raises(HandCardError, match="not found"):
        load_hand(tmp_path / "nope" / "card.toml")


def test_list_hands_reports_every_bundled_hand_and_extra_cards():
    extra = [FIXTURE_CARD] if MENAGERIE_XML.is_file() else []
    infos = list_hands(extra)
    names = [i.name for i in infos]
    assert names[: len(HAND_NAMES)] == HAND_NAMES
    for info in infos:
        if info.bundled:
            assert (info.dofs, info.joints) == EXPECTED_DOFS[info.name]
        assert info.source
        json.dumps(info.to_dict())
    if extra:
        assert names[-1] == "menagerie_allegro" and not infos[-1].bundled


def test_hands_command_lists_the_outside_card_as_json(capsys):
    from pipeline.cli import main

    extra = [str(FIXTURE_CARD)] if MENAGERIE_XML.is_file() else []
    assert main(["hands", "--json", *sum((["--card", c] for c in extra), [])]) == 0
    listed = {entry["name"]: entry for entry in json.loads(capsys.readouterr().out)}
    assert (listed["barrett"]["dofs"], listed["barrett"]["joints"], listed["barrett"]["couplings"]) == (4, 8, 4)
    if extra:
        assert listed["menagerie_allegro"]["dofs"] == 16 and not listed["menagerie_allegro"]["bundled"]


# --------------------------------------------------------------------------- the outside hand end to end


@pytest.mark.slow
@has_menagerie
def test_menagerie_hand_runs_the_whole_pipeline(tmp_path, capsys):
    """`contactgrasp run mug --hand <Menagerie card>`: every stage, down to the shake test;
    then `report` keeps the hand without being told its card, and its grasp file is a demo."""
    import importlib.util

    from pipeline.cli import main

    if importlib.util.find_spec("pipeline.contact") is None:
        pytest.skip("pipeline.contact is not in the tree yet")
    runs = tmp_path / "runs"
    small = ["sample.n_approach_points=4", "sample.graspit_steps=300", "sample.graspit_start_step=200",
             "sample.n_steps=20", "contact.n_points=512", "optimize.max_iterations=5", "rank.top_k=2"]
    code = main(["run", "mug", "--hand", str(FIXTURE_CARD), "--intent", "use", "--runs-dir", str(runs),
                 "--no-report", "--set", *small])
    assert code == 0, capsys.readouterr().err
    stage_dir = runs / "mug" / "menagerie_allegro"
    from pipeline.grasps import GraspSet

    optimized = GraspSet.load(stage_dir / "use" / "optimize" / "grasps.npz")
    assert optimized.joints.shape[1] == 16 and len(optimized) > 0
    summary = (stage_dir / "use" / "shake" / "summary.csv").read_text().strip().splitlines()
    assert len(summary) == 1 + 2  # header + one row per top-2 grasp, tested in physics

    # The report, rebuilt without naming the card, still shows the card hand's runs.
    code = main(["report", "mug", "--runs-dir", str(runs), "--reports-dir", str(tmp_path / "reports"),
                 "--set", "report.top_k=1"])
    assert code == 0, capsys.readouterr().err
    assert 'id="menagerie_allegro-use"' in (tmp_path / "reports" / "mug" / "index.html").read_text()

    # Its top grasp file, moved anywhere, is a demonstration: the record names its card,
    # which the hand's name alone would not find.
    record = json.loads((stage_dir / "use" / "rank" / "top" / "grasp_000.json").read_text())
    assert Path(record["hand_card"]) == FIXTURE_CARD.resolve()
    demo = tmp_path / "elsewhere" / "demo.json"
    demo.parent.mkdir()
    demo.write_text(json.dumps(record))
    code = main(["contact", "mug", "--intent", "demo", "--demo", str(demo), "--runs-dir", str(runs),
                 "--set", "contact.n_points=512"])
    assert code == 0, capsys.readouterr().err
    from pipeline.contact import ContactMap

    demo_map = ContactMap.load(runs / "mug" / "contact" / "demo" / "contact_map.npz")
    assert demo_map.attractive.any() and "menagerie_allegro" in demo_map.source
    del record["hand_card"]
    demo.write_text(json.dumps(record))
    capsys.readouterr()
    code = main(["contact", "mug", "--intent", "demo2", "--demo", str(demo), "--runs-dir", str(runs)])
    err = capsys.readouterr().err
    assert code == 2 and "unknown hand 'menagerie_allegro'" in err and '"hand_card"' in err, err


@has_menagerie
def test_nested_hand_samples_the_grasps_of_the_original(nested_card, tmp_path, capsys):
    """`contactgrasp sample` on the re-rooted hand gives the original Menagerie hand's grasps."""
    from pipeline.cli import main
    from pipeline.grasps import GraspSet

    runs = tmp_path / "runs"
    small = Path(__file__).parent / "fixtures" / "small_run.toml"
    sampled = {}
    for card in (nested_card, FIXTURE_CARD):
        code = main(["sample", "cell_phone", "--hand", str(card), "--runs-dir", str(runs), "--params", str(small)])
        assert code == 0, capsys.readouterr().err
        name = read_card(card).name
        sampled[name] = GraspSet.load(runs / "cell_phone" / name / "sample" / "grasps.npz")
    nested, original = sampled[NESTED], sampled["menagerie_allegro"]
    assert len(nested) == len(original) > 0 and nested.joints.shape[1] == 16
    np.testing.assert_allclose(nested.joints, original.joints, rtol=0, atol=1e-6)
    np.testing.assert_allclose(nested.palm_pos, original.palm_pos, rtol=0, atol=1e-6)
