"""The stage engine: skip when inputs are unchanged, rerun only dependents, atomic outputs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pipeline.errors import StageError
from pipeline.make import (
    MANIFEST,
    Stage,
    State,
    graph_state,
    run_graph,
    run_stage,
    state_of,
)


class Counter:
    """Builds that count their calls and write a file derived from their inputs."""

    def __init__(self) -> None:
        self.calls: dict[str, int] = {}

    def build(self, name: str, text_of: callable):
        def build(out: Path) -> None:
            self.calls[name] = self.calls.get(name, 0) + 1
            (out / "result.txt").write_text(text_of())
        return build


def chain(tmp_path: Path, counter: Counter, source_text: str = "mesh", scale: float = 1.0,
          top_k: int = 10):
    source = tmp_path / "source.txt"
    if not source.exists() or source.read_text() != source_text:
        source.write_text(source_text)
    first = Stage(
        name="first", label="a", folder=tmp_path / "runs" / "a" / "first",
        build=counter.build("first", lambda: source.read_text() * 2),
        files={"source": source}, params={"scale": scale}, code=["make.py"])
    second = Stage(
        name="second", label="a", folder=tmp_path / "runs" / "a" / "second",
        build=counter.build("second", lambda: (first.folder / "result.txt").read_text()[::-1]),
        upstream=[first], params={"top_k": top_k}, code=["make.py"])
    return first, second


def test_second_run_does_no_work(tmp_path: Path) -> None:
    counter = Counter()
    results = run_graph(chain(tmp_path, counter))
    assert [r.ran for r in results] == [True, True]
    results = run_graph(chain(tmp_path, counter))
    assert [r.ran for r in results] == [False, False]
    assert counter.calls == {"first": 1, "second": 1}


def test_changing_a_parameter_reruns_only_that_stage_and_its_dependents(tmp_path: Path) -> None:
    counter = Counter()
    run_graph(chain(tmp_path, counter))
    first, second = chain(tmp_path, counter, top_k=5)
    assert state_of(first) is State.UP_TO_DATE
    assert state_of(second) is State.STALE
    assert [r.ran for r in run_graph([second])] == [False, True]
    assert counter.calls == {"first": 1, "second": 2}

    results = run_graph(chain(tmp_path, counter, scale=2.0, top_k=5))
    assert [r.ran for r in results] == [True, False], "same first output, second stays up to date"


def test_status_reads_a_stage_after_a_stale_one_as_stale(tmp_path: Path) -> None:
    """As `make -n` lists it: the second stage is up to date itself, but a run rebuilds the
    first before deciding on it. The run may then skip it (the first's output unchanged)."""
    counter = Counter()
    run_graph(chain(tmp_path, counter))
    first, second = chain(tmp_path, counter, scale=2.0)
    assert state_of(second) is State.UP_TO_DATE
    known: dict = {}
    assert graph_state(second, known) == (State.STALE, True)
    assert known[first.folder] == (State.STALE, False)
    run_graph([second])
    assert graph_state(second) == (State.UP_TO_DATE, False) == graph_state(first)


def test_changed_upstream_output_reruns_downstream(tmp_path: Path) -> None:
    counter = Counter()
    run_graph(chain(tmp_path, counter))
    results = run_graph(chain(tmp_path, counter, source_text="other mesh"))
    assert [r.ran for r in results] == [True, True]
    second = chain(tmp_path, counter, source_text="other mesh")[1]
    assert (second.folder / "result.txt").read_text() == ("other mesh" * 2)[::-1]


def test_force_reruns_even_when_up_to_date(tmp_path: Path) -> None:
    counter = Counter()
    run_graph(chain(tmp_path, counter))
    results = run_graph(chain(tmp_path, counter), force={"second"})
    assert [r.ran for r in results] == [False, True]


def test_a_stage_that_fails_mid_write_leaves_no_partial_output(tmp_path: Path) -> None:
    counter = Counter()
    first, second = chain(tmp_path, counter)
    run_stage(first)

    def crash(out: Path) -> None:
        (out / "result.txt").write_text("half")
        raise RuntimeError("killed mid-write")

    broken = Stage(name="second", label="a", folder=second.folder, build=crash, upstream=[first],
                   params=second.params, code=second.code)
    with pytest.raises(RuntimeError, match="killed mid-write"):
        run_stage(broken)
    assert not second.folder.exists()
    assert not list(second.folder.parent.glob(".second*")), "no temporary folder is left"
    assert state_of(second) is State.MISSING

    assert run_stage(second).ran
    assert (second.folder / "result.txt").read_text() == ("mesh" * 2)[::-1]


def test_a_failed_rerun_keeps_the_previous_complete_outputs(tmp_path: Path) -> None:
    counter = Counter()
    first, _ = chain(tmp_path, counter)
    run_stage(first)
    before = (first.folder / "result.txt").read_text()

    def crash(out: Path) -> None:
        (out / "result.txt").write_text("half")
        raise KeyboardInterrupt

    broken = Stage(name="first", label="a", folder=first.folder, build=crash, files=first.files,
                   params={"scale": 3.0}, code=first.code)
    with pytest.raises(KeyboardInterrupt):
        run_stage(broken)
    assert (first.folder / "result.txt").read_text() == before
    assert state_of(broken) is State.STALE


def test_manifest_records_inputs_outputs_and_versions(tmp_path: Path) -> None:
    counter = Counter()
    first, _ = chain(tmp_path, counter, scale=1.5)
    run_stage(first)
    manifest = json.loads((first.folder / MANIFEST).read_text())
    assert manifest["inputs"]["params"] == {"scale": 1.5}
    assert manifest["outputs"] == ["result.txt"]
    assert "mujoco" in manifest["packages"]
    assert manifest["wall_s"] >= 0


def test_missing_upstream_is_a_clear_error(tmp_path: Path) -> None:
    _, second = chain(tmp_path, Counter())
    with pytest.raises(StageError, match="needs first .* has not run"):
        run_stage(second)


def test_deleted_output_makes_the_stage_stale(tmp_path: Path) -> None:
    counter = Counter()
    first, _ = chain(tmp_path, counter)
    run_stage(first)
    (first.folder / "result.txt").unlink()
    assert state_of(first) is State.STALE
    assert run_stage(first).ran
