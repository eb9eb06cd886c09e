"""End-to-end and scaling benchmark of `contactgrasp batch` (issue 10).

1. End to end: object x hand x intent items at the full default sizes (D of >= 2048 grasps, all
   optimized, top 10 shaken) with CoACD already cached, and the split over the stages, read from
   the stage manifests.
2. Scaling (its own report, ``batch_scaling.md``): one small batch (tests/fixtures/small_run.toml sizes) run from scratch with the local
   executor at 1 and 2 jobs and with Ray at 2, as speedup ratios against 1 local job measured in
   this same run; peak resident memory per worker.

``--sweep`` times every bundled object x hand x intent end to end instead of the bottle alone
and writes ``batch_sweep.md``. Within one object x hand the intents share D (the sample stage
is contact-agnostic and runs once), so each row also gives the item on its own: its measured
wall plus the sample stage's wall where it was reused.

Usage: python -m benchmarks.bench_batch [--objects bottle] [--hands human20 allegro barrett]
       [--intents use] [--sweep] [--scaling-objects knife mug] [--skip-end-to-end]
       [--skip-scaling]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

from benchmarks.common import markdown_table, write_report
from pipeline.batch import plan, run_waves
from pipeline.params import Params, load_params
from pipeline.stages import RunContext

ROOT = Path(__file__).resolve().parent.parent
SMALL = ROOT / "tests" / "fixtures" / "small_run.toml"
STAGES = ("prepare", "contact", "sample", "optimize", "rank", "shake")


def stage_walls(runs: Path, obj: str, hand: str, intent: str) -> dict[str, float]:
    folders = {
        "prepare": runs / obj / "prepare", "contact": runs / obj / "contact" / intent,
        "sample": runs / obj / hand / "sample", "optimize": runs / obj / hand / intent / "optimize",
        "rank": runs / obj / hand / intent / "rank", "shake": runs / obj / hand / intent / "shake",
    }
    walls = {}
    for stage, folder in folders.items():
        try:
            walls[stage] = json.loads((folder / "manifest.json").read_text())["wall_s"]
        except FileNotFoundError:
            walls[stage] = float("nan")
    return walls


def compile_kernels(obj: str, hand: str, intent: str, workers: int) -> float:
    """Runs one item at the small fixture's sizes, untimed by the items, so that the numba
    kernels of the sampler and the optimizer are compiled and cached before them (once per
    machine and source version: a fresh clone's first item would pay it, in each of its
    optimize workers at once). Returns its wall time, s."""
    runs = Path(tempfile.mkdtemp(prefix="bench_e2e_compile_"))
    ctx = RunContext(runs_dir=runs, params=load_params(SMALL), seed=0, workers=workers)
    start = time.perf_counter()
    try:
        results = run_waves(plan([obj], [hand], [intent], report=False), ctx, runs / "reports", False)
    finally:
        shutil.rmtree(runs, ignore_errors=True)
    failed = [r for r in results if r.status == "failed"]
    if failed:
        raise RuntimeError(f"the kernel warm-up item failed: {failed[0].error}")
    return time.perf_counter() - start


def end_to_end(objects: list[str], hands: list[str], intents: list[str], workers: int) -> tuple[str, list, float]:
    """Times every item; returns the markdown table, the rows (last column: the goal) and
    the wall time of :func:`compile_kernels` before them, s."""
    from pipeline.grasps import GraspSet

    warm_up_s = compile_kernels(objects[0], hands[0], intents[0], workers)
    runs = Path(tempfile.mkdtemp(prefix="bench_e2e_"))
    ctx = RunContext(runs_dir=runs, params=Params(), seed=0, workers=workers)
    # CoACD cached: prepare first, outside the timed items.
    run_waves(plan(objects, hands, intents, report=False)[:1], ctx, runs / "reports", False)
    rows = []
    for obj in objects:
        for hand in hands:
            for position, intent in enumerate(intents):
                start = time.perf_counter()
                results = run_waves(plan([obj], [hand], [intent], report=False), ctx, runs / "reports",
                                    False)
                wall = time.perf_counter() - start
                failed = [r for r in results if r.status == "failed"]
                walls = stage_walls(runs, obj, hand, intent)
                # The first intent of an object x hand ran the sample stage; later ones reused D.
                alone = wall + (walls["sample"] if position > 0 else 0.0)
                try:
                    size = len(GraspSet.load(runs / obj / hand / "sample" / "grasps.npz"))
                except Exception:  # noqa: BLE001 - a failed item still gets its row
                    size = 0
                rows.append([obj, hand, intent, size, wall, alone,
                             *[walls[s] for s in STAGES[1:]],
                             "goal met" if alone < 60 and not failed else
                             ("FAILED: " + failed[0].error[:60] if failed else "over 60 s")])
    shutil.rmtree(runs, ignore_errors=True)
    header = ["object", "hand", "intent", "|D|", "item wall s (CoACD cached)",
              "item alone s (with sample)", *[f"{s} s" for s in STAGES[1:]], "goal < 60 s"]
    return markdown_table(header, rows), rows, warm_up_s


def warm_up_note(warm_up_s: float) -> str:
    return (f"Before the items, one item at the sizes of tests/fixtures/small_run.toml ({warm_up_s:.0f} s, "
            "untimed) compiled the numba kernels into their cache, as a machine's first run does once.")


def sweep_summary(rows: list) -> str:
    """Per hand: items meeting the goal, and the spread of the item-alone wall."""
    import numpy as np

    lines = ["| hand | items | goal met | item alone s: min | median | max |", "|---|---|---|---|---|---|"]
    for hand in dict.fromkeys(r[1] for r in rows):
        alone = np.array([r[5] for r in rows if r[1] == hand])
        met = sum(r[-1] == "goal met" for r in rows if r[1] == hand)
        lines.append(f"| {hand} | {len(alone)} | {met} | {alone.min():.1f} | {np.median(alone):.1f} | "
                     f"{alone.max():.1f} |")
    return "\n".join(lines)


def scaling(objects: list[str], hands: list[str], intents: list[str]) -> str:
    params = load_params(SMALL)
    # (label, executor, jobs, Ray started before the clock): the last row is a batch sent to
    # a Ray that is already up, as on a cluster; the one before it pays Ray's start-up.
    configs = [("local", "local", 1, False), ("local", "local", 2, False),
               ("ray (starts Ray)", "ray", 2, False), ("ray (Ray already up)", "ray", 2, True)]
    rows, base = [], None
    for label, executor, jobs, warm in configs:
        runs = Path(tempfile.mkdtemp(prefix=f"bench_scale_{executor}{jobs}_"))
        ctx = RunContext(runs_dir=runs, params=params, seed=0, workers=1)
        waves = plan(objects, hands, intents, report=False)
        ray = None
        try:
            if warm:
                import ray

                ray.init(num_cpus=jobs, include_dashboard=False, log_to_driver=False)
            start = time.perf_counter()
            results = run_waves(waves, ctx, runs / "reports", False, executor=executor, jobs=jobs)
            wall = time.perf_counter() - start
        except Exception as error:  # noqa: BLE001 - Ray may be missing: say so in the report
            rows.append([label, jobs, "-", "-", "-", f"not run: {error}"])
            continue
        finally:
            if ray is not None:
                ray.shutdown()
        base = base or wall
        peak = max(r.peak_rss_mb for r in results)
        failed = sum(r.status == "failed" for r in results)
        rows.append([label, jobs, wall, base / wall, peak, f"{failed} failed of {len(results)} tasks"])
        shutil.rmtree(runs, ignore_errors=True)
    header = ["executor", "jobs", "wall s", "speedup vs local x1", "peak RSS per worker MB", "tasks"]
    return markdown_table(header, rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--objects", nargs="+", default=["bottle"])
    parser.add_argument("--hands", nargs="+", default=["human20", "allegro", "barrett"])
    parser.add_argument("--intents", nargs="+", default=["use"])
    parser.add_argument("--workers", type=int, default=2, help="optimize workers per item")
    parser.add_argument("--scaling-objects", nargs="+", default=["knife", "bottle"])
    parser.add_argument("--skip-end-to-end", action="store_true")
    parser.add_argument("--skip-scaling", action="store_true")
    parser.add_argument("--sweep", action="store_true",
                        help="every bundled object x hand x intent (batch_sweep.md), no scaling")
    args = parser.parse_args()

    # Separate reports, so that each part can be re-run alone (e.g. the scaling on a quiet machine).
    if args.sweep:
        objects = sorted(p.parent.name for p in (ROOT / "objects").glob("*/mesh.obj"))
        intents = sorted(p.stem for p in (ROOT / "objects" / objects[0]).glob("*.json"))
        load_before = os.getloadavg()
        table, rows, warm_up_s = end_to_end(objects, args.hands, intents, args.workers)
        path = write_report("batch_sweep", "Batch: end to end, every bundled object x hand x intent", (
            "## Every item, full default sizes\n\n"
            f"optimize with {args.workers} worker processes; stage times from the manifests; CoACD "
            "cached (prepare ran first, untimed). Items run one after the other in this order; an "
            "object x hand's second intent reuses its D, so *item alone* adds the sample stage's "
            "wall to it: that is the item as a batch of its own would take, and the goal applies "
            f"to it. {warm_up_note(warm_up_s)} Load average (1 min) before: {load_before[0]:.1f}, at the end: "
            f"{os.getloadavg()[0]:.1f} (2 cores).\n\n"
            + sweep_summary(rows) + "\n\n" + table))
        print(path.read_text())
        return
    if not args.skip_end_to_end:
        table, _, warm_up_s = end_to_end(args.objects, args.hands, args.intents, args.workers)
        path = write_report("batch", "Batch: end to end per item", (
            "## End to end per item, full default sizes\n\n"
            f"optimize with {args.workers} worker processes; stage times from the manifests. "
            f"{warm_up_note(warm_up_s)}\n\n" + table))
        print(path.read_text())
    if args.skip_scaling:
        return
    load_before = os.getloadavg()
    table = scaling(args.scaling_objects, ["barrett", "allegro"], ["use"])
    path = write_report("batch_scaling", "Batch: scaling over executors", (
        "## Scaling: the same small batch from scratch\n\n"
        f"objects {', '.join(args.scaling_objects)} x hands barrett, allegro x intent use, sizes of "
        "tests/fixtures/small_run.toml; speedup against 1 local job in this run. "
        f"Load average (1 min) before the first run: {load_before[0]:.1f}, at the end: "
        f"{os.getloadavg()[0]:.1f} (2 cores; other work on the machine lowers every speedup).\n\n"
        + table))
    print(path.read_text())


if __name__ == "__main__":
    main()
