"""The `contactgrasp` command line: make semantics through real stages, status, one-line errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.cli import main
from pipeline.objects import bundled_mesh, bundled_spec

OBJECT = "mug"


def cli(*args: str, runs: Path, capsys) -> tuple[int, str, str]:
    code = main([*args, "--runs-dir", str(runs)])
    out, err = capsys.readouterr()
    return code, out, err


def test_help_lists_every_stage() -> None:
    result = subprocess.run([sys.executable, "-m", "pipeline.cli", "--help"], capture_output=True,
                            text=True, check=True)
    for command in ("prepare", "contact", "sample", "optimize", "rank", "shake", "report", "run",
                    "batch", "status", "hands"):
        assert command in result.stdout


def test_second_prepare_does_no_work_and_a_parameter_change_reruns_only_dependents(
        tmp_path: Path, capsys) -> None:
    runs = tmp_path / "runs"
    mesh = bundled_mesh(OBJECT)
    code, out, _ = cli("prepare", str(mesh), "--name", OBJECT, runs=runs, capsys=capsys)
    assert code == 0 and "prepare (mug): ran" in out
    prepared = (runs / OBJECT / "prepare" / "manifest.json").read_text()

    code, out, _ = cli("prepare", str(mesh), "--name", OBJECT, runs=runs, capsys=capsys)
    assert code == 0 and "prepare (mug): up to date, nothing to do" in out
    assert (runs / OBJECT / "prepare" / "manifest.json").read_text() == prepared

    spec = str(bundled_spec(OBJECT, "use"))
    code, out, _ = cli("contact", OBJECT, "--intent", "use", "--spec", spec, runs=runs, capsys=capsys)
    assert code == 0 and "contact (mug / use): ran" in out and "prepare (mug): up to date" in out

    code, out, _ = cli("contact", OBJECT, "--intent", "use", "--spec", spec, "--set",
                       "contact.n_points=512", runs=runs, capsys=capsys)
    assert code == 0
    assert "prepare (mug): up to date" in out and "contact (mug / use): ran" in out
    manifest = json.loads((runs / OBJECT / "contact" / "use" / "manifest.json").read_text())
    assert manifest["inputs"]["params"]["n_points"] == 512

    code, out, _ = cli("status", OBJECT, "--hands", "allegro", "--intents", "use", runs=runs,
                       capsys=capsys)
    assert code == 0
    lines = out.splitlines()
    assert any(line.startswith("up to date") and "prepare" in line for line in lines)
    assert any(line.startswith("stale") and "contact" in line for line in lines), (
        "status without --set sees the 2048-point default, not the 512-point map on disk")
    assert any(line.startswith("missing") and "sample" in line for line in lines)
    assert any(line.startswith("missing") and "shake" in line for line in lines)


def test_every_set_applies_repeated_or_listed(tmp_path: Path, capsys) -> None:
    """``--set a --set b`` and ``--set a b`` both apply a and b: a repeated option used to keep
    only its last value, silently dropping the others (the README's recipes repeat it)."""
    runs = tmp_path / "runs"
    spec = str(bundled_spec(OBJECT, "use"))
    code, _, _ = cli("prepare", str(bundled_mesh(OBJECT)), "--name", OBJECT, runs=runs, capsys=capsys)
    assert code == 0
    manifest_path = runs / OBJECT / "contact" / "use" / "manifest.json"
    for sets in (["--set", "contact.n_points=512", "--set", "contact.tau_t=0.4"],
                 ["--set", "contact.n_points=640", "contact.tau_t=0.45"],
                 ["--set", "contact.n_points=768", "contact.tau_t=0.5", "--set", "contact.demo_distance_m=0.004"]):
        code, _, err = cli("contact", OBJECT, "--intent", "use", "--spec", spec, *sets, runs=runs, capsys=capsys)
        assert code == 0, err
        recorded = json.loads(manifest_path.read_text())["inputs"]["params"]
        for item in sets[1:]:
            if item != "--set":
                field, value = item.removeprefix("contact.").split("=")
                assert recorded[field] == pytest.approx(float(value)), (sets, field)


@pytest.mark.parametrize("name", ["../escape", "a/b", "..", "bad name", "x\\y"])
def test_object_names_cannot_leave_the_runs_dir(tmp_path: Path, capsys, name: str) -> None:
    runs = tmp_path / "runs"
    code, _, err = cli("prepare", str(bundled_mesh(OBJECT)), "--name", name, runs=runs, capsys=capsys)
    assert code == 2
    assert err.startswith("contactgrasp: error:") and len(err.strip().splitlines()) == 1
    assert "Traceback" not in err
    assert not (tmp_path / "escape").exists()
    assert not runs.exists() or not any(runs.rglob("manifest.json"))


def test_errors_are_one_line_with_a_nonzero_exit(tmp_path: Path, capsys) -> None:
    runs = tmp_path / "runs"
    code, _, err = cli("prepare", str(tmp_path / "absent.obj"), runs=runs, capsys=capsys)
    assert code == 2 and "absent.obj does not exist" in err and len(err.strip().splitlines()) == 1

    code, _, err = cli("sample", "no_such_object", "--hand", "allegro", runs=runs, capsys=capsys)
    assert code == 2 and "unknown object 'no_such_object'" in err and "mug" in err

    code, _, err = cli("sample", OBJECT, "--hand", "no_such_hand", runs=runs, capsys=capsys)
    assert code == 2 and "no_such_hand" in err and "allegro" in err

    # Worker counts below 1 were taken as 1 without a word.
    code, _, err = cli("sample", OBJECT, "--hand", "barrett", "--workers", "0", runs=runs, capsys=capsys)
    assert code == 2 and "--workers 0: give a whole number >= 1" in err and not (runs / OBJECT).exists()
    code, _, err = cli("batch", OBJECT, "--hands", "barrett", "--jobs", "-1", runs=runs, capsys=capsys)
    assert code == 2 and "--jobs -1: give a whole number >= 1" in err and not (runs / OBJECT).exists()


def test_own_object_path_with_one_intent_ends_in_a_report_and_a_clean_exit(tmp_path: Path) -> None:
    """The README's path for your own mesh (prepare, contact --spec, run) with the one intent
    it has a map for: every stage and the report run, exit 0, and nothing on stderr but the
    log; then a full-size sample in workers exits as cleanly, and status says once that
    the other default intent has no map. Before, the report step
    demanded a handoff map the object never had (exit 2 after every stage had run), and a
    sample whose chunks went to workers ended on an "Exception ignored" traceback from the
    pool left to the interpreter's shutdown (a D of a few chunks, as the small run's, starts
    no pool)."""
    mesh = tmp_path / "my_cup.obj"  # no spec beside it: nothing bundled is picked up
    mesh.write_bytes(bundled_mesh(OBJECT).read_bytes())
    small = ["--params", str(Path(__file__).parent / "fixtures" / "small_run.toml"), "--set", "contact.n_points=512"]
    runs, reports = tmp_path / "runs", tmp_path / "reports"
    steps = [["prepare", str(mesh), "--name", "my_cup"],
             ["contact", "my_cup", "--intent", "use", "--spec", str(bundled_spec(OBJECT, "use")), *small],
             ["run", "my_cup", "--hand", "barrett", "--intent", "use", "--workers", "2",
              "--reports-dir", str(reports), *small],
             ["sample", "my_cup", "--hand", "barrett", "--workers", "2", "--force"]]
    for step in steps:
        result = subprocess.run([sys.executable, "-m", "pipeline.cli", *step, "--runs-dir", str(runs)],
                                capture_output=True, text=True, check=False)
        assert result.returncode == 0, result.stderr
        problems = [line for line in result.stderr.splitlines() if not line.startswith(("INFO ", "WARNING "))]
        assert problems == [], result.stderr
    page = (reports / "my_cup" / "index.html").read_text()
    assert "use" in page and (runs / "my_cup" / "barrett" / "use" / "shake" / "summary.csv").exists()
    assert not (runs / "my_cup" / "contact" / "handoff").exists()
    # status names the missing map once, not as an error per hand, and still lists the use
    # intent's stages (stale: the sample reran at full size, and status reads the defaults).
    result = subprocess.run([sys.executable, "-m", "pipeline.cli", "status", "my_cup", "--runs-dir", str(runs)],
                            capture_output=True, text=True, check=False)
    lines = result.stdout.splitlines()
    assert result.returncode == 0 and not any(line.startswith("error") for line in lines), result.stdout
    assert [line.split(":")[0] for line in lines if "handoff" in line] == ["missing    contact   my_cup / handoff"]
    assert "stale      optimize  my_cup / barrett / use" in lines
