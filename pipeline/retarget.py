"""Kinematic retargeting of a grasp from one hand to another (the paper's baseline).

The ContactGrasp paper compares its Allegro grasps with the human grasp mapped onto the
Allegro by kinematic retargeting in the manner of Tosun et al. (2014): every finger is
a separate kinematic chain, sampled with 50 points evenly spaced along its length from
the knuckle to the fingertip, the pinky is discarded, and each robot finger is posed so
that its chain points match those of the human finger with the same role.

Here the palm is placed first, by a rigid (Kabsch) fit of the target's palm centre and
knuckles onto the source's, since those points do not move with the finger joints; then
each finger's DOFs are fit on their own (bounded least squares on the 50 chain points);
then the palm is refit to all chain points and the fingers again (``rounds`` times), which
lowers the chain error when the hands differ in size (human20 -> Allegro: about 16 -> 14 mm).
Fingers pair up by role (thumb, index, middle, ring), recognised from the card's finger
names (``th``/``thumb``, ``ff``/``index``, ...).
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Any

import mujoco
import numpy as np
from scipy.optimize import least_squares

from pipeline.errors import HandCardError, InputError, name_list
from pipeline.grasps import GraspSet

log = logging.getLogger("contactgrasp.retarget")

ROLE_ALIASES: dict[str, tuple[str, ...]] = {
    "thumb": ("thumb", "th"),
    "index": ("index", "ff", "if", "first"),
    "middle": ("middle", "mf"),
    "ring": ("ring", "rf"),
    "little": ("little", "pinky", "lf", "pf"),
}
"""Finger role -> finger names (case-insensitive) in hand cards that take that role."""

RETARGET_ROLES = ("thumb", "index", "middle", "ring")
"""Roles that are retargeted; the pinky (little) is discarded as in Tosun et al."""


@dataclasses.dataclass(frozen=True)
class FingerChain:
    """One finger of a hand as a kinematic chain.

    Attributes:
        name: the finger's name in the hand card.
        body_ids: (B,) the finger's bodies from the knuckle out; their origins are the
            chain's nodes.
        tip_site_id: the fingertip site on the last body: the chain's end.
        dof_columns: indices into ``hand.dof_names`` of the DOFs that move this finger.
    """

    name: str
    body_ids: np.ndarray
    tip_site_id: int
    dof_columns: np.ndarray


def finger_roles(hand: Any) -> dict[str, str]:
    """Role (thumb, index, middle, ring, little) -> the hand's finger name, where recognised."""
    roles = {}
    for finger in hand.finger_bodies:
        for role, aliases in ROLE_ALIASES.items():
            if finger.lower() in aliases and role not in roles:
                roles[role] = finger
    return roles


def shared_roles(source_hand: Any, target_hand: Any) -> list[str]:
    """The finger roles (of ``RETARGET_ROLES``) both hands have, in that order.

    Raises:
        InputError: they share fewer than two, too few to retarget a grasp.
    """
    source_roles, target_roles = finger_roles(source_hand), finger_roles(target_hand)
    roles = [r for r in RETARGET_ROLES if r in source_roles and r in target_roles]
    if len(roles) < 2:
        raise InputError(
            f"cannot retarget {source_hand.name} to {target_hand.name}: fingers with a shared role "
            f"(thumb, index, middle, ring) are {name_list(roles)}; the hands' fingers are "
            f"{name_list(source_hand.finger_bodies)} and {name_list(target_hand.finger_bodies)}; "
            "name fingers th/ff/mf/rf (or thumb/index/middle/ring) in the cards")
    return roles


def finger_chain(hand: Any, finger: str) -> FingerChain:
    """The chain of ``finger``: body origins from the knuckle, then its fingertip site.

    Raises:
        HandCardError: the finger has no fingertip site among ``hand.fingertip_site_ids``.
    """
    model = hand.model
    body_ids = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, b)
                         for b in hand.finger_bodies[finger]], dtype=int)
    tips = [int(s) for s in hand.fingertip_site_ids if model.site_bodyid[s] in set(body_ids.tolist())]
    if not tips:
        raise HandCardError(
            f"hand '{hand.name}' (card {hand.card.path}): finger '{finger}' has no fingertip site on its "
            f"bodies {name_list(hand.finger_bodies[finger])}; list one in 'fingertip_sites'")
    # The tip of the chain is the fingertip site on the outermost body.
    depth = {int(b): i for i, b in enumerate(body_ids)}
    tip = max(tips, key=lambda s: depth[int(model.site_bodyid[s])])
    joint_columns = [j for j, jid in enumerate(hand.joint_ids) if model.jnt_bodyid[jid] in depth]
    dof_columns = np.flatnonzero(np.abs(hand.coupling_matrix[joint_columns]).sum(axis=0) > 0)
    return FingerChain(finger, body_ids, tip, dof_columns)


def resample_polyline(nodes: np.ndarray, n_points: int) -> np.ndarray:
    """``n_points`` points evenly spaced by arc length along a polyline, ends included.

    Args:
        nodes: (P, 3) polyline vertices, P >= 2.
        n_points: number of samples, >= 2.

    Returns:
        (n_points, 3) points; the first is ``nodes[0]``, the last ``nodes[-1]``.
    """
    nodes = np.asarray(nodes, dtype=float)
    lengths = np.linalg.norm(np.diff(nodes, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(lengths)])
    if arc[-1] <= 0.0:
        return np.repeat(nodes[:1], n_points, axis=0)
    targets = np.linspace(0.0, arc[-1], n_points)
    return np.stack([np.interp(targets, arc, nodes[:, axis]) for axis in range(3)], axis=1)


def chain_points(data: mujoco.MjData, chain: FingerChain, n_points: int) -> np.ndarray:
    """(n_points, 3) world points along ``chain`` for the kinematics in ``data``."""
    nodes = np.vstack([data.xpos[chain.body_ids], data.site_xpos[chain.tip_site_id][None]])
    return resample_polyline(nodes, n_points)


def rigid_fit(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation R (3, 3) and translation t (3,) minimizing sum |R source_i + t - target_i|^2.

    Args:
        source, target: (P, 3) corresponding points, P >= 3 not collinear.
    """
    source_mean, target_mean = source.mean(axis=0), target.mean(axis=0)
    covariance = (source - source_mean).T @ (target - target_mean)
    u, _, vt = np.linalg.svd(covariance)
    flip = np.sign(np.linalg.det(vt.T @ u.T))
    rotation = vt.T @ np.diag([1.0, 1.0, flip]) @ u.T
    return rotation, target_mean - rotation @ source_mean


def _palm_pose(rotation: np.ndarray, translation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(palm_pos (3,), palm_quat (4,) w-first) of a rigid transform from the palm frame."""
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(rotation).reshape(-1))
    return translation, quat


@dataclasses.dataclass(frozen=True)
class Retargeted:
    """A retargeted grasp and how well its chains match.

    Attributes:
        grasp: one grasp of the target hand (object and intent of the source).
        roles: role -> (source finger, target finger) of the fingers that were matched.
        chain_rms_m: role -> RMS distance between matched chain points, metres.
    """

    grasp: GraspSet
    roles: dict[str, tuple[str, str]]
    chain_rms_m: dict[str, float]


def retarget_grasp(source_hand: Any, source: GraspSet, index: int, target_hand: Any,
                   n_points: int = 50, rounds: int = 3) -> Retargeted:
    """Maps grasp ``index`` of ``source`` (a grasp of ``source_hand``) onto ``target_hand``.

    Args:
        source_hand: the demonstrating hand (``pipeline.hands.Hand``).
        source: grasps of that hand; row ``index`` is retargeted.
        target_hand: the hand to pose.
        n_points: chain samples per finger (Tosun et al.: 50).
        rounds: palm/finger alternations; round 1 places the palm by the knuckles, later
            rounds refit it to all chain points with the fingers as last posed.

    Returns:
        The target grasp (palm from the rigid knuckle fit, DOFs per finger from bounded
        least squares) and the per-finger RMS chain distance.

    Raises:
        InputError: the hands share fewer than two finger roles.
    """
    roles = shared_roles(source_hand, target_hand)
    source_roles, target_roles = finger_roles(source_hand), finger_roles(target_hand)
    source_chains = {r: finger_chain(source_hand, source_roles[r]) for r in roles}
    target_chains = {r: finger_chain(target_hand, target_roles[r]) for r in roles}

    source_data = mujoco.MjData(source_hand.model)
    source_data.qpos[:] = source_hand.qpos(source.palm_pos[index], source.palm_quat[index],
                                           source.joints[index])
    mujoco.mj_kinematics(source_hand.model, source_data)
    wanted = {r: chain_points(source_data, source_chains[r], n_points) for r in roles}

    # Palm: the palm centre and the knuckles (chain starts) do not move with finger joints.
    model, data = target_hand.model, mujoco.MjData(target_hand.model)
    dofs = np.clip(target_hand.eigengrasp_origin, target_hand.dof_lower, target_hand.dof_upper)

    def pose(palm_pos: np.ndarray, palm_quat: np.ndarray, dof_values: np.ndarray) -> None:
        data.qpos[:] = target_hand.qpos(palm_pos, palm_quat, target_hand.joints_from_dofs(dof_values))
        mujoco.mj_kinematics(model, data)

    identity = np.array([1.0, 0.0, 0.0, 0.0])
    pose(np.zeros(3), identity, dofs)
    local = np.vstack([data.site_xpos[target_hand.palm_site_id]]
                      + [data.xpos[target_chains[r].body_ids[0]] for r in roles])
    world = np.vstack([source_data.site_xpos[source_hand.palm_site_id]]
                      + [source_data.xpos[source_chains[r].body_ids[0]] for r in roles])
    palm_pos, palm_quat = _palm_pose(*rigid_fit(local, world))

    rms: dict[str, float] = {}
    for round_ in range(max(rounds, 1)):
        if round_:
            # Refit the palm to every chain point with the fingers as posed: a better palm
            # than the knuckles alone give when the two hands differ in size.
            pose(np.zeros(3), identity, dofs)
            local = np.vstack([chain_points(data, target_chains[r], n_points) for r in roles])
            palm_pos, palm_quat = _palm_pose(*rigid_fit(local, np.vstack([wanted[r] for r in roles])))
        # Fingers: each chain alone; a DOF shared by two fingers is fit with the first.
        solved: set[int] = set()
        for role in roles:
            columns = np.array([c for c in target_chains[role].dof_columns if c not in solved], dtype=int)
            solved.update(columns.tolist())

            def residual(values: np.ndarray, columns=columns, role=role) -> np.ndarray:
                trial = dofs.copy()
                trial[columns] = values
                pose(palm_pos, palm_quat, trial)
                return (chain_points(data, target_chains[role], n_points) - wanted[role]).reshape(-1)

            if columns.size:
                lower, upper = target_hand.dof_lower[columns], target_hand.dof_upper[columns]
                start = np.clip(dofs[columns], lower + 1e-9, upper - 1e-9)
                dofs[columns] = least_squares(residual, start, bounds=(lower, upper), diff_step=1e-6).x
            rms[role] = float(np.sqrt(3.0 * np.mean(residual(dofs[columns]) ** 2)))

    joints = target_hand.joints_from_dofs(dofs)
    grasp = GraspSet(
        hand=target_hand.name, object=source.object, intent=source.intent,
        joint_names=list(target_hand.joint_names), dof_names=list(target_hand.dof_names),
        palm_pos=palm_pos[None], palm_quat=palm_quat[None], joints=joints[None], dofs=dofs[None])
    log.debug("retargeted %s -> %s, chain RMS %s", source_hand.name, target_hand.name, rms)
    return Retargeted(grasp, {r: (source_roles[r], target_roles[r]) for r in roles}, rms)
