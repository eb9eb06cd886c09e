"""Recovery trials: does ``optimize`` find a known grasp again from its own contact map?

A trial takes a demonstration (a grasp of the hand), builds its contact map with the real
``contact --demo`` source, perturbs the demonstration (palm shift, palm turn, joint noise)
and optimizes from there; it succeeds when the result is back within a stated distance of
the demonstration. ``benchmarks/bench_optimize_recovery.py`` runs the issue's protocol and
smaller perturbations; ``tests/test_optimize.py`` checks the local case.

A perturbed start often penetrates the object (on the mug, 35-44 of 50 issue-size starts
per hand are deeper than the 2 mm bound, mostly the thin wall cutting through a finger or
the palm). The stage's optimizer cannot leave such a start: its QP stays feasible, but the
points deeper than the bound have no limit row and the acceptance rule refuses any step
that leaves the deepest point deeper than before, so it either refuses six steps in a row
or takes one tiny step and stops on the relative tolerance. ``GraspOptimizer`` therefore
drives such a start out of the object first (``OptimizeParams.drive_out_penetrating_start``:
the penalties alone, as the paper's optimizer has them, plus ``tasks.SurfaceInsideTask`` for
the object surface inside hand parts), then optimizes from there.
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from pipeline.contact import build_contact_map, sample_surface
from pipeline.geometry import nearest_part, update_kinematics
from pipeline.grasps import pose_distance, write_grasp_json
from pipeline.params import ContactParams


@dataclasses.dataclass(frozen=True)
class Perturbation:
    """How far a trial's start is from the demonstration (the issue's defaults)."""

    translation_m: float = 0.02
    """Palm shift, uniform in [0, this] along a uniformly random direction, metres."""
    rotation_deg: float = 20.0
    """Palm turn about its body origin, uniform in [0, this] about a random axis, degrees."""
    joint_std_rad: float = 0.1
    """Standard deviation of the Gaussian noise on every independent DOF, radians (the
    result is clipped to the DOF limits and mapped through the couplings)."""

    def scaled(self, translation: float, rotation: float, joints: float) -> Perturbation:
        """This perturbation with each of its three parts multiplied by a factor."""
        return Perturbation(self.translation_m * translation, self.rotation_deg * rotation,
                            self.joint_std_rad * joints)


@dataclasses.dataclass(frozen=True)
class RecoveryCriterion:
    """When an optimized grasp counts as the demonstration found again (the issue's)."""

    palm_mm: float = 5.0
    """Largest palm position error, millimetres."""
    angle_deg: float = 5.0
    """Largest palm orientation error, degrees."""
    joint_rms_rad: float = 0.1
    """Largest RMS joint error (over every joint of the full vector), radians."""

    def met(self, palm_mm: float, angle_deg: float, joint_rms_rad: float) -> bool:
        return palm_mm < self.palm_mm and angle_deg < self.angle_deg and joint_rms_rad < self.joint_rms_rad


@dataclasses.dataclass(frozen=True)
class TrialResult:
    """One recovery trial.

    Attributes:
        palm_mm, angle_deg, joint_rms_rad: error of the optimized grasp to the demonstration.
        residual: the optimized grasp's L.
        demo_residual: L at the demonstration itself (same map and parameters).
        iterations: QP solves the optimizer used.
        start_moved: True if the result differs from the (clipped) start by more than
            1 mm, 1 deg or 0.01 rad joint RMS (False: the optimizer could not leave it).
        start_depth_mm: penetration of the (clipped) start, millimetres (the optimizer's
            measure: hand samples in the object and contact points inside hand parts).
        penetration_mm: penetration of the result, millimetres.
        cpu_seconds: process CPU time of the optimization, basin hops included, seconds.
        touched_joints: how many joints move a link the demo map touches (``run_trial``'s
            ``touched``; 0 where not asked for).
        touched_joint_rms_rad: joint RMS error over those joints, radians; NaN where not
            asked for or none.
        start_errors: (palm mm, angle deg, joint RMS rad) of the result of every start
            that ``run_trial``'s restarts optimized (the given start first); empty without
            restarts. The result above is the one of lowest L among them.
    """

    palm_mm: float
    angle_deg: float
    joint_rms_rad: float
    residual: float
    demo_residual: float
    iterations: int
    start_moved: bool
    start_depth_mm: float = 0.0
    penetration_mm: float = 0.0
    cpu_seconds: float = 0.0
    touched_joints: int = 0
    touched_joint_rms_rad: float = float("nan")
    start_errors: tuple[tuple[float, float, float], ...] = ()

    def any_start_met(self, criterion: RecoveryCriterion) -> bool:
        """True if the result of one of the restarts' starts meets ``criterion``, whichever
        L chose (what a perfect choice among them would reach)."""
        return any(criterion.met(*errors) for errors in self.start_errors)

    def outcome(self, criterion: RecoveryCriterion) -> str:
        """'recovered', 'stuck' (never left the start), 'local minimum' (L above ten times
        the demonstration's, and above 1e-6) or 'other optimum' (L as low as at the
        demonstration, elsewhere: the map does not pin the pose down to the criterion)."""
        if criterion.met(self.palm_mm, self.angle_deg, self.joint_rms_rad):
            return "recovered"
        if not self.start_moved:
            return "stuck"
        if self.residual > 10.0 * max(self.demo_residual, 1e-7) and self.residual > 1e-6:
            return "local minimum"
        return "other optimum"


OUTCOMES = ("recovered", "stuck", "local minimum", "other optimum")

HOP_KICK = Perturbation().scaled(0.5, 0.5, 0.5)
"""A basin hop's default kick (:func:`run_trial`): half the issue's perturbation."""


def pose_error(hand: Any, found: np.ndarray, truth: np.ndarray) -> tuple[float, float, float]:
    """(palm error mm, palm angle deg, joint RMS rad) between two configurations (nq,)."""
    adr, joints = hand.palm_qpos_adr, hand.joint_qpos_adr
    distance, angle, rms = pose_distance(found[adr:adr + 3], found[adr + 3:adr + 7], found[joints],
                                         truth[adr:adr + 3], truth[adr + 3:adr + 7], truth[joints])
    return 1e3 * float(distance[0]), float(np.degrees(angle[0])), float(rms[0])


def perturb(hand: Any, qpos: np.ndarray, rng: np.random.Generator,
            perturbation: Perturbation = Perturbation()) -> np.ndarray:
    """A start (nq,) near the demonstration ``qpos`` (nq,), drawn from ``perturbation``."""
    q = np.array(qpos, dtype=float)
    adr = hand.palm_qpos_adr
    shift = rng.normal(size=3)
    q[adr:adr + 3] += rng.uniform(0.0, perturbation.translation_m) * shift / np.linalg.norm(shift)
    axis = rng.normal(size=3)
    turn, turned = np.zeros(4), np.zeros(4)
    mujoco.mju_axisAngle2Quat(turn, axis / np.linalg.norm(axis),
                              np.radians(rng.uniform(0.0, perturbation.rotation_deg)))
    mujoco.mju_mulQuat(turned, turn, q[adr + 3:adr + 7])
    q[adr + 3:adr + 7] = turned
    dofs = hand.dofs_from_joints(q[hand.joint_qpos_adr])
    dofs = dofs + rng.normal(0.0, perturbation.joint_std_rad, len(hand.dof_names))
    q[hand.joint_qpos_adr] = hand.joints_from_dofs(np.clip(dofs, hand.dof_lower, hand.dof_upper))
    return q


def demo_contact_map(obj: Any, hand: Any, qpos: np.ndarray, params: ContactParams = ContactParams(),
                     seed: int = 0) -> Any:
    """The real ``contact --demo`` map of the grasp ``qpos`` (nq,) of ``hand`` on ``obj``
    (the grasp goes through a grasp JSON as a user's demonstration would)."""
    adr = hand.palm_qpos_adr
    record = {"hand": hand.name, "object": obj.name, "intent": "demo",
              "palm": {"pos": qpos[adr:adr + 3].tolist(), "quat": qpos[adr + 3:adr + 7].tolist()},
              "joints": {name: float(v) for name, v in zip(hand.joint_names, qpos[hand.joint_qpos_adr])}}
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        write_grasp_json(folder / "demo.json", record)
        return build_contact_map(obj, "demo", folder / "contact", params, seed=seed, demo=folder / "demo.json")


def thumb_touching_demos(obj: Any, hand: Any, qpos: np.ndarray, count: int) -> np.ndarray:
    """The ``count`` configurations of ``qpos`` (M, nq) whose thumb contact point lies
    nearest the object surface (the thumb term assumes the thumb touches), (count, nq)."""
    data = mujoco.MjData(hand.model)
    thumb = np.empty((len(qpos), 3))
    for i, q in enumerate(qpos):
        data.qpos[:] = q
        mujoco.mj_kinematics(hand.model, data)
        thumb[i] = data.site_xpos[hand.thumb_site_id]
    order = np.argsort(np.abs(obj.sdf.signed_distance(thumb)), kind="stable")
    return np.asarray(qpos)[order[:count]]


def touched_links(obj: Any, hand: Any, qpos: np.ndarray, params: ContactParams | None = None,
                  seed: int = 0) -> list[np.ndarray]:
    """The hand links each configuration of ``qpos`` (M, nq) would get attractive points from
    in its own ``contact --demo`` map: per configuration the sorted MuJoCo body ids nearest
    to the surface points (the map's ``n_points`` samples, drawn with ``seed``) that lie
    within ``demo_distance_m`` of the hand's collision geoms (default ``ContactParams()``)."""
    params = params if params is not None else ContactParams()
    points, _ = sample_surface(obj.mesh, params.n_points, seed)
    model, geoms = hand.model, np.asarray(hand.collision_geom_ids)
    data = mujoco.MjData(model)
    links = []
    for q in qpos:
        data.qpos[:] = q
        update_kinematics(model, data)
        dist, column = nearest_part(model, data, geoms, points)[:2]
        links.append(np.unique(model.geom_bodyid[geoms[column[dist <= params.demo_distance_m]]]))
    return links


def links_touching(obj: Any, hand: Any, qpos: np.ndarray, params: ContactParams = ContactParams(),
                   seed: int = 0) -> np.ndarray:
    """How many hand links each configuration of ``qpos`` (M, nq) would get attractive points
    from in its own ``contact --demo`` map, (M,) (the lengths of :func:`touched_links`)."""
    return np.array([len(links) for links in touched_links(obj, hand, qpos, params, seed)], dtype=int)


def joints_moving(hand: Any, bodies: np.ndarray) -> np.ndarray:
    """(J,) True for the joints of ``hand.joint_qpos_adr`` that move one of ``bodies``
    (MuJoCo body ids): the joint's body is the body or one of its ancestors. Only these
    joints change where a demo map's attractive points are touched; the others are seen by
    the map only through repulsion, if their links come near the surface."""
    model = hand.model
    moved = np.zeros(model.nbody, dtype=bool)  # bodies whose pose some touched link depends on
    for body in np.asarray(bodies, dtype=int):
        while body > 0 and not moved[body]:
            moved[body] = True
            body = model.body_parentid[body]
    joint_of_adr = {int(model.jnt_qposadr[j]): j for j in range(model.njnt)}
    return np.array([moved[model.jnt_bodyid[joint_of_adr[int(adr)]]] for adr in hand.joint_qpos_adr], dtype=bool)


def contact_rich_demos(obj: Any, hand: Any, qpos: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``count`` configurations of ``qpos`` (M, nq) whose demo maps touch the most links
    (:func:`links_touching`; ties in ``qpos`` order), (count, nq), with their link counts (count,)."""
    links = links_touching(obj, hand, qpos)
    order = np.argsort(-links, kind="stable")[:count]
    return np.asarray(qpos)[order], links[order]


def run_trial(optimizer: Any, hand: Any, demo: np.ndarray, start: np.ndarray, hops: int = 0,
              kick: Perturbation = HOP_KICK,
              rng: np.random.Generator | None = None, touched: np.ndarray | None = None,
              restarts: int = 0, spread: Perturbation = Perturbation()) -> TrialResult:
    """Optimizes from ``start`` with ``optimizer`` (a ``GraspOptimizer`` built on the
    demonstration's contact map) and compares the result with ``demo`` (both (nq,)).

    With ``restarts`` > 0 it also optimizes from that many starts drawn around ``start``
    with ``spread`` (the issue's perturbation by default: the demonstration lies within it
    of the start) and keeps the result of lowest L within the 2 mm penetration bound;
    ``TrialResult.start_errors`` holds every start's result.

    With ``hops`` > 0 the search goes on by basin hopping: the best grasp so far is kicked
    by ``kick`` (drawn with ``rng``) and optimized again, ``hops`` times, keeping a result
    of lower L within the 2 mm penetration bound. The demonstration never enters the
    search, so a hop that ends far from it with an L as low as its own shows that the map
    does not determine the pose, whatever the solver.

    ``touched`` (J,): optional mask of the joints that move a link the demonstration's map
    touches (:func:`joints_moving`); the result's joint RMS over these alone is reported too.
    """
    demo_residual, _ = optimizer.evaluate(demo)
    optimizer.evaluate(optimizer.clip_to_limits(start))
    start_depth_mm = optimizer.penetration_mm()
    started = time.process_time()
    result = optimizer.optimize(start)
    rng = rng if rng is not None else np.random.default_rng(0)
    start_errors = []
    if restarts:
        results = [result] + [optimizer.optimize(perturb(hand, start, rng, spread)) for _ in range(restarts)]
        start_errors = [pose_error(hand, r.qpos, demo) for r in results]
        within = [r for r in results if r.penetration_mm <= 1e3 * optimizer.params.max_penetration_m] or results
        result = min(within, key=lambda r: r.residual)
    for _ in range(hops):
        hop = optimizer.optimize(perturb(hand, result.qpos, rng, kick))
        if hop.residual < result.residual and hop.penetration_mm <= 1e3 * optimizer.params.max_penetration_m:
            result = hop
    moved = pose_error(hand, result.qpos, optimizer.clip_to_limits(start))
    return TrialResult(*pose_error(hand, result.qpos, demo), residual=float(result.residual),
                       demo_residual=float(demo_residual), iterations=int(result.iterations),
                       start_moved=bool(moved[0] > 1.0 or moved[1] > 1.0 or moved[2] > 0.01),
                       start_depth_mm=float(start_depth_mm), penetration_mm=float(result.penetration_mm),
                       cpu_seconds=time.process_time() - started,
                       touched_joints=0 if touched is None else int(np.count_nonzero(touched)),
                       touched_joint_rms_rad=_masked_joint_rms(hand, result.qpos, demo, touched),
                       start_errors=tuple(start_errors))


def _masked_joint_rms(hand: Any, found: np.ndarray, truth: np.ndarray, mask: np.ndarray | None) -> float:
    """RMS error (rad) over the joints of ``mask`` (J,), NaN without a mask or an empty one."""
    if mask is None or not np.any(mask):
        return float("nan")
    error = (found[hand.joint_qpos_adr] - truth[hand.joint_qpos_adr])[np.asarray(mask, dtype=bool)]
    return float(np.sqrt(np.mean(error ** 2)))
