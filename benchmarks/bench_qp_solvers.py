"""QP backends for the optimizer's LM step: on its own QPs, then end to end.

Every LM step of ``pipeline.optimize.GraspOptimizer`` solves one QP: H = W^T W + damping on
the 22 velocities of Allegro's palm and joints, about a thousand inequality rows (joint
limits, the trust region's box, the non-penetration rows), equality rows only where a
coupled hand is stepped through ``mink.solve_ik``. The stage hands it to daqp directly
(``GraspOptimizer.step``); ``OptimizeParams.solver`` names any other backend that qpsolvers
finds installed (``pip install -e ".[qp]"``), called through ``mink.solve_ik``.
Candidate: daqp as the stage calls it. Baselines, same run: every other installed backend.

1. The QPs alone: every ``CAPTURE_EVERY``-th QP that the warm optimizer hands to daqp on
   ``bench_optimize``'s D (mug x Allegro, 122 grasps, each intent) is kept, then solved by
   daqp as the stage calls it and by every backend through ``qpsolvers.solve_qp``
   (daqp included: what the generic layer costs), ``ROUNDS`` rounds with the backends
   alternating, every QP timed on its own. Against daqp's answer: the largest difference
   of the step, the largest constraint violation, the objective's excess.
2. End to end: a ``GraspOptimizer`` with ``solver`` set to daqp and to each backend within
   ``SLOW_FACTOR`` of it on the QPs, on the same D, without the penetration certificate
   (its reruns are not the QP's), ``E2E_ROUNDS`` rounds alternating: CPU ms per QP solve,
   solves per grasp, the final L against daqp's.

Writes reports/benchmarks/qp_solvers.md (~5 min on 2 cores).
Run: ``.venv/bin/python -m benchmarks.bench_qp_solvers``
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
import warnings
from pathlib import Path
from unittest import mock

import numpy as np

from benchmarks.bench_optimize import HAND, OBJECT, small_d
from benchmarks.common import markdown_table, write_report

CAPTURE_EVERY = 5
"""Every this many-th QP of the warm optimizer's descents is kept for the QP table."""
ROUNDS = 3
"""Rounds of the QP table, every backend once a round, so the host's drift falls on all."""
PILOT_QPS = 20
"""QPs of the pilot that sorts the backends into fast and slow."""
SLOW_FACTOR = 5.0
"""A backend slower than this times daqp on the pilot is timed on ``SLOW_QPS`` QPs only."""
SLOW_QPS = 120
E2E_BUDGET_S = 30.0
"""CPU seconds after which a backend's first end-to-end round stops at the next grasp."""
E2E_ROUNDS = 3
"""Rounds of the end-to-end table, the backends alternating."""
EQUALITY = 5
"""daqp's sense flag of an equality row."""
BACKEND_OPTIONS = {"highs": {"time_limit": 1.0}}
"""Options handed to a backend in the QP table: HiGHS's QP solver can run for minutes on a
single one of these QPs, so it gets a second each (a QP it stops on counts as a failure)."""


@dataclasses.dataclass(frozen=True)
class CapturedQP:
    """One QP as the optimizer hands it to daqp: min 1/2 x^T H x + c^T x, A x <= upper
    (rows flagged ``EQUALITY`` in ``sense``: A x = upper)."""

    H: np.ndarray
    c: np.ndarray
    A: np.ndarray
    upper: np.ndarray
    lower: np.ndarray
    sense: np.ndarray

    def objective(self, x: np.ndarray) -> float:
        return float(0.5 * x @ self.H @ x + self.c @ x)

    def violation(self, x: np.ndarray) -> float:
        """The largest violation of a row by x (0 where it satisfies them all)."""
        if not len(self.upper):
            return 0.0
        excess = self.A @ x - self.upper
        equality = self.sense == EQUALITY
        excess[equality] = np.abs(excess[equality])
        return float(max(excess.max(), 0.0))


def capture_qps(optimizer, qpos: np.ndarray, every: int) -> list[CapturedQP]:
    """Every ``every``-th QP that ``optimizer`` (solver daqp) hands to ``daqp.solve``
    while it optimizes the rows of ``qpos`` (M, nq)."""
    import daqp

    solve = daqp.solve
    seen: list[CapturedQP] = []
    count = 0

    def recording(H, c, A, upper, lower, sense, **kwargs):
        nonlocal count
        if count % every == 0:
            seen.append(CapturedQP(*(np.array(a, copy=True) for a in (H, c, A, upper, lower, sense))))
        count += 1
        return solve(H, c, A, upper, lower, sense, **kwargs)

    with mock.patch.object(daqp, "solve", recording):
        for q in qpos:
            optimizer.optimize(q)
    for qp in seen:
        inequality = qp.sense != EQUALITY
        if np.any(qp.lower[inequality] > -1e29):
            raise RuntimeError("a captured QP has lower bounds on its rows: the qpsolvers form below drops them")
    return seen


def stage_daqp(qp: CapturedQP) -> np.ndarray | None:
    """daqp called as ``GraspOptimizer.step`` calls it."""
    import daqp

    x, _, exitflag, _ = daqp.solve(qp.H, qp.c, qp.A, qp.upper, qp.lower, qp.sense)
    return np.asarray(x) if exitflag > 0 else None


def through_qpsolvers(name: str):
    """A function solving a :class:`CapturedQP` with backend ``name`` through
    ``qpsolvers.solve_qp`` (its rows as G x <= h and A x = b, ``BACKEND_OPTIONS``)."""
    import qpsolvers

    options = BACKEND_OPTIONS.get(name, {})

    def solve(qp: CapturedQP) -> np.ndarray | None:
        equality = qp.sense == EQUALITY
        inequality = ~equality
        return qpsolvers.solve_qp(
            qp.H, qp.c,
            G=qp.A[inequality] if inequality.any() else None, h=qp.upper[inequality] if inequality.any() else None,
            A=qp.A[equality] if equality.any() else None, b=qp.upper[equality] if equality.any() else None,
            solver=name, **options)

    return solve


def guarded(solve, qp: CapturedQP) -> np.ndarray | None:
    """``solve(qp)``, None where it raises or answers with a non-finite step."""
    try:
        x = solve(qp)
    except Exception:  # noqa: BLE001 - a backend's failure is a row of the table, not the end of the run
        return None
    return None if x is None or not np.all(np.isfinite(x)) else np.asarray(x)


def time_backends(qps: list[CapturedQP], backends: dict, rounds: int) -> tuple[dict, dict, dict]:
    """Every backend on ``qps`` (the slow ones on the first ``SLOW_QPS``), ``rounds`` rounds
    alternating, every QP timed on its own.

    Returns:
        (per backend the indices of the QPs it solved, per backend (rounds, len(indices))
        seconds per QP, per backend its answers of the last round).
    """
    pilot = qps[:PILOT_QPS]

    def pilot_time(solve) -> float:
        start = time.perf_counter()
        for qp in pilot:
            guarded(solve, qp)
        return time.perf_counter() - start

    reference = pilot_time(backends["daqp, as the stage calls it"])
    indices = {name: np.arange(len(qps) if pilot_time(solve) <= SLOW_FACTOR * reference else min(SLOW_QPS, len(qps)))
               for name, solve in backends.items()}
    seconds = {name: np.zeros((rounds, len(index))) for name, index in indices.items()}
    answers: dict[str, list] = {}
    for round_ in range(rounds):
        for name, solve in backends.items():
            found = []
            for k, i in enumerate(indices[name]):
                start = time.perf_counter()
                x = guarded(solve, qps[i])
                seconds[name][round_, k] = time.perf_counter() - start
                found.append(x)
            answers[name] = found
    return indices, seconds, answers


def qp_rows(intent: str, qps: list[CapturedQP], backends: dict) -> tuple[list[list], dict[str, float]]:
    """The QP table's rows of one intent, and per backend its time per QP over daqp's."""
    indices, seconds, answers = time_backends(qps, backends, ROUNDS)
    stage = "daqp, as the stage calls it"
    reference = answers[stage]
    rows, ratios = [], {}
    for name in backends:
        index = indices[name]
        per_qp = np.median(seconds[name].mean(axis=1))
        # daqp's own time on the same QPs, in the same rounds.
        theirs = np.median(seconds[stage][:, index].mean(axis=1))
        solved = [(qps[i], x, reference[i]) for i, x in zip(index, answers[name]) if x is not None]
        failures = len(index) - len(solved)
        step_diff = max((np.abs(x - r).max() for _, x, r in solved if r is not None), default=np.nan)
        violation = max((qp.violation(x) for qp, x, _ in solved), default=np.nan)
        excess = [(qp.objective(x) - qp.objective(r)) / max(abs(qp.objective(r)), 1e-300)
                  for qp, x, r in solved if r is not None]
        ratios[name] = float(per_qp / theirs)
        rows.append([intent, name, len(index), f"{1e6 * per_qp:.0f}", f"{ratios[name]:.2f}", failures,
                     f"{step_diff:.1e}", f"{violation:.1e}", f"{max(excess, default=np.nan):.1e}"])
    return rows, ratios


def end_to_end(hand, contact_map, sdf, qpos: np.ndarray, solvers: list[str]) -> dict[str, dict]:
    """Per backend: the optimizer with ``solver`` = it on the rows of ``qpos`` (in the first
    round until ``E2E_BUDGET_S`` CPU seconds are spent, later rounds the same grasps),
    ``E2E_ROUNDS`` rounds with the backends alternating.

    Returns:
        {backend: {"results": its results, "cpu_s": (E2E_ROUNDS,) CPU seconds of each round}}.
    """
    from pipeline.optimize import GraspOptimizer
    from pipeline.params import OptimizeParams
    from pipeline.tasks import ContactPoints, HandGeometry

    optimizers = {}
    for name in solvers:
        params = dataclasses.replace(OptimizeParams(), solver=name, certify_penetration=False)
        optimizers[name] = GraspOptimizer(HandGeometry.from_hand(hand, params),
                                          ContactPoints.select(contact_map, params, 0), sdf, params)
        optimizers[name].optimize(qpos[0])  # kernels and the backend's first-call costs
    found = {name: {"results": [], "cpu_s": np.zeros(E2E_ROUNDS)} for name in solvers}
    for round_ in range(E2E_ROUNDS):
        for name, optimizer in optimizers.items():
            grasps = qpos if round_ == 0 else qpos[:len(found[name]["results"])]
            results, cpu_s = [], 0.0
            for q in grasps:
                start = time.process_time()
                results.append(optimizer.optimize(q))
                cpu_s += time.process_time() - start
                if round_ == 0 and cpu_s > E2E_BUDGET_S:
                    break
            found[name]["results"], found[name]["cpu_s"][round_] = results, cpu_s
    return found


def e2e_rows(intent: str, found: dict[str, dict]) -> tuple[list[list], dict[str, np.ndarray]]:
    """The end-to-end table's rows of one intent, and per backend its time per QP solve over
    daqp's in each round (E2E_ROUNDS,)."""
    reference = found["daqp"]
    ref_ms = reference["cpu_s"] / sum(r.iterations for r in reference["results"])
    rows, ratios = [], {}
    for name, run in found.items():
        results = run["results"]
        solves = sum(r.iterations for r in results)
        ms = run["cpu_s"] / solves
        ratios[name] = ms / ref_ms
        ratio = np.array([r.residual / d.residual for r, d in zip(results, reference["results"])])
        rows.append([intent, name if name != "daqp" else "daqp (the stage's direct call)", len(results),
                     f"{1e3 * np.median(ms):.2f}", f"{np.median(ratios[name]):.2f}", f"{solves / len(results):.1f}",
                     float(np.median([r.residual for r in results])), float(np.median(ratio)),
                     f"{np.count_nonzero(np.abs(ratio - 1.0) <= 0.01)} of {len(results)}",
                     f"{max(r.penetration_mm for r in results):.2f}",
                     f"{ratios[name].min():.2f}-{ratios[name].max():.2f}"])
    return rows, ratios


def main() -> None:
    import qpsolvers

    from pipeline.hands import load_hand
    from pipeline.optimize import GraspOptimizer, grasp_qpos
    from pipeline.params import OptimizeParams
    from pipeline.tasks import ContactPoints, HandGeometry
    from pipeline.threads import one_blas_thread

    # qpsolvers turns dense matrices into sparse ones for the sparse backends, with a warning per call.
    warnings.simplefilter("ignore")
    others = sorted(name for name in qpsolvers.available_solvers if name != "daqp")
    if not others:
        raise SystemExit("bench_qp_solvers: qpsolvers finds no backend besides daqp; "
                         "install them with: pip install -e '.[qp]' (make setup does)")
    backends = {"daqp, as the stage calls it": stage_daqp, "daqp (qpsolvers)": through_qpsolvers("daqp")}
    backends.update({f"{name} (qpsolvers)": through_qpsolvers(name) for name in others})
    hand = load_hand(HAND)
    params = OptimizeParams()
    started = time.perf_counter()
    qp_table, e2e_table, sizes = [], [], []
    e2e_ratios: dict[str, list[np.ndarray]] = {}  # per backend, per intent its rounds' ratios
    with tempfile.TemporaryDirectory() as tmp, one_blas_thread():
        tmp = Path(tmp)
        obj, D, _, contact_maps = small_d(tmp, hand)
        qpos = grasp_qpos(hand, D)
        for intent, contact_map in contact_maps.items():
            optimizer = GraspOptimizer(HandGeometry.from_hand(hand, params), ContactPoints.select(contact_map, params, 0),
                                       obj.sdf, params)
            optimizer.optimize(qpos[0])
            qps = capture_qps(optimizer, qpos, CAPTURE_EVERY)
            row_counts = np.array([len(qp.upper) for qp in qps])
            sizes.append(f"{intent}: {len(qps)} QPs, {qps[0].H.shape[0]} unknowns, rows median "
                         f"{np.median(row_counts):.0f} (range {row_counts.min()}-{row_counts.max()})")
            rows, qp_ratios = qp_rows(intent, qps, backends)
            qp_table += rows
            near = [name for name in others if qp_ratios[f"{name} (qpsolvers)"] <= SLOW_FACTOR]
            rows, ratios = e2e_rows(intent, end_to_end(hand, contact_map, obj.sdf, qpos, ["daqp", *near]))
            e2e_table += rows
            for name in near:
                e2e_ratios.setdefault(name, []).append(ratios[name])
    fastest_qp = min((row for row in qp_table if not row[1].startswith("daqp")), key=lambda row: float(row[4]))
    fastest_e2e = min((row for row in e2e_table if not row[1].startswith("daqp")), key=lambda row: float(row[4]),
                      default=None)
    fastest_line = (f"Of the other backends, the fastest end to end: {fastest_e2e[1]} ({fastest_e2e[0]}) at "
                    f"{fastest_e2e[4]}x daqp's time per QP solve." if fastest_e2e else
                    f"No other backend came within {SLOW_FACTOR:g}x of daqp on the QPs.")
    # Faster in every round, on every intent: the host's drift alone does not do that.
    beaten = sorted(name for name, per_intent in e2e_ratios.items()
                    if len(per_intent) == len(contact_maps) and max(r.max() for r in per_intent) < 1.0)
    verdict = ("No other backend is faster than daqp in every round on both intents: the stage keeps "
               "daqp (`OptimizeParams.solver`)." if not beaten else
               "Faster than daqp in every round on both intents: " + ", ".join(beaten)
               + ": a case for changing `OptimizeParams.solver`'s default.")
    write_report("qp_solvers", "optimize: QP backends for the LM step", f"""
Object `{OBJECT}` (bundled), hand `{HAND}`, `bench_optimize`'s D ({len(qpos)} grasps), one BLAS
thread (as the stage's workers run), {(time.perf_counter() - started) / 60:.1f} min in all.
Backends installed: daqp and {", ".join(others) or "no other"} (`pip install -e ".[qp]"`).

## The QPs alone

Every {CAPTURE_EVERY}th QP that the warm optimizer (stage defaults) hands to daqp on the D,
solved again by each backend; {ROUNDS} rounds with the backends alternating, every QP timed
on its own, the median round's mean per QP. A backend more than {SLOW_FACTOR:g}x slower
than daqp on the first {PILOT_QPS} QPs is timed on the first {SLOW_QPS} only. Options given:
{"; ".join(f"{name} {options}" for name, options in BACKEND_OPTIONS.items())} (HiGHS's QP solver
ran for minutes on single QPs without a limit; a QP it stops on is a failure). *x daqp*
divides by the stage's daqp time on the same QPs in the same rounds. Against the stage's
daqp answer: the largest difference of the step (any component; metres for the palm's
translation, radians otherwise), the largest violation of a row, and the largest excess of
the objective (relative; negative: lower than daqp's, within the backend's tolerance).
{"; ".join(sizes)}.

{markdown_table(["intent", "backend", "QPs", "us per QP", "x daqp", "failures", "max step difference",
                 "max row violation", "max objective excess"], qp_table)}

Of the other backends, the fastest here: {fastest_qp[1]} on the {fastest_qp[0]} QPs at
{fastest_qp[4]}x daqp's time.

## End to end

The optimizer with `OptimizeParams.solver` set to daqp (the stage's direct call) and to
each backend within {SLOW_FACTOR:g}x of it on that intent's QPs above (through `mink.solve_ik`
and qpsolvers; a slower one cannot come near daqp here) on the D, without the penetration certificate, one warm optimizer each, {E2E_ROUNDS} rounds with
the backends alternating (the first stopping after the grasp that passes {E2E_BUDGET_S:g} CPU
seconds), the median round's time and the range of the rounds' ratios to daqp's time in
the same round. *L / daqp's*: median over the same grasps of
each final L divided by daqp's; different backends' answers differ within their tolerances,
and a descent that takes a different step goes on to a different end.

{markdown_table(["intent", "backend", "grasps", "CPU ms per QP solve", "x daqp", "QP solves per grasp",
                 "median L", "median L / daqp's", "L within 1 % of daqp's", "max penetration mm",
                 "x daqp, range of the rounds"], e2e_table)}

{fastest_line} {verdict}
""")


if __name__ == "__main__":
    main()
