"""End-to-end and scaling benchmark of `contactgrasp batch` (issue 10).

1. End to end: object x hand x intent items at the full default sizes (D of >= 2048 grasps, all
   optimized, top 10 shaken) with CoACD already cached, and the split over the stages, read from
   the stage manifests.
2. Scaling (its own report, ``batch_scaling.md``): one small batch (tests/fixtures/small_run.toml sizes) run from scratch with the local
   executor at 1 and 2 jobs and with Ray at 2, as speedup ratios against 1 local job measured in
   this same run; peak resident memory per worker.

Usage: python -m benchmarks.bench_batch [--objects bottle] [--hands human20 allegro barrett]
       [--intents use] [--scaling-objects knife mug] [--skip-end-to-end]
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


def end_to_end(objects: list[str], hands: list[str], intents: list[str], workers: int) -> str:
    runs = Path(tempfile.mkdtemp(prefix="bench_e2e_"))
    ctx = RunContext(runs_dir=runs, params=Params(), seed=0, workers=workers)
    # CoACD cached: prepare first, outside the timed items.
    run_waves(plan(objects, hands, intents, report=False)[:1], ctx, runs / "reports", False)
    rows = []
    for obj in objects:
        for hand in hands:
            for intent in intents:
                start = time.perf_counter()
                results = run_waves(plan([obj], [hand], [intent], report=False), ctx, runs / "reports",
                                    False)
                wall = time.perf_counter() - start
                failed = [r for r in results if r.status == "failed"]
                walls = stage_walls(runs, obj, hand, intent)
                from pipeline.grasps import GraspSet

                try:
                    size = len(GraspSet.load(runs / obj / hand / "sample" / "grasps.npz"))
                except Exception:  # noqa: BLE001 - a failed item still gets its row
                    size = 0
                rows.append([obj, hand, intent, size, wall,
                             *[walls[s] for s in STAGES[1:]],
                             "goal met" if wall < 60 and not failed else
                             ("FAILED: " + failed[0].error[:60] if failed else "over 60 s")])
    shutil.rmtree(runs, ignore_errors=True)
    header = ["object", "hand", "intent", "|D|", "item wall s (CoACD cached)", *[f"{s} s" for s in STAGES[1:]],
              "goal < 60 s"]
    return markdown_table(header, rows)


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
    args = parser.parse_args()

    # Two reports, so that either part can be re-run alone (e.g. the scaling on a quiet machine).
    if not args.skip_end_to_end:
        path = write_report("batch", "Batch: end to end per item", (
            "## End to end per item, full default sizes\n\n"
            f"optimize with {args.workers} worker processes; stage times from the manifests.\n\n"
            + end_to_end(args.objects, args.hands, args.intents, args.workers)))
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
