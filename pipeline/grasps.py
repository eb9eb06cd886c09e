"""A set of grasps as arrays, the one record every stage and export shares.

Object frame = the prepared mesh's frame; metres; quaternions w-first (MuJoCo order).
A single grasp as JSON::

    {"hand": "allegro", "object": "mug", "intent": "use",
     "palm": {"pos": [x, y, z], "quat": [w, x, y, z]},
     "joints": {"ffj0": 0.1, ...},
     "dofs": {...},
     "scores": {"residual": 0.0, "l_grasp": 0.0, "contact_energy": 0.0}}

A hand that is not bundled (loaded from a card) adds ``"hand_card": "/abs/path/card.toml"``.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import InputError
from pipeline.io import load_npz, read_json, save_npz, write_json


@dataclasses.dataclass
class GraspSet:
    """M grasps of one hand on one object.

    Attributes:
        hand: hand name (as in ``contactgrasp hands``).
        object: object name.
        intent: intent name, or "" for contact-agnostic grasps (sample).
        joint_names: names of the hand's articulation joints, length J.
        dof_names: names of the independent DOFs, length K (== joint_names if uncoupled).
        palm_pos: (M, 3) palm body position in the object frame, metres.
        palm_quat: (M, 4) palm body orientation, w-first.
        joints: (M, J) joint values, radians (or metres for slides).
        dofs: (M, K) independent DOF values.
        scores: name -> (M,) float arrays (contact_energy, residual, l_grasp, ...).
        extra: name -> (M, ...) arrays (seed_point, seed_theta, seed_distance, ...).
    """

    hand: str
    object: str
    intent: str
    joint_names: list[str]
    dof_names: list[str]
    palm_pos: np.ndarray
    palm_quat: np.ndarray
    joints: np.ndarray
    dofs: np.ndarray
    scores: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    extra: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        m = len(self.palm_pos)
        self.palm_pos = np.asarray(self.palm_pos, dtype=float).reshape(m, 3)
        self.palm_quat = np.asarray(self.palm_quat, dtype=float).reshape(m, 4)
        self.joints = np.asarray(self.joints, dtype=float).reshape(m, len(self.joint_names))
        self.dofs = np.asarray(self.dofs, dtype=float).reshape(m, len(self.dof_names))
        for key, value in {**self.scores, **self.extra}.items():
            if len(value) != m:
                raise ValueError(f"grasp array '{key}' has {len(value)} rows, expected {m}")

    def __len__(self) -> int:
        return len(self.palm_pos)

    def subset(self, index: np.ndarray | list[int]) -> "GraspSet":
        """The grasps at ``index`` (integer indices or a boolean mask), in that order."""
        index = np.asarray(index)
        if index.size == 0:  # np.asarray([]) is float; an empty selection is still a selection
            index = index.astype(int)
        return dataclasses.replace(
            self,
            palm_pos=self.palm_pos[index],
            palm_quat=self.palm_quat[index],
            joints=self.joints[index],
            dofs=self.dofs[index],
            scores={k: v[index] for k, v in self.scores.items()},
            extra={k: v[index] for k, v in self.extra.items()},
        )

    def record(self, i: int, hand_card: str | Path | None = None) -> dict[str, Any]:
        """Grasp ``i`` as the JSON-ready record shown in the module docstring; with
        ``hand_card`` (the card of a hand that is not bundled, whose name alone does not
        find it) also ``"hand_card"``, so the file loads as a demonstration anywhere."""
        record = {
            "hand": self.hand,
            "object": self.object,
            "intent": self.intent,
            "palm": {"pos": self.palm_pos[i].tolist(), "quat": self.palm_quat[i].tolist()},
            "joints": dict(zip(self.joint_names, self.joints[i].tolist())),
            "dofs": dict(zip(self.dof_names, self.dofs[i].tolist())),
            "scores": {k: float(v[i]) for k, v in self.scores.items()},
        }
        if hand_card is not None:
            record["hand_card"] = str(Path(hand_card).resolve())
        return record

    @classmethod
    def from_records(cls, records: list[dict[str, Any]]) -> "GraspSet":
        """Builds a set from records of one hand (see :meth:`record`)."""
        if not records:
            raise InputError("no grasp records given")
        first = records[0]
        joint_names = list(first["joints"])
        dof_names = list(first.get("dofs", first["joints"]))
        score_names = list(first.get("scores", {}))
        return cls(
            hand=first["hand"],
            object=first.get("object", ""),
            intent=first.get("intent", ""),
            joint_names=joint_names,
            dof_names=dof_names,
            palm_pos=np.array([r["palm"]["pos"] for r in records]),
            palm_quat=np.array([r["palm"]["quat"] for r in records]),
            joints=np.array([[r["joints"][n] for n in joint_names] for r in records]),
            dofs=np.array([[r.get("dofs", r["joints"])[n] for n in dof_names] for r in records]),
            scores={s: np.array([r["scores"][s] for r in records]) for s in score_names},
        )

    def save(self, path: Path | str) -> None:
        """Writes the set to one ``.npz`` (atomic, no pickle)."""
        arrays = {
            "palm_pos": self.palm_pos,
            "palm_quat": self.palm_quat,
            "joints": self.joints,
            "dofs": self.dofs,
            "meta": np.array(json.dumps({
                "hand": self.hand, "object": self.object, "intent": self.intent,
                "joint_names": self.joint_names, "dof_names": self.dof_names,
            })),
        }
        arrays.update({f"score__{k}": v for k, v in self.scores.items()})
        arrays.update({f"extra__{k}": v for k, v in self.extra.items()})
        save_npz(path, **arrays)

    @classmethod
    def load(cls, path: Path | str) -> "GraspSet":
        """Reads a set written by :meth:`save`."""
        path = Path(path)
        if not path.exists():
            raise InputError(f"grasp file {path} does not exist; run the stage that writes it first")
        data = load_npz(path)
        meta = json.loads(str(data["meta"]))
        return cls(
            hand=meta["hand"], object=meta["object"], intent=meta["intent"],
            joint_names=meta["joint_names"], dof_names=meta["dof_names"],
            palm_pos=data["palm_pos"], palm_quat=data["palm_quat"],
            joints=data["joints"], dofs=data["dofs"],
            scores={k[len("score__"):]: v for k, v in data.items() if k.startswith("score__")},
            extra={k[len("extra__"):]: v for k, v in data.items() if k.startswith("extra__")},
        )


def write_grasp_json(path: Path | str, record: dict[str, Any]) -> None:
    """Writes one grasp record as JSON (atomic)."""
    write_json(path, record)


def read_grasp_json(path: Path | str) -> dict[str, Any]:
    """Reads one grasp record, with a clear error when the file is missing or malformed."""
    record = read_json(path, "grasp file", InputError)
    for key in ("hand", "palm", "joints"):
        if key not in record:
            raise InputError(f"grasp file {path} lacks '{key}'; expected keys hand, palm, joints")
    return record


def pose_distance(palm_pos: np.ndarray, palm_quat: np.ndarray, joints: np.ndarray,
                  ref_pos: np.ndarray, ref_quat: np.ndarray, ref_joints: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Distance of M grasp poses to one reference pose of the same hand.

    Args:
        palm_pos: (M, 3) palm positions, metres.
        palm_quat: (M, 4) palm orientations (w-first, any norm).
        joints: (M, J) joint values.
        ref_pos, ref_quat, ref_joints: (3,), (4,), (J,) the reference.

    Returns:
        palm distance (M,) metres, palm angle (M,) radians in [0, pi] (the rotation
        between the two orientations), joint RMS (M,) radians.
    """
    palm_pos, palm_quat, joints = np.atleast_2d(palm_pos), np.atleast_2d(palm_quat), np.atleast_2d(joints)
    distance = np.linalg.norm(palm_pos - ref_pos, axis=1)
    quats = palm_quat / np.linalg.norm(palm_quat, axis=1, keepdims=True)
    angle = 2.0 * np.arccos(np.clip(np.abs(quats @ (ref_quat / np.linalg.norm(ref_quat))), 0.0, 1.0))
    joint_rms = np.sqrt(np.mean((joints - ref_joints) ** 2, axis=1))
    return distance, angle, joint_rms
