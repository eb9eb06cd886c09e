"""Exports read back: the MJCF keyframe scene, the DexGraspNet-layout .npy and the JSON."""

from __future__ import annotations


import mujoco
import numpy as np
import pytest

from pipeline import export
from pipeline.errors import InputError
from pipeline.grasps import GraspSet, read_grasp_json
from pipeline.params import PrepareParams
from shared_data import CONTACTDB_MESHES

MESH = CONTACTDB_MESHES / "torus_medium.stl"


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    if not MESH.exists():
        pytest.skip(f"ContactDB mesh {MESH} is absent")
    from pipeline.objects import PreparedObject, prepare_object

    out = tmp_path_factory.mktemp("runs") / "torus" / "prepare"
    prepare_object(MESH, "torus", out, PrepareParams())
    return PreparedObject.load(out)


def random_grasps(hand, intent: str, count: int, seed: int) -> GraspSet:
    """Grasps with every joint inside its limits and arbitrary palm poses near the object."""
    rng = np.random.default_rng(seed)
    dofs = rng.uniform(hand.dof_lower, hand.dof_upper, size=(count, hand.num_dofs))
    quat = rng.normal(size=(count, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    quat *= np.sign(quat[:, :1])
    return GraspSet(hand=hand.name, object="torus", intent=intent, joint_names=list(hand.joint_names),
                    dof_names=list(hand.dof_names), palm_pos=rng.normal(scale=0.08, size=(count, 3)),
                    palm_quat=quat, joints=hand.joints_from_dofs(dofs), dofs=dofs,
                    scores={"residual": np.sort(rng.random(count)), "l_grasp": rng.random(count),
                            "contact_energy": rng.random(count), "contact_energy_rank": rng.permutation(count) + 1.0,
                            "penetration_mm": rng.random(count)},
                    extra={"grasp_id": rng.permutation(100)[:count]})


@pytest.mark.parametrize("hand_name", ["allegro", "barrett"])
def test_keyframe_scene_and_npy_give_back_the_grasps(tmp_path, prepared, hand_name):
    from pipeline.hands import load_hand

    hand = load_hand(hand_name)
    sets = [random_grasps(hand, "use", 4, 0), random_grasps(hand, "handoff", 3, 1)]

    scene_path = export.write_keyframe_scene(tmp_path / "exports" / "scene.xml", hand, prepared, sets)
    npy_path = tmp_path / "exports" / f"torus_{hand_name}.npy"
    export.save_dexgraspnet_npy(npy_path, sets)

    # The scene loads from its own folder (assets copied beside it) and has one key per grasp.
    model = mujoco.MjModel.from_xml_path(str(scene_path))
    names = [model.key(k).name for k in range(model.nkey)]
    assert names == [export.keyframe_name(s.intent, i + 1) for s in sets for i in range(len(s))]
    data = mujoco.MjData(model)
    hand_data = mujoco.MjData(hand.model)
    palm = model.body(hand.palm_body).id
    for s in sets:
        for i in range(len(s)):
            mujoco.mj_resetDataKeyframe(model, data, model.key(export.keyframe_name(s.intent, i + 1)).id)
            mujoco.mj_kinematics(model, data)
            for j, joint in enumerate(s.joint_names):
                assert data.qpos[model.joint(joint).qposadr[0]] == pytest.approx(s.joints[i, j], abs=1e-9)
            # The palm sits where the grasp puts it, object frame = world frame.
            np.testing.assert_allclose(data.xpos[palm], s.palm_pos[i], atol=1e-9)
            np.testing.assert_allclose(np.abs(data.xquat[palm] @ s.palm_quat[i]), 1.0, atol=1e-9)
            # Fingertips agree with the hand model posed by the same grasp.
            hand_data.qpos[:] = hand.qpos(s.palm_pos[i], s.palm_quat[i], s.joints[i])
            mujoco.mj_kinematics(hand.model, hand_data)
            for site in hand.fingertip_site_ids:
                name = hand.model.site(site).name
                np.testing.assert_allclose(data.site_xpos[model.site(name).id], hand_data.site_xpos[site], atol=1e-9)
    np.testing.assert_allclose(data.xpos[model.body("object/object").id], 0.0, atol=1e-12)
    assert model.ngeom > hand.model.ngeom, "the object's geoms are in the scene"

    # The .npy loads without pickle, in DexGraspNet's qpos-by-name layout.
    rows = np.load(npy_path, allow_pickle=False)
    assert len(rows) == 7
    assert rows[0]["qpos"]["WRJTx"] == pytest.approx(sets[0].palm_pos[0, 0])
    assert rows[0]["qpos"][hand.joint_names[0]] == pytest.approx(sets[0].joints[0, 0])
    euler = np.stack([rows["qpos"][n] for n in export.ROTATION_NAMES], axis=1)
    quat = export.euler_sxyz_to_quat(euler)
    both = np.concatenate([s.palm_quat for s in sets])
    np.testing.assert_allclose(np.abs(np.sum(quat * both, axis=1)), 1.0, atol=1e-9)
    back = export.load_dexgraspnet_npy(npy_path)
    for s in sets:
        got = back[s.intent]
        np.testing.assert_array_equal(got.joints, s.joints)
        np.testing.assert_array_equal(got.palm_pos, s.palm_pos)
        np.testing.assert_array_equal(got.palm_quat, s.palm_quat)
        np.testing.assert_array_equal(got.extra["grasp_id"], s.extra["grasp_id"])
        np.testing.assert_array_equal(got.scores["residual"], s.scores["residual"])


def test_euler_matches_static_xyz_rotations():
    a, b, c = 0.3, -0.7, 1.1
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    rz = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, (rz @ ry @ rx).reshape(-1))
    np.testing.assert_allclose(export.quat_to_euler_sxyz(quat), [a, b, c], atol=1e-12)
    np.testing.assert_allclose(np.abs(export.euler_sxyz_to_quat(np.array([a, b, c])) @ quat), 1.0, atol=1e-12)


def test_json_export_round_trip(tmp_path):
    from pipeline.hands import load_hand

    hand = load_hand("allegro")
    grasps = random_grasps(hand, "use", 3, 2)
    for i in range(3):
        export.export_grasp_json(grasps, i, tmp_path / f"grasp_{i:03d}.json", rank=i + 1)
    records = [read_grasp_json(tmp_path / f"grasp_{i:03d}.json") for i in range(3)]
    assert [r["rank"] for r in records] == [1, 2, 3]
    assert records[0]["grasp_id"] == int(grasps.extra["grasp_id"][0])
    assert set(records[0]["joints"]) == set(hand.joint_names)
    back = GraspSet.from_records(records)
    np.testing.assert_array_equal(back.joints, grasps.joints)
    np.testing.assert_array_equal(back.palm_quat, grasps.palm_quat)


def test_mixed_hands_and_foreign_files_are_refused(tmp_path):
    from pipeline.hands import load_hand

    allegro, barrett = load_hand("allegro"), load_hand("barrett")
    with pytest.raises(InputError, match="export each hand separately"):
        export.dexgraspnet_array([random_grasps(allegro, "use", 2, 0), random_grasps(barrett, "use", 2, 0)])
    foreign = tmp_path / "plain.npy"
    np.save(foreign, np.zeros(3))
    with pytest.raises(InputError, match="not a grasp export"):
        export.load_dexgraspnet_npy(foreign)
    with pytest.raises(InputError, match="does not exist"):
        export.load_dexgraspnet_npy(tmp_path / "missing.npy")
