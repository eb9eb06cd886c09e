"""Batches: local and Ray executors agree; one broken item does not stop the rest."""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from pipeline.batch import plan, run_waves
from pipeline.cli import main
from pipeline.grasps import GraspSet
from pipeline.params import load_params
from pipeline.stages import RunContext

SMALL = Path(__file__).parent / "fixtures" / "small_run.toml"
pytestmark = pytest.mark.slow


def small_context(runs: Path) -> RunContext:
    return RunContext(runs_dir=runs, params=load_params(SMALL), seed=3)


def ranked(runs: Path, obj: str, hand: str, intent: str) -> GraspSet:
    return GraspSet.load(runs / obj / hand / intent / "rank" / "grasps.npz")


def test_local_and_ray_executors_give_the_same_grasps(tmp_path: Path) -> None:
    pytest.importorskip("ray")
    waves = plan(["knife"], ["barrett"], ["use"], report=False)
    local = run_waves(waves, small_context(tmp_path / "local"), tmp_path / "reports", force=False,
                      executor="local", jobs=2)
    ray = run_waves(waves, small_context(tmp_path / "ray"), tmp_path / "reports", force=False,
                    executor="ray", jobs=2)
    assert all(r.status == "ran" for r in local + ray), [(r.task.name, r.error) for r in local + ray]
    a = ranked(tmp_path / "local", "knife", "barrett", "use")
    b = ranked(tmp_path / "ray", "knife", "barrett", "use")
    assert len(a) > 0
    np.testing.assert_array_equal(a.palm_pos, b.palm_pos)
    np.testing.assert_array_equal(a.joints, b.joints)
    np.testing.assert_array_equal(a.scores["residual"], b.scores["residual"])


def test_a_broken_mesh_fails_alone_and_a_rerun_does_only_the_missing_work(tmp_path: Path,
                                                                          capsys) -> None:
    broken = tmp_path / "broken.obj"
    broken.write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n")  # one degenerate triangle
    runs = tmp_path / "runs"
    args = ["batch", "knife", str(broken), "--hands", "barrett", "--intents", "use", "--jobs", "2",
            "--no-report", "--runs-dir", str(runs), "--params", str(SMALL), "--seed", "3"]
    assert main(args) == 1
    out = capsys.readouterr().out
    assert "failed: prepare / broken" in out
    with open(runs / "batch_summary.csv") as handle:
        rows = list(csv.DictReader(handle))
    status = {(r["task"], r["object"]): r["status"] for r in rows}
    assert status[("prepare", "broken")] == "failed"
    assert status[("item", "broken")] == "skipped"
    assert status[("item", "knife")] == "ran"
    assert any("broken.obj" in r["error"] for r in rows if r["object"] == "broken")
    assert (runs / "knife" / "barrett" / "use" / "shake" / "shake.csv").exists()
    assert not (runs / "broken" / "prepare").exists()

    # Mend the mesh: the rerun prepares it and runs its items; the knife's stages are up to date.
    knife_shake = (runs / "knife" / "barrett" / "use" / "shake" / "manifest.json").read_text()
    broken.unlink()
    mesh = Path(__file__).parent.parent / "objects" / "bottle" / "mesh.obj"
    fixed = tmp_path / "broken.obj"
    fixed.write_bytes(mesh.read_bytes())
    (tmp_path / "broken.use.json").write_bytes((mesh.parent / "use.json").read_bytes())
    assert main(args) == 0
    with open(runs / "batch_summary.csv") as handle:
        rows = list(csv.DictReader(handle))
    status = {(r["task"], r["object"]): r["status"] for r in rows}
    assert status[("prepare", "knife")] == "up to date"
    assert status[("item", "knife")] == "up to date"
    assert status[("prepare", "broken")] == "ran"
    assert status[("item", "broken")] == "ran"
    assert (runs / "knife" / "barrett" / "use" / "shake" / "manifest.json").read_text() == knife_shake


def test_plan_orders_shared_stages_before_items() -> None:
    waves = plan(["mug", "knife"], ["allegro", "barrett"], ["use", "handoff"], report=True)
    kinds = [sorted({t.kind for t in wave}) for wave in waves]
    assert kinds == [["prepare"], ["contact", "sample"], ["item"], ["report"]]
    assert len(waves[2]) == 2 * 2 * 2
    keys = [t.key() for wave in waves for t in wave]
    assert len(keys) == len(set(keys)), "no stage folder is built by two tasks"
    seen: set = set()
    for wave in waves:
        for task in wave:
            assert all(k in seen for k in task.upstream_keys()), task
        seen |= {t.key() for t in wave}


def test_batch_options_are_frozen_dataclass_fields() -> None:
    from pipeline.cli import Batch

    names = {f.name for f in dataclasses.fields(Batch)}
    assert {"objects", "hands", "intents", "executor", "address", "jobs"} <= names


def test_a_report_shows_the_items_that_ran_when_another_failed(tmp_path: Path, capsys) -> None:
    """A mesh with a spec for one of the two intents: the other intent's contact fails and its
    item is skipped, but the object's report is built from the item that ran (and says the
    other was not run); the batch still exits 1."""
    mesh = Path(__file__).parent.parent / "objects" / "mug" / "mesh.obj"
    (tmp_path / "kettle.obj").write_bytes(mesh.read_bytes())
    (tmp_path / "kettle.use.json").write_bytes((mesh.parent / "use.json").read_bytes())
    runs, reports = tmp_path / "runs", tmp_path / "reports"
    args = ["batch", str(tmp_path / "kettle.obj"), "--hands", "barrett", "--intents", "use", "handoff",
            "--jobs", "2", "--runs-dir", str(runs), "--reports-dir", str(reports), "--params", str(SMALL)]
    assert main(args) == 1
    capsys.readouterr()
    with open(runs / "batch_summary.csv") as handle:
        status = {(r["task"], r["intent"]): r["status"] for r in csv.DictReader(handle)}
    assert status[("contact", "handoff")] == "failed" and status[("item", "handoff")] == "skipped"
    assert status[("item", "use")] == "ran" and status[("report", "")] == "ran"
    page = (reports / "kettle" / "index.html").read_text()
    assert 'id="barrett-use"' in page and "use_rank01" in page
    assert 'id="barrett-handoff"' in page and "not run" in page.split('id="barrett-handoff"')[1][:200]


def _children(pid: int) -> list[int]:
    """Process ids whose parent is ``pid`` (from /proc)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue  # ended while listed
        if int(fields[1]) == pid:
            found.append(int(stat.parent.name))
    return found


def _descendants(pid: int) -> list[int]:
    """``pid``'s children, their children and so on (from /proc)."""
    found, frontier = [], [pid]
    while frontier:
        children = [child for parent in frontier for child in _children(parent)]
        found += children
        frontier = children
    return found


def _runs_coacd(pid: int) -> bool:
    try:
        return b"_coacd_child" in Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return False


def _running(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"  # a zombie has ended; only its parent's wait is missing


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc; the workers' end is Linux's")
@pytest.mark.parametrize("stop", [signal.SIGTERM, signal.SIGKILL], ids=["sigterm", "sigkill"])
def test_a_stopped_batch_leaves_no_process_running(tmp_path: Path, stop: signal.Signals) -> None:
    """Stopped while its workers run CoACD in prepare, by SIGTERM (``kill``, a scheduler) or
    SIGKILL (the OOM killer; the workers then get SIGTERM as their parent ends): the
    workers end, and so do their CoACD processes, which used to run on as orphans. CoACD
    is set to a finer decomposition here, which takes it over a minute on the mug (5.5 s
    at the defaults), so that an orphan would still be running when the test looks (the
    bottle's takes longer still). What CoACD was working on stays in the run directory,
    where the stage's next run clears it (it used to stay in the system's temporary
    directory)."""
    runs = tmp_path / "runs"
    system_tmp = tmp_path / "tmp"  # the system's temporary directory, as the batch sees it
    system_tmp.mkdir()
    slow_coacd = ["prepare.coacd_threshold=0.005", "prepare.coacd_max_parts=-1", "prepare.coacd_mcts_iterations=200"]
    batch = subprocess.Popen(
        [sys.executable, "-m", "pipeline.cli", "batch", "bottle", "mug", "--hands", "barrett", "--intents", "use",
         "--jobs", "2", "--no-report", "--runs-dir", str(runs), "--params", str(SMALL), "--set", *slow_coacd],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True,
        env=dict(os.environ, TMPDIR=str(system_tmp)))
    started: list[int] = []
    try:
        deadline = time.monotonic() + 120.0
        while time.monotonic() < deadline and sum(map(_runs_coacd, started)) < 2:
            assert batch.poll() is None, batch.stderr.read().decode()
            started = _descendants(batch.pid)
            time.sleep(0.02)
        assert sum(map(_runs_coacd, started)) == 2, "the two workers did not both reach CoACD within 120 s"
        # A stage's temporary folder, named by its process, shows that the worker runs it.
        assert any(p.name.rsplit("-", 1)[1] in map(str, started) for p in runs.glob("*/.*.tmp-*"))
        batch.send_signal(stop)
        batch.wait(timeout=60)
        deadline = time.monotonic() + 15.0
        while time.monotonic() < deadline and any(map(_running, started)):
            time.sleep(0.1)
        assert not [pid for pid in started if _running(pid)], "processes outlived the stopped batch"
        # CoACD's input and output lie in the stage's temporary folder, which the next run
        # clears, not in the system's temporary directory, which nothing clears.
        assert not list(system_tmp.glob("contactgrasp-coacd-*"))
        assert len(list(runs.glob("*/.prepare.tmp-*/contactgrasp-coacd-*/in.npz"))) == 2
        if stop == signal.SIGTERM:
            assert batch.returncode == 128 + signal.SIGTERM
            assert "terminated" in batch.stderr.read().decode()
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(batch.pid, signal.SIGKILL)  # the session: whatever survived a failure
        for pid in started:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        batch.wait()


def test_a_batch_whose_jobs_sample_in_worker_processes_ends(tmp_path: Path) -> None:
    """A job samples with worker processes (``--workers 2``, D in several chunks), whose pool
    stays for the job's later calls; the job must still end when the batch closes its pool,
    and with it the batch. (The jobs used to wait forever on their idle sampling workers.)"""
    runs = tmp_path / "runs"
    args = [sys.executable, "-m", "pipeline.cli", "batch", "knife", "--hands", "barrett", "--intents", "use",
            "--jobs", "1", "--workers", "2", "--no-report", "--runs-dir", str(runs), "--params", str(SMALL),
            "--set", "sample.chunk_points=1"]
    batch = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    try:
        _, err = batch.communicate(timeout=240)
    except subprocess.TimeoutExpired:
        os.killpg(batch.pid, signal.SIGKILL)
        batch.wait()
        pytest.fail("the batch did not end within 240 s")
    assert batch.returncode == 0, err.decode()
    sampled = GraspSet.load(runs / "knife" / "barrett" / "sample" / "grasps.npz")
    assert len(sampled) > 0
    assert (runs / "knife" / "barrett" / "use" / "shake" / "shake.csv").exists()
