"""Batches: the stage graph of many objects x hands x intents, on a process pool or Ray.

Work is scheduled in waves so that no two workers ever build the same stage folder:
``prepare`` per object, then ``contact`` per object x intent and ``sample`` per
object x hand, then optimize/rank/shake per object x hand x intent, then one report
per object (each in a worker process of its own, so no EGL context is shared). A
task whose upstream failed is skipped and recorded; a failed task never stops the
batch. Every task goes through the same make semantics as a single command, so a
rerun does only what failed or is missing.
"""

from __future__ import annotations

import csv
import dataclasses
import logging
import multiprocessing
import resource
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from pipeline.errors import ContactGraspError, InputError
from pipeline.io import atomic_path
from pipeline.params import Params
from pipeline.stages import RunContext
from pipeline.threads import use_one_blas_thread
from pipeline.workers import start_worker

log = logging.getLogger("contactgrasp.batch")

MESH_SUFFIXES = (".obj", ".stl", ".ply", ".off", ".glb", ".gltf")
SUMMARY_FIELDS = ("wave", "task", "object", "hand", "intent", "status", "stages_run", "wall_s",
                  "peak_rss_mb", "error")


@dataclasses.dataclass(frozen=True)
class Task:
    """One unit of batch work.

    Attributes:
        kind: prepare, contact, sample, item (optimize + rank + shake) or report.
        object: object name.
        hand: hand name or card path (sample, item).
        intent: intent (contact, item).
        mesh: mesh file for prepare when the object is given as a file.
        hands, intents: what a report task covers.
    """

    kind: str
    object: str
    hand: str = ""
    intent: str = ""
    mesh: str = ""
    hands: tuple[str, ...] = ()
    intents: tuple[str, ...] = ()

    @property
    def name(self) -> str:
        return " / ".join(p for p in (self.kind, self.object, Path(self.hand).stem if self.hand else "",
                                      self.intent) if p)

    def upstream_keys(self) -> list[tuple[str, ...]]:
        """Keys of the tasks this one needs (see :meth:`key`)."""
        prepare = ("prepare", self.object)
        if self.kind == "prepare":
            return []
        if self.kind in ("contact", "sample"):
            return [prepare]
        if self.kind == "item":
            return [prepare, ("contact", self.object, self.intent), ("sample", self.object, self.hand)]
        return [("item", self.object, h, i) for h in self.hands for i in self.intents]

    def blocked_by(self, failed: set[tuple[str, ...]]) -> list[tuple[str, ...]]:
        """The failed upstream tasks that keep this one from running: any of them, but for a
        report only all of its items (its page shows the items that did run and names
        those that did not)."""
        upstream = self.upstream_keys()
        blocked = [k for k in upstream if k in failed]
        if self.kind == "report" and len(blocked) < len(upstream):
            return []
        return blocked

    def key(self) -> tuple[str, ...]:
        if self.kind == "prepare":
            return ("prepare", self.object)
        if self.kind == "contact":
            return ("contact", self.object, self.intent)
        if self.kind == "sample":
            return ("sample", self.object, self.hand)
        if self.kind == "item":
            return ("item", self.object, self.hand, self.intent)
        return ("report", self.object)


@dataclasses.dataclass(frozen=True)
class TaskResult:
    task: Task
    status: str  # ran, up to date, failed, skipped
    stages_run: int
    wall_s: float
    peak_rss_mb: float
    error: str = ""
    grasps: dict[str, Any] = dataclasses.field(default_factory=dict)


def plan(objects: Sequence[str], hands: Sequence[str], intents: Sequence[str],
         report: bool) -> list[list[Task]]:
    """The waves of tasks for a batch; tasks within a wave are independent.

    Args:
        objects: object names, or mesh files (their stem becomes the object name).
        hands: hand names or card paths.
        intents: intent names.
        report: add a report wave.
    """
    resolved = []
    for entry in objects:
        path = Path(entry)
        if path.suffix.lower() in MESH_SUFFIXES:
            if not path.exists():
                raise InputError(f"batch: mesh file {path} does not exist")
            resolved.append((path.stem, str(path.resolve())))
        else:
            resolved.append((entry, ""))
    waves = [
        [Task("prepare", name, mesh=mesh) for name, mesh in resolved],
        [Task("contact", name, intent=i) for name, _ in resolved for i in intents]
        + [Task("sample", name, hand=h) for name, _ in resolved for h in hands],
        [Task("item", name, hand=h, intent=i) for name, _ in resolved for h in hands for i in intents],
    ]
    if report:
        waves.append([Task("report", name, hands=tuple(hands), intents=tuple(intents))
                      for name, _ in resolved])
    return waves


def execute(task: Task, ctx: RunContext, reports_dir: str, force: bool) -> TaskResult:
    """Runs one task in the current process; errors become a failed result, never an exception."""
    from pipeline import stages
    from pipeline.make import run_graph, run_stage

    start = time.perf_counter()
    try:
        if task.kind == "prepare":
            results = [run_stage(stages.prepare_stage(ctx, task.object, Path(task.mesh) if task.mesh else None),
                                 force=force)]
        elif task.kind == "contact":
            results = [run_stage(stages.contact_stage(ctx, task.object, task.intent), force=force)]
        elif task.kind == "sample":
            results = [run_stage(stages.sample_stage(ctx, task.object, task.hand), force=force)]
        elif task.kind == "item":
            targets = stages.item_stages(ctx, task.object, task.hand, task.intent)[3:]
            results = run_graph(targets, force={"optimize", "rank", "shake"} if force else False)
        else:
            stage = stages.report_stage(ctx, Path(reports_dir), task.object, list(task.hands),
                                        list(task.intents))
            results = [run_stage(stage, force=force)]
        ran = sum(r.ran for r in results)
        grasps = _grasp_digest(ctx, task) if task.kind == "item" else {}
        return TaskResult(task, "ran" if ran else "up to date", ran, time.perf_counter() - start,
                          _peak_rss_mb(), grasps=grasps)
    except Exception as error:  # noqa: BLE001 - one failed item must not stop the batch
        message = str(error) if isinstance(error, ContactGraspError) else (
            f"{type(error).__name__}: {error}")
        log.debug("task %s failed:\n%s", task.name, traceback.format_exc())
        return TaskResult(task, "failed", 0, time.perf_counter() - start, _peak_rss_mb(),
                          error=message.replace("\n", " "))


def _grasp_digest(ctx: RunContext, task: Task) -> dict[str, Any]:
    """The top grasp's numbers, so callers can compare executors without reading files."""
    from pipeline import stages
    from pipeline.grasps import GraspSet

    rank = stages.rank_stage(ctx, task.object, task.hand, task.intent)
    top = GraspSet.load(rank.folder / "grasps.npz")
    return {"palm_pos": top.palm_pos[:3].tolist(), "joints": top.joints[:3].tolist()}


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class LocalExecutor:
    """A spawn-started process pool (fresh interpreters: no inherited EGL or MuJoCo state)."""

    def __init__(self, jobs: int):
        self.pool = ProcessPoolExecutor(max_workers=max(1, jobs),
                                        mp_context=multiprocessing.get_context("spawn"),
                                        initializer=start_worker)

    def map(self, fn: Callable[..., TaskResult], tasks: list[Task], *args: Any) -> Iterable[TaskResult]:
        futures = [self.pool.submit(fn, t, *args) for t in tasks]
        for future in futures:
            yield future.result()

    def close(self) -> None:
        self.pool.shutdown()


def execute_in_ray_worker(task: Task, ctx: RunContext, reports_dir: str, force: bool) -> TaskResult:
    """:func:`execute` in a Ray worker, which runs beside others on its node: one BLAS thread."""
    use_one_blas_thread()
    return execute(task, ctx, reports_dir, force)


class RayExecutor:
    """The same tasks as Ray tasks, on a cluster (``address``) or a local Ray."""

    def __init__(self, jobs: int, address: str | None):
        try:
            import ray
        except ImportError:
            raise InputError("--executor ray needs Ray: pip install 'contactgrasp[ray]'") from None
        self.ray = ray
        # A Ray the caller started (a notebook, a benchmark, a driver script) stays up.
        self.owns_ray = not ray.is_initialized()
        if self.owns_ray:
            kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
            if address:
                kwargs["address"] = address
            else:
                kwargs["num_cpus"] = max(1, jobs)
            ray.init(**kwargs)
        self.remote = ray.remote(num_cpus=1)(execute_in_ray_worker)

    def map(self, fn: Callable[..., TaskResult], tasks: list[Task], *args: Any) -> Iterable[TaskResult]:
        refs = [self.remote.remote(t, *args) for t in tasks]
        for ref in refs:
            yield self.ray.get(ref)

    def close(self) -> None:
        if self.owns_ray:
            self.ray.shutdown()


def run_waves(waves: list[list[Task]], ctx: RunContext, reports_dir: Path, force: bool,
              executor: str = "local", jobs: int = 1, address: str | None = None) -> list[TaskResult]:
    """Runs the waves in order with the chosen executor; returns every task's result."""
    from pipeline.progress import track

    pool = RayExecutor(jobs, address) if executor == "ray" else LocalExecutor(jobs)
    results: list[TaskResult] = []
    failed: set[tuple[str, ...]] = set()
    total = sum(len(w) for w in waves)
    try:
        done = iter(track(range(total), f"batch ({executor}, {jobs} jobs)", total=total))
        for wave in waves:
            runnable = []
            for task in wave:
                blocked = task.blocked_by(failed)
                if blocked:
                    failed.add(task.key())
                    results.append(TaskResult(task, "skipped", 0, 0.0, 0.0,
                                              error=f"upstream failed: {' / '.join(blocked[0])}"))
                    next(done, None)
                else:
                    runnable.append(task)
            for result in pool.map(execute, runnable, ctx, str(reports_dir), force):
                if result.status == "failed":
                    failed.add(result.task.key())
                    log.warning("%s failed: %s", result.task.name, result.error)
                results.append(result)
                next(done, None)
    finally:
        pool.close()
    return results


def write_summary(path: Path, waves: list[list[Task]], results: list[TaskResult]) -> None:
    """The batch summary CSV: one row per task."""
    wave_of = {t.key(): i for i, w in enumerate(waves) for t in w}
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=SUMMARY_FIELDS)
        writer.writeheader()
        for r in results:
            writer.writerow({
                "wave": wave_of[r.task.key()], "task": r.task.kind, "object": r.task.object,
                "hand": r.task.hand, "intent": r.task.intent, "status": r.status,
                "stages_run": r.stages_run, "wall_s": f"{r.wall_s:.3f}",
                "peak_rss_mb": f"{r.peak_rss_mb:.0f}", "error": r.error,
            })


def run_batch(args: Any) -> list[TaskResult]:
    """The `contactgrasp batch` command; returns the failed and skipped results."""
    from pipeline import objects as objects_module
    from pipeline.report import build_index

    ctx = args.common.context()
    if args.jobs < 1:
        raise InputError(f"--jobs {args.jobs}: give a whole number >= 1 (items run at the same time)")
    objects = list(args.objects) or objects_module.bundled_objects()
    waves = plan(objects, args.hands, args.intents, report=not args.no_report)
    results = run_waves(waves, ctx, args.reports_dir, args.common.force, args.executor, args.jobs,
                        args.address)
    summary = args.summary or Path(ctx.runs_dir) / "batch_summary.csv"
    write_summary(summary, waves, results)
    if not args.no_report:
        build_index(Path(ctx.runs_dir), Path(args.reports_dir))
    bad = [r for r in results if r.status in ("failed", "skipped")]
    counts = {s: sum(r.status == s for r in results) for s in ("ran", "up to date", "failed", "skipped")}
    print(f"batch: {len(results)} tasks: " + ", ".join(f"{n} {s}" for s, n in counts.items())
          + f"; summary {summary}")
    for r in bad:
        print(f"  {r.status}: {r.task.name}: {r.error}")
    return bad


def context_for(runs_dir: Path, params: Params, seed: int = 0, workers: int = 1) -> RunContext:
    """A run context for library callers of :func:`run_waves`."""
    return RunContext(runs_dir=Path(runs_dir), params=params, seed=seed, workers=workers)
