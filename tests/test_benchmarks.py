"""The benchmark reports' provenance: the command a report records runs it again."""

from pathlib import Path

from benchmarks.common import rerun_command

ROOT = Path(__file__).resolve().parent.parent


def test_a_report_names_the_module_not_the_clone_it_ran_in(tmp_path):
    """A benchmark run as a module from any clone is recorded as ``python -m benchmarks.x``
    with its arguments; a script outside the package keeps its own path."""
    script = ROOT / "benchmarks" / "bench_sample.py"
    command = rerun_command([str(script), "--sweep"])
    assert command.split()[1:] == ["-m", "benchmarks.bench_sample", "--sweep"]
    other = tmp_path / "bench_sample.py"
    assert rerun_command([str(other)]).split()[1:] == [str(other)]


def test_every_committed_report_command_names_a_benchmark_that_exists():
    """Each report's command line, typed from the repository root, starts a benchmark
    module of this repository."""
    reports = sorted((ROOT / "reports" / "benchmarks").glob("*.md"))
    assert reports
    for report in reports:
        line = next(l for l in report.read_text().splitlines() if l.startswith("- command: `"))
        words = line.split("`")[1].split()
        assert words[1] == "-m" and words[2].startswith("benchmarks."), (report.name, line)
        module = ROOT / Path(*words[2].split(".")).with_suffix(".py")
        assert module.is_file(), (report.name, line)
