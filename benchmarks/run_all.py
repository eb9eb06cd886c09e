"""Runs every benchmark (`make bench`), each in its own process; exits non-zero if one fails.

Each benchmark writes reports/benchmarks/<name>.md; a full run (no name filter) also writes
reports/benchmarks/index.md: every benchmark with its status and wall time, so a report can
be told apart from one left over by an earlier, partial run.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main() -> int:
    names = sorted(p.stem for p in HERE.glob("bench_*.py"))
    if len(sys.argv) > 1:
        names = [n for n in names if any(arg in n for arg in sys.argv[1:])]
    failed, rows = [], []
    started = time.perf_counter()
    for name in names:
        start = time.perf_counter()
        print(f"== {name}", flush=True)
        code = subprocess.call([sys.executable, "-m", f"benchmarks.{name}"], cwd=HERE.parent)
        print(f"== {name}: {'ok' if code == 0 else f'FAILED ({code})'} in {time.perf_counter() - start:.0f} s",
              flush=True)
        rows.append([f"[{name}]({name.removeprefix('bench_')}.md)", "ok" if code == 0 else f"FAILED ({code})",
                     f"{time.perf_counter() - start:.0f}"])
        if code:
            failed.append(name)
    if len(sys.argv) == 1:
        from benchmarks.common import markdown_table, write_report

        total = time.perf_counter() - started
        write_report("index", "make bench: every benchmark of one run", f"""
Total {total / 60:.1f} min. Each benchmark ran in its own process, one after the other; the
report of each names its own numbers and baselines.

{markdown_table(["benchmark", "status", "wall s"], rows)}
""")
    print(f"reports in {HERE.parent / 'reports' / 'benchmarks'}")
    if failed:
        print("failed: " + ", ".join(failed))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
