"""The `optimize` stage: every grasp of D refined against one contact map with mink.

For each grasp the objective L = L_grasp + L_thumb + L_int (see :mod:`pipeline.tasks`) is
minimized by Levenberg-Marquardt steps, each one ``mink.solve_ik`` QP (assembled by
:meth:`GraspOptimizer.step` as mink assembles it, then handed to daqp directly): the tasks
give their weighted residuals and analytic Jacobians, stacked into one QP that daqp
solves with, as inequalities, the joint limits (``ConfigurationLimit``), hard
hand-object non-penetration (``tasks.PenetrationLimit``) and a trust region on the step
(``tasks.StepLimit``); a coupled hand's unknowns are its independent DOFs (below).

- Damping starts at the authors' 25 (added to the diagonal of J^T J), is divided by
  ``lm_decrease`` after an accepted step and multiplied by ``lm_increase`` (step retried)
  after a refused one. A step is refused when it raises L or leaves the hand deeper than
  ``max_penetration_m`` (and deeper than before).
- Activations (which contact points pull or push) are frozen during each step so the
  QP's model and the acceptance test see the same smooth function; they are re-evaluated
  at every accepted point. Since activations change along the path, the grasp returned is
  the iterate of least true L (never worse than the input).
- A grasp stops when an accepted step lowers L by less than ``relative_tolerance`` of the
  part of L a step can lower (L less :meth:`GraspOptimizer.parked_cost`, the
  constant of the attractive points parked beyond reach) or below ``absolute_tolerance``,
  after ``max_rejections`` refused steps in a row, or after ``max_iterations`` QP solves.
- A start deeper than ``max_penetration_m`` (``drive_out_penetrating_start``) first runs a
  drive-out phase: the same loop on L plus the object surface inside hand parts, without
  the hard rows and the no-deeper rule. From such a start the QP stays feasible, but the
  points deeper than the bound have no row and every step that leaves the deepest point
  deeper than before is refused, so the loop used to refuse six steps in a row or take one
  tiny step and stop on the relative tolerance, in penetration. ``iterations`` counts the
  QP solves of both phases.
- The stage proves every result within ``max_penetration_m`` on the whole of both surfaces
  (``certify_penetration``, :class:`PenetrationCertificate`): the samples can miss where an
  edge of the hand crosses an edge of the object between them. A descent whose result the
  check cannot prove is run again from its start with every step proven before it is
  accepted (:meth:`GraspOptimizer._certified`).
- With ``restarts`` > 0 the grasp is also optimized from that many palm poses drawn
  around its start (seeded by the start itself), and the result of least L within the
  penetration bound is returned (or, with ``restart_choice = "labels"`` or ``"band"``,
  the one whose contact reproduces the map best: ``GraspOptimizer.map_fit``);
  ``iterations`` counts the QP solves of all starts.

Coupled hands (Barrett) are optimized in their independent DOFs: where every equality of
the model is a linear joint coupling (:func:`coupling_basis`), the QP's unknown is the
velocity of the palm and the independent joints, z, with the full step dq = T z. The tasks
keep one Jacobian layout (MuJoCo's nv columns) for every hand and the QP takes their rows
times T; the coupled joints keep their own limits as inequalities (rows times T), and the
damping stays the one on dq (T^T T). Restricted to its feasible set, the QP with the
couplings as equality rows (``mink.solve_ik`` with ``EqualityConstraintTask``, which
another ``solver`` still uses) is this one, so the step is the same
(tests/test_optimize.py), in 4 fewer unknowns and 4 fewer rows for Barrett. The start is
put on the couplings (:meth:`GraspOptimizer.clip_to_limits`) and every step keeps it there.

Grasps run in worker processes (``workers``), each holding one optimizer; they are forked
where that is safe (``pipeline.workers.worker_context``), so they start with this process's
imports and compiled kernels.
"""

from __future__ import annotations

import ctypes
import dataclasses
import logging
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import daqp
import mink
import mujoco
import numpy as np

from pipeline.contact import surface_guard_points
from pipeline.errors import InputError, StageError
from pipeline.geometry import nearest_part
from pipeline.grasps import GraspSet
from pipeline.io import write_json
from pipeline.params.optimize import OptimizeParams
from pipeline.progress import track
from pipeline.sdf import portable_sdf
from pipeline.tasks import (
    ContactPoints,
    ContactTask,
    HandGeometry,
    Kinematics,
    PenetrationLimit,
    PenetrationTask,
    SelfCollisionTask,
    StepLimit,
    SurfaceInsideTask,
    ThumbContactTask,
    geom_points_world,
)
from pipeline.threads import one_blas_thread
from pipeline.workers import load_payload, payload_file, start_worker, worker_context

log = logging.getLogger("contactgrasp.optimize")

GRASPS_FILE = "grasps.npz"
SUMMARY_FILE = "optimize.json"


@dataclasses.dataclass
class GraspResult:
    """One optimized grasp.

    Attributes:
        qpos: (nq,) final configuration (palm free joint + joints).
        residual: final L (all terms).
        l_grasp: final L_grasp (contact terms only).
        l_grasp_initial: L_grasp of the input grasp.
        reached_initial: attractive points within the attraction distance of a hand part
            at the input grasp; with none, attraction is a constant there and L_grasp can
            fall only by repulsion (the paper's reach leaves the map out of sight).
        iterations: QP solves used (accepted and rejected steps).
        penetration_mm: deepest hand-object penetration at the end, millimetres.
        converged: True if it stopped on the tolerance, False on the iteration limit.
        penetration_certified: True where :class:`PenetrationCertificate` proves the
            result within the depth bound, False where it cannot, None without one.
        penetration_rerun: True where the certificate could not prove the first descent's
            result and the descent was run again with every step proven
            (:meth:`GraspOptimizer._certified`).
    """

    qpos: np.ndarray
    residual: float
    l_grasp: float
    l_grasp_initial: float
    reached_initial: int
    iterations: int
    penetration_mm: float
    converged: bool
    penetration_certified: bool | None = None
    penetration_rerun: bool = False


def _initial_of(result: GraspResult) -> dict[str, Any]:
    """The fields of ``result`` that describe its start: a result that continues another
    descent (after the drive-out, a certified rerun, restarts) reports the first start's."""
    return {"l_grasp_initial": result.l_grasp_initial, "reached_initial": result.reached_initial}


class PenetrationCertificate:
    """Proof that a grasp sinks into the object by at most a bound, everywhere on both
    surfaces and not only at the optimizer's samples.

    It is the sample stage's final check (:meth:`pipeline.sample.GraspSampler.penetration_check`):
    the hand's geom surfaces are cut into cells and the object's surface into covers; a cell
    of radius r whose sample lies d from the other surface is no deeper than r - d (signed
    distances are 1-Lipschitz), and a cell this leaves possibly too deep is split and
    measured again down to ``SampleParams.min_cell_radius_m`` (the object's covers down to
    ``finest_object_spacing_m``). It errs only on the safe side, by up to its finest cells.
    Pickled, it keeps the hand and the object's surface and rebuilds the check in the worker
    that loads it.

    Args:
        hand: a ``pipeline.hands.Hand``.
        obj: a ``pipeline.objects.PreparedObject`` (its ``mesh`` and ``sdf``).
        max_penetration_m: the bound, metres.
        finest_object_spacing_m: spacing of the finest object-surface cover, appended to the
            sample stage's (``OptimizeParams.certificate_object_spacing_m``), metres.
    """

    def __init__(self, hand: Any, obj: Any, max_penetration_m: float, finest_object_spacing_m: float):
        self.hand, self.obj, self.max_penetration_m = hand, obj, max_penetration_m
        self.finest_object_spacing_m = finest_object_spacing_m
        self._sampler: Any = None  # built on first use (~1-2 s): a parent that farms out never needs it

    def __getstate__(self) -> tuple:
        # The collision pieces and the SDF's caches stay behind (see portable_sdf).
        light = dataclasses.replace(self.obj, parts=[], sdf=portable_sdf(self.obj.sdf))
        return self.hand, light, self.max_penetration_m, self.finest_object_spacing_m

    def __setstate__(self, state: tuple) -> None:
        self.__init__(*state)

    def holds_all(self, qpos: np.ndarray) -> np.ndarray:
        """(M,) bool: True where the grasp of ``qpos`` (M, nq) is proven no deeper than the
        bound. One call for many grasps costs far less per grasp than one call each
        (~2 against ~8 ms for Allegro on the wine glass, 16 at a time)."""
        from pipeline.params import SampleParams
        from pipeline.sample import GraspSampler

        if self._sampler is None:
            sample = SampleParams()
            params = dataclasses.replace(sample, max_penetration_m=self.max_penetration_m, object_refine_spacings_m=(
                *sample.object_refine_spacings_m, self.finest_object_spacing_m))
            self._sampler = GraspSampler(self.obj, self.hand, params)
        return self._sampler.proven_within_bound(*_split_qpos(self.hand, np.atleast_2d(qpos)))

    def holds(self, qpos: np.ndarray) -> bool:
        """True where the grasp ``qpos`` (nq,) is proven no deeper than the bound."""
        return bool(self.holds_all(qpos)[0])


class GraspOptimizer:
    """The tasks, limits and constraints of one (hand, contact map, object) problem.

    Args:
        hand: task view of the hand (:class:`pipeline.tasks.HandGeometry`).
        contact: the contact-map points in use.
        object_sdf: the object's signed distance (``pipeline.sdf.ObjectSDF``).
        params: optimizer parameters.
        guard: the guard points (default: :func:`guard_points` of ``object_sdf``).
        certificate: where given, every result is proven within ``max_penetration_m``
            (``OptimizeParams.certify_penetration``; see :meth:`_certified`).
    """

    def __init__(self, hand: HandGeometry, contact: ContactPoints, object_sdf: Any,
                 params: OptimizeParams, guard: ContactPoints | None = None,
                 certificate: PenetrationCertificate | None = None):
        model = hand.model
        self.hand = hand
        self.params = params
        self.certificate = certificate
        self.configuration = mink.Configuration(model)
        self.kinematics = Kinematics(model, np.concatenate(
            [hand.geom_body, [model.site_bodyid[hand.thumb_site_id]]]))
        self.contact_task = ContactTask(hand, self.kinematics, contact, params)
        self.thumb_task = ThumbContactTask(hand, self.kinematics, object_sdf, params)
        self.penetration_task = PenetrationTask(hand, self.kinematics, object_sdf, params)
        self.self_task = SelfCollisionTask(hand, self.kinematics, params)
        self.tasks = [self.contact_task, self.thumb_task, self.penetration_task, self.self_task]
        if guard is None:
            guard = guard_points(object_sdf, params)
        self.guard_task: SurfaceInsideTask | None = None
        if guard is not None:
            self.guard_task = SurfaceInsideTask(hand, self.kinematics, guard, params,
                                                reach_m=params.guard_margin_m)
            self.tasks.append(self.guard_task)
        # The tasks whose object-surface points count in the penetration depth.
        self.surface_tasks = [self.contact_task] + ([self.guard_task] if self.guard_task is not None else [])
        step_limit = StepLimit(model, params.step_translation_m, params.step_rotation_rad, params.step_joint_rad)
        self.limits: list[mink.Limit] = [mink.ConfigurationLimit(model), step_limit]
        if params.penetration_limit:
            self.limits.append(PenetrationLimit(self.penetration_task, self.guard_task or self.contact_task, params,
                                                step_bound=step_limit.bound))
        self.constraints = ([mink.EqualityConstraintTask(model, cost=params.coupling_cost)]
                            if model.neq > 0 else [])
        self._couplings = coupling_basis(model)
        limited = model.jnt_limited.astype(bool) & np.isin(model.jnt_type, (2, 3))
        self._limited_adr = model.jnt_qposadr[limited]
        self._limited_range = model.jnt_range[limited]
        self._drive_out: GraspOptimizer | None = None
        if params.drive_out_penetrating_start:
            # max_penetration_m = inf switches the no-deeper rule off, the flag the rows.
            free = dataclasses.replace(params, penetration_limit=False, max_penetration_m=np.inf,
                                       drive_out_penetrating_start=False, restarts=0)
            self._drive_out = GraspOptimizer(hand, contact, object_sdf, free, guard=guard)
            if self._drive_out.guard_task is None:
                self._drive_out.tasks.append(
                    SurfaceInsideTask(hand, self._drive_out.kinematics, contact, free))

    def objective(self) -> float:
        """L at the configuration's current q (with the activations in force)."""
        return float(sum(task.value(self.configuration) for task in self.tasks))

    def parked_cost(self) -> float:
        """The contact term's constant for the attractive points parked beyond reach at the
        current q; L less it is the part of L a step can lower.

        An attractive point beyond the attraction distance costs the constant
        ``w_a (d_a - tol)^2`` whatever the step (a point that comes within reach starts
        pulling from that value). Where most points are parked (a start far from the
        map's attractive region, common with the paper's 2 cm reach) the constant is most
        of L: measured against all of L, the relative-decrease test ended such descents
        after a few steps (tests/test_optimize.py's starts: Barrett and human20 a mean
        4.5 and 7.2 QP solves, median L_grasp 0.86 and 0.92 of the start's; against this
        part 19 and 22 solves, 0.53 and 0.40).
        """
        return float(self.contact_task.state(self.configuration)["constant"])

    def true_objective(self) -> float:
        """L at the current q with activations evaluated there (the reported residual)."""
        return float(sum(task.true_value(self.configuration) for task in self.tasks))

    def penetration_mm(self) -> float:
        """Deepest hand-object penetration at the current q, millimetres.

        The largest of: hand surface samples inside the object, and contact-map points and
        guard points (on the object surface) inside a hand part.
        """
        return self._depth_mm(self.penetration_task.state(self.configuration),
                              [task.state(self.configuration) for task in self.surface_tasks])

    @staticmethod
    def _depth_mm(hand_state: dict, surface_states: list[dict]) -> float:
        depth = max([hand_state["depth"], 0.0] + [-state["dist"].min(initial=0.0) for state in surface_states])
        return 1e3 * depth

    def step(self, damping: float) -> np.ndarray | None:
        """The LM step (nv,) at the current q: ``mink.solve_ik``'s QP and answer, or None
        where the solver finds none.

        With daqp the QP is assembled here as ``mink.build_ik`` assembles it (W and e of
        :meth:`stacked_residual`: H = W^T W + damping I, c = e^T W; the
        limits' inequality rows and the constraints' equality rows in mink's order) and
        handed to daqp as qpsolvers hands it over: the same problem and the same step
        (tests/test_optimize.py), without the generic layers' per-call cost. For a coupled
        hand the unknown is z with dq = T z (:class:`CouplingBasis`): W T, the rows times T,
        damping T^T T and no equality rows, the same step again.
        """
        configuration = self.configuration
        if self.params.solver != "daqp":
            try:
                return mink.solve_ik(configuration, self.tasks, 1.0, self.params.solver, damping=damping,
                                     limits=self.limits, constraints=self.constraints)
            except mink.NoSolutionFound:
                return None
        couplings = self._couplings
        W, e, task_diagonal = self.stacked_residual()
        if couplings is not None:
            W = W @ couplings.basis
        n = W.shape[1]
        H = W.T @ W
        c = e @ W
        diagonal = damping + task_diagonal
        if couplings is None:
            H.flat[:: n + 1] += diagonal
        else:
            H += diagonal * couplings.gram
        rows, bounds = [], []
        for limit in self.limits:
            inequality = limit.compute_qp_inequalities(configuration, 1.0)
            if not inequality.inactive:
                rows.append(inequality.G if couplings is None else inequality.G @ couplings.basis)
                bounds.append(inequality.h)
        n_inequalities = sum(len(h) for h in bounds)
        if couplings is None:
            for task in self.constraints:
                rows.append(task.compute_jacobian(configuration))
                bounds.append(-task.gain * task.compute_error(configuration))
        if rows:
            A = np.vstack(rows)
            upper = np.hstack(bounds)
        else:
            A, upper = np.zeros((0, n)), np.zeros(0)
        lower = np.full(len(upper), -1e30)
        sense = np.zeros(len(upper), dtype=ctypes.c_int)
        sense[n_inequalities:] = 5  # equality rows
        x, _, exitflag, _ = daqp.solve(H, c, A, upper, lower, sense)
        if exitflag <= 0:
            return None
        return np.asarray(x) if couplings is None else couplings.basis @ np.asarray(x)

    def stacked_residual(self) -> tuple[np.ndarray, np.ndarray, float]:
        """The least-squares part of the step's QP at the current q: the tasks' stacked
        weighted Jacobian W (rows, nv), their stacked weighted residual e (rows,), whose
        linear model after a step dq is ``e + W dq``, and the sum of the tasks' own diagonal
        terms added to ``W^T W``."""
        residuals = [task.compute_qp_residual(self.configuration) for task in self.tasks]
        return (np.vstack([r[0] for r in residuals]), -np.concatenate([r[1] for r in residuals]),
                sum(r[2] for r in residuals))

    def scores(self) -> tuple[float, float, float]:
        """(:meth:`objective`, :meth:`true_objective`, :meth:`penetration_mm`) at the current
        q from one state lookup per task (the same sums, in the same order)."""
        configuration = self.configuration
        states = [task.state(configuration) for task in self.tasks]
        frozen = sum(float(state["error"] @ state["error"] + state.get("constant", 0.0)) for state in states)
        true = sum(float(state.get("true_value", float(state["error"] @ state["error"]))) for state in states)
        depth = self._depth_mm(states[self.tasks.index(self.penetration_task)],
                               [states[self.tasks.index(task)] for task in self.surface_tasks])
        return float(frozen), float(true), depth

    def clip_to_limits(self, qpos: np.ndarray) -> np.ndarray:
        """A copy of qpos with hinge/slide joints inside their ranges (mink needs it) and, for
        a coupled hand, every coupled joint where its driver puts it."""
        qpos = np.array(qpos, dtype=float)
        qpos[self._limited_adr] = np.clip(qpos[self._limited_adr], self._limited_range[:, 0],
                                          self._limited_range[:, 1])
        if self._couplings is not None:
            qpos = self._couplings.couple(qpos)
        quat = qpos[3:7]
        qpos[3:7] = quat / np.linalg.norm(quat)
        return qpos

    def optimize(self, qpos: np.ndarray) -> GraspResult:
        """The optimized grasp from ``qpos`` (nq,): :meth:`best_of` :meth:`optimize_starts`
        (with ``restarts`` = 0 the one descent from ``qpos``)."""
        return self.best_of(self.optimize_starts(qpos))

    def optimize_all(self, qpos: np.ndarray) -> list[GraspResult]:
        """:meth:`optimize` of every row of ``qpos`` (M, nq), the same results; without
        restarts the certificate checks all the rows' descents in one call."""
        if self.params.restarts:
            return [self.optimize(q) for q in qpos]
        return self._certified([self._descend(q) for q in qpos])

    def optimize_starts(self, qpos: np.ndarray) -> list[GraspResult]:
        """The result from ``qpos`` (nq,) and, after it, those from the ``restarts`` palm
        poses drawn around it (:func:`perturb_palm`, seeded by ``qpos`` itself)."""
        starts = [qpos]
        params = self.params
        if params.restarts:
            entropy = np.frombuffer(np.ascontiguousarray(qpos, dtype=float).tobytes(), dtype=np.uint32)
            rng = np.random.default_rng(entropy)
            starts += [perturb_palm(qpos, rng, params.restart_translation_m, params.restart_rotation_deg)
                       for _ in range(params.restarts)]
        return self._certified([self._descend(q) for q in starts])

    def best_of(self, results: list[GraspResult]) -> GraspResult:
        """The result that ``restart_choice`` picks among those within
        ``max_penetration_m`` (among all if none is): least L, or best :meth:`map_fit`
        (fewest label disagreements, or least band violation) then least L; with
        ``iterations`` the QP solves of all of them and the first one's initial L_grasp
        (the given start's). Where some results are proven within the bound
        (``penetration_certified``) the pick is among those alone: the others are within
        it on the optimizer's samples only."""
        choice = self.params.restart_choice
        proven = [r for r in results if r.penetration_certified]
        pool = proven or results
        fits = ([self.map_fit(r.qpos) for r in pool] if choice != "residual" and len(pool) > 1
                else [(0, 0.0)] * len(pool))
        best = pool[restart_pick([r.residual for r in pool], [r.penetration_mm for r in pool], fits,
                                 choice, 1e3 * self.params.max_penetration_m)]
        if len(results) == 1:
            return best
        return dataclasses.replace(best, iterations=sum(r.iterations for r in results),
                                   **_initial_of(results[0]))

    def map_fit(self, qpos: np.ndarray) -> tuple[int, float]:
        """How far the grasp ``qpos`` (nq,) is from reproducing the contact map as a
        demonstration, over the points in use, with d the distance of a point to its
        nearest hand part and delta ``label_contact_distance_m`` (the demo source's rule:
        a point is attractive where d <= delta).

        Returns:
            (disagreements, band violation): the points whose label differs from the one
            that rule gives them at this grasp; and the sum of (d - delta)^2 over
            attractive points with d > delta and of (delta - d)^2 over repulsive points
            with d < delta, m^2 (zero exactly where every label agrees, and it grows with
            how far each point lies on the wrong side).
        """
        self.configuration.update(np.asarray(qpos, dtype=float))
        hand, task = self.hand, self.contact_task
        contact, delta = task.contact, self.params.label_contact_distance_m
        data = self.configuration.data
        if task.reach.min() >= delta:
            # The contact task's nearest parts cover every point nearer than its reach
            # (those within delta among them, but for one exactly at the reach, a
            # measure-zero case): ~40x faster than all the pairs (Barrett, 8192 points).
            # Only an attractive point beyond the reach needs its distance measured.
            index, dist, _, _ = task.nearest(data)
            distance = np.full(len(contact.points), np.inf)
            distance[index] = dist
            far = np.flatnonzero(contact.attractive & np.isinf(distance))
            if far.size:
                distance[far] = nearest_part(hand.model, data, hand.geom_ids, contact.points[far])[0]
        else:
            distance = nearest_part(hand.model, data, hand.geom_ids, contact.points)[0]
        attractive = contact.attractive
        disagreements = int(np.count_nonzero((distance <= delta) != attractive))
        excess = np.where(attractive, distance - delta, delta - distance)
        band = float(np.sum(np.square(np.maximum(excess, 0.0))))
        return disagreements, band

    def _descend(self, qpos: np.ndarray) -> tuple[np.ndarray, GraspResult]:
        """Levenberg-Marquardt from ``qpos`` (nq,), after the drive-out phase if ``qpos``
        penetrates deeper than the bound; see the module docstring. Returns the start of the
        Levenberg-Marquardt phase (``qpos`` or where the drive-out ended) and the result."""
        if self._drive_out is not None:
            self.configuration.update(self.clip_to_limits(qpos))
            self._set_exact_sdf(True)
            if self.penetration_mm() > 1e3 * self.params.max_penetration_m:
                _, out = self._drive_out._descend(qpos)
                result = self._levenberg_marquardt(out.qpos)
                return out.qpos, dataclasses.replace(result, iterations=out.iterations + result.iterations,
                                                     **_initial_of(out))
        return qpos, self._levenberg_marquardt(qpos)

    def _certified(self, descents: list[tuple[np.ndarray, GraspResult]]) -> list[GraspResult]:
        """The results of :meth:`_descend`, checked by the certificate (where there is one)
        in one call. A result it cannot prove within the bound came from steps that the
        samples let through: where the descent's start is proven, it is run again from there
        with every step proven before it is accepted, ``iterations`` counting both runs' QP
        solves. Where the start cannot be proven either (a perturbed start, driven out on
        its samples) the first result stays, marked uncertified."""
        certificate = self.certificate
        if certificate is None:
            return [result for _, result in descents]
        proven = certificate.holds_all(np.array([result.qpos for _, result in descents]))
        checked = []
        for (start, result), ok in zip(descents, proven):
            if not ok:
                start = self.clip_to_limits(start)
                if certificate.holds(start):
                    again = self._levenberg_marquardt(start, certify_steps=True)
                    result = dataclasses.replace(again, iterations=result.iterations + again.iterations,
                                                 penetration_rerun=True, **_initial_of(result))
                    ok = certificate.holds(result.qpos)
            checked.append(dataclasses.replace(result, penetration_certified=bool(ok)))
        return checked

    def _levenberg_marquardt(self, qpos: np.ndarray, certify_steps: bool = False) -> GraspResult:
        params = self.params
        configuration = self.configuration
        configuration.update(self.clip_to_limits(qpos))
        self._set_exact_sdf(not params.grid_sdf_in_iterations)
        self._unfreeze()
        l_grasp_initial = self.contact_task.l_grasp(configuration)
        reached_initial = self.contact_task.attractive_reached(configuration)
        self._freeze()
        value = self.objective()
        reducible = value - self.parked_cost()
        best = (self.true_objective(), configuration.q.copy())
        damping = params.lm_damping
        # The grid SDF errs by up to ~0.5 mm near the surface: keep that much in reserve so
        # the exact depth of the result still meets the bound.
        depth_bound_mm = 1e3 * (params.max_penetration_m - (
            params.grid_penetration_margin_m if params.grid_sdf_in_iterations else 0.0))
        iterations = rejections = 0
        depth_now = self.penetration_mm()
        converged = value < params.absolute_tolerance or reducible <= 0.0
        while not converged and iterations < params.max_iterations:
            iterations += 1
            q_now = configuration.q.copy()
            velocity = self.step(damping)
            if velocity is not None:
                configuration.update(configuration.integrate(velocity, 1.0))
                trial, true_trial, depth = self.scores()
                # Refused like an increase: a step that pushes the hand into the object.
                if depth > max(depth_bound_mm, depth_now) or (
                        certify_steps and not self.certificate.holds(configuration.q)):
                    trial = np.inf
            if velocity is not None and trial < value:
                depth_now = depth
                if true_trial < best[0]:
                    best = (true_trial, configuration.q.copy())
                damping = max(damping / params.lm_decrease, params.lm_min_damping)
                rejections = 0
                converged = (value - trial < params.relative_tolerance * reducible
                             or trial < params.absolute_tolerance)
                self._freeze()  # activations of the accepted point
                value = self.objective()
                reducible = value - self.parked_cost()
            else:
                configuration.update(q_now)
                damping *= params.lm_increase
                rejections += 1
                converged = rejections >= params.max_rejections
        # Activations switch terms on and off, so the true L can rise along a path that
        # lowers the frozen one: the result is the iterate of least true L.
        self._unfreeze()
        self._set_exact_sdf(True)  # the reported residual and penetration are exact
        configuration.update(best[1])
        return GraspResult(
            qpos=configuration.q.copy(), residual=self.objective(),
            l_grasp=self.contact_task.l_grasp(configuration), l_grasp_initial=l_grasp_initial,
            reached_initial=reached_initial,
            iterations=iterations, penetration_mm=self.penetration_mm(), converged=converged)

    def _freeze(self) -> None:
        for task in self.tasks:
            task.freeze(self.configuration)

    def _set_exact_sdf(self, exact: bool) -> None:
        for task in self.tasks:
            task.set_exact_sdf(exact)

    def _unfreeze(self) -> None:
        for task in self.tasks:
            task.unfreeze()

    def evaluate(self, qpos: np.ndarray) -> tuple[float, float]:
        """(L, L_grasp) at ``qpos`` without optimizing (joints not clipped)."""
        self._unfreeze()
        self.configuration.update(np.asarray(qpos, dtype=float))
        return self.objective(), self.contact_task.l_grasp(self.configuration)


@dataclasses.dataclass(frozen=True)
class CouplingBasis:
    """A model's linear joint couplings as a basis of the velocities that keep them.

    With u = q - qpos0 (MuJoCo's joint equality acts on it), a coupled joint f follows an
    independent joint d as u_f = offset + ratio * u_d (chains resolved), or is held at
    u_f = offset where it follows none.

    Attributes:
        basis: (nv, nz) T: every velocity dq = T z that keeps the couplings, z the
            velocities of the DOFs that follow no other (palm included), in nv order.
        gram: (nz, nz) T^T T (a damping d on dq is d T^T T on z).
        follower_adr: (F,) qpos addresses of the coupled joints.
        driver_adr: (F,) qpos address of the joint each follows (-1: none).
        ratio: (F,) du_f / du_d.
        offset: (F,) u_f at u_d = 0, radians or metres.
        driver_lower, driver_upper: (F,) range of each follower's driver within which
            the driver and every joint coupled to it stay inside their ranges.
        qpos0: (nq,) the model's qpos0.
    """

    basis: np.ndarray
    gram: np.ndarray
    follower_adr: np.ndarray
    driver_adr: np.ndarray
    ratio: np.ndarray
    offset: np.ndarray
    driver_lower: np.ndarray
    driver_upper: np.ndarray
    qpos0: np.ndarray

    def couple(self, qpos: np.ndarray) -> np.ndarray:
        """A copy of ``qpos`` (nq,) with each driver clipped to its coupled range and every
        coupled joint set from it."""
        qpos = np.array(qpos, dtype=float)
        driven = self.driver_adr >= 0
        drivers = self.driver_adr[driven]
        qpos[drivers] = np.clip(qpos[drivers], self.driver_lower[driven], self.driver_upper[driven])
        u_driver = np.where(driven, qpos[self.driver_adr] - self.qpos0[self.driver_adr], 0.0)
        qpos[self.follower_adr] = self.qpos0[self.follower_adr] + self.offset + self.ratio * u_driver
        return qpos


def coupling_basis(model: mujoco.MjModel) -> CouplingBasis | None:
    """The couplings of ``model`` as a :class:`CouplingBasis`, or None where it has no
    equality or one that is not an active linear coupling of hinge/slide joints (the
    optimizer then keeps the couplings as equality rows of its QP). It reads the model, not
    the hand card's coupling matrix: the optimizer sees only the model, whose MJCF may hold
    couplings that the card leaves out, and MuJoCo holds the grasp to all of them.

    Raises:
        StageError: the couplings form a cycle.
    """
    if model.neq == 0:
        return None
    one_dof = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))
    follows: dict[int, tuple[int, float, float]] = {}  # joint -> (driver joint or -1, c0, c1)
    for i in range(model.neq):
        joint, driver = int(model.eq_obj1id[i]), int(model.eq_obj2id[i])
        if (model.eq_type[i] != mujoco.mjtEq.mjEQ_JOINT or not model.eq_active0[i]
                or np.any(model.eq_data[i, 2:5] != 0.0) or joint in follows
                or any(int(model.jnt_type[j]) not in one_dof for j in (joint, driver) if j >= 0)):
            return None
        follows[joint] = (driver, float(model.eq_data[i, 0]), float(model.eq_data[i, 1]))

    def resolved(joint: int) -> tuple[int, float, float]:
        driver, offset, ratio, seen = joint, 0.0, 1.0, set()
        while driver in follows:
            if driver in seen:
                name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, driver)
                raise StageError(f"joint couplings form a cycle through '{name}': couple every joint to an "
                                 "independent one")
            seen.add(driver)
            upstream, c0, c1 = follows[driver]
            offset, ratio, driver = offset + ratio * c0, ratio * c1, upstream
        return driver, offset, ratio

    followers = sorted(follows)
    chains = [resolved(j) for j in followers]
    follower_dof = {int(model.jnt_dofadr[j]): chain for j, chain in zip(followers, chains)}
    free = [v for v in range(model.nv) if v not in follower_dof]
    column = {v: k for k, v in enumerate(free)}
    basis = np.zeros((model.nv, len(free)))
    basis[free, range(len(free))] = 1.0
    for dof, (driver, _, ratio) in follower_dof.items():
        if driver >= 0:
            basis[dof, column[int(model.jnt_dofadr[driver])]] = ratio
    qpos0 = model.qpos0.copy()
    driver_adr = np.array([model.jnt_qposadr[d] if d >= 0 else -1 for d, _, _ in chains], dtype=int)
    offset = np.array([c[1] for c in chains])
    ratio = np.array([c[2] for c in chains])

    def driver_range(joint: int, c0: float, c1: float) -> tuple[float, float]:
        """The driver's u range that keeps ``joint`` (u = c0 + c1 u_driver) inside its own."""
        if not model.jnt_limited[joint]:
            return -np.inf, np.inf
        bounds = (model.jnt_range[joint] - qpos0[model.jnt_qposadr[joint]] - c0) / c1
        return float(bounds.min()), float(bounds.max())

    # Each driver's own range, narrowed by every joint that follows it.
    ranges = {driver: driver_range(driver, 0.0, 1.0) for driver, _, _ in chains if driver >= 0}
    for joint, (driver, c0, c1) in zip(followers, chains):
        if driver >= 0:
            lo, hi = driver_range(joint, c0, c1)
            ranges[driver] = (max(ranges[driver][0], lo), min(ranges[driver][1], hi))
    u0 = np.where(driver_adr >= 0, qpos0[driver_adr], 0.0)
    lower = np.array([ranges[d][0] if d >= 0 else -np.inf for d, _, _ in chains]) + u0
    upper = np.array([ranges[d][1] if d >= 0 else np.inf for d, _, _ in chains]) + u0
    return CouplingBasis(basis=basis, gram=basis.T @ basis,
                         follower_adr=model.jnt_qposadr[followers].astype(int), driver_adr=driver_adr,
                         ratio=ratio, offset=offset, driver_lower=lower, driver_upper=upper, qpos0=qpos0)


def guard_points(object_sdf: Any, params: OptimizeParams) -> ContactPoints | None:
    """The object-surface points that guard penetration (``params.guard_spacing_m``), as
    repulsive :class:`ContactPoints`; None when the spacing is 0 or the SDF has no mesh."""
    mesh = getattr(object_sdf, "mesh", None)
    if mesh is None or params.guard_spacing_m <= 0.0:
        return None
    points, normals = surface_guard_points(mesh, params.guard_spacing_m, params.guard_sharp_angle_deg,
                                           edge_spacing_m=params.guard_edge_spacing_m,
                                           crease_radius_m=params.guard_crease_radius_m)
    return ContactPoints(points, normals, np.zeros(len(points), dtype=bool))


def restart_pick(residuals: list[float], depths_mm: list[float], fits: list[tuple[int, float]], choice: str,
                 bound_mm: float) -> int:
    """Index of the result that ``choice`` (``OptimizeParams.restart_choice``) keeps among
    results with these L, penetration depths (mm) and :meth:`GraspOptimizer.map_fit`
    answers: among those within ``bound_mm`` (all if none is), least L (``"residual"``),
    fewest label disagreements (``"labels"``) or least band violation (``"band"``), ties
    by L."""
    within = [i for i, depth in enumerate(depths_mm) if depth <= bound_mm] or list(range(len(residuals)))
    if choice == "labels":
        return min(within, key=lambda i: (fits[i][0], residuals[i]))
    if choice == "band":
        return min(within, key=lambda i: (fits[i][1], residuals[i]))
    return min(within, key=lambda i: residuals[i])


# --------------------------------------------------------------------------------------
# Grasp sets <-> configurations


def dense_penetration_mm(hand: Any, obj: Any, qpos: np.ndarray, samples_per_cm2: float = 25.0,
                         seed: int = 0) -> np.ndarray:
    """Deepest hand-object penetration per grasp from dense surface samples, millimetres
    (0 where they do not overlap): the larger of the hand's collision-geom surfaces inside
    the object (exact signed distance) and the object's surface inside a hand part (a
    corner or edge of the object pressed into a flat part). The hand is sampled
    ``samples_per_cm2`` per cm^2 (25: about a 2 mm spacing) with its boxes' corners and
    edges; the object by ``contact.surface_guard_points`` at that spacing with every mesh
    edge (its vertices included).

    A check of the optimizer's own measure (``GraspResult.penetration_mm``), which looks at
    ``OptimizeParams.hand_samples_per_cm2`` (0.5) hand samples and the guard points
    (``guard_spacing_m``, 4 mm): between them a part can sink a little deeper. On a convex
    object it matches MuJoCo's contact depth against the object's pieces
    (tests/test_optimize.py).

    Args:
        hand: a ``pipeline.hands.Hand``.
        obj: a ``pipeline.objects.PreparedObject`` (its ``mesh`` and ``sdf``).
        qpos: (M, nq) grasps of ``hand``.
        samples_per_cm2: sample density on both surfaces.
        seed: seed of the object-surface sample.

    Returns:
        (M,) depths, millimetres.
    """
    from scipy.spatial import cKDTree

    from pipeline.sample import primitive_surface_points

    geometry = HandGeometry.from_hand(hand, dataclasses.replace(OptimizeParams(), hand_samples_per_cm2=samples_per_cm2))
    # Primitives sampled with their corners and edges (a palm box's corner sinks first).
    spacing = 0.01 / np.sqrt(samples_per_cm2)
    corners = [(k, primitive_surface_points(int(hand.model.geom_type[g]), hand.model.geom_size[g], spacing))
               for k, g in enumerate(geometry.geom_ids) if hand.model.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH]
    extra_geom = np.concatenate([np.full(len(p), k) for k, p in corners]) if corners else np.zeros(0, int)
    extra_local = np.concatenate([p for _, p in corners]) if corners else np.zeros((0, 3))
    # Every mesh edge (an angle of 0), its corners included: where a convex object first
    # presses into a part.
    surface, _ = surface_guard_points(obj.mesh, spacing, sharp_angle_deg=0.0, seed=seed)
    tree = cKDTree(surface)
    model, data = hand.model, mujoco.MjData(hand.model)
    geoms = geometry.geom_ids
    geoms_of_extra = geoms[extra_geom]
    qpos = np.atleast_2d(qpos)
    depth = np.zeros(len(qpos))
    for i, q in enumerate(qpos):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        hand_points = np.concatenate([
            geometry.sample_world(data),
            geom_points_world(data, geoms_of_extra, extra_local)])
        object_side = 0.0
        # A point inside a part lies within the part's bounding sphere.
        for geom, near in zip(geoms, tree.query_ball_point(data.geom_xpos[geoms], geometry.bound_radius)):
            if near:
                object_side = max(object_side, -float(nearest_part(model, data, np.array([geom]),
                                                                   surface[near])[0].min()))
        hand_side = -float(obj.sdf.signed_distance(hand_points).min())
        depth[i] = max(0.0, hand_side, object_side)
    return 1e3 * depth


def grasp_qpos(hand: Any, grasps: GraspSet) -> np.ndarray:
    """(M, nq) configurations of a grasp set (joints from the set's DOFs via the couplings).

    Raises:
        InputError: the set belongs to another hand or its joint names differ.
    """
    if list(grasps.joint_names) != list(hand.joint_names):
        raise InputError(
            f"grasp set of hand '{grasps.hand}' has joints {', '.join(grasps.joint_names)}; "
            f"hand '{hand.name}' has {', '.join(hand.joint_names)}: optimize it with its own hand")
    joints = hand.joints_from_dofs(grasps.dofs) if len(hand.dof_names) < len(hand.joint_names) else grasps.joints
    return hand.qpos(grasps.palm_pos, grasps.palm_quat, joints).reshape(len(grasps), -1)


def palm_pose_facing(hand: Any, target: np.ndarray, approach: np.ndarray, joints: np.ndarray,
                     roll: float = 0.0) -> np.ndarray:
    """qpos (nq,) that puts the palm-centre site at ``target`` with the palm facing ``approach``.

    Args:
        hand: a ``pipeline.hands.Hand``.
        target: (3,) world position of the palm-centre site, metres.
        approach: (3,) world direction the palm should face (the card's approach axis).
        joints: (J,) joint values.
        roll: rotation about the approach direction, radians.
    """
    model = hand.model
    approach = np.asarray(approach, dtype=float) / np.linalg.norm(approach)
    axis = np.asarray(hand.approach_axis, dtype=float)
    # Shortest rotation taking the palm's approach axis onto ``approach``, then the roll.
    quat = np.zeros(4)
    cross = np.cross(axis, approach)
    angle = np.arctan2(np.linalg.norm(cross), axis @ approach)
    rot_axis = cross / np.linalg.norm(cross) if np.linalg.norm(cross) > 1e-9 else _perpendicular(axis)
    mujoco.mju_axisAngle2Quat(quat, rot_axis, angle)
    spin = np.zeros(4)
    mujoco.mju_axisAngle2Quat(spin, approach, roll)
    palm_quat = np.zeros(4)
    mujoco.mju_mulQuat(palm_quat, spin, quat)
    qpos = hand.qpos(np.zeros(3), palm_quat, np.asarray(joints, dtype=float))
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    site = data.site_xpos[hand.palm_site_id] - data.xpos[hand.palm_body_id]
    return hand.qpos(np.asarray(target, dtype=float) - site, palm_quat, np.asarray(joints, dtype=float))


def perturb_palm(qpos: np.ndarray, rng: np.random.Generator, translation_m: float,
                 rotation_deg: float, palm_adr: int = 0) -> np.ndarray:
    """A copy of ``qpos`` (nq,) with its palm (the free joint at ``palm_adr``: position,
    then quaternion) shifted by a length uniform in [0, ``translation_m``] along a
    uniformly random direction and turned by an angle uniform in [0, ``rotation_deg``]
    about a uniformly random axis (world frame, about the palm's origin); joints as given."""
    q = np.array(qpos, dtype=float)
    shift = rng.normal(size=3)
    q[palm_adr:palm_adr + 3] += rng.uniform(0.0, translation_m) * shift / np.linalg.norm(shift)
    axis = rng.normal(size=3)
    turn, turned = np.zeros(4), np.zeros(4)
    mujoco.mju_axisAngle2Quat(turn, axis / np.linalg.norm(axis), np.radians(rng.uniform(0.0, rotation_deg)))
    mujoco.mju_mulQuat(turned, turn, q[palm_adr + 3:palm_adr + 7])
    q[palm_adr + 3:palm_adr + 7] = turned
    return q


def _perpendicular(v: np.ndarray) -> np.ndarray:
    other = np.eye(3)[np.argmin(np.abs(v))]
    w = np.cross(v, other)
    return w / np.linalg.norm(w)


def _split_qpos(hand: Any, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    adr = hand.palm_qpos_adr
    pos = qpos[:, adr:adr + 3]
    quat = qpos[:, adr + 3:adr + 7]
    quat = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    return pos, quat, qpos[:, hand.joint_qpos_adr]


def l_grasp(hand: Any, contact_map: Any, grasps: GraspSet, params: OptimizeParams | None = None,
            seed: int = 0) -> np.ndarray:
    """The paper's L_grasp (contact terms only) of every grasp, as the optimizer defines it.

    Rank and eval import this so that every stage scores grasps the same way; ``seed``
    must be the optimize stage's seed (it picks the same subsample of the contact map).

    Args:
        hand: a ``pipeline.hands.Hand``.
        contact_map: a ``pipeline.contact.ContactMap``.
        grasps: M grasps of that hand.
        params: optimizer parameters (weights, activation); defaults if None.
        seed: subsampling seed.

    Returns:
        (M,) L_grasp values.
    """
    params = params or OptimizeParams()
    geometry = HandGeometry.from_hand(hand, params)
    contact = ContactPoints.select(contact_map, params, seed)
    kinematics = Kinematics(geometry.model, geometry.geom_body)
    task = ContactTask(geometry, kinematics, contact, params)
    configuration = mink.Configuration(geometry.model)
    values = np.empty(len(grasps))
    for i, qpos in enumerate(grasp_qpos(hand, grasps)):
        configuration.update(qpos)
        values[i] = task.l_grasp(configuration)
    return values


# --------------------------------------------------------------------------------------
# Worker processes


_WORKER: GraspOptimizer | None = None


def _init_worker(payload_path: str) -> None:
    global _WORKER
    start_worker()
    hand_geometry, contact, object_sdf, params, certificate = load_payload(payload_path)
    _WORKER = GraspOptimizer(hand_geometry, contact, object_sdf, params, certificate=certificate)


def _run_chunk(qpos: np.ndarray) -> list[GraspResult]:
    assert _WORKER is not None
    return _WORKER.optimize_all(qpos)


def optimize_qpos(hand_geometry: HandGeometry, contact: ContactPoints, object_sdf: Any,
                  qpos: np.ndarray, params: OptimizeParams, workers: int = 1,
                  chunk: int | None = None, description: str = "optimize",
                  certificate: PenetrationCertificate | None = None) -> list[GraspResult]:
    """Optimizes M configurations (M, nq); ``workers`` > 1 uses worker processes, and a
    ``certificate`` proves every result within the depth bound (``GraspOptimizer``).

    Results come back in input order and do not depend on ``workers``. ``chunk`` grasps
    go to a worker at a time; by default about 8 chunks per worker (at most 16 grasps),
    so that no worker is left with a long last chunk while the others idle.
    """
    qpos = np.asarray(qpos, dtype=float).reshape(len(qpos), -1)
    if chunk is None:
        chunk = int(np.clip(np.ceil(len(qpos) / (8 * max(workers, 1))), 1, 16))
    chunks = [qpos[i:i + chunk] for i in range(0, len(qpos), chunk)]
    if workers <= 1 or len(chunks) <= 1:
        optimizer = GraspOptimizer(hand_geometry, contact, object_sdf, params, certificate=certificate)
        # As in a worker: more BLAS threads only spin on the optimizer's 22-column matrices.
        with one_blas_thread():
            return [result for part in track(chunks, description, total=len(chunks))
                    for result in optimizer.optimize_all(part)]
    context = worker_context()
    results: list[GraspResult] = []
    with payload_file((hand_geometry, contact, portable_sdf(object_sdf), params, certificate)) as path, \
            ProcessPoolExecutor(max_workers=min(workers, len(chunks)), mp_context=context,
                                initializer=_init_worker, initargs=(path,)) as pool:
        for part in track(pool.map(_run_chunk, chunks), description, total=len(chunks)):
            results.extend(part)
    return results


# --------------------------------------------------------------------------------------
# The stage


def optimize_grasps(obj: Any, contact_map: Any, grasps: GraspSet, hand: Any, out_dir: Path,
                    params: OptimizeParams, seed: int, workers: int = 1) -> GraspSet:
    """Optimizes every grasp of D against one contact map; writes ``out_dir/grasps.npz``.

    Args:
        obj: the ``PreparedObject`` (its ``sdf`` serves the thumb and intersection terms).
        contact_map: the ``ContactMap`` of one intent.
        grasps: D, M grasps of ``hand`` from the sample stage.
        hand: the ``Hand``.
        out_dir: the (temporary) stage folder.
        params: optimizer parameters.
        seed: seed of the contact-map subsampling.
        workers: worker processes (1: in this process).

    Returns:
        The optimized set (also written), with scores ``residual``, ``l_grasp``,
        ``l_grasp_initial``, ``reached_initial`` (attractive points within reach of the
        input grasp), ``iterations``, ``penetration_mm``, ``converged``,
        ``penetration_certified`` (1 where :class:`PenetrationCertificate` proves the
        depth bound; with ``certify_penetration``), ``penetration_rerun`` (1 where the
        descent was run again under the certificate; with it) and the input's
        ``contact_energy`` (and other input scores) carried over.

    Raises:
        StageError: D is empty.
        InputError / ContactMapError: D belongs to another hand, the map has no attractive point.
    """
    out_dir = Path(out_dir)
    if len(grasps) == 0:
        raise StageError(f"grasp set of '{grasps.object}' / '{grasps.hand}' is empty: "
                         "rerun `contactgrasp sample` with more seeds")
    started = time.perf_counter()
    geometry = HandGeometry.from_hand(hand, params)
    contact = ContactPoints.select(contact_map, params, seed)
    certificate = (PenetrationCertificate(hand, obj, params.max_penetration_m, params.certificate_object_spacing_m)
                   if params.certify_penetration else None)
    results = optimize_qpos(geometry, contact, obj.sdf, grasp_qpos(hand, grasps), params,
                            workers=workers, description=f"optimize {grasps.object}/{hand.name}",
                            certificate=certificate)
    qpos = np.stack([r.qpos for r in results])
    palm_pos, palm_quat, joints = _split_qpos(hand, qpos)
    scores = {k: v for k, v in grasps.scores.items()}
    scores.update({
        "residual": np.array([r.residual for r in results]),
        "l_grasp": np.array([r.l_grasp for r in results]),
        "l_grasp_initial": np.array([r.l_grasp_initial for r in results]),
        "reached_initial": np.array([r.reached_initial for r in results], dtype=float),
        "iterations": np.array([r.iterations for r in results], dtype=float),
        "penetration_mm": np.array([r.penetration_mm for r in results]),
        "converged": np.array([r.converged for r in results], dtype=float),
    })
    if certificate is not None:
        scores["penetration_certified"] = np.array([bool(r.penetration_certified) for r in results], dtype=float)
        scores["penetration_rerun"] = np.array([r.penetration_rerun for r in results], dtype=float)
    optimized = dataclasses.replace(
        grasps, intent=getattr(contact_map, "intent", grasps.intent), palm_pos=palm_pos,
        palm_quat=palm_quat, joints=joints, dofs=hand.dofs_from_joints(joints), scores=scores,
        extra=dict(grasps.extra))
    out_dir.mkdir(parents=True, exist_ok=True)
    optimized.save(out_dir / GRASPS_FILE)
    elapsed = time.perf_counter() - started
    decreased = scores["l_grasp"] < scores["l_grasp_initial"]
    reaching = scores["reached_initial"] > 0
    write_json(out_dir / SUMMARY_FILE, {
        "grasps": len(optimized), "workers": workers, "seconds": elapsed,
        "grasps_per_second": len(optimized) / elapsed,
        "attractive_points": int(contact.attractive.sum()),
        "repulsive_points": int((~contact.attractive).sum()),
        "l_grasp_decreased_fraction": float(decreased.mean()),
        "starts_out_of_reach": int(np.count_nonzero(~reaching)),
        "l_grasp_decreased_fraction_in_reach": float(decreased[reaching].mean()) if reaching.any() else None,
        "median_iterations": float(np.median(scores["iterations"])),
        "max_penetration_mm": float(scores["penetration_mm"].max()),
        "penetration_uncertified": (int(np.count_nonzero(scores["penetration_certified"] == 0.0))
                                    if certificate is not None else None),
        "penetration_reruns": (int(np.count_nonzero(scores["penetration_rerun"]))
                               if certificate is not None else None),
    })
    log.info("optimized %d grasps of %s/%s in %.1f s (%.1f grasps/s); L_grasp decreased on %.0f %%",
             len(optimized), grasps.object, hand.name, elapsed, len(optimized) / elapsed,
             100 * decreased.mean())
    return optimized
