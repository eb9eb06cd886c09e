"""Shared report writer for the benchmarks: the command, the machine, the numbers."""

from __future__ import annotations

import datetime
import os
import platform
import sys
from pathlib import Path

from pipeline.io import write_text

REPORT_DIR = Path(__file__).resolve().parent.parent / "reports" / "benchmarks"


def machine_description() -> str:
    """One line: CPU model, core count, memory, Python and MuJoCo versions."""
    import mujoco

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        mem_kb = int(next(l for l in Path("/proc/meminfo").read_text().splitlines()
                          if l.startswith("MemTotal")).split()[1])
        mem = f"{mem_kb / 2**20:.0f} GiB"
    except (OSError, StopIteration):
        mem = "unknown memory"
    return (f"{cpu}, {os.cpu_count()} cores, {mem}, Python {platform.python_version()}, "
            f"MuJoCo {mujoco.__version__}")


def markdown_table(header: list[str], rows: list[list[object]]) -> str:
    """A GitHub-flavoured markdown table; floats get 4 significant digits."""
    def cell(value: object) -> str:
        return f"{value:.4g}" if isinstance(value, float) else str(value)

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def rerun_command(argv: list[str] | None = None) -> str:
    """The command line that runs this benchmark again from the repository root.

    Python gives a module started with ``-m`` (as ``make bench`` and the README start every
    benchmark) the absolute path of its file as ``argv[0]``: a path into whichever clone ran
    it, and a command that fails with ModuleNotFoundError when typed as written. A file of
    this package is therefore written as ``python -m benchmarks.<name>``.

    Args:
        argv: the command's arguments, ``sys.argv`` if None.
    """
    argv = list(sys.argv if argv is None else argv)
    script = Path(argv[0]) if argv else Path()
    if script.suffix == ".py" and script.resolve().parent == Path(__file__).resolve().parent:
        head = ["-m", f"benchmarks.{script.stem}"]
    else:
        head = argv[:1]
    return " ".join([Path(sys.executable).name, *head, *argv[1:]])


def write_report(name: str, title: str, body: str) -> Path:
    """Writes reports/benchmarks/<name>.md with the command line and machine; returns its path."""
    command = rerun_command()
    text = (f"# {title}\n\n"
            f"- command: `{command}`\n"
            f"- machine: {machine_description()}\n"
            f"- date: {datetime.datetime.now().isoformat(timespec='seconds')}\n\n"
            f"{body.strip()}\n")
    path = REPORT_DIR / f"{name}.md"
    write_text(path, text)
    return path
