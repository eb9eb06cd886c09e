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
the penalties alone, as the paper's optimizer has them, with ``tasks.SurfaceInsideTask`` on
the guard points for the object surface inside hand parts), then optimizes from there.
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
from pipeline.optimize import perturb_palm, restart_pick
from pipeline.params import ContactParams, OptimizeParams
from pipeline.tasks import PalmPositionTask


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
            the optimizer's restarts optimized (the given start first); empty without
            restarts. The result above is the one ``OptimizeParams.restart_choice`` kept.
        start_scores: (L, penetration mm, label disagreements, band violation m^2) of
            the same results (``GraspOptimizer.map_fit``), so that every restart choice
            can be scored on the same trial (:meth:`chosen_met`).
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
    start_scores: tuple[tuple[float, float, int, float], ...] = ()

    def chosen_met(self, choice: str, criterion: RecoveryCriterion, bound_mm: float) -> bool:
        """True if the start result that ``choice`` (``OptimizeParams.restart_choice``)
        keeps, with the penetration bound ``bound_mm``, meets ``criterion``."""
        residuals, depths = [s[0] for s in self.start_scores], [s[1] for s in self.start_scores]
        fits = [s[2:] for s in self.start_scores]
        return criterion.met(*self.start_errors[restart_pick(residuals, depths, fits, choice, bound_mm)])

    def any_start_met(self, criterion: RecoveryCriterion) -> bool:
        """True if the result of one of the optimizer's starts meets ``criterion``, whichever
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
    q = perturb_palm(qpos, rng, perturbation.translation_m, perturbation.rotation_deg, hand.palm_qpos_adr)
    dofs = hand.dofs_from_joints(q[hand.joint_qpos_adr])
    dofs = dofs + rng.normal(0.0, perturbation.joint_std_rad, len(hand.dof_names))
    q[hand.joint_qpos_adr] = hand.joints_from_dofs(np.clip(dofs, hand.dof_lower, hand.dof_upper))
    return q


def demo_contact_map(obj: Any, hand: Any, qpos: np.ndarray, params: ContactParams = ContactParams(),
                     seed: int = 0) -> Any:
    """The real ``contact --demo`` map of the grasp ``qpos`` (nq,) of ``hand`` on ``obj``
    (the grasp goes through a grasp JSON as a user's demonstration would)."""
    from pipeline.hands import record_card

    adr = hand.palm_qpos_adr
    card = record_card(hand)
    record = {"hand": hand.name, **({"hand_card": str(card)} if card is not None else {}),
              "object": obj.name, "intent": "demo",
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


@dataclasses.dataclass(frozen=True)
class EquivalentPose:
    """A pose away from a demonstration that its own contact map cannot tell from it.

    Attributes:
        qpos: (nq,) the pose.
        palm_mm, angle_deg, joint_rms_rad: its error to the demonstration.
        l_grasp: L_grasp there (the contact terms of the demonstration's map).
        penetration_mm: its penetration, millimetres.
        labels_differing: how many labels of the demonstration's map the pose's own demo
            map (same points) has the other way.
        attractive: attractive points of the demonstration's map.
    """

    qpos: np.ndarray
    palm_mm: float
    angle_deg: float
    joint_rms_rad: float
    l_grasp: float
    penetration_mm: float
    labels_differing: int
    attractive: int


def strict_demo_params(contact_params: ContactParams | None = None,
                       base: OptimizeParams | None = None) -> OptimizeParams:
    """``base`` with the demo map's own contact definition and no early stop, for
    :func:`equivalent_pose`: L vanishes exactly where every attractive point is within
    ``demo_distance_m`` of its nearest part and every repulsive point farther than that
    from its nearest part (no normal gate, no line radius), and the loop runs on
    (absolute tolerance 0, relative 1e-4, up to 100 QP solves) until L is zero or stops
    falling. Defaults: ``ContactParams()`` and ``OptimizeParams()``."""
    band = (contact_params or ContactParams()).demo_distance_m
    return dataclasses.replace(base or OptimizeParams(), attract_tolerance_m=band, repulse_distance_m=band, tau_n=-1.0,
                               repulse_line_radius_m=1.0, absolute_tolerance=0.0, relative_tolerance=1e-4,
                               max_iterations=100, restarts=0)


def equivalent_pose(optimizer: Any, obj: Any, hand: Any, demo: np.ndarray, demo_map: Any,
                    direction: np.ndarray, offsets_m: tuple[float, ...],
                    contact_params: ContactParams | None = None,
                    l_grasp_bound: float = 1e-9, pin_weight: float = 1e4,
                    seed: int = 0) -> EquivalentPose | None:
    """The farthest pose along ``direction`` at which the demonstration's map is still
    satisfied: the palm is held (``tasks.PalmPositionTask``) at the demonstration's palm
    position plus each of ``offsets_m`` (increasing, metres) times ``direction`` (3,) in
    turn, each time optimizing L (all terms) from the last pose found, and the walk stops
    at the first offset where L_grasp, the map's own terms, ends above ``l_grasp_bound``
    or the pose penetrates deeper than the optimizer's bound.

    ``demo_map`` is the demonstration's own map (``demo_contact_map`` with ``contact_params``,
    default ``ContactParams()``, and ``seed``) and ``optimizer`` a ``GraspOptimizer`` on
    it, usually with :func:`strict_demo_params`, under which L_grasp vanishes at the demonstration unless
    it sinks into the object. With ``l_grasp_bound`` at least L_grasp there, the map's
    terms cannot rank the demonstration above the pose found; the pose's own demo map
    counts the labels that tell the two apart. Returns None where no offset satisfies
    the map.
    """
    model = hand.model
    palm_body = int(model.jnt_bodyid[model.jnt_type.tolist().index(mujoco.mjtJoint.mjJNT_FREE)])
    data = mujoco.MjData(model)
    data.qpos[:] = demo
    mujoco.mj_kinematics(model, data)
    origin = data.xpos[palm_body].copy()
    unit = np.asarray(direction, dtype=float) / np.linalg.norm(direction)
    bound_mm = 1e3 * optimizer.params.max_penetration_m
    found, q = None, np.array(demo, dtype=float)
    for offset in offsets_m:
        hold = PalmPositionTask(optimizer.kinematics, palm_body, origin + offset * unit, pin_weight)
        optimizer.tasks.append(hold)
        try:
            result = optimizer.optimize(q)
        finally:
            optimizer.tasks.remove(hold)
        _, l_grasp = optimizer.evaluate(result.qpos)
        if l_grasp > l_grasp_bound or result.penetration_mm > bound_mm:
            break
        found, q = (result, l_grasp), result.qpos
    if found is None:
        return None
    result, l_grasp = found
    own_map = demo_contact_map(obj, hand, result.qpos, contact_params or ContactParams(), seed)
    return EquivalentPose(result.qpos, *pose_error(hand, result.qpos, demo), l_grasp=float(l_grasp),
                          penetration_mm=float(result.penetration_mm),
                          labels_differing=int(np.count_nonzero(own_map.labels != demo_map.labels)),
                          attractive=int(demo_map.attractive.sum()))


def run_trial(optimizer: Any, hand: Any, demo: np.ndarray, start: np.ndarray, hops: int = 0,
              kick: Perturbation = HOP_KICK,
              rng: np.random.Generator | None = None, touched: np.ndarray | None = None) -> TrialResult:
    """Optimizes from ``start`` with ``optimizer`` (a ``GraspOptimizer`` built on the
    demonstration's contact map) and compares the result with ``demo`` (both (nq,)).

    With the optimizer's ``OptimizeParams.restarts`` > 0 its result is the one its
    ``restart_choice`` keeps among its starts' (the given one and the palm poses drawn
    around it); ``TrialResult.start_errors`` and ``start_scores`` hold every start's result.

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
    results = optimizer.optimize_starts(start)
    result = optimizer.best_of(results)
    rng = rng if rng is not None else np.random.default_rng(0)
    for _ in range(hops):
        hop = optimizer.optimize(perturb(hand, result.qpos, rng, kick))
        if hop.residual < result.residual and hop.penetration_mm <= 1e3 * optimizer.params.max_penetration_m:
            result = hop
    cpu_seconds = time.process_time() - started
    start_errors = [pose_error(hand, r.qpos, demo) for r in results] if len(results) > 1 else []
    start_scores = ([(r.residual, r.penetration_mm, *optimizer.map_fit(r.qpos)) for r in results]
                    if len(results) > 1 else [])
    moved = pose_error(hand, result.qpos, optimizer.clip_to_limits(start))
    return TrialResult(*pose_error(hand, result.qpos, demo), residual=float(result.residual),
                       demo_residual=float(demo_residual), iterations=int(result.iterations),
                       start_moved=bool(moved[0] > 1.0 or moved[1] > 1.0 or moved[2] > 0.01),
                       start_depth_mm=float(start_depth_mm), penetration_mm=float(result.penetration_mm),
                       cpu_seconds=cpu_seconds,
                       touched_joints=0 if touched is None else int(np.count_nonzero(touched)),
                       touched_joint_rms_rad=_masked_joint_rms(hand, result.qpos, demo, touched),
                       start_errors=tuple(start_errors), start_scores=tuple(start_scores))


def _masked_joint_rms(hand: Any, found: np.ndarray, truth: np.ndarray, mask: np.ndarray | None) -> float:
    """RMS error (rad) over the joints of ``mask`` (J,), NaN without a mask or an empty one."""
    if mask is None or not np.any(mask):
        return float("nan")
    error = (found[hand.joint_qpos_adr] - truth[hand.joint_qpos_adr])[np.asarray(mask, dtype=bool)]
    return float(np.sqrt(np.mean(error ** 2)))
