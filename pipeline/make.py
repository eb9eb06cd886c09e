"""Make-style stage engine: content hashes decide what is stale.

A :class:`Stage` names its output folder, its inputs (files, upstream stages,
parameters, the stage's code) and a function that writes the outputs into a folder
it is given. :func:`run_stage` hashes the inputs; when the hash equals the one in the
folder's ``manifest.json`` and every listed output is present, nothing runs. Else the
function writes into a fresh temporary folder beside the target, the engine adds the
manifest, and the temporary folder replaces the target in one rename, so an
interrupted stage leaves the previous complete outputs (or nothing) and the next run
redoes just that stage.
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import json
import logging
import os
import platform
import shutil
import time
from collections.abc import Callable, Iterable
from importlib import metadata
from pathlib import Path
from typing import Any

from pipeline.errors import StageError
from pipeline.io import write_json

log = logging.getLogger("contactgrasp.make")

MANIFEST = "manifest.json"
_PACKAGES = ("contactgrasp", "mujoco", "mink", "numpy", "scipy", "trimesh", "coacd", "daqp")
_PIPELINE_DIR = Path(__file__).resolve().parent


class State(str, enum.Enum):
    """Where a stage stands, as ``contactgrasp status`` prints it."""

    UP_TO_DATE = "up to date"
    STALE = "stale"
    MISSING = "missing"


@dataclasses.dataclass
class Stage:
    """One node of the stage graph.

    Attributes:
        name: stage name (prepare, contact, sample, optimize, rank, shake, report).
        label: what this node is about, for messages ("mug / allegro / use").
        folder: the output folder; replaced as a whole when the stage runs.
        build: writes every output into the folder it is given.
        files: input files whose contents are hashed (missing files are an error).
        upstream: stages whose outputs this one reads.
        params: the parameter values the stage uses (JSON-ready).
        code: source files or folders (relative to pipeline/ or absolute) whose text is the
            stage's code version.
        extra: further hashed values (seed, source kind, ...).
        info: values recorded in the manifest but not hashed (a description of the inputs).
    """

    name: str
    label: str
    folder: Path
    build: Callable[[Path], None]
    files: dict[str, Path] = dataclasses.field(default_factory=dict)
    upstream: list["Stage"] = dataclasses.field(default_factory=list)
    params: dict[str, Any] = dataclasses.field(default_factory=dict)
    code: list[str | Path] = dataclasses.field(default_factory=list)
    extra: dict[str, Any] = dataclasses.field(default_factory=dict)
    info: dict[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def manifest_path(self) -> Path:
        return self.folder / MANIFEST

    def read_manifest(self) -> dict[str, Any] | None:
        try:
            return json.loads(self.manifest_path.read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            return None


@dataclasses.dataclass(frozen=True)
class StageResult:
    stage: str
    label: str
    ran: bool
    wall_s: float
    folder: Path


def file_hash(path: Path) -> str:
    """SHA-256 of a file's bytes, or of every file below a folder (names and bytes)."""
    digest = hashlib.sha256()
    path = Path(path)
    if path.is_dir():
        for sub in sorted(p for p in path.rglob("*") if p.is_file() and "__pycache__" not in p.parts):
            digest.update(str(sub.relative_to(path)).encode())
            digest.update(hashlib.sha256(sub.read_bytes()).digest())
    else:
        with open(path, "rb") as handle:
            for chunk in iter(lambda: handle.read(1 << 20), b""):
                digest.update(chunk)
    return digest.hexdigest()


def code_hash(sources: Iterable[str | Path]) -> str:
    """Hash of the stage's source files (paths relative to the pipeline package)."""
    digest = hashlib.sha256()
    for source in sorted(str(s) for s in sources):
        path = Path(source) if Path(source).is_absolute() else _PIPELINE_DIR / source
        digest.update(source.encode())
        digest.update(file_hash(path).encode())
    return digest.hexdigest()


def input_hashes(stage: Stage) -> dict[str, Any]:
    """Every hashed input of ``stage``; an upstream stage contributes its output hash.

    Raises:
        StageError: an input file is missing, or an upstream stage has not run.
    """
    files = {}
    for key, path in sorted(stage.files.items()):
        if not Path(path).exists():
            raise StageError(f"{stage.name} ({stage.label}): input {key} {path} does not exist")
        files[key] = file_hash(Path(path))
    upstream = {}
    for up in stage.upstream:
        manifest = up.read_manifest()
        if manifest is None:
            raise StageError(
                f"{stage.name} ({stage.label}) needs {up.name} ({up.label}), which has not run; "
                f"run it first (or use `contactgrasp run`)")
        upstream[f"{up.name}:{up.label}"] = manifest["output_hash"]
    return {
        "files": files,
        "upstream": upstream,
        "params": stage.params,
        "code": code_hash(stage.code),
        "extra": stage.extra,
    }


def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def state_of(stage: Stage, input_hash: str | None = None) -> State:
    """Up to date, stale, or missing, without running anything.

    Args:
        stage: the stage to look at.
        input_hash: its input hash when the caller has computed it already.
    """
    manifest = stage.read_manifest()
    if manifest is None:
        return State.MISSING
    if input_hash is None:
        try:
            input_hash = _digest(input_hashes(stage))
        except StageError:
            return State.STALE
    if manifest.get("input_hash") != input_hash:
        return State.STALE
    if any(not (stage.folder / out).exists() for out in manifest.get("outputs", [])):
        return State.STALE
    return State.UP_TO_DATE


def graph_state(stage: Stage, known: dict[Path, tuple[State, bool]] | None = None) -> tuple[State, bool]:
    """:func:`state_of` read through the graph, as ``make -n`` reads it: a stage that is up
    to date itself but has a stale or missing stage upstream is stale too (a run rebuilds
    that one first, and reruns this one if the rebuilt output differs).

    Args:
        stage: the stage to look at.
        known: states found so far, by stage folder (shared across calls, so a stage
            upstream of many is hashed once).

    Returns:
        The state, and whether it is stale only because of a stage upstream.
    """
    known = {} if known is None else known
    if stage.folder not in known:
        state = state_of(stage)
        inherited = state is State.UP_TO_DATE and any(
            graph_state(up, known)[0] is not State.UP_TO_DATE for up in stage.upstream)
        known[stage.folder] = (State.STALE, True) if inherited else (state, False)
    return known[stage.folder]


def _package_versions() -> dict[str, str]:
    versions = {}
    for name in _PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return versions


def _outputs_and_hash(folder: Path) -> tuple[list[str], str]:
    outputs = sorted(str(p.relative_to(folder)) for p in folder.rglob("*")
                     if p.is_file() and p.name != MANIFEST)
    digest = hashlib.sha256()
    for out in outputs:
        digest.update(out.encode())
        digest.update(file_hash(folder / out).encode())
    return outputs, digest.hexdigest()


def _clear_leftovers(folder: Path) -> None:
    """Removes temporary folders that an interrupted run of this stage left behind."""
    for leftover in folder.parent.glob(f".{folder.name}.tmp-*"):
        shutil.rmtree(leftover, ignore_errors=True)
    for leftover in folder.parent.glob(f".{folder.name}.old-*"):
        shutil.rmtree(leftover, ignore_errors=True)


def run_stage(stage: Stage, force: bool = False) -> StageResult:
    """Runs ``stage`` unless it is up to date; returns whether it ran.

    Args:
        stage: the stage to bring up to date (its upstream stages must have run).
        force: run even when up to date.
    """
    hashes = input_hashes(stage)
    input_hash = _digest(hashes)
    if not force and state_of(stage, input_hash) is State.UP_TO_DATE:
        log.info("%s (%s): up to date, nothing to do", stage.name, stage.label)
        return StageResult(stage.name, stage.label, False, 0.0, stage.folder)

    stage.folder.parent.mkdir(parents=True, exist_ok=True)
    _clear_leftovers(stage.folder)
    tmp = stage.folder.parent / f".{stage.folder.name}.tmp-{os.getpid()}"
    tmp.mkdir()
    start = time.perf_counter()
    try:
        stage.build(tmp)
        wall = time.perf_counter() - start
        outputs, output_hash = _outputs_and_hash(tmp)
        write_json(tmp / MANIFEST, {
            "stage": stage.name,
            "label": stage.label,
            "input_hash": input_hash,
            "inputs": hashes,
            "info": stage.info,
            "output_hash": output_hash,
            "outputs": outputs,
            "packages": _package_versions(),
            "python": platform.python_version(),
            "wall_s": round(wall, 3),
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
        })
        old = stage.folder.parent / f".{stage.folder.name}.old-{os.getpid()}"
        if stage.folder.exists():
            os.replace(stage.folder, old)
        os.replace(tmp, stage.folder)
        shutil.rmtree(old, ignore_errors=True)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    log.info("%s (%s): done in %.1f s", stage.name, stage.label, wall)
    return StageResult(stage.name, stage.label, True, wall, stage.folder)


def run_graph(targets: Iterable[Stage], force: bool | Iterable[str] = False) -> list[StageResult]:
    """Brings every target and its upstream stages up to date, upstream first, each once.

    Args:
        targets: the stages wanted.
        force: True reruns all of them; a set of stage names reruns those stages only.
    """
    order: list[Stage] = []
    seen: set[Path] = set()

    def visit(stage: Stage) -> None:
        if stage.folder in seen:
            return
        for up in stage.upstream:
            visit(up)
        seen.add(stage.folder)
        order.append(stage)

    for target in targets:
        visit(target)
    forced = set(force) if not isinstance(force, bool) else None
    return [run_stage(s, force=force if forced is None else s.name in forced) for s in order]
