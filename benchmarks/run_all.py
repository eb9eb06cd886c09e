"""Runs every benchmark (`make bench`), each in its own process; exits non-zero if one fails.

Each benchmark writes reports/benchmarks/<name>.md; a full run (no name filter) also writes
reports/benchmarks/index.md: every benchmark with its status and wall time, so a report can
be told apart from one left over by an earlier, partial run. A full run also runs the sweeps
over every bundled object and every ContactDB mesh of ``../shared/data`` (``SWEEPS``);
``--quick`` leaves them out.

Usage: python -m benchmarks.run_all [--quick] [NAME_FILTER ...]
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
# Runs of a benchmark with arguments, after its plain run, and sweep-only modules (no
# arguments; they have no plain run): (module, arguments, report).
SWEEPS = [("bench_sample", ["--sweep"], "sample_sweep"), ("bench_batch", ["--sweep"], "batch_sweep"),
          ("bench_optimize_sweep", [], "optimize_sweep"),
          ("bench_optimize_sweep", ["--contactdb"], "optimize_sweep_contactdb")]
SWEEP_ONLY = {module for module, extra, _ in SWEEPS if not extra}


def main() -> int:
    arguments = sys.argv[1:]
    quick = "--quick" in arguments
    filters = [a for a in arguments if a != "--quick"]
    runs = [(p.stem, [], p.stem.removeprefix("bench_")) for p in sorted(HERE.glob("bench_*.py"))
            if p.stem not in SWEEP_ONLY]
    if not quick:
        runs += SWEEPS
    if filters:
        runs = [run for run in runs if any(f in run[0] for f in filters)]
    failed, rows = [], []
    started = time.perf_counter()
    for name, extra, report in runs:
        label = " ".join([name, *extra])
        start = time.perf_counter()
        print(f"== {label}", flush=True)
        code = subprocess.call([sys.executable, "-m", f"benchmarks.{name}", *extra], cwd=HERE.parent)
        print(f"== {label}: {'ok' if code == 0 else f'FAILED ({code})'} in {time.perf_counter() - start:.0f} s",
              flush=True)
        rows.append([f"[{label}]({report}.md)", "ok" if code == 0 else f"FAILED ({code})",
                     f"{time.perf_counter() - start:.0f}"])
        if code:
            failed.append(label)
    if not filters:
        from benchmarks.common import markdown_table, write_report

        total = time.perf_counter() - started
        write_report("index", "make bench: every benchmark of one run", f"""
Total {total / 60:.1f} min{" (--quick: no sweeps)" if quick else ""}. Each benchmark ran in its
own process, one after the other; the report of each names its own numbers and baselines.

{markdown_table(["benchmark", "status", "wall s"], rows)}
""")
    print(f"reports in {HERE.parent / 'reports' / 'benchmarks'}")
    if failed:
        print("failed: " + ", ".join(failed))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
