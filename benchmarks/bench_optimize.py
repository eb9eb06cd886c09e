"""Optimize throughput and quality on a sampled D, against scipy's least_squares.

Candidate: :func:`pipeline.optimize.optimize_grasps` (LM steps through ``mink.solve_ik``
with daqp, analytic Jacobians, worker processes) on a D that the sampler
makes for the bundled mug and the Allegro hand, against the mug's ``use`` spec.
Baseline, same run: the same objective (fixed-length residual vector: every contact
point, every hand sample, the thumb point) solved per grasp by
``scipy.optimize.least_squares`` (method 'trf', joint limits as bounds, 2-point finite
differences), final residuals compared grasp by grasp. Also reported: L_grasp decrease
vs the unoptimized input, penetration, iterations, CPU seconds (the machine is shared:
grasps per CPU-second move less with the load than grasps per second), the steady rate
of one warm optimizer (no process start-up) and the start-up cost of two workers (forked,
as the stage starts them here, and spawned, as on macOS or from a threaded process), from
which the time of a 2048-grasp D on 2 cores is estimated; then that time measured: a
full-size D of the same object and hand optimized on 2 workers for each of the object's
intents, and the L_grasp goal checked on Barrett's and human20's full-size D too. Last, looser
stopping tolerances on that D, and a screen on the loosest: what they save against which
grasps they rank on top. And where one QP solve's time goes: the compiled kernels, daqp and
MuJoCo against the Python around them, which bounds what removing that Python could gain;
and what the cull of hand samples by their grid cell and finding nearest parts afresh at every
configuration save, each against its alternative, alternating.
Run as ``.venv/bin/python -m benchmarks.bench_optimize``.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import itertools
import multiprocessing
import os
import pickle
import resource
import tempfile
import time
from pathlib import Path
from unittest import mock

import mujoco
import numpy as np

from benchmarks.common import markdown_table, write_report

ROOT = Path(__file__).resolve().parent.parent
OBJECT = "mug"
HAND = "allegro"
APPROACH_POINTS = 6
"""Sampler seeds of this benchmark's D: 6 points x 4 rolls x 4 distances x 2 kept."""
FULL_SIZE_INTENTS = ("use", "handoff")
"""Intents whose maps optimize a full-size D (the stage's default sampler size, >= 2048
grasps) on 2 workers: the goal measured directly, not estimated."""
OTHER_HANDS = ("barrett", "human20")
"""Hands whose full-size D is also optimized for each intent: the L_grasp goal holds for
every hand, and these two keep the paper's 2 cm attraction reach (Allegro's card: 5 cm)."""
DAMPING_SWEEP = (25.0, 3.0, 1.0, 0.3)
"""Initial LM damping values compared on the same D (25: the authors', the default)."""
BASELINE_GRASPS = 6
"""Grasps solved by the scipy baseline (it is slow: one objective call per FD column)."""
TOLERANCE_SWEEP = (0.02, 0.05)
"""Looser stops (``OptimizeParams.relative_tolerance``, default 0.01) run on the full-size D
of the first intent: what ending each descent sooner saves, and what it does to the
grasps that rank on top."""
RECHECK_SAMPLES_PER_CM2 = 100.0
"""Density of the finer dense measure (1 mm apart) that rechecks the deepest grasps: the
25-per-cm^2 measure's box edges lie where the optimizer's own edge samples do (both 2 mm
apart), so on its own it cannot see an edge sinking in between them."""
RECHECK_FROM_MM = 1.4
"""Grasps whose 25-per-cm^2 dense depth exceeds this are rechecked at 1 mm (the finer
measure is ~4x slower per grasp, too slow for all of a full-size D)."""
SCREEN_SHARE = 0.1
"""Share of D, lowest L first, that the screen (the loosest stop's run) hands on to be
optimized again from where it stopped, at the default tolerance."""
HOST_PROBE_GRASPS = 48
"""Grasps of the small D that the warm optimizer solves again just before each full-size
row (one BLAS thread, ~1-2 s): the same work every time, so its rate per CPU-second shows
how far the shared host's speed moves within a run. A second or two does not stand for a
row's minute (the b1ae597 run: a probe at 0.59x before a row that ran 1.11x faster), so the
report gives the spread and corrects no row by it."""
FULL_SIZE_ROUNDS = 3
"""Runs of each full-size row of the goal (the stage's defaults and the same without the
certificate), the two taking turns in an order that flips each round. One run is one
stretch of a shared host whose speed moves 1.5-1.9x within this benchmark (its host
probes, b1ae597 to acb0f02): the rows give the fastest run, the one its neighbours slowed
least (timeit's convention), every run's rate beside it, and how many runs met the goal."""
AB_ROUNDS = 3
"""Rounds of each A/B on the warm optimizer (the cell cull of hand samples, the candidate
margin): both variants alternating, so that the host's drift falls on both alike."""
AB_CHUNK = 4
"""Grasps each variant of an A/B runs before the other takes its turn."""
AB_CANDIDATE_MARGIN_M = 0.01
"""The candidate margin that the default (0: each point's nearest part found afresh at
every configuration) is measured against: the default until 696725a."""


class FixedResidual:
    """The optimizer's objective as a fixed-length vector for scipy (one slot per term)."""

    def __init__(self, optimizer, qpos0: np.ndarray):
        self.optimizer = optimizer
        self.qpos0 = qpos0.copy()
        self.model = optimizer.hand.model
        self.n_points = len(optimizer.contact_task.contact.points)
        self.n_samples = len(optimizer.hand.sample_local)

    def qpos(self, x: np.ndarray) -> np.ndarray:
        q = self.qpos0.copy()
        mujoco.mj_integratePos(self.model, q, x, 1.0)
        return q

    def __call__(self, x: np.ndarray) -> np.ndarray:
        opt = self.optimizer
        opt.configuration.update(self.qpos(x))
        out = np.zeros(self.n_points + 2 * self.n_samples + 2)
        contact = opt.contact_task.state(opt.configuration)
        slots = contact["index"][contact["selected"]]
        out[slots] = contact["error"]
        parked = contact["constant"]
        out[-1] = np.sqrt(parked)
        thumb = opt.thumb_task.state(opt.configuration)["error"]
        out[-2] = thumb[0] if thumb.size else 0.0
        pen = opt.penetration_task.compute_error(opt.configuration)
        out[self.n_points:self.n_points + pen.size] = np.sort(pen)
        selfc = opt.self_task.compute_error(opt.configuration)
        out[self.n_points + self.n_samples:self.n_points + self.n_samples + selfc.size] = np.sort(selfc)[:self.n_samples]
        return out


def scipy_baseline(optimizer, qpos0: np.ndarray, max_nfev: int) -> tuple[float, float, int, float]:
    """(final L, seconds, function evaluations, penetration mm) of least_squares from qpos0."""
    from scipy.optimize import least_squares

    model = optimizer.hand.model
    qpos0 = optimizer.clip_to_limits(qpos0)
    residual = FixedResidual(optimizer, qpos0)
    lower = np.full(model.nv, -np.inf)
    upper = np.full(model.nv, np.inf)
    for joint in range(model.njnt):
        if model.jnt_type[joint] in (2, 3) and model.jnt_limited[joint]:
            adr, dof = model.jnt_qposadr[joint], model.jnt_dofadr[joint]
            lower[dof] = model.jnt_range[joint, 0] - qpos0[adr]
            upper[dof] = model.jnt_range[joint, 1] - qpos0[adr]
    lower, upper = np.minimum(lower, -1e-9), np.maximum(upper, 1e-9)
    optimizer._unfreeze()
    start = time.perf_counter()
    result = least_squares(residual, np.zeros(model.nv), bounds=(lower, upper), method="trf",
                           diff_step=1e-6, max_nfev=max_nfev)
    seconds = time.perf_counter() - start
    optimizer.configuration.update(residual.qpos(result.x))
    return optimizer.true_objective(), seconds, int(result.nfev), optimizer.penetration_mm()


COLD_START = """
import pickle, sys, time
start = time.perf_counter()
from pipeline.optimize import GraspOptimizer
geometry, contact, sdf, params, qpos = pickle.load(open(sys.argv[1], "rb"))
optimizer = GraspOptimizer(geometry, contact, sdf, params)
ready = time.perf_counter()
optimizer.optimize(qpos[0])
first = time.perf_counter()
optimizer.optimize(qpos[1])
print(ready - start, first - ready, time.perf_counter() - first)
"""
"""A fresh process: imports + optimizer, first grasp (compiles or loads the numba kernels),
second grasp (steady state), seconds."""


def process_start(payload: Path, numba_cache: Path | None) -> list[float]:
    """[start-up s, first grasp s, second grasp s] of a fresh process; with ``numba_cache``
    an empty folder, the kernels are compiled as on a machine that never ran them."""
    import subprocess
    import sys

    env = dict(os.environ)
    if numba_cache is not None:
        env["NUMBA_CACHE_DIR"] = str(numba_cache)
    out = subprocess.run([sys.executable, "-c", COLD_START, str(payload)], cwd=ROOT, env=env,
                         capture_output=True, text=True, check=True).stdout
    return [float(x) for x in out.split()[-3:]]


def optimize_in_chunks(optimizer, qpos: np.ndarray, chunk: int = 16) -> list:
    """``optimizer.optimize_all`` on ``chunk`` rows of ``qpos`` (M, nq) at a time, as a worker
    of the stage gets them (the certificate checks a chunk's descents in one call)."""
    return [result for i in range(0, len(qpos), chunk) for result in optimizer.optimize_all(qpos[i:i + chunk])]


@contextlib.contextmanager
def cpu_in(instance, method: str):
    """Times ``instance.method`` while the block runs: yields a one-item list that every
    call adds its process CPU seconds to."""
    function, spent = getattr(instance, method), [0.0]

    def timed(*args, **kwargs):
        start = time.process_time()
        try:
            return function(*args, **kwargs)
        finally:
            spent[0] += time.process_time() - start

    with mock.patch.object(instance, method, timed):
        yield spent


def recheck_deepest(hand, obj, qpos: np.ndarray, dense_mm: np.ndarray) -> np.ndarray:
    """The grasps of ``qpos`` (M, nq) whose dense depth ``dense_mm`` (M,) exceeds
    ``RECHECK_FROM_MM``, measured again at ``RECHECK_SAMPLES_PER_CM2``: (K,) mm."""
    from pipeline.optimize import dense_penetration_mm

    deep = np.flatnonzero(dense_mm > RECHECK_FROM_MM)
    if deep.size == 0:
        return np.zeros(0)
    return dense_penetration_mm(hand, obj, qpos[deep], samples_per_cm2=RECHECK_SAMPLES_PER_CM2)


def same_grasps(hand, first, again) -> bool:
    """Whether two optimized sets of the same D hold bitwise the same grasps and scores."""
    from pipeline.optimize import grasp_qpos

    return (np.array_equal(grasp_qpos(hand, first), grasp_qpos(hand, again))
            and first.scores.keys() == again.scores.keys()
            and all(np.array_equal(first.scores[key], again.scores[key]) for key in first.scores))


def recheck_cell(finer_mm: np.ndarray) -> str:
    """'grasps / max mm / deeper than 2 mm' of a :func:`recheck_deepest` answer."""
    return f"{finer_mm.size} / {finer_mm.max(initial=0.0):.2f} / {np.count_nonzero(finer_mm > 2.0)}"


def hand_quality_row(label: str, result, seconds: float, dense_mm: np.ndarray) -> list:
    """A row of the per-hand table: L_grasp against the start's, L, iterations, rate, depth."""
    scores = result.scores
    decreased = scores["l_grasp"] < scores["l_grasp_initial"]
    ratio = scores["l_grasp"] / np.maximum(scores["l_grasp_initial"], 1e-12)
    return [label, len(decreased), f"{100 * decreased.mean():.1f} %", float(np.median(ratio)),
            float(np.median(scores["residual"])), float(np.mean(scores["iterations"])), len(decreased) / seconds,
            f"{100 * np.mean(dense_mm > 2.0):.1f} %", float(dense_mm.max())]


def tolerance_row(label: str, result, seconds: float, reference_top: np.ndarray, top_k: int) -> list:
    """A row of the stopping-tolerance table: rate, iterations, L, and how many of the
    default run's top ``top_k`` grasps (indices into D) this run ranks in its own top."""
    from pipeline.rank import ranking_order

    residual = result.scores["residual"]
    top = ranking_order(residual)[:top_k]
    decreased = result.scores["l_grasp"] < result.scores["l_grasp_initial"]
    return [label, len(residual), seconds, len(residual) / seconds, float(np.mean(result.scores["iterations"])),
            float(np.median(residual)), float(residual[top[0]]), float(np.median(residual[top])),
            f"{len(set(top.tolist()) & set(reference_top.tolist()))} / {top_k}", f"{100 * decreased.mean():.1f} %"]


def small_d(tmp: Path, hand) -> tuple:
    """The benchmark's object prepared under ``tmp``, its small D for ``hand``
    (``APPROACH_POINTS`` sampler seeds) and a contact map of every intent of
    ``FULL_SIZE_INTENTS`` from the object's specs: what this benchmark and those that reuse
    its D (``bench_optimize_steps``, ``bench_qp_solvers``) optimize.

    Returns:
        (PreparedObject, the D (``GraspSet``), the sampler's wall seconds, {intent: ContactMap}).
    """
    from pipeline.contact import build_contact_map
    from pipeline.objects import PreparedObject, prepare_object
    from pipeline.params import ContactParams, PrepareParams, SampleParams
    from pipeline.sample import sample_grasps

    prepare_object(ROOT / "objects" / OBJECT / "mesh.obj", OBJECT, tmp / "prepare", PrepareParams())
    obj = PreparedObject.load(tmp / "prepare")
    started = time.perf_counter()
    sample_params = dataclasses.replace(SampleParams(), n_approach_points=APPROACH_POINTS, min_grasps=1,
                                        max_approach_points=APPROACH_POINTS)
    D = sample_grasps(obj, hand, tmp / "sample", sample_params, seed=0)
    sample_seconds = time.perf_counter() - started
    contact_maps = {intent: build_contact_map(obj, intent, tmp / f"contact_{intent}", ContactParams(), seed=0,
                                              spec=ROOT / "objects" / OBJECT / f"{intent}.json")
                    for intent in FULL_SIZE_INTENTS}
    return obj, D, sample_seconds, contact_maps


def host_speed(optimizer, qpos: np.ndarray) -> float:
    """Grasps per CPU-second of the warm ``optimizer`` on ``qpos`` (M, nq), one BLAS thread."""
    from pipeline.threads import one_blas_thread

    with one_blas_thread():
        start = time.process_time()
        optimize_in_chunks(optimizer, qpos)
        return len(qpos) / (time.process_time() - start)


def cpu_seconds() -> float:
    """CPU time of this process and of its finished children (the workers), seconds."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def alternating_ab(variants: dict, qpos: np.ndarray, rounds: int) -> tuple[dict[str, float], bool]:
    """Each named variant, a (warm optimizer, context factory) pair, on every configuration
    of ``qpos`` (M, nq) inside its context, one BLAS thread, ``rounds`` times. The variants
    take turns every :data:`AB_CHUNK` grasps, in an order that flips each turn: the shared
    host's speed moves within seconds, and turns of a whole D each (5-10 s) put one variant
    on a faster stretch than the other (the 1d43c92 run, handoff: 0.97x against 1.09-1.10x alternating
    every 4 grasps).

    Returns:
        (median over the rounds of each variant's CPU ms per QP solve, whether every result
        (qpos, L, depth, iterations) is bitwise the same for all of them).
    """
    from pipeline.threads import one_blas_thread

    names = list(variants)
    per_solve: dict[str, list[float]] = {name: [] for name in names}
    found: dict[str, list] = {}
    with one_blas_thread():
        for _ in range(rounds):
            seconds, solves = dict.fromkeys(names, 0.0), dict.fromkeys(names, 0)
            found = {name: [] for name in names}
            for turn, first in enumerate(range(0, len(qpos), AB_CHUNK)):
                for name in (names if turn % 2 == 0 else names[::-1]):
                    optimizer, context = variants[name]
                    with context():
                        start = time.process_time()
                        results = [optimizer.optimize(q) for q in qpos[first:first + AB_CHUNK]]
                        seconds[name] += time.process_time() - start
                    solves[name] += sum(r.iterations for r in results)
                    found[name] += results
            for name in names:
                per_solve[name].append(1e3 * seconds[name] / solves[name])
    records = [np.array([np.concatenate([r.qpos, [r.residual, r.penetration_mm, r.iterations]]) for r in results])
               for results in found.values()]
    return ({name: float(np.median(times)) for name, times in per_solve.items()},
            all(np.array_equal(records[0], other) for other in records[1:]))


def cull_ab(optimizer, sdf, qpos: np.ndarray, rounds: int) -> tuple[float, float, bool]:
    """:func:`alternating_ab` of the warm ``optimizer`` with the penetration task's cell cull
    and without it (``sdf``'s cell bound made -inf, so every sample of a near geom is queried).

    Returns:
        (median CPU ms per QP solve with the cull, the same without it, results bitwise the same).
    """
    never = np.full(len(sdf.cell_minima()), -np.inf)

    def no_cull() -> contextlib.ExitStack:
        stack = contextlib.ExitStack()
        stack.enter_context(mock.patch.object(sdf, "cell_minima", lambda: never))
        stack.enter_context(mock.patch.object(sdf, "grid_lower_bound", lambda points: np.full(len(points), -np.inf)))
        return stack

    times, same = alternating_ab({"cull": (optimizer, contextlib.nullcontext), "no cull": (optimizer, no_cull)},
                                 qpos, rounds)
    return times["cull"], times["no cull"], same


def margin_ab(geometry, contact, sdf, params, qpos: np.ndarray, rounds: int) -> tuple[float, float, bool]:
    """:func:`alternating_ab` of warm optimizers at ``params``' candidate margin and at
    :data:`AB_CANDIDATE_MARGIN_M`.

    Returns:
        (median CPU ms per QP solve at params' margin, the same at the other, results bitwise the same).
    """
    from pipeline.optimize import GraspOptimizer

    variants = {}
    for margin in (params.candidate_margin_m, AB_CANDIDATE_MARGIN_M):
        optimizer = GraspOptimizer(geometry, contact, sdf, dataclasses.replace(params, candidate_margin_m=margin))
        optimizer.optimize(qpos[0])
        variants[margin] = (optimizer, contextlib.nullcontext)
    times, same = alternating_ab(variants, qpos, rounds)
    return times[params.candidate_margin_m], times[AB_CANDIDATE_MARGIN_M], same


def time_split(optimizer, qpos: np.ndarray) -> tuple[float, float, list[tuple[str, float, float]]]:
    """Optimizes every configuration of ``qpos`` (M, nq) with one BLAS thread, a timer around
    every call of a compiled kernel (``pipeline.kernels``), daqp and MuJoCo.

    Returns:
        (ms per QP solve, the timed calls' share of the wall time, and per callee its name
        (a kernel's, ``daqp.solve``, ``mujoco.mj_...``), ms per QP solve and calls per QP
        solve, largest first). The timers add their own
        cost to the untimed side, so the share is a lower bound.
    """
    import daqp
    from numba.core.registry import CPUDispatcher

    from pipeline import kernels
    from pipeline.threads import one_blas_thread

    seconds: collections.Counter = collections.Counter()
    calls: collections.Counter = collections.Counter()
    replaced = []

    def timed(module, name: str) -> None:
        function = getattr(module, name)
        label = name if module is kernels else f"{module.__name__}.{name}"

        def call(*args, **kwargs):
            start = time.perf_counter()
            try:
                return function(*args, **kwargs)
            finally:
                seconds[label] += time.perf_counter() - start
                calls[label] += 1

        replaced.append((module, name, function))
        setattr(module, name, call)

    try:
        for name in dir(kernels):
            if isinstance(getattr(kernels, name), CPUDispatcher):
                timed(kernels, name)
        timed(daqp, "solve")
        for name in dir(mujoco):
            if name.startswith("mj_") and callable(getattr(mujoco, name)):
                timed(mujoco, name)
        with one_blas_thread():
            start = time.perf_counter()
            solves = sum(optimizer.optimize(q).iterations for q in qpos)
            wall = time.perf_counter() - start
    finally:
        for module, name, function in replaced:
            setattr(module, name, function)
    items = [(name, 1e3 * seconds[name] / solves, calls[name] / solves) for name, _ in seconds.most_common()]
    return 1e3 * wall / solves, sum(seconds.values()) / wall, items


def main() -> None:
    import pipeline.optimize as optimize_module
    from pipeline import kernels
    from pipeline.hands import load_hand
    from pipeline.optimize import (
        GraspOptimizer,
        PenetrationCertificate,
        dense_penetration_mm,
        grasp_qpos,
        optimize_grasps,
        optimize_qpos,
    )
    from pipeline.params import OptimizeParams, RankParams, SampleParams
    from pipeline.rank import ranking_order
    from pipeline.sample import release_workers, sample_grasps
    from pipeline.sdf import portable_sdf
    from pipeline.tasks import ContactPoints, HandGeometry
    from pipeline.threads import blas_threads, one_blas_thread
    from pipeline.workers import worker_context

    hand = load_hand(HAND)
    params = OptimizeParams()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        obj, D, sample_seconds, contact_maps = small_d(tmp, hand)
        contact_map = contact_maps["use"]

        # Untimed, so that the first row does not carry the compiled kernels' compile (a
        # fresh clone's or a new CPU's numba cache is empty: 24 grasps took 15.8 instead of
        # 0.8 s) or their load from the cache; the fresh-process rows below measure both.
        optimize_grasps(obj, contact_map, D.subset(np.arange(1)), hand, tmp / "opt_warm_up", params, seed=0,
                        workers=1)
        rows = []
        runs = {}
        for workers in (1, 2):
            subset = D if workers == 2 else D.subset(np.arange(min(len(D), 24)))
            start, cpu = time.perf_counter(), cpu_seconds()
            result = optimize_grasps(obj, contact_map, subset, hand, tmp / f"opt{workers}", params, seed=0,
                                     workers=workers)
            seconds, cpu = time.perf_counter() - start, cpu_seconds() - cpu
            runs[workers] = result
            rows.append([f"mink + daqp, {workers} worker(s)", len(subset), seconds, len(subset) / seconds,
                         cpu, len(subset) / cpu, float(np.median(result.scores["residual"])),
                         float(np.mean(result.scores["residual"])), float(np.median(result.scores["l_grasp"])),
                         float(np.mean(result.scores["l_grasp"])),
                         float(np.mean(result.scores["iterations"])),
                         float(np.mean(result.scores["l_grasp"] < result.scores["l_grasp_initial"])),
                         float(result.scores["penetration_mm"].max())])

        # Steady rate of one warm optimizer (what every worker runs after its start-up) and
        # the start-up of two spawned workers (two one-grasp chunks).
        geometry = HandGeometry.from_hand(hand, params)
        contact = ContactPoints.select(contact_map, params, 0)
        all_qpos = grasp_qpos(hand, D)
        # numpy's default BLAS threads first, then one thread as every worker and the stage's
        # in-process path run it: the optimizer's matrices are small (22 columns).
        # With the stage's certificate, and the grasps in chunks as a worker gets them.
        certificate = PenetrationCertificate(hand, obj, params.max_penetration_m, params.certificate_object_spacing_m)
        warm = GraspOptimizer(geometry, contact, obj.sdf, params, certificate=certificate)
        warm.optimize(all_qpos[0])
        default_threads = blas_threads()
        start, cpu = time.perf_counter(), cpu_seconds()
        threaded_results = optimize_in_chunks(warm, all_qpos)
        threaded_seconds, threaded_cpu = time.perf_counter() - start, cpu_seconds() - cpu
        # The certificate's own checks, timed inside this run (its share needs no second run
        # on another hour of the host).
        with one_blas_thread(), cpu_in(certificate, "holds_all") as certificate_cpu:
            start, cpu = time.perf_counter(), cpu_seconds()
            warm_results = optimize_in_chunks(warm, all_qpos)
            warm_seconds, warm_cpu = time.perf_counter() - start, cpu_seconds() - cpu
        for label, found, wall, cpu_s in (
                (f"mink + daqp, 1 warm optimizer in this process, {default_threads} BLAS threads (no start-up)",
                 threaded_results, threaded_seconds, threaded_cpu),
                ("the same, 1 BLAS thread (as in every worker)", warm_results, warm_seconds, warm_cpu)):
            rows.append([label, len(D), wall, len(D) / wall, cpu_s, len(D) / cpu_s,
                         float(np.median([r.residual for r in found])), float(np.mean([r.residual for r in found])),
                         float(np.median([r.l_grasp for r in found])), float(np.mean([r.l_grasp for r in found])),
                         float(np.mean([r.iterations for r in found])), "", ""])
        # The same warm optimizer on the numpy code (numba kernels off): the kernels' share
        # of the speed-up, in this run. Its exact mesh query tests the triangles of the
        # nearest surface samples, the compiled one every triangle (they differ at some
        # points, by up to 0.6 mm: bench_prepare.md), and LM paths amplify such
        # differences: compare the medians, not grasp by grasp.
        numpy_rate, numpy_gap = None, None
        if kernels.AVAILABLE:
            kernels.AVAILABLE = False
            try:
                reference = GraspOptimizer(geometry, contact, obj.sdf, params, certificate=certificate)
                reference.optimize(all_qpos[0])
                with one_blas_thread():
                    start_cpu = cpu_seconds()
                    reference_results = optimize_in_chunks(reference, all_qpos)
                    numpy_rate = len(all_qpos) / (cpu_seconds() - start_cpu)
            finally:
                kernels.AVAILABLE = True
            numpy_gap = float(np.max(np.abs(np.array([r.residual for r in reference_results])
                                            - np.array([r.residual for r in warm_results]))))
            rows.append(["the same, numpy code (numba kernels off)", len(D), "", "", "", numpy_rate,
                         float(np.median([r.residual for r in reference_results])),
                         float(np.mean([r.residual for r in reference_results])),
                         float(np.median([r.l_grasp for r in reference_results])),
                         float(np.mean([r.l_grasp for r in reference_results])),
                         float(np.mean([r.iterations for r in reference_results])), "", ""])
        # Fresh processes as the batch spawns them: numba kernels compiled (empty cache) or
        # loaded from the cache that the runs above filled.
        payload = tmp / "problem.pkl"
        payload.write_bytes(pickle.dumps((geometry, contact, portable_sdf(obj.sdf), params, all_qpos[:2])))
        cold = process_start(payload, tmp / "empty_numba_cache")
        cached = process_start(payload, None)
        stage_start = worker_context().get_start_method()
        startups = {}
        for method in dict.fromkeys((stage_start, "spawn")):
            with mock.patch.object(optimize_module, "worker_context", lambda m=method: multiprocessing.get_context(m)):
                start = time.perf_counter()
                optimize_qpos(geometry, contact, obj.sdf, all_qpos[:2], params, workers=2, chunk=1)
            # Two grasps on two workers: the start-up plus about one grasp's time.
            startups[method] = time.perf_counter() - start - warm_seconds / len(D)
        startup = startups[stage_start]
        same = (np.array_equal([r.residual for r in warm_results], runs[2].scores["residual"])
                and np.array_equal([r.penetration_mm for r in warm_results], runs[2].scores["penetration_mm"]))

        # Where a QP solve's time goes, per intent, on the same warm problem.
        split, culled, margins = {}, {}, {}
        for intent in FULL_SIZE_INTENTS:
            intent_contact = ContactPoints.select(contact_maps[intent], params, 0)
            split_optimizer = GraspOptimizer(geometry, intent_contact, obj.sdf, params)
            split_optimizer.optimize(all_qpos[0])
            split[intent] = time_split(split_optimizer, all_qpos)
            culled[intent] = cull_ab(split_optimizer, obj.sdf, all_qpos, AB_ROUNDS)
            margins[intent] = margin_ab(geometry, intent_contact, obj.sdf, params, all_qpos, AB_ROUNDS)

        # Baseline: the same objective with scipy, on the first grasps of D.
        optimizer = GraspOptimizer(geometry, contact, obj.sdf, params)
        qpos = grasp_qpos(hand, D)[:BASELINE_GRASPS]
        ours = runs[2].scores["residual"][:BASELINE_GRASPS]
        ours_depth = runs[2].scores["penetration_mm"][:BASELINE_GRASPS]
        theirs, theirs_depth, seconds, evaluations = [], [], 0.0, 0
        for q in qpos:
            value, sec, nfev, depth = scipy_baseline(optimizer, q, max_nfev=40 * (hand.model.nv + 1))
            theirs.append(value)
            theirs_depth.append(depth)
            seconds += sec
            evaluations += nfev
        theirs, theirs_depth = np.array(theirs), np.array(theirs_depth)
        start = time.perf_counter()
        for q in qpos:
            optimizer.optimize(q)
        ours_seconds = time.perf_counter() - start
        # The same objective as scipy sees: penalties only, no hard non-penetration.
        penalty = dataclasses.replace(params, penetration_limit=False, max_penetration_m=1.0)
        penalty_optimizer = GraspOptimizer(geometry, ContactPoints.select(contact_map, penalty, 0), obj.sdf, penalty)
        penalty_runs = [penalty_optimizer.optimize(q) for q in qpos]
        ours_penalty = np.array([r.residual for r in penalty_runs])
        ours_penalty_depth = np.array([r.penetration_mm for r in penalty_runs])
        # The authors' LM damping (25) is in their objective's units; ours weights and
        # normalizes L differently, so the initial damping is measured here, same D.
        damping_rows = []
        for damping in DAMPING_SWEEP:
            swept = dataclasses.replace(params, lm_damping=damping)
            sweeper = GraspOptimizer(geometry, contact, obj.sdf, swept)
            with one_blas_thread():
                start_cpu = cpu_seconds()
                swept_runs = [sweeper.optimize(q) for q in all_qpos]
                swept_cpu = cpu_seconds() - start_cpu
            values = np.array([r.residual for r in swept_runs])
            damping_rows.append([damping, len(all_qpos) / swept_cpu, float(np.median(values)), float(values.mean()),
                                 float(np.median([r.iterations for r in swept_runs])),
                                 float(max(r.penetration_mm for r in swept_runs))])
        rows.append(["scipy least_squares trf (FD Jacobian), 1 process", len(qpos), seconds,
                     len(qpos) / seconds, "", "", "", "", "", "", evaluations / len(qpos), "", ""])
        rows.append([f"mink + daqp, same {len(qpos)} grasps, 1 process", len(qpos), ours_seconds,
                     len(qpos) / ours_seconds, "", "", "", "", "", "", "", "", ""])

        # The goal itself: a full-size D (the sampler's defaults), every grasp optimized by the
        # stage's function on 2 workers, start-up included.
        full_D = sample_grasps(obj, hand, tmp / "sample_full", SampleParams(), seed=0, workers=2)
        release_workers()  # as in a process that runs the optimize stage alone (no sampling pool)
        full_start = worker_context().get_start_method()
        full_rows = []
        full_rates = {}
        full_defaults = {}  # intent -> (the stage default's result, seconds)
        hand_rows = []  # the L_grasp goal per hand: Allegro's from this loop, the others' below
        # The stage's defaults, then the same D without the penetration certificate, and
        # without it, the guard points and the box-edge samples (the optimizer before they
        # were added): what the proven 2 mm bound costs, and what its samples cost, this run.
        uncertified = dataclasses.replace(params, certify_penetration=False)
        unguarded = dataclasses.replace(uncertified, guard_spacing_m=0.0, hand_edge_spacing_m=0.0)
        full_variants = {"stage": ("", params), "uncertified": (", without the certificate", uncertified),
                         "unguarded": (", without the certificate, guard points or edge samples", unguarded)}
        # The goal's rows run FULL_SIZE_ROUNDS times, taking turns, the unguarded ones once.
        timed_kinds = ("stage", "uncertified")
        schedule = [(intent, kind) for turn in range(FULL_SIZE_ROUNDS) for intent in FULL_SIZE_INTENTS
                    for kind in (timed_kinds if turn % 2 == 0 else timed_kinds[::-1])]
        schedule += [(intent, "unguarded") for intent in FULL_SIZE_INTENTS]
        full_runs: dict[tuple[str, str], list[tuple[float, float, float]]] = {}  # (seconds, CPU s, probe)
        full_results = {}  # (intent, kind) -> the first run's result
        repeats_same = True
        for intent, kind in schedule:
            probe = host_speed(warm, all_qpos[:HOST_PROBE_GRASPS])
            start, cpu = time.perf_counter(), cpu_seconds()
            full = optimize_grasps(obj, contact_maps[intent], full_D, hand, tmp / f"opt_full_{intent}_{kind}",
                                   full_variants[kind][1], seed=0, workers=2)
            full_runs.setdefault((intent, kind), []).append(
                (time.perf_counter() - start, cpu_seconds() - cpu, probe))
            if (intent, kind) in full_results:
                repeats_same &= same_grasps(hand, full_results[intent, kind], full)
            else:
                full_results[intent, kind] = full
        probes = [run[2] for timings in full_runs.values() for run in timings]
        for (kind, (label, _)), intent in itertools.product(full_variants.items(), FULL_SIZE_INTENTS):
            full, timings = full_results[intent, kind], full_runs[intent, kind]
            seconds, cpu, _ = min(timings)
            full_rates[intent, kind] = len(full_D) / seconds
            full_decreased = full.scores["l_grasp"] < full.scores["l_grasp_initial"]
            full_qpos = grasp_qpos(hand, full)
            dense = dense_penetration_mm(hand, obj, full_qpos)  # untimed: a check
            recheck = "-" if label else recheck_cell(recheck_deepest(hand, obj, full_qpos, dense))
            certified = full.scores.get("penetration_certified")
            rates = [len(full_D) / run[0] for run in timings]
            full_rows.append([intent + label, len(full_D), seconds, len(full_D) / seconds, cpu,
                              " / ".join(f"{rate:.1f}" for rate in rates),
                              float(np.median(full.scores["residual"])), float(np.mean(full.scores["iterations"])),
                              f"{100 * full_decreased.mean():.1f} %", float(full.scores["penetration_mm"].max()),
                              f"{np.median(dense):.2f} / {np.quantile(dense, 0.9):.2f} / {dense.max():.2f}",
                              f"{100 * np.mean(dense > 2.0):.1f} %", recheck,
                              "-" if certified is None else f"{int(certified.sum())} of {len(certified)}",
                              f"{sum(rate >= 50 for rate in rates)} of {len(rates)}",
                              " / ".join(f"{run[2]:.1f}" for run in timings)])
            if not label:
                hand_rows.append(hand_quality_row(f"{HAND}, {intent}", full, seconds, dense))
                full_defaults[intent] = (full, seconds)
        # Each round's stage and uncertified runs of an intent ran back to back: their ratio
        # is the certificate's cost on the same stretch of the host.
        certificate_cost = {intent: float(np.median([with_it[0] / without[0] for with_it, without in zip(
            full_runs[intent, "stage"], full_runs[intent, "uncertified"])])) for intent in FULL_SIZE_INTENTS}

        # Looser stops on the same D: the time they save, and which grasps then rank on top
        # (rank's top_k, against the default run's), as the rank and shake stages see them.
        # The screen: the loosest run, then its lowest-L share optimized again from where
        # it stopped at the default tolerance, every other grasp left at its loose result.
        top_k = RankParams().top_k
        screen_intent = FULL_SIZE_INTENTS[0]
        reference, reference_seconds = full_defaults[screen_intent]
        reference_top = ranking_order(reference.scores["residual"])[:top_k]
        tolerance_rows = [tolerance_row(f"{params.relative_tolerance:g} (default)", reference, reference_seconds,
                                        reference_top, top_k)]
        loose_runs = {}  # tolerance -> (result, seconds)
        for tolerance in TOLERANCE_SWEEP:
            start = time.perf_counter()
            loose_run = optimize_grasps(obj, contact_maps[screen_intent], full_D, hand, tmp / f"opt_tolerance_{tolerance}",
                                      dataclasses.replace(params, relative_tolerance=tolerance), seed=0, workers=2)
            loose_runs[tolerance] = (loose_run, time.perf_counter() - start)
            tolerance_rows.append(tolerance_row(f"{tolerance:g}", *loose_runs[tolerance], reference_top, top_k))
        loosest = max(TOLERANCE_SWEEP)
        loose, loosest_seconds = loose_runs[loosest]
        handed_on = ranking_order(loose.scores["residual"])[:int(np.ceil(SCREEN_SHARE * len(full_D)))]
        start = time.perf_counter()
        refined = optimize_grasps(obj, contact_maps[screen_intent], loose.subset(handed_on), hand,
                                  tmp / "opt_screen_refined", params, seed=0, workers=2)
        refine_seconds = time.perf_counter() - start
        screened = dataclasses.replace(loose, scores={name: values.copy() for name, values in loose.scores.items()})
        screened.scores["residual"][handed_on] = refined.scores["residual"]
        screened.scores["l_grasp"][handed_on] = refined.scores["l_grasp"]
        screened.scores["iterations"][handed_on] += refined.scores["iterations"]  # both passes' QP solves
        tolerance_rows.append(tolerance_row(
            f"{loosest:g}, then its {100 * SCREEN_SHARE:g} % of lowest L at {params.relative_tolerance:g}",
            screened, loosest_seconds + refine_seconds, reference_top, top_k))
        default_top_in_loosest = np.sort(
            np.argsort(ranking_order(loose.scores["residual"]))[reference_top]) + 1
        # How far the default run's top grasps travelled from their starts, against all of D.
        travel_mm = 1e3 * np.linalg.norm(reference.palm_pos - full_D.palm_pos, axis=1)

        # The L_grasp goal on the other hands' full-size D, the stage's defaults (untimed goal:
        # the rates are for scale).
        for other_name, intent in itertools.product(OTHER_HANDS, FULL_SIZE_INTENTS):
            other = load_hand(other_name)
            if intent == FULL_SIZE_INTENTS[0]:
                other_D = sample_grasps(obj, other, tmp / f"sample_{other_name}", SampleParams(), seed=0, workers=2)
                release_workers()
            start = time.perf_counter()
            other_result = optimize_grasps(obj, contact_maps[intent], other_D, other,
                                           tmp / f"opt_{other_name}_{intent}", params, seed=0, workers=2)
            seconds = time.perf_counter() - start
            hand_rows.append(hand_quality_row(f"{other_name}, {intent}", other_result, seconds,
                                              dense_penetration_mm(other, obj, grasp_qpos(other, other_result))))

    decreased = runs[2].scores["l_grasp"] < runs[2].scores["l_grasp_initial"]
    estimate = startup + 2048 / (2 * len(D) / warm_cpu)
    load = os.getloadavg()
    body = f"""
Load average at the end (1/5/15 min): {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} on 2 cores:
the machine is shared, so the rates are lower bounds.

Object `{OBJECT}` (bundled), hand `{HAND}`, intent `use` (the object's spec), D sampled here
({APPROACH_POINTS} approach points, {len(D)} grasps, {sample_seconds:.0f} s). Goal: >= 50 grasps/s on 2
cores for Allegro.

{markdown_table(["solver", "grasps", "seconds", "grasps/s", "CPU s (with workers)", "grasps per CPU-s",
                 "median L", "mean L", "median L_grasp", "mean L_grasp",
                 "mean iterations (scipy: evaluations)", "L_grasp decreased", "max penetration mm"], rows)}

- BLAS threads: with numpy's default {default_threads} the warm optimizer used
  {threaded_cpu / threaded_seconds:.2f} CPU-seconds per second and ran at {threaded_seconds / warm_seconds:.2f}x
  the wall time of one thread ({threaded_cpu / warm_cpu:.2f}x its CPU time). The rates per
  CPU-second below are one thread's.
- Compiled kernels (numba, `pipeline/kernels.py`): {"on" if kernels.AVAILABLE else "OFF (numba missing)"}.
  {"" if numpy_rate is None else f"The warm optimizer runs {len(D) / warm_cpu / numpy_rate:.2f}x the numpy code's rate in this run (both one BLAS thread); largest difference of a grasp's final L {numpy_gap:.1e} (the numpy path's exact mesh query misses the nearest triangle at some points, by up to 0.6 mm (prepare.md), which moves some LM paths; the medians are in the table)."}
  A fresh process (imports and optimizer {cached[0]:.2f} s): first grasp {cold[1]:.2f} s with an
  empty numba cache (every kernel compiled, once per machine and source version), {cached[1]:.2f} s
  with the cache filled; a second grasp {cached[2]:.3f} s.

- Start-up of 2 workers ({stage_start}ed, as the stage starts them here: `pipeline.workers.worker_context`): {startup:.2f} s{"" if stage_start == "spawn" else f"; spawned (imports, optimizer, exact mesh query), as on macOS or from a process with other threads: {startups['spawn']:.2f} s"}.
  Estimate for a 2048-grasp D on 2 cores, each at the warm optimizer's rate per CPU-second
  with one BLAS thread (as the workers run):
  {startup:.1f} + 2048 / (2 x {len(D) / warm_cpu:.1f}) = {estimate:.0f} s, {2048 / estimate:.0f} grasps/s
  (goal: 50 grasps/s).
- Measured at full size in this run: the sampler's default D of the same object and hand
  ({len(full_D)} grasps), every grasp optimized by the stage's `optimize_grasps` on 2 {full_start}ed workers
  (start-up included), one contact map per intent. The first four rows ran {FULL_SIZE_ROUNDS} times each,
  each intent's row with and without the certificate back to back, in an order that flips
  each round (the last two once): *seconds*, *grasps/s* and *CPU s* are the fastest run's,
  the run the shared host slowed least; *every run* gives each run's rate in the order
  they ran, the goal column how many of them met it. Every repeat's grasps and scores
  equal its first run's bitwise: {repeats_same}.

{markdown_table(["intent", "grasps", "seconds", "grasps/s", "CPU s (with workers)",
                 "grasps/s, every run", "median L",
                 "mean iterations", "L_grasp decreased", "max penetration mm",
                 "dense depth mm: median / p90 / max", "dense depth > 2 mm",
                 f"1 mm recheck of those > {RECHECK_FROM_MM:g} mm: grasps / max mm / > 2 mm",
                 "proven within 2 mm (certificate)", "runs that met the goal of >= 50 grasps/s",
                 "host probe: grasps per CPU-s just before each run"],
                full_rows)}

  *Host probe*: the warm optimizer above on {HOST_PROBE_GRASPS} grasps of the small D, one BLAS
  thread, just before each run: the same work each time, so it shows the shared host's speed
  per run ({min(probes):.1f}-{max(probes):.1f} grasps per CPU-second this run,
  {max(probes) / min(probes):.2f}x apart). It samples a second or two of a host
  whose speed changes within a run's minute, so it shows how far the runs' stretches differ; it
  does not correct a run for them.

  *Max penetration* is the optimizer's own measure, which the 2 mm bound holds to: hand
  samples at {params.hand_samples_per_cm2:g} per cm^2 (box edges every {1e3 * params.hand_edge_spacing_m:g} mm) inside the object, and the
  contact-map points in use and the guard points (every {1e3 * params.guard_spacing_m:g} mm on the object) inside a
  part. *Dense depth* measures the same grasps at 25 samples per cm^2 on both surfaces, every
  mesh edge included (`pipeline.optimize.dense_penetration_mm`, which matches MuJoCo's
  contact depth on a convex object: tests/test_optimize.py). Its box edges are sampled
  every 2 mm, where the optimizer's own edge samples lie, so the grasps deeper than
  {RECHECK_FROM_MM:g} mm on it are measured again at {RECHECK_SAMPLES_PER_CM2:g} per cm^2 (1 mm apart; the stage's
  rows only). Neither is a proof: the stage's certificate (`optimize.PenetrationCertificate`,
  `OptimizeParams.certify_penetration`) proves each grasp within 2 mm on the whole of both
  surfaces, and a descent it cannot prove is run again under it (`penetration_rerun`):
  {", ".join(f"{intent} {int(full_defaults[intent][0].scores['penetration_rerun'].sum())} of {len(full_D)}" for intent in FULL_SIZE_INTENTS)}
  descents here. Timed inside one run, its checks took {100 * certificate_cpu[0] / warm_cpu:.1f} % of the warm
  optimizer's CPU time (1 BLAS thread, the small D above, intent `{FULL_SIZE_INTENTS[0]}`; descents run
  again there: {sum(r.penetration_rerun for r in warm_results)} of {len(warm_results)}). At full size, each round's runs with and without
  it, back to back, took {", ".join(f"{intent} {certificate_cost[intent]:.2f}x" for intent in FULL_SIZE_INTENTS)} the time with it
  (the median over the {FULL_SIZE_ROUNDS} rounds). Without the guard points and edge samples a part sinks deeper
  between the samples; they cost {", ".join(f"{intent} {full_rates[intent, 'unguarded'] / full_rates[intent, 'uncertified']:.2f}x" for intent in FULL_SIZE_INTENTS)}
  (both without the certificate; the fastest runs, the unguarded row's only one).

- The warm optimizer's residuals and penetrations equal the 2-worker run's bitwise: {same}
  (worker count and chunking change nothing).
- L_grasp (paper: contact terms only) decreased on {100 * decreased.mean():.1f} % of D (goal >= 95 %).
  On every hand's full-size D (the sampler's defaults; Allegro's rows are the runs above,
  2 workers each, the stage's parameters):

{markdown_table(["hand, intent", "grasps", "L_grasp decreased (goal >= 95 %)", "median L_grasp / start's",
                 "median L", "mean iterations", "grasps/s", "dense depth > 2 mm", "dense depth max mm"],
                hand_rows)}

  Barrett and human20 keep the paper's 2 cm attraction reach, Allegro's card sets 5 cm: a
  start with no attractive point within reach has nothing pulling it, and its L_grasp
  moves only with the repulsive points.
- Final residual L on the same {len(qpos)} grasps (scipy: the same objective, joint limits as
  bounds, nothing else):

{markdown_table(["solver", "median L", "median L / scipy's", "lower than scipy on", "max penetration mm"], [
    ["scipy least_squares", float(np.median(theirs)), 1.0, "", float(theirs_depth.max())],
    ["mink, stage default (hard non-penetration, trust region)", float(np.median(ours)),
     float(np.median(ours / np.maximum(theirs, 1e-12))), f"{np.mean(ours < theirs) * 100:.0f} %", float(ours_depth.max())],
    ["mink, penalties only (scipy's problem)", float(np.median(ours_penalty)),
     float(np.median(ours_penalty / np.maximum(theirs, 1e-12))), f"{np.mean(ours_penalty < theirs) * 100:.0f} %",
     float(ours_penalty_depth.max())]])}

  With penalties alone (scipy's problem) the attraction pulls parts up to
  {float(ours_penalty_depth.max()):.1f} mm (mink) and {float(theirs_depth.max()):.1f} mm (scipy) into the object; the stage
  default's hard rows hold the 2 mm bound.
- QP solvers: daqp against every other installed backend, on these QPs and end to end: `qp_solvers.md`.

## Initial LM damping, same D (one warm optimizer each)

{markdown_table(["initial damping", "grasps per CPU-s", "median L", "mean L", "median iterations",
                 "max penetration mm"], damping_rows)}

The stage keeps the authors' 25 (`OptimizeParams.lm_damping`); the damping adapts per grasp
after the first step, so the initial value mostly decides how far the first steps go.

## Stopping tolerance, full-size D (intent `{screen_intent}`, 2 workers each)

A descent stops once a step lowers L by less than the relative tolerance times the part of
L a step can lower (`OptimizeParams.relative_tolerance`). *Top {top_k} shared* counts the
grasps of the default run's top {top_k} (rank's `top_k`, what the shake stage tests) that
this run also ranks in its top {top_k}. The last row is a screen: the loosest run, then its
{100 * SCREEN_SHARE:g} % of lowest L ({len(handed_on)} grasps) optimized again from where they stopped, at the
default tolerance ({refine_seconds:.1f} s of its time).

{markdown_table(["relative tolerance", "grasps", "seconds", "grasps/s", "mean iterations", "median L", "best L",
                 f"median L of its top {top_k}", f"top {top_k} shared with the default's", "L_grasp decreased"],
                tolerance_rows)}

The default run's top {top_k} stand at ranks {", ".join(str(int(r)) for r in default_top_in_loosest)} of
{len(full_D)} in the loosest run. Their palms moved a median {np.median(travel_mm[reference_top]):.0f} mm from their
starts, against {np.median(travel_mm):.0f} mm over all of D (the default run).

## Where a QP solve's time goes (one warm optimizer, one BLAS thread, the D above)

A timer around every call of a compiled kernel (`pipeline/kernels.py`), daqp and MuJoCo
(`time_split`); the rest is the Python around them (mink's configuration, the tasks' and the
LM loop's bookkeeping, the timers' own cost). Removed altogether, that rest would shorten a
solve to the timed part: the last column is the full-size rate above divided by the timed share,
what the stage could reach with no Python left at all.

{markdown_table(["intent", "grasps", "ms per QP solve", "timed: kernels, daqp, MuJoCo", "the rest",
                 "full-size grasps/s", "with no Python at all (at most)"],
                [[intent, len(all_qpos), split[intent][0], f"{100 * split[intent][1]:.0f} %",
                  f"{100 * (1 - split[intent][1]):.0f} %", full_rates[intent, "stage"],
                  full_rates[intent, "stage"] / split[intent][1]] for intent in FULL_SIZE_INTENTS])}

The largest timed callees, intent `{FULL_SIZE_INTENTS[0]}`:

{markdown_table(["callee", "ms per QP solve", "calls per QP solve"], split[FULL_SIZE_INTENTS[0]][2][:10])}

## Hand samples left out by their grid cell (A/B, one warm optimizer, one BLAS thread, the D above)

The penetration task uses only the hand samples within its margin; a grid cell's least node
distance bounds every interpolated distance in the cell from below, so a sample whose cell
lies beyond the margin + 2 mm is left out before interpolating it (`ObjectSDF.cell_minima`).
Without it every sample of a geom near the object is interpolated. {AB_ROUNDS} rounds, the two
taking turns every {AB_CHUNK} grasps; CPU time per QP solve, median of the rounds:

{markdown_table(["intent", "grasps", "ms per QP solve, cull", "ms per QP solve, no cull", "speed-up",
                 "results bitwise the same"],
                [[intent, len(all_qpos), culled[intent][0], culled[intent][1], culled[intent][1] / culled[intent][0],
                  culled[intent][2]] for intent in FULL_SIZE_INTENTS])}

## Nearest parts found afresh at every configuration (A/B, warm optimizers, one BLAS thread, the D above)

The contact and guard terms need each object point's nearest hand part. With a candidate
margin m > 0 the (point, part) pairs that can be nearest are kept while no part has moved
by more than m, and evaluated again until then (`OptimizeParams.candidate_margin_m`); at
the default {params.candidate_margin_m * 1e3:g} mm they are those of each configuration alone.
Against a {AB_CANDIDATE_MARGIN_M * 1e3:g} mm margin, {AB_ROUNDS} rounds, the two taking turns every {AB_CHUNK}
grasps; CPU time per QP solve, median of the rounds:

{markdown_table(["intent", "grasps", f"ms per QP solve, margin {params.candidate_margin_m * 1e3:g} mm",
                 f"ms per QP solve, margin {AB_CANDIDATE_MARGIN_M * 1e3:g} mm", "speed-up", "results bitwise the same"],
                [[intent, len(all_qpos), margins[intent][0], margins[intent][1], margins[intent][1] / margins[intent][0],
                  margins[intent][2]] for intent in FULL_SIZE_INTENTS])}
"""
    path = write_report("optimize", "optimize: throughput and residuals vs scipy least_squares", body)
    print(path.read_text())


if __name__ == "__main__":
    main()
