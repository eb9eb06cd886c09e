"""Grasp exports that other tools read: JSON per grasp, DexGraspNet-style .npy, MJCF keyframes.

- JSON: the shared grasp record (:meth:`pipeline.grasps.GraspSet.record`) plus rank and
  grasp id: hand, palm position + quaternion (w-first) in the object frame, joints by name.
- ``.npy``: one file per object x hand in DexGraspNet's layout: per grasp a ``qpos``
  mapping joint name -> value with the palm pose as ``WRJTx/y/z`` (metres) and
  ``WRJRx/y/z`` (static-axes x-y-z Euler angles, radians, DexGraspNet's ``sxyz``), and a
  ``scale``. DexGraspNet pickles a list of dicts; here it is a structured numpy array
  with the same field names, so ``np.load(path)`` reads it without pickle and
  ``grasps[i]["qpos"]["WRJTx"]`` works as in DexGraspNet. The exact quaternion is kept
  as ``palm_quat`` beside the Euler angles.
- MJCF: the hand + object scene (:mod:`pipeline.scene`) with one keyframe per grasp
  (``<intent>_rank01`` ...), meshes copied next to it, so ``python -m mujoco.viewer
  --mjcf scene.xml`` opens it and the keyframe list steps through the grasps.
"""

from __future__ import annotations

import hashlib
import shutil
from xml.etree import ElementTree
from pathlib import Path
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from pipeline import scene
from pipeline.errors import InputError
from pipeline.grasps import GraspSet, write_grasp_json
from pipeline.io import atomic_path, write_text

if TYPE_CHECKING:
    from pipeline.hands import Hand
    from pipeline.objects import PreparedObject

TRANSLATION_NAMES = ("WRJTx", "WRJTy", "WRJTz")
ROTATION_NAMES = ("WRJRx", "WRJRy", "WRJRz")
SCORE_FIELDS = ("residual", "l_grasp", "contact_energy", "contact_energy_rank", "penetration_mm")
"""Scores copied into the .npy rows (NaN where a set lacks one)."""


# --------------------------------------------------------------------------- rotations


def quat_to_euler_sxyz(quat: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4), w first -> static-axes x, y, z Euler angles (..., 3), radians.

    R = Rz(c) @ Ry(b) @ Rx(a) for the returned (a, b, c), as transforms3d's ``sxyz``.
    """
    from scipy.spatial.transform import Rotation

    quat = np.asarray(quat, dtype=float)
    xyzw = np.concatenate([quat[..., 1:], quat[..., :1]], axis=-1).reshape(-1, 4)
    return Rotation.from_quat(xyzw).as_euler("xyz").reshape(quat.shape[:-1] + (3,))


def euler_sxyz_to_quat(euler: np.ndarray) -> np.ndarray:
    """Inverse of :func:`quat_to_euler_sxyz`: (..., 3) -> (..., 4) w-first, w >= 0."""
    from scipy.spatial.transform import Rotation

    euler = np.asarray(euler, dtype=float)
    xyzw = Rotation.from_euler("xyz", euler.reshape(-1, 3)).as_quat()
    wxyz = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1)
    wxyz *= np.where(wxyz[:, :1] < 0, -1.0, 1.0)
    return wxyz.reshape(euler.shape[:-1] + (4,))


# --------------------------------------------------------------------------- JSON


def export_grasp_json(grasps: GraspSet, index: int, path: Path, rank: int | None = None,
                      hand_card: Path | None = None) -> None:
    """Writes grasp ``index`` of ``grasps`` as one JSON record (atomic).

    The record is :meth:`GraspSet.record` (with ``hand_card``, see there) plus ``rank``
    (1 = best) and ``grasp_id`` (row in D) when known.
    """
    record = grasps.record(index, hand_card)
    if rank is not None:
        record["rank"] = int(rank)
    if "grasp_id" in grasps.extra:
        record["grasp_id"] = int(grasps.extra["grasp_id"][index])
    write_grasp_json(path, record)


# --------------------------------------------------------------------------- DexGraspNet


def dexgraspnet_dtype(joint_names: list[str]) -> np.dtype:
    """The structured dtype of one exported grasp for a hand with these joints."""
    clash = set(joint_names) & set(TRANSLATION_NAMES + ROTATION_NAMES)
    if clash:
        raise InputError(f"hand joints {sorted(clash)} clash with DexGraspNet's palm names; rename them")
    qpos = np.dtype([(name, "f8") for name in (*TRANSLATION_NAMES, *ROTATION_NAMES, *joint_names)])
    return np.dtype([
        ("qpos", qpos), ("scale", "f8"), ("palm_quat", "f8", (4,)),
        ("hand", "U64"), ("object", "U64"), ("intent", "U64"), ("rank", "i4"), ("grasp_id", "i8"),
        *[(name, "f8") for name in SCORE_FIELDS],
    ])


def dexgraspnet_array(sets: list[GraspSet], scale: float = 1.0) -> np.ndarray:
    """Grasp sets of one object x hand (e.g. one per intent) as one structured array.

    Args:
        sets: sets of the same hand, each sorted best first (rank = row + 1).
        scale: DexGraspNet's object scale; 1.0 because grasps here are in the prepared
            object's own metric frame.

    Returns:
        (sum of lengths,) structured array of :func:`dexgraspnet_dtype`.
    """
    if not sets:
        raise InputError("no grasp sets to export")
    joint_names = list(sets[0].joint_names)
    for s in sets[1:]:
        if list(s.joint_names) != joint_names or s.hand != sets[0].hand:
            raise InputError(f"grasp sets of hands {sets[0].hand} and {s.hand} cannot share one .npy; "
                             "export each hand separately")
    rows = np.zeros(sum(len(s) for s in sets), dtype=dexgraspnet_dtype(joint_names))
    start = 0
    for s in sets:
        block = rows[start:start + len(s)]
        euler = quat_to_euler_sxyz(s.palm_quat)
        for k, name in enumerate(TRANSLATION_NAMES):
            block["qpos"][name] = s.palm_pos[:, k]
        for k, name in enumerate(ROTATION_NAMES):
            block["qpos"][name] = euler[:, k]
        for j, name in enumerate(joint_names):
            block["qpos"][name] = s.joints[:, j]
        block["scale"] = scale
        block["palm_quat"] = s.palm_quat
        block["hand"], block["object"], block["intent"] = s.hand, s.object, s.intent
        block["rank"] = np.arange(1, len(s) + 1)
        block["grasp_id"] = s.extra.get("grasp_id", np.arange(len(s)))
        for name in SCORE_FIELDS:
            block[name] = s.scores.get(name, np.full(len(s), np.nan))
        start += len(s)
    return rows


def save_dexgraspnet_npy(path: Path, sets: list[GraspSet], scale: float = 1.0) -> None:
    """Writes :func:`dexgraspnet_array` of ``sets`` to ``path`` (atomic, no pickle)."""
    rows = dexgraspnet_array(sets, scale)
    with atomic_path(path, suffix=".npy") as tmp:
        np.save(tmp, rows, allow_pickle=False)


def load_dexgraspnet_npy(path: Path) -> dict[str, GraspSet]:
    """Reads an exported .npy back into one GraspSet per intent (rank order kept).

    The palm orientation comes from ``palm_quat``; :func:`euler_sxyz_to_quat` of the
    ``WRJR*`` angles gives the same rotation.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(f"grasp export {path} does not exist")
    rows = np.load(path, allow_pickle=False)
    if rows.dtype.names is None or "qpos" not in rows.dtype.names:
        raise InputError(f"{path} is not a grasp export (no 'qpos' field); write it with save_dexgraspnet_npy")
    palm_names = set(TRANSLATION_NAMES + ROTATION_NAMES)
    joint_names = [n for n in rows.dtype["qpos"].names if n not in palm_names]
    sets = {}
    for intent in dict.fromkeys(rows["intent"].tolist()):
        block = rows[rows["intent"] == intent]
        joints = np.stack([block["qpos"][n] for n in joint_names], axis=1)
        sets[intent] = GraspSet(
            hand=str(block["hand"][0]), object=str(block["object"][0]), intent=intent,
            joint_names=joint_names, dof_names=joint_names,
            palm_pos=np.stack([block["qpos"][n] for n in TRANSLATION_NAMES], axis=1),
            palm_quat=block["palm_quat"], joints=joints, dofs=joints,
            scores={n: block[n].astype(float) for n in SCORE_FIELDS},
            extra={"grasp_id": block["grasp_id"].astype(int)})
    return sets


# --------------------------------------------------------------------------- MJCF


def keyframe_name(intent: str, rank: int) -> str:
    """Keyframe name of the grasp ranked ``rank`` (1 = best) for ``intent``."""
    return f"{intent or 'grasp'}_rank{rank:02d}"


def keyframe_scene_spec(hand: "Hand", obj: "PreparedObject", sets: list[GraspSet]) -> mujoco.MjSpec:
    """The hand + object scene with one keyframe per grasp of ``sets`` (rank order).

    Each keyframe sets the hand's qpos to the grasp and the position actuators' ctrl to
    the grasp's joint values, so pressing play holds the pose. Gravity is off: the palm
    joint is free and this scene is for looking, not for the shake test.
    """
    spec = scene.grasp_scene_spec(hand, obj)
    spec.option.gravity = [0.0, 0.0, 0.0]
    model = scene.compile_spec(spec, f"{hand.name} + {obj.name} keyframe")
    index = scene.hand_qpos_index(model, hand)
    joint_actuators = np.flatnonzero(model.actuator_trntype == mujoco.mjtTrn.mjTRN_JOINT)
    for s in sets:
        hand_qpos = hand.qpos(s.palm_pos, s.palm_quat, s.joints)
        for i in range(len(s)):
            qpos = model.qpos0.copy()
            qpos[index] = hand_qpos[i]
            ctrl = np.zeros(model.nu)
            targets = model.jnt_qposadr[model.actuator_trnid[joint_actuators, 0]]
            ctrl[joint_actuators] = qpos[targets]
            limited = model.actuator_ctrllimited.astype(bool)
            ctrl[limited] = np.clip(ctrl[limited], *model.actuator_ctrlrange[limited].T)
            spec.add_key(name=keyframe_name(s.intent, i + 1), qpos=qpos.tolist(), ctrl=ctrl.tolist())
    return spec


def write_keyframe_scene(path: Path, hand: "Hand", obj: "PreparedObject", sets: list[GraspSet],
                         asset_dir: str = "assets") -> Path:
    """Writes the keyframe scene to ``path`` with every mesh copied under ``asset_dir``.

    Args:
        path: the scene.xml to write (its folder receives ``asset_dir``).
        hand, obj: the hand and prepared object of the grasps.
        sets: grasp sets (e.g. one per intent), each sorted best first.
        asset_dir: folder for the meshes, relative to ``path``'s folder.

    Returns:
        ``path``.
    """
    path = Path(path)
    spec = keyframe_scene_spec(hand, obj, sets)
    target = path.parent / asset_dir
    target.mkdir(parents=True, exist_ok=True)
    relative = {}
    for asset in [*spec.meshes, *spec.textures]:
        if not asset.file:
            continue
        source = Path(asset.file)
        # The content hash in the name keeps same-named files of hand and object apart.
        digest = hashlib.sha256(source.read_bytes()).hexdigest()[:10]
        name = f"{source.stem}-{digest}{source.suffix}"
        if not (target / name).exists():
            with atomic_path(target / name) as tmp:
                shutil.copyfile(source, tmp)
        asset.file = str((target / name).resolve())
        relative[asset.file] = f"{asset_dir}/{name}"
    # to_xml compiles the spec, so the files must resolve (absolute) while it runs; the
    # written scene names them relative to its own folder instead.
    root = ElementTree.fromstring(spec.to_xml())
    for element in root.iter():
        if element.tag in ("mesh", "texture") and element.get("file") in relative:
            element.set("file", relative[element.get("file")])
    # to_xml prints 6 significant digits; keyframes are the grasps themselves, so they are
    # written again at full double precision.
    keys = {k.name: k for k in spec.keys}
    for element in root.iter("key"):
        key = keys[element.get("name")]
        for field in ("qpos", "ctrl"):
            values = np.asarray(getattr(key, field), dtype=float)
            if values.size:
                element.set(field, " ".join(repr(float(v)) for v in values))
    compiler = root.find("compiler")
    if compiler is not None:
        for key in ("meshdir", "texturedir", "assetdir"):
            compiler.attrib.pop(key, None)
    ElementTree.indent(root)
    write_text(path, ElementTree.tostring(root, encoding="unicode") + "\n")
    return path
