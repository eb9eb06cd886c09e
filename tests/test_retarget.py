"""Kinematic retargeting (the paper's Human - Allegro baseline): chains, fits, recovery."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.grasps import GraspSet
from pipeline.hands import load_hand
from pipeline.retarget import finger_chain, finger_roles, resample_polyline, retarget_grasp, rigid_fit
from shared_data import MENAGERIE_ALLEGRO_XML, SHARED_DATA

MENAGERIE_CARD = Path(__file__).parent / "fixtures" / "menagerie_allegro" / "card.toml"
has_menagerie = pytest.mark.skipif(not MENAGERIE_ALLEGRO_XML.is_file(), reason="Menagerie Allegro not present")


@pytest.fixture(scope="module")
def allegro():
    return load_hand("allegro")


def _grasp(hand, rng) -> GraspSet:
    dofs = rng.uniform(hand.dof_lower, hand.dof_upper)
    quat = rng.normal(size=4)
    return GraspSet(
        hand=hand.name, object="mug", intent="use", joint_names=hand.joint_names,
        dof_names=hand.dof_names, palm_pos=[rng.normal(scale=0.1, size=3)],
        palm_quat=[quat / np.linalg.norm(quat)], joints=[hand.joints_from_dofs(dofs)], dofs=[dofs])


def test_resample_polyline_spaces_points_evenly_by_arc_length():
    nodes = np.array([[0.0, 0, 0], [0.03, 0, 0], [0.03, 0.01, 0]])  # 4 cm long, one corner
    points = resample_polyline(nodes, 50)
    assert points.shape == (50, 3)
    np.testing.assert_allclose(points[0], nodes[0])
    np.testing.assert_allclose(points[-1], nodes[-1])
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    # Every step is 4 cm / 49 except the one that cuts the corner (shorter).
    assert np.sum(np.abs(steps - 0.04 / 49) > 1e-9) <= 1
    assert steps.max() == pytest.approx(0.04 / 49)


def test_rigid_fit_recovers_a_rotation_and_translation():
    rng = np.random.default_rng(0)
    source = rng.normal(size=(6, 3))
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    angle = 0.8
    skew = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rotation = np.eye(3) + np.sin(angle) * skew + (1 - np.cos(angle)) * skew @ skew
    target = source @ rotation.T + np.array([0.1, -0.2, 0.3])
    fitted_rotation, fitted_translation = rigid_fit(source, target)
    np.testing.assert_allclose(fitted_rotation, rotation, atol=1e-10)
    np.testing.assert_allclose(fitted_translation, [0.1, -0.2, 0.3], atol=1e-10)


def test_allegro_fingers_take_the_four_roles(allegro):
    assert finger_roles(allegro) == {"index": "ff", "middle": "mf", "ring": "rf", "thumb": "th"}
    chain = finger_chain(allegro, "ff")
    assert [allegro.dof_names[c] for c in chain.dof_columns] == ["ffj0", "ffj1", "ffj2", "ffj3"]


def test_retargeting_a_hand_onto_itself_recovers_the_grasp(allegro):
    grasp = _grasp(allegro, np.random.default_rng(4))
    mapped = retarget_grasp(allegro, grasp, 0, allegro, n_points=50)
    assert max(mapped.chain_rms_m.values()) < 1e-4
    np.testing.assert_allclose(mapped.grasp.palm_pos, grasp.palm_pos, atol=1e-9)
    # q and -q are the same rotation.
    assert abs(float(mapped.grasp.palm_quat[0] @ grasp.palm_quat[0])) == pytest.approx(1.0, abs=1e-9)
    np.testing.assert_allclose(mapped.grasp.joints, grasp.joints, atol=0.01)


@has_menagerie
def test_retargeting_onto_another_model_of_the_same_kinematics_matches_the_chains(allegro):
    """Our Allegro MJCF onto Menagerie's (other bodies, other tip sites, same kinematics)."""
    menagerie = load_hand(MENAGERIE_CARD)
    grasp = _grasp(allegro, np.random.default_rng(7))
    mapped = retarget_grasp(allegro, grasp, 0, menagerie)
    assert mapped.grasp.hand == "menagerie_allegro"
    assert set(mapped.roles) == {"thumb", "index", "middle", "ring"}
    assert max(mapped.chain_rms_m.values()) < 1e-3  # metres
    assert np.all(mapped.grasp.joints >= menagerie.joint_lower - 1e-9)
    assert np.all(mapped.grasp.joints <= menagerie.joint_upper + 1e-9)


@has_menagerie
def test_hands_without_shared_finger_roles_are_refused(allegro, tmp_path):
    card = MENAGERIE_CARD.read_text()
    for old, new in (("ff =", "f1 ="), ("mf =", "f2 ="), ("rf =", "f3 ="), ("th =", "f4 =")):
        card = card.replace(old, new)
    renamed = tmp_path / "card.toml"
    renamed.write_text(card.replace("../../../../shared", str(SHARED_DATA.parent)))
    other = load_hand(renamed)
    with pytest.raises(InputError, match=r"shared role.*f1, f2, f3, f4"):
        retarget_grasp(allegro, _grasp(allegro, np.random.default_rng(0)), 0, other)


def test_human_to_allegro_drops_the_pinky_and_follows_the_human_fingers(allegro):
    """The paper's Human - Allegro baseline: four chains matched, the pinky left out."""
    human = load_hand("human20")
    rng = np.random.default_rng(2)
    dofs = np.clip(human.eigengrasp_origin + 0.3 * rng.uniform(-1, 1, human.num_dofs),
                   human.dof_lower, human.dof_upper)
    grasp = GraspSet(hand=human.name, object="mug", intent="use", joint_names=human.joint_names,
                     dof_names=human.dof_names, palm_pos=[[0.0, 0.05, 0.1]], palm_quat=[[1.0, 0, 0, 0]],
                     joints=[human.joints_from_dofs(dofs)], dofs=[dofs])
    mapped = retarget_grasp(human, grasp, 0, allegro)
    assert mapped.roles == {"thumb": ("thumb", "th"), "index": ("index", "ff"),
                            "middle": ("middle", "mf"), "ring": ("ring", "rf")}
    # The Allegro is about 1.5 times a human hand, so chains cannot coincide; within 3 cm RMS
    # they follow the same fingers (a finger in the wrong place is off by 5 cm and more).
    assert max(mapped.chain_rms_m.values()) < 0.03
    assert np.all(mapped.grasp.joints >= allegro.joint_lower - 1e-9)
    assert np.all(mapped.grasp.joints <= allegro.joint_upper + 1e-9)
    one_round = retarget_grasp(human, grasp, 0, allegro, rounds=1)
    assert np.mean(list(mapped.chain_rms_m.values())) <= np.mean(list(one_round.chain_rms_m.values())) + 1e-6
