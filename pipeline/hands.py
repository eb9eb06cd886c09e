"""Hand models: hand cards, MJCF loading, couplings and the reduced DOF space.

A hand is an MJCF file plus a small TOML *hand card* that tells the pipeline what the
MJCF means: which body is the palm and which bodies make each finger, where the palm
centre, the thumb contact point, the fingertips and the virtual contacts are, which way
each DOF closes, how joints are coupled, the eigengrasps and the actuator gains. A new
hand therefore needs no code. The bundled hands live in ``mjcf_hands/<name>/``; any other
MJCF hand loads through a card path (``load_hand("path/to/card.toml")``).

The loader compiles the MJCF through :class:`mujoco.MjSpec` and adds what the pipeline
needs and an outside MJCF usually lacks: the free joint ``palm_free`` on the palm, the
sites the card declares (body + local position + outward normal), the joint equality
constraints of the couplings, and position actuators for the independent DOFs.

Card format (every key is checked; a name the MJCF lacks fails with the names it has)::

    name = "allegro"
    source = "where the kinematic facts come from"
    mjcf = "hand.xml"                       # relative to the card's folder
    palm_body = "palm"
    approach_axis = [1, 0, 0]               # palm frame: the direction the palm faces
    palm_site = "palm_centre"
    thumb_site = "thumb_contact"
    fingertip_sites = ["ff_tip", ...]
    virtual_contact_sites = ["vc_*"]        # names or shell patterns
    collision_group = 3                     # geoms of this group are the collision geoms

    [fingers]                               # finger name -> its bodies, palm to tip
    ff = ["ff_base", "ff_proximal", "ff_medial", "ff_distal"]

    [closing]                               # DOF -> +1 / -1 (the sign that closes), 0: spread
    ffj0 = 0

    [actuators]
    kp = 10.0                               # one gain, or a table DOF -> gain

    [[couplings]]                           # joint = ratio * follows + offset (radians)
    joint = "f1_distal"
    follows = "f1_proximal"
    ratio = 0.333
    offset = 0.0

    [eigengrasps]
    origin = [...]                          # (K,)
    vectors = [[...], ...]                  # (E, K), rows in DOF order

    [optimize]                              # per-hand overrides a stage may read (also
    attract_distance_m = 0.05               # [sample], [shake]); kept in ``HandCard.raw``

    [[sites]]                               # sites to add to an MJCF that lacks them
    name = "palm_centre"
    body = "palm"
    pos = [0.0, 0.0, 0.0]
    normal = [1.0, 0.0, 0.0]                # optional: the site's z axis

    [wrist]                                 # optional: fixed values of the wrist joints
    rh_WRJ2 = 0.0                           # radians (whatever the MJCF's angle unit) or metres

A palm nested under a forearm or wrist (MuJoCo Menagerie's Shadow hand: forearm -> wrist
joints -> palm) is re-rooted: the wrist joints (the joints of the palm and of its
ancestors) are set to their ``[wrist]`` values (default: their reference, ``qpos0``), the
palm's subtree moves under ``<worldbody>`` at the palm's world pose in that configuration,
and the ancestors (their geoms, sites and other children) and the wrist joints are
removed: the free joint ``palm_free`` replaces the wrist. Actuators, tendons, sensors,
equalities and contact pairs/excludes that refer to a removed element are dropped, and so
are keyframes (their qpos no longer fits); an INFO log lists everything removed.

The independent DOFs are the joints that follow no other joint, in MJCF order; each DOF
is named after that (driver) joint.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import logging
import sys
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from pipeline.errors import HandCardError, SimulationError, UnknownNameError, name_list

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = [
    "BUNDLED_DIR",
    "FREE_JOINT",
    "Hand",
    "HandCard",
    "HandInfo",
    "bundled_hands",
    "list_hands",
    "load_hand",
    "read_card",
]

log = logging.getLogger("contactgrasp.hands")

BUNDLED_DIR = Path(__file__).resolve().parents[1] / "mjcf_hands"
"""Folder of the bundled hands, one sub-folder with a ``card.toml`` per hand."""

FREE_JOINT = "palm_free"
"""Name of the 6-DOF free joint the loader adds to the palm body."""

_REQUIRED_KEYS = (
    "name",
    "mjcf",
    "palm_body",
    "approach_axis",
    "palm_site",
    "thumb_site",
    "fingertip_sites",
    "virtual_contact_sites",
    "fingers",
    "closing",
)
_STAGE_TABLES = ("sample", "optimize", "shake")
"""Per-hand parameter tables a card may carry for the stages that read them."""
_KNOWN_KEYS = set(_REQUIRED_KEYS) | set(_STAGE_TABLES) | {
    "source",
    "collision_group",
    "actuators",
    "couplings",
    "eigengrasps",
    "sites",
    "wrist",
}


# --------------------------------------------------------------------------- cards


@dataclasses.dataclass(frozen=True)
class CardSite:
    """A site the card adds to the MJCF: ``body``-local position and outward normal."""

    name: str
    body: str
    pos: tuple[float, float, float]
    normal: tuple[float, float, float] | None


@dataclasses.dataclass(frozen=True)
class Coupling:
    """``joint = ratio * follows + offset`` (radians), a joint equality constraint."""

    joint: str
    follows: str
    ratio: float
    offset: float


@dataclasses.dataclass(frozen=True)
class HandCard:
    """A parsed hand card; names are checked against the MJCF by :func:`load_hand`."""

    path: Path
    name: str
    source: str
    mjcf: Path
    palm_body: str
    approach_axis: tuple[float, float, float]
    palm_site: str
    thumb_site: str
    fingertip_sites: tuple[str, ...]
    virtual_contact_sites: tuple[str, ...]
    collision_group: int
    fingers: dict[str, tuple[str, ...]]
    closing: dict[str, int]
    kp: float | dict[str, float] | None
    couplings: tuple[Coupling, ...]
    eigengrasp_origin: tuple[float, ...] | None
    eigengrasp_vectors: tuple[tuple[float, ...], ...] | None
    sites: tuple[CardSite, ...]
    wrist: dict[str, float] = dataclasses.field(default_factory=dict)
    """Fixed values of the wrist joints a nested palm is re-rooted at (radians or metres)."""
    raw: dict[str, Any] = dataclasses.field(default_factory=dict, repr=False)
    """The whole parsed TOML, for stage tables such as ``[optimize]``."""


def _card_error(path: Path, what: str, fix: str) -> HandCardError:
    return HandCardError(f"hand card {path}: {what}; {fix}")


def _vector3(path: Path, key: str, value: Any) -> tuple[float, float, float]:
    try:
        vec = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        vec = np.zeros(0)
    if vec.shape != (3,) or not np.all(np.isfinite(vec)):
        raise _card_error(path, f"'{key}' must be 3 finite numbers, got {value!r}",
                          "write it as [x, y, z]")
    return tuple(float(v) for v in vec)


def _string_list(path: Path, key: str, value: Any) -> tuple[str, ...]:
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
        raise _card_error(path, f"'{key}' must be a non-empty list of names, got {value!r}",
                          'write ["a", "b"]')
    return tuple(value)


def read_card(path: Path | str) -> HandCard:
    """Reads and type-checks a hand card (names are checked later, against the MJCF).

    Args:
        path: The card's TOML file.

    Returns:
        The parsed card, with ``mjcf`` resolved relative to the card's folder.

    Raises:
        HandCardError: The file is missing, not TOML, lacks a key or has a malformed value.
    """
    path = Path(path).resolve()
    if not path.is_file():
        raise _card_error(path, "file not found",
                          "pass the path of an existing card.toml or a bundled hand name")
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise _card_error(path, f"not valid TOML ({exc})", "fix the TOML syntax") from exc

    missing = [key for key in _REQUIRED_KEYS if key not in raw]
    if missing:
        raise _card_error(
            path,
            f"missing key(s) {', '.join(missing)} (present: {name_list(raw)})",
            "add them (see the card format in pipeline/hands.py)",
        )
    unknown = sorted(set(raw) - _KNOWN_KEYS)
    if unknown:
        raise _card_error(path, f"unknown key(s) {', '.join(unknown)}",
                          f"use only: {name_list(_KNOWN_KEYS)}")

    for table in _STAGE_TABLES:
        if table in raw and not isinstance(raw[table], dict):
            raise _card_error(path, f"'{table}' must be a table of parameters",
                              f"write [{table}] name = value")

    mjcf = (path.parent / str(raw["mjcf"])).resolve()
    if not mjcf.is_file():
        raise _card_error(path, f"mjcf file {mjcf} not found",
                          "set 'mjcf' to the hand MJCF, relative to the card")

    approach = np.asarray(_vector3(path, "approach_axis", raw["approach_axis"]))
    if np.linalg.norm(approach) < 1e-9:
        raise _card_error(path, "'approach_axis' is zero",
                          "give the direction the palm faces, in the palm frame")

    fingers_raw = raw["fingers"]
    if not isinstance(fingers_raw, dict) or not fingers_raw:
        raise _card_error(path, "'fingers' must be a table finger -> list of bodies",
                          'write [fingers] ff = ["b1", "b2"]')
    fingers = {str(k): _string_list(path, f"fingers.{k}", v) for k, v in fingers_raw.items()}

    closing_raw = raw["closing"]
    if not isinstance(closing_raw, dict):
        raise _card_error(path, "'closing' must be a table DOF -> +1, -1 or 0", "write [closing] j1 = 1")
    closing = {}
    for key, value in closing_raw.items():
        if value not in (-1, 0, 1) or isinstance(value, bool):
            raise _card_error(path, f"closing.{key} = {value!r} is not +1, -1 or 0",
                              "use the sign that closes the DOF")
        closing[str(key)] = int(value)

    kp: float | dict[str, float] | None = None
    actuators = raw.get("actuators", {})
    if "kp" in actuators:
        kp_raw = actuators["kp"]
        if isinstance(kp_raw, dict):
            kp = {str(k): float(v) for k, v in kp_raw.items()}
            bad = [k for k, v in kp.items() if not v > 0]
        else:
            kp = float(kp_raw)
            bad = [] if kp > 0 else ["kp"]
        if bad:
            raise _card_error(path, f"actuator gain(s) {', '.join(bad)} not positive",
                              "give kp > 0 (N m / rad)")

    couplings: list[Coupling] = []
    for i, entry in enumerate(raw.get("couplings", [])):
        lacking = [k for k in ("joint", "follows", "ratio") if k not in entry]
        if lacking:
            raise _card_error(path, f"couplings[{i}] lacks {', '.join(lacking)}",
                              "give joint, follows, ratio (offset)")
        try:
            coupling = Coupling(str(entry["joint"]), str(entry["follows"]), float(entry["ratio"]),
                                float(entry.get("offset", 0.0)))
        except (TypeError, ValueError) as exc:
            raise _card_error(path, f"couplings[{i}] has a non-numeric ratio or offset",
                              "give numbers (radians)") from exc
        if coupling.ratio == 0.0:
            raise _card_error(path, f"couplings[{i}] ({coupling.joint}) has ratio 0",
                              "a coupled joint must move with its DOF")
        if any(c.joint == coupling.joint for c in couplings):
            raise _card_error(path, f"joint '{coupling.joint}' is coupled twice", "give one coupling per joint")
        couplings.append(coupling)

    origin = vectors = None
    if "eigengrasps" in raw:
        eig = raw["eigengrasps"]
        if "vectors" not in eig or "origin" not in eig:
            raise _card_error(path, "[eigengrasps] needs 'origin' and 'vectors'",
                              "give origin (K,) and vectors (E,K)")
        try:
            origin = tuple(float(v) for v in eig["origin"])
            vectors = tuple(tuple(float(v) for v in row) for row in eig["vectors"])
        except (TypeError, ValueError) as exc:
            raise _card_error(path, "[eigengrasps] origin and vectors must be lists of numbers",
                              "give origin (K,) and vectors (E,K)") from exc
        if len({len(row) for row in vectors}) > 1 or not vectors:
            raise _card_error(path, "[eigengrasps] vectors are empty or of unequal length",
                              "give E rows of K numbers each")

    sites = []
    for i, entry in enumerate(raw.get("sites", [])):
        lacking = [k for k in ("name", "body", "pos") if k not in entry]
        if lacking:
            raise _card_error(path, f"sites[{i}] lacks {', '.join(lacking)}",
                              "give name, body, pos (and normal)")
        normal = _vector3(path, f"sites[{i}].normal", entry["normal"]) if "normal" in entry else None
        if normal is not None and np.linalg.norm(normal) < 1e-9:
            raise _card_error(path, f"sites[{i}].normal is zero", "give the outward surface normal")
        pos = _vector3(path, f"sites[{i}].pos", entry["pos"])
        sites.append(CardSite(str(entry["name"]), str(entry["body"]), pos, normal))

    wrist_raw = raw.get("wrist", {})
    if not isinstance(wrist_raw, dict):
        raise _card_error(path, "'wrist' must be a table wrist joint -> fixed value",
                          "write [wrist] joint_name = 0.0 (radians or metres)")
    wrist = {}
    for key, value in wrist_raw.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
            raise _card_error(path, f"wrist.{key} = {value!r} is not a finite number",
                              "give the joint's fixed value in radians (hinge) or metres (slide)")
        wrist[str(key)] = float(value)

    return HandCard(
        path=path,
        name=str(raw["name"]),
        source=str(raw.get("source", "")),
        mjcf=mjcf,
        palm_body=str(raw["palm_body"]),
        approach_axis=tuple(float(v) for v in approach / np.linalg.norm(approach)),
        palm_site=str(raw["palm_site"]),
        thumb_site=str(raw["thumb_site"]),
        fingertip_sites=_string_list(path, "fingertip_sites", raw["fingertip_sites"]),
        virtual_contact_sites=_string_list(path, "virtual_contact_sites", raw["virtual_contact_sites"]),
        collision_group=int(raw.get("collision_group", 3)),
        fingers=fingers,
        closing=closing,
        kp=kp,
        couplings=tuple(couplings),
        eigengrasp_origin=origin,
        eigengrasp_vectors=vectors,
        sites=tuple(sites),
        wrist=wrist,
        raw=raw,
    )


# --------------------------------------------------------------------------- spec


def _names(elements) -> list[str]:
    return [e.name for e in elements if e.name]


def _subtree_bodies(body: mujoco.MjsBody) -> list[mujoco.MjsBody]:
    """The body and all its descendants, depth first (MJCF order)."""
    out = [body]
    for child in body.bodies:
        out.extend(_subtree_bodies(child))
    return out


# Where each referencing element keeps the names it refers to, by element kind.
_TRN_KIND = {
    mujoco.mjtTrn.mjTRN_JOINT: "joint",
    mujoco.mjtTrn.mjTRN_JOINTINPARENT: "joint",
    mujoco.mjtTrn.mjTRN_TENDON: "tendon",
    mujoco.mjtTrn.mjTRN_SITE: "site",
    mujoco.mjtTrn.mjTRN_SLIDERCRANK: "site",
    mujoco.mjtTrn.mjTRN_BODY: "body",
}
_OBJ_KIND = {
    mujoco.mjtObj.mjOBJ_BODY: "body",
    mujoco.mjtObj.mjOBJ_XBODY: "body",
    mujoco.mjtObj.mjOBJ_JOINT: "joint",
    mujoco.mjtObj.mjOBJ_GEOM: "geom",
    mujoco.mjtObj.mjOBJ_SITE: "site",
    mujoco.mjtObj.mjOBJ_CAMERA: "camera",
    mujoco.mjtObj.mjOBJ_TENDON: "tendon",
    mujoco.mjtObj.mjOBJ_ACTUATOR: "actuator",
}
_EQ_KIND = {
    mujoco.mjtEq.mjEQ_CONNECT: "body",
    mujoco.mjtEq.mjEQ_WELD: "body",
    mujoco.mjtEq.mjEQ_JOINT: "joint",
    mujoco.mjtEq.mjEQ_TENDON: "tendon",
}
_WRAP_KIND = {
    mujoco.mjtWrap.mjWRAP_JOINT: "joint",
    mujoco.mjtWrap.mjWRAP_SITE: "site",
    mujoco.mjtWrap.mjWRAP_SPHERE: "geom",
    mujoco.mjtWrap.mjWRAP_CYLINDER: "geom",
}


def _element_name(reference) -> str:
    """The name behind a reference that is a name, an element or None."""
    if reference is None or isinstance(reference, str):
        return reference or ""
    return getattr(reference, "name", "") or ""


def _references(element, kind: str) -> list[tuple[str, str]]:
    """(kind, name) of every element that ``element`` (an actuator, tendon, ...) refers to."""
    if kind == "actuator":
        refs = [(_TRN_KIND.get(element.trntype, ""), element.target)]
        refs += [("site", element.refsite), ("site", element.slidersite)]
    elif kind == "tendon":
        refs = []
        for wrap in element.path:  # a wrap holds the elements themselves, not their names
            refs.append((_WRAP_KIND.get(wrap.type, ""), _element_name(wrap.target)))
            refs.append(("site", _element_name(wrap.sidesite)))
    elif kind == "sensor":
        refs = [(_OBJ_KIND.get(element.objtype, ""), element.objname),
                (_OBJ_KIND.get(element.reftype, ""), element.refname)]
    elif kind == "equality":
        # A parsed MJCF leaves objtype unknown: the equality's type says what it connects.
        obj = _OBJ_KIND.get(element.objtype, "") or _EQ_KIND.get(element.type, "")
        refs = [(obj, element.name1), (obj, element.name2)]
    elif kind == "contact exclude":
        refs = [("body", element.bodyname1), ("body", element.bodyname2)]
    else:  # contact pair
        refs = [("geom", element.geomname1), ("geom", element.geomname2)]
    return [(k, n) for k, n in refs if k and n]


def _label(element, kind: str) -> str:
    """A name for the log: the element's own, else what it connects."""
    if element.name:
        return element.name
    if kind == "contact exclude":
        return f"{element.bodyname1}-{element.bodyname2}"
    if kind == "contact pair":
        return f"{element.geomname1}-{element.geomname2}"
    return f"({', '.join(n for _, n in _references(element, kind))})"


def _drop_dangling(spec: mujoco.MjSpec, removed: dict[str, set[str]]) -> dict[str, list[str]]:
    """Deletes every actuator, tendon, sensor, equality and contact pair/exclude of ``spec``
    that refers to a removed element, until none is left (a dropped tendon drops its actuator).

    Args:
        spec: The model being edited.
        removed: Element kind ("body", "joint", "geom", "site", "camera", "tendon",
            "actuator") -> names that are (about to be) removed; grows with what is dropped.

    Returns:
        Kind -> labels of the dropped elements.
    """
    collections = {
        "tendon": lambda: spec.tendons,
        "actuator": lambda: spec.actuators,
        "sensor": lambda: spec.sensors,
        "equality": lambda: spec.equalities,
        "contact exclude": lambda: spec.excludes,
        "contact pair": lambda: spec.pairs,
    }
    dropped: dict[str, list[str]] = {}
    changed = True
    while changed:
        changed = False
        for kind, elements in collections.items():
            for element in list(elements()):
                if any(name in removed.get(k, ()) for k, name in _references(element, kind)):
                    dropped.setdefault(kind, []).append(_label(element, kind))
                    if element.name:
                        removed.setdefault(kind, set()).add(element.name)
                    spec.delete(element)
                    changed = True
    return dropped


def _wrist_pose(card: HandCard, spec: mujoco.MjSpec, wrist_joints: list) -> tuple[np.ndarray, np.ndarray]:
    """World position (3,) and quaternion (4,) of the palm with the wrist joints at the card's
    ``[wrist]`` values (the others at their reference), from the MJCF as it is."""
    names = [j.name for j in wrist_joints if j.name]
    unknown = [n for n in card.wrist if n not in names]
    if unknown:
        raise UnknownNameError("wrist joint", unknown[0], names, f"{card.path} [wrist]")
    try:
        model = spec.compile()
    except ValueError as exc:
        raise SimulationError(f"hand MJCF {card.mjcf} (card {card.path}) does not compile: {exc}; "
                              "fix the MJCF") from exc
    data = mujoco.MjData(model)
    data.qpos[:] = model.qpos0
    for name, value in card.wrist.items():
        joint = model.joint(name)
        if int(joint.type[0]) not in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
            raise _card_error(card.path, f"wrist joint '{name}' is a ball or free joint",
                              "give [wrist] values only to hinge and slide joints")
        low, high = joint.range
        if model.jnt_limited[joint.id] and not low - 1e-12 <= value <= high + 1e-12:
            raise _card_error(card.path, f"wrist.{name} = {value} is outside the joint range [{low}, {high}]",
                              "give a value inside the range (radians or metres)")
        data.qpos[joint.qposadr[0]] = value
    mujoco.mj_kinematics(model, data)
    palm_id = model.body(card.palm_body).id
    return data.xpos[palm_id].copy(), data.xquat[palm_id].copy()


def _reroot_palm(spec: mujoco.MjSpec, card: HandCard, palm: mujoco.MjsBody) -> str | None:
    """Makes the palm a jointless child of the worldbody at its wrist pose (see the module doc).

    Args:
        spec: The hand's MJCF, edited in place.
        card: The hand card (``palm_body``, ``wrist``).
        palm: The palm body of ``spec``.

    Returns:
        A one-line account of what was removed, or None when the palm is already a
        jointless child of the worldbody.

    Raises:
        UnknownNameError: ``[wrist]`` names a joint that is not a wrist joint.
        HandCardError: A wrist value is outside its joint's range or the joint is not 1-DOF.
        SimulationError: The MJCF does not compile as it is.
    """
    ancestors = []  # the palm's parent first
    body = palm.parent
    while body != spec.worldbody:
        ancestors.append(body)
        body = body.parent
    wrist_joints = [j for b in (*reversed(ancestors), palm) for j in b.joints]
    if not ancestors and not wrist_joints:
        if card.wrist:
            raise UnknownNameError("wrist joint", next(iter(card.wrist)), [], f"{card.path} [wrist]")
        return None
    target_pos, target_quat = _wrist_pose(card, spec, wrist_joints)

    # Everything that goes: the wrist joints, the ancestors' own geoms, sites, cameras and
    # lights, and the ancestors' other children (an arm's other links, say) with their subtrees.
    on_chain = [*ancestors, palm]
    side_bodies = [c for b in ancestors for c in b.bodies if not any(c == x for x in on_chain)]
    gone_bodies = list(ancestors) + [d for c in side_bodies for d in _subtree_bodies(c)]
    removed = {
        "body": {b.name for b in gone_bodies if b.name},
        "joint": {j.name for j in wrist_joints if j.name} | {j.name for c in gone_bodies[len(ancestors):]
                                                           for j in c.joints if j.name},
        "geom": {g.name for b in gone_bodies for g in b.geoms if g.name},
        "site": {s.name for b in gone_bodies for s in b.sites if s.name},
        "camera": {c.name for b in gone_bodies for c in b.cameras if c.name},
    }
    geom_count = sum(len(b.geoms) for b in gone_bodies)
    dropped = _drop_dangling(spec, removed)

    for joint in wrist_joints:
        spec.delete(joint)
    for child in side_bodies:
        spec.delete(child)
    for ancestor in ancestors:
        for element in (*ancestor.geoms, *ancestor.sites, *ancestor.cameras, *ancestor.lights):
            spec.delete(element)
    for ancestor in ancestors:  # the parent first: its children move up to the grandparent
        ancestor.to_frame()

    # The palm's pose relative to the world is now that of whatever frames remain above it;
    # compile once with the palm at identity to read them, then place the palm at the target.
    palm.alt.type = mujoco.mjtOrientation.mjORIENTATION_QUAT
    palm.pos, palm.quat = [0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]
    try:
        trial = spec.compile()
    except ValueError as exc:  # a reference kind the loader does not follow yet
        raise SimulationError(f"hand MJCF {card.mjcf} (card {card.path}): re-rooting the palm left a "
                              f"model that does not compile: {exc}; move the palm under <worldbody> "
                              "in a copy of the MJCF") from exc
    frame_id = trial.body(card.palm_body).id
    frame_pos, frame_quat = trial.body_pos[frame_id], trial.body_quat[frame_id]
    inverse = np.zeros(4)
    mujoco.mju_negQuat(inverse, frame_quat)
    local_pos, local_quat = np.zeros(3), np.zeros(4)
    mujoco.mju_rotVecQuat(local_pos, target_pos - frame_pos, inverse)
    mujoco.mju_mulQuat(local_quat, inverse, target_quat)
    palm.pos, palm.quat = local_pos.tolist(), local_quat.tolist()

    values = {j.name: card.wrist.get(j.name, "ref") for j in wrist_joints}
    parts = [f"bodies {name_list(removed['body'])}" if removed["body"] else "",
             f"joints {name_list(removed['joint'])}" if removed["joint"] else "",
             f"{geom_count} geom(s)" if geom_count else "",
             f"sites {name_list(removed['site'])}" if removed["site"] else ""]
    plural = {"equality": "equalities"}
    parts += [f"{plural.get(kind, kind + 's')} {name_list(labels)}" for kind, labels in dropped.items()]
    chain = " > ".join(b.name for b in reversed(ancestors)) or "world"
    return (f"hand card {card.path}: palm '{card.palm_body}' re-rooted from under {chain} with wrist "
            f"joints at {values}; removed {'; '.join(p for p in parts if p)}")


def _build_spec(card: HandCard, log_level: int = logging.INFO) -> mujoco.MjSpec:
    """Parses the card's MJCF, re-roots a nested palm, adds the free joint, card sites,
    couplings and actuators.

    Args:
        card: The hand card.
        log_level: Level of the log line that lists what re-rooting removed.

    Raises:
        SimulationError: The MJCF cannot be parsed.
        UnknownNameError: The card names a body or joint the MJCF lacks.
        HandCardError: A wrist value or a coupling contradicts the MJCF.
    """
    try:
        spec = mujoco.MjSpec.from_file(str(card.mjcf))
    except Exception as exc:  # mujoco raises ValueError with the parser's message
        raise SimulationError(f"hand MJCF {card.mjcf} does not parse: {exc}; fix the MJCF") from exc

    where = str(card.mjcf)
    body_names = _names(spec.bodies)
    palm = spec.body(card.palm_body)
    if palm is None:
        raise UnknownNameError("palm body", card.palm_body, body_names, f"{where} ({card.path} palm_body)")
    account = _reroot_palm(spec, card, palm)
    if spec.keys:
        # A keyframe's qpos no longer fits once the palm gets its free joint; the pipeline
        # sets qpos itself.
        names = [k.name or f"#{i}" for i, k in enumerate(spec.keys)]
        for key in list(spec.keys):
            spec.delete(key)
        account = (account or f"hand card {card.path}: removed") + f"; keyframes {name_list(names)}"
    if account:
        log.log(log_level, "%s", account)
    body_names = _names(spec.bodies)
    palm.add_freejoint(name=FREE_JOINT)

    existing_sites = set(_names(spec.sites))
    for site in card.sites:
        if site.name in existing_sites:
            raise _card_error(card.path, f"site '{site.name}' already exists in {where}",
                              "rename the card's site or drop it")
        body = spec.body(site.body)
        if body is None:
            raise UnknownNameError("body", site.body, body_names, f"{card.path} [[sites]] '{site.name}'")
        quat = np.array([1.0, 0.0, 0.0, 0.0])
        if site.normal is not None:
            # Virtual contacts carry their outward normal as the site's z axis.
            mujoco.mju_quatZ2Vec(quat, np.asarray(site.normal, dtype=float))
        body.add_site(name=site.name, pos=list(site.pos), quat=list(quat), group=5, size=[0.002, 0, 0])

    hand_joints = [j for b in _subtree_bodies(palm) for j in b.joints
                   if j.type != mujoco.mjtJoint.mjJNT_FREE]
    joint_names = [j.name for j in hand_joints]
    for coupling in card.couplings:
        for name in (coupling.joint, coupling.follows):
            if name not in joint_names:
                raise UnknownNameError("joint", name, joint_names, f"{card.path} [[couplings]]")
    _add_couplings(spec, card)
    _add_actuators(spec, card, hand_joints)
    return spec


def _add_couplings(spec: mujoco.MjSpec, card: HandCard) -> None:
    """Adds one joint equality per card coupling unless the MJCF already has it."""
    existing = {
        (e.name1, e.name2): np.asarray(e.data[:5])
        for e in spec.equalities
        if e.type == mujoco.mjtEq.mjEQ_JOINT
    }
    for c in card.couplings:
        # polycoef: q_joint - q_joint0 = a0 + a1 (q_follows - q_follows0); hinge refs are 0.
        poly = np.array([c.offset, c.ratio, 0.0, 0.0, 0.0])
        if (c.joint, c.follows) in existing:
            if not np.allclose(existing[(c.joint, c.follows)], poly, atol=1e-6):
                raise _card_error(
                    card.path,
                    f"coupling {c.joint} <- {c.follows} (ratio {c.ratio}, offset {c.offset}) contradicts "
                    f"the MJCF's equality polycoef {existing[(c.joint, c.follows)].tolist()}",
                    "make the card and the MJCF agree",
                )
            continue
        # The data array's length varies across MuJoCo versions: fill the one it has.
        equality = spec.add_equality(type=mujoco.mjtEq.mjEQ_JOINT, name1=c.joint, name2=c.follows)
        data = np.zeros(len(equality.data))
        data[:5] = poly
        equality.data = data


def _add_actuators(spec: mujoco.MjSpec, card: HandCard, hand_joints: list) -> None:
    """Makes sure each independent DOF has a position actuator and sets the card's gains."""
    followers = {c.joint for c in card.couplings}
    drivers = [j for j in hand_joints if j.name not in followers]
    if isinstance(card.kp, dict):
        names = [j.name for j in drivers]
        for key in card.kp:
            if key not in names:
                raise UnknownNameError("DOF", key, names, f"{card.path} [actuators] kp")
    by_joint = {a.target: a for a in spec.actuators if a.trntype == mujoco.mjtTrn.mjTRN_JOINT}
    for joint in drivers:
        kp = card.kp.get(joint.name) if isinstance(card.kp, dict) else card.kp
        actuator = by_joint.get(joint.name)
        if actuator is None:
            actuator = spec.add_actuator(name=f"{joint.name}_position", target=joint.name,
                                         trntype=mujoco.mjtTrn.mjTRN_JOINT)
            actuator.set_to_position(kp=kp if kp is not None else 10.0)
            actuator.inheritrange = 1.0
            continue
        # A position servo: force = kp (ctrl - q) - kv qdot, i.e. an affine bias of -kp on q.
        if actuator.biastype != mujoco.mjtBias.mjBIAS_AFFINE or actuator.biasprm[1] >= 0:
            raise _card_error(card.path, f"joint '{joint.name}' is driven by actuator '{actuator.name}', "
                              "which is not a position servo", "make it a <position> actuator or remove it")
        if kp is not None:
            actuator.gainprm[0] = kp
            actuator.biasprm[1] = -kp


# --------------------------------------------------------------------------- hand


@dataclasses.dataclass(frozen=True)
class HandInfo:
    """One line of ``contactgrasp hands``."""

    name: str
    dofs: int
    """Independent articulation DOFs K (the palm's 6 not counted)."""
    joints: int
    """Articulated joints J."""
    couplings: int
    eigengrasps: int
    source: str
    card: str
    bundled: bool

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _subtree_ids(model: mujoco.MjModel, root: int) -> set[int]:
    """Ids of ``root`` and its descendants (children always follow their parent in MuJoCo)."""
    bodies = {root}
    for i in range(root + 1, model.nbody):
        if model.body_parentid[i] in bodies:
            bodies.add(i)
    return bodies


def _coupling_matrices(card: HandCard, joint_names: list[str]) -> tuple[list[str], np.ndarray, np.ndarray]:
    """DOF names (the joints that follow none) and A (J, K), b (J,) with joints = A @ dofs + b.

    Chains (a follows b follows c) are resolved into one ratio and offset per joint.
    """
    follows = {c.joint: c for c in card.couplings}
    dof_names = [n for n in joint_names if n not in follows]
    A = np.zeros((len(joint_names), len(dof_names)))
    b = np.zeros(len(joint_names))
    for j, name in enumerate(joint_names):
        ratio, offset, current, seen = 1.0, 0.0, name, set()
        while current in follows:
            if current in seen:
                raise _card_error(card.path, f"couplings form a cycle through '{current}'",
                                  "couple every joint to an independent one")
            seen.add(current)
            coupling = follows[current]
            offset += ratio * coupling.offset
            ratio *= coupling.ratio
            current = coupling.follows
        A[j, dof_names.index(current)] = ratio
        b[j] = offset
    return dof_names, A, b


def _dof_limits(card: HandCard, dof_names: list[str], A: np.ndarray, b: np.ndarray,
                joint_lower: np.ndarray, joint_upper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(K,) DOF ranges: the driver's range, narrowed so that every follower stays in its range."""
    lower = np.full(len(dof_names), -np.inf)
    upper = np.full(len(dof_names), np.inf)
    for j in range(A.shape[0]):
        k = int(np.flatnonzero(A[j])[0])
        bounds = (np.array([joint_lower[j], joint_upper[j]]) - b[j]) / A[j, k]
        lower[k] = max(lower[k], bounds.min())
        upper[k] = min(upper[k], bounds.max())
    empty = [dof_names[k] for k in range(len(dof_names)) if lower[k] > upper[k]]
    if empty:
        raise _card_error(card.path, f"DOFs {name_list(empty)} have no value keeping all coupled joints in range",
                          "fix the joint ranges or the couplings")
    return lower, upper


def _position_actuator(model: mujoco.MjModel, joint_id: int) -> int:
    """The first actuator that drives ``joint_id`` directly."""
    hits = np.flatnonzero((model.actuator_trntype == int(mujoco.mjtTrn.mjTRN_JOINT))
                          & (model.actuator_trnid[:, 0] == joint_id))
    return int(hits[0])


class Hand:
    """A compiled hand model and everything the pipeline needs to know about it.

    Use :func:`load_hand`. Conventions: ``joints`` vectors are (J,) in ``joint_names``
    order, ``dofs`` vectors are (K,) in ``dof_names`` order, joints = A @ dofs + b with
    A = ``coupling_matrix`` (J, K) and b = ``coupling_offset`` (J,).
    """

    def __init__(self, card: HandCard):
        self.card = card
        self.name = card.name
        self.source = card.source
        try:
            self.model: mujoco.MjModel = _build_spec(card).compile()
        except ValueError as exc:
            raise SimulationError(f"hand MJCF {card.mjcf} (card {card.path}) does not compile: {exc}; "
                                  "fix the MJCF or the card's sites") from exc
        model = self.model

        self.palm_body = card.palm_body
        self.palm_body_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, card.palm_body)
        self.free_joint_id = int(model.body_jntadr[self.palm_body_id])
        self.palm_qpos_adr = int(model.jnt_qposadr[self.free_joint_id])
        self.palm_dof_adr = int(model.jnt_dofadr[self.free_joint_id])
        hand_bodies = _subtree_ids(model, self.palm_body_id)

        self._init_joints(hand_bodies)
        self.dof_names, self.coupling_matrix, self.coupling_offset = _coupling_matrices(card, self.joint_names)
        self._A_pinv = np.linalg.pinv(self.coupling_matrix)
        self.dof_joint_ids = self.joint_ids[[self.joint_names.index(n) for n in self.dof_names]]
        self.dof_lower, self.dof_upper = _dof_limits(
            card, self.dof_names, self.coupling_matrix, self.coupling_offset, self.joint_lower, self.joint_upper)
        self._init_sites_and_fingers()
        self._init_closing_and_eigengrasps()

        # Collision geoms: the card's group, colliding, on a hand body.
        self.collision_geom_ids = np.flatnonzero(
            np.isin(model.geom_bodyid, list(hand_bodies))
            & (model.geom_group == card.collision_group)
            & ((model.geom_contype != 0) | (model.geom_conaffinity != 0))
        )
        if self.collision_geom_ids.size == 0:
            raise _card_error(card.path, f"no colliding geom in group {card.collision_group}",
                              "set 'collision_group' to the group of the collision geoms")

        # One position actuator per DOF (_build_spec made sure it exists).
        self.dof_actuator_ids = np.array([_position_actuator(model, j) for j in self.dof_joint_ids], dtype=int)
        self.actuator_kp = model.actuator_gainprm[self.dof_actuator_ids, 0].copy()
        log.debug("loaded hand %s from %s: J=%d K=%d", self.name, card.path, self.num_joints, self.num_dofs)

    def _init_joints(self, hand_bodies: set[int]) -> None:
        model, card = self.model, self.card
        ids = [j for j in range(model.njnt)
               if model.jnt_bodyid[j] in hand_bodies and int(model.jnt_type[j]) != int(mujoco.mjtJoint.mjJNT_FREE)]
        names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in ids]
        articulated = {int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)}
        bad = [n for n, j in zip(names, ids) if int(model.jnt_type[j]) not in articulated]
        if bad:
            raise _card_error(card.path, f"joints {name_list(bad)} are not hinge or slide", "use hinge/slide joints")
        unlimited = [n for n, j in zip(names, ids) if not model.jnt_limited[j]]
        if unlimited:
            raise _card_error(card.path, f"joints {name_list(unlimited)} have no range", "give every hand joint a range")
        self.joint_ids = np.array(ids, dtype=int)
        self.joint_names = names
        self.joint_qpos_adr = model.jnt_qposadr[self.joint_ids].astype(int)
        self.joint_dof_adr = model.jnt_dofadr[self.joint_ids].astype(int)
        self.joint_lower = model.jnt_range[self.joint_ids, 0].copy()
        self.joint_upper = model.jnt_range[self.joint_ids, 1].copy()
        # Joint equalities act on q - qpos0; our couplings assume qpos0 = 0 (no joint 'ref').
        coupled = {n for c in card.couplings for n in (c.joint, c.follows)}
        shifted = [n for n, adr in zip(names, self.joint_qpos_adr) if n in coupled and model.qpos0[adr] != 0.0]
        if shifted:
            raise _card_error(card.path, f"coupled joints {name_list(shifted)} have a nonzero 'ref'",
                              "drop 'ref' from coupled joints (put the offset in the coupling)")

    def _init_sites_and_fingers(self) -> None:
        model, card = self.model, self.card
        site_names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SITE, i) or "" for i in range(model.nsite)]
        named_sites = [s for s in site_names if s]

        def site_ids(patterns: tuple[str, ...], key: str) -> np.ndarray:
            ids: list[int] = []
            for pattern in patterns:
                hits = [i for i, s in enumerate(site_names) if s and fnmatch.fnmatchcase(s, pattern)]
                if not hits:
                    raise UnknownNameError("site", pattern, named_sites, f"{card.path} '{key}'")
                ids.extend(h for h in hits if h not in ids)
            return np.array(ids, dtype=int)

        self.palm_site_id = int(site_ids((card.palm_site,), "palm_site")[0])
        self.thumb_site_id = int(site_ids((card.thumb_site,), "thumb_site")[0])
        self.fingertip_site_ids = site_ids(card.fingertip_sites, "fingertip_sites")
        self.virtual_contact_site_ids = site_ids(card.virtual_contact_sites, "virtual_contact_sites")
        self.approach_axis = np.array(card.approach_axis)

        body_names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, i) or "" for i in range(model.nbody)]
        for finger, bodies in card.fingers.items():
            for body in bodies:
                if body not in body_names:
                    raise UnknownNameError("body", body, [n for n in body_names if n], f"{card.path} fingers.{finger}")
        self.finger_bodies = {k: list(v) for k, v in card.fingers.items()}

    def _init_closing_and_eigengrasps(self) -> None:
        card, K = self.card, self.num_dofs
        missing = [n for n in self.dof_names if n not in card.closing]
        if missing:
            raise _card_error(card.path, f"[closing] lacks DOF(s) {', '.join(missing)} "
                              f"(DOFs: {name_list(self.dof_names)})", "give +1, -1 or 0 for each")
        extra = [n for n in card.closing if n not in self.dof_names]
        if extra:
            raise UnknownNameError("DOF", extra[0], self.dof_names, f"{card.path} [closing]")
        self.closing_dofs = np.array([card.closing[n] for n in self.dof_names], dtype=int)
        self.closing_joints = (np.sign(self.coupling_matrix) @ self.closing_dofs).astype(int)

        # The card's eigengrasps, else one per DOF (the identity) about the middle of the ranges.
        if card.eigengrasp_vectors is None:
            self.eigengrasps, self.eigengrasp_origin = np.eye(K), 0.5 * (self.dof_lower + self.dof_upper)
            return
        vectors = np.array(card.eigengrasp_vectors, dtype=float)
        origin = np.array(card.eigengrasp_origin, dtype=float)
        if vectors.shape[1] != K or origin.shape != (K,):
            raise _card_error(
                card.path,
                f"[eigengrasps] has origin {origin.shape} and vectors {vectors.shape}, the hand has K = {K} DOFs",
                f"give origin (K,) and vectors (E, K) in DOF order: {', '.join(self.dof_names)}",
            )
        self.eigengrasps, self.eigengrasp_origin = vectors, origin

    # ----------------------------------------------------------------- helpers

    @property
    def num_joints(self) -> int:
        """J, the articulated joints."""
        return len(self.joint_names)

    @property
    def num_dofs(self) -> int:
        """K, the independent articulation DOFs."""
        return len(self.dof_names)

    def spec(self) -> mujoco.MjSpec:
        """A fresh MjSpec of :attr:`model` (free joint, sites, couplings included)."""
        return _build_spec(self.card, log_level=logging.DEBUG)

    def joints_from_dofs(self, dofs: np.ndarray) -> np.ndarray:
        """(..., K) DOF values -> (..., J) joint values, radians."""
        return np.asarray(dofs, dtype=float) @ self.coupling_matrix.T + self.coupling_offset

    def dofs_from_joints(self, joints: np.ndarray) -> np.ndarray:
        """(..., J) joint values -> (..., K) DOF values (least squares where inconsistent)."""
        return (np.asarray(joints, dtype=float) - self.coupling_offset) @ self._A_pinv.T

    def clip_dofs(self, dofs: np.ndarray) -> np.ndarray:
        """(..., K) DOF values clipped to [dof_lower, dof_upper]."""
        return np.clip(dofs, self.dof_lower, self.dof_upper)

    def open_dofs(self) -> np.ndarray:
        """(K,) the fully open hand: closing DOFs at their opening limit, spreads at 0 (clipped)."""
        neutral = np.clip(0.0, self.dof_lower, self.dof_upper)
        return np.where(self.closing_dofs > 0, self.dof_lower,
                        np.where(self.closing_dofs < 0, self.dof_upper, neutral))

    def closed_dofs(self) -> np.ndarray:
        """(K,) the fully closed hand: closing DOFs at their closing limit, spreads at 0 (clipped)."""
        neutral = np.clip(0.0, self.dof_lower, self.dof_upper)
        return np.where(self.closing_dofs > 0, self.dof_upper,
                        np.where(self.closing_dofs < 0, self.dof_lower, neutral))

    def qpos(self, palm_pos: np.ndarray, palm_quat: np.ndarray, joints: np.ndarray) -> np.ndarray:
        """Full ``qpos`` (..., nq) from palm position (..., 3) in metres, palm quaternion (..., 4,
        w first, normalized here) and joints (..., J); other entries from ``model.qpos0``."""
        palm_pos = np.asarray(palm_pos, dtype=float)
        palm_quat = np.asarray(palm_quat, dtype=float)
        joints = np.asarray(joints, dtype=float)
        batch = np.broadcast_shapes(palm_pos.shape[:-1], palm_quat.shape[:-1], joints.shape[:-1])
        out = np.broadcast_to(self.model.qpos0, batch + (self.model.nq,)).copy()
        out[..., self.palm_qpos_adr : self.palm_qpos_adr + 3] = palm_pos
        quat = palm_quat / np.linalg.norm(palm_quat, axis=-1, keepdims=True)
        out[..., self.palm_qpos_adr + 3 : self.palm_qpos_adr + 7] = quat
        out[..., self.joint_qpos_adr] = joints
        return out

    def info(self, bundled: bool = False) -> HandInfo:
        """The listing line of this hand."""
        return HandInfo(
            name=self.name,
            dofs=self.num_dofs,
            joints=self.num_joints,
            couplings=len(self.card.couplings),
            eigengrasps=int(self.eigengrasps.shape[0]),
            source=self.source,
            card=str(self.card.path),
            bundled=bundled,
        )

    def __repr__(self) -> str:
        return f"Hand({self.name!r}, J={self.num_joints}, K={self.num_dofs}, card={str(self.card.path)!r})"


# --------------------------------------------------------------------------- lookup


def bundled_hands() -> dict[str, Path]:
    """Bundled hand names -> their card paths."""
    return {p.parent.name: p for p in sorted(BUNDLED_DIR.glob("*/card.toml"))}


def load_hand(name_or_card: str | Path) -> Hand:
    """Loads a bundled hand by name, or any hand through the path of its card.toml.

    Raises:
        UnknownNameError: ``name_or_card`` is neither a bundled name nor an existing file.
        HandCardError, SimulationError: The card or its MJCF is broken.
    """
    bundled = bundled_hands()
    key = str(name_or_card)
    if key in bundled:
        return Hand(read_card(bundled[key]))
    path = Path(name_or_card)
    if path.suffix == ".toml" or path.exists() or "/" in key:
        if path.is_dir():
            path = path / "card.toml"
        card = read_card(path)
        if card.name in bundled and bundled[card.name].resolve() != Path(card.path).resolve():
            # Runs live under runs/<object>/<hand name>/: the two hands would overwrite each other's.
            raise _card_error(card.path, f"name '{card.name}' is a bundled hand's",
                              "give the hand its own name (its runs go to runs/<object>/<name>/)")
        return Hand(card)
    raise UnknownNameError("hand", key, bundled, "mjcf_hands/ (or pass a path to a card.toml)")


def record_card(hand: Hand) -> Path | None:
    """The ``"hand_card"`` a grasp record of ``hand`` carries: None for a bundled hand (its
    name finds it), else its card's path."""
    bundled = bundled_hands().get(hand.name)
    return None if bundled is not None and bundled.resolve() == Path(hand.card.path).resolve() else hand.card.path


def record_hand(record: dict, path: Path | str) -> str:
    """What :func:`load_hand` takes for the hand of a grasp ``record`` read from ``path``: the
    record's ``"hand_card"`` where it has one (relative to the file's folder when not
    absolute), else its ``"hand"``: a bundled name, or a card's path.

    Raises:
        UnknownNameError: the hand is neither bundled nor given by a card.
    """
    name = str(record["hand"])
    card = record.get("hand_card")
    if card:
        card_path = Path(card)
        return str(card_path if card_path.is_absolute() else (Path(path).parent / card_path).resolve())
    if name in bundled_hands() or name.endswith(".toml"):
        return name
    raise UnknownNameError("hand", name, bundled_hands(),
                           f"grasp file {path} (a hand loaded from a card needs \"hand_card\": "
                           f"\"path/to/card.toml\" in the file, as rank and report write it)")


def list_hands(extra_cards: tuple[str | Path, ...] | list[str | Path] = ()) -> list[HandInfo]:
    """Every bundled hand, then each extra card, as :class:`HandInfo` lines."""
    infos = [Hand(read_card(p)).info(bundled=True) for p in bundled_hands().values()]
    infos += [load_hand(Path(p)).info(bundled=False) for p in extra_cards]
    return infos
