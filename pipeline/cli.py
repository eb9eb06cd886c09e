"""The `contactgrasp` command line: one subcommand per stage, plus run, batch and status.

Every subcommand is a frozen dataclass parsed by tyro; its fields' docstrings are the
``--help`` text. Errors the pipeline raises on purpose print as one line and exit 2;
anything else prints one line and exits 1; ``-v`` shows the traceback and debug logs.
"""

from __future__ import annotations

import dataclasses
import logging
import multiprocessing
import os
import signal
import sys
from pathlib import Path
from typing import Annotated, Literal

# Images are rendered headless; MuJoCo reads MUJOCO_GL when it is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")

import tyro  # noqa: E402

from pipeline.cli_args import SetOverrides, set_items  # noqa: E402
from pipeline.errors import ContactGraspError, InputError, StageError  # noqa: E402
from pipeline.evaluate import Eval  # noqa: E402

log = logging.getLogger("contactgrasp.cli")

DEFAULT_HANDS = ("human20", "allegro", "barrett")
DEFAULT_INTENTS = ("use", "handoff")


@dataclasses.dataclass(frozen=True)
class Common:
    runs_dir: Path = Path("runs")
    """Root of the run directory where every stage writes."""
    force: bool = False
    """Rerun the stages asked for even when they are up to date."""
    seed: int = 0
    """Random seed of the stochastic stages; recorded in the manifests."""
    workers: int = 1
    """Worker processes for stages that parallelize over grasps."""
    params: Path | None = None
    """A TOML file of parameter overrides, one table per stage ([optimize] lambda_a = 120)."""
    set: SetOverrides = ()
    """Parameter overrides SECTION.FIELD=VALUE, applied after --params (e.g. sample.n_approach_points=32);
    repeat --set or list several after one."""
    verbose: Annotated[bool, tyro.conf.arg(aliases=["-v"])] = False
    """Debug logs, and a traceback on errors."""

    def context(self, **param_overrides: dict[str, object]):
        from pipeline.params import load_params
        from pipeline.stages import RunContext

        params = load_params(self.params, set_items(self.set))
        if param_overrides:
            params = params.with_overrides(param_overrides, source="command line")
        return RunContext(runs_dir=self.runs_dir, params=params, seed=self.seed, workers=self.workers)


CommonArgs = tyro.conf.OmitArgPrefixes[Common]


@dataclasses.dataclass(frozen=True)
class Prepare:
    """Prepare an object mesh: checks, scale, CoACD collision parts, object MJCF, signed-distance grid."""

    mesh: Annotated[tyro.conf.Positional[Path], tyro.conf.arg(metavar="MESH")]
    """Mesh file (OBJ, STL, PLY, OFF, GLB/GLTF), in metres unless --scale says otherwise."""
    name: str | None = None
    """Object name (letters, digits, _ - .); default: the file's stem."""
    scale: float | None = None
    """Factor applied to the vertices (0.001 for a mesh in millimetres)."""
    density: float | None = None
    """Object density in kg/m^3 for its mass."""
    common: CommonArgs = Common()

    def __call__(self) -> None:
        from pipeline.make import run_stage
        from pipeline.stages import prepare_stage

        overrides = {k: v for k, v in (("scale", self.scale), ("density", self.density)) if v is not None}
        ctx = self.common.context(**({"prepare": overrides} if overrides else {}))
        if not self.mesh.exists():
            raise InputError(f"mesh file {self.mesh} does not exist")
        _report(run_stage(prepare_stage(ctx, self.name or self.mesh.stem, self.mesh), self.common.force))


@dataclasses.dataclass(frozen=True)
class Contact:
    """Make the contact map of an object for one intent from a spec, a ContactDB PLY or a demo grasp."""

    object: Annotated[tyro.conf.Positional[str], tyro.conf.arg(metavar="OBJECT")]
    """Object name (prepared before, or bundled)."""
    intent: str = "use"
    """Intent name (use, handoff, or your own)."""
    spec: Path | None = None
    """Region spec JSON ({"intent": ..., "regions": [box | sphere | halfspace, ...]})."""
    contactdb: Path | None = None
    """ContactDB textured PLY (contact in the first colour channel of each vertex)."""
    demo: Path | None = None
    """A grasp JSON of any hand whose contact with the object becomes the map."""
    n_points: int | None = None
    """Number of surface points of the map (default 2048)."""
    common: CommonArgs = Common()

    def __call__(self) -> None:
        from pipeline.make import run_graph
        from pipeline.stages import contact_stage

        given = [(k, v) for k, v in (("spec", self.spec), ("contactdb", self.contactdb), ("demo", self.demo))
                 if v is not None]
        if len(given) > 1:
            raise InputError("give one of --spec, --contactdb, --demo")
        for _, path in given:
            if not path.exists():
                raise InputError(f"contact source {path} does not exist")
        source, path = given[0] if given else (None, None)
        ctx = self.common.context(**({"contact": {"n_points": self.n_points}} if self.n_points else {}))
        stage = contact_stage(ctx, self.object, self.intent, source, path)
        _report(*run_graph([stage], force={"contact"} if self.common.force else False))


@dataclasses.dataclass(frozen=True)
class Hands:
    """List every known hand: articulation DOFs, joints, couplings, source."""

    card: tuple[Path, ...] = ()
    """Extra hand cards (card.toml) to list with the bundled hands."""
    json: bool = False
    """Print JSON for tools instead of a table."""
    verbose: Annotated[bool, tyro.conf.arg(aliases=["-v"])] = False
    """Debug logs, and a traceback on errors."""

    def __call__(self) -> None:
        from pipeline.hands import list_hands

        infos = list_hands(self.card)
        if self.json:
            import json

            print(json.dumps([i.to_dict() for i in infos], indent=2, default=str))
            return
        print(f"{'hand':<18} {'dofs':>4} {'+palm':>5} {'joints':>6} {'couplings':>9} {'eigen':>5}  source")
        for i in infos:
            where = "bundled" if i.bundled else i.card
            print(f"{i.name:<18} {i.dofs:>4} {i.dofs + 6:>5} {i.joints:>6} {i.couplings:>9} "
                  f"{i.eigengrasps:>5}  {i.source} ({where})")


@dataclasses.dataclass(frozen=True)
class Sample:
    """Sample contact-agnostic diverse grasps of an object by a hand (GraspIt!-style annealing)."""

    object: Annotated[tyro.conf.Positional[str], tyro.conf.arg(metavar="OBJECT")]
    """Object name (prepared before, or bundled)."""
    hand: str = "allegro"
    """Hand name (see `contactgrasp hands`) or path to a hand card.toml."""
    common: CommonArgs = Common()

    def __call__(self) -> None:
        from pipeline.make import run_graph
        from pipeline.stages import sample_stage

        target = sample_stage(self.common.context(), self.object, self.hand)
        _report(*run_graph([target], force={"sample"} if self.common.force else False))


@dataclasses.dataclass(frozen=True)
class _ItemCommand:
    object: Annotated[tyro.conf.Positional[str], tyro.conf.arg(metavar="OBJECT")]
    """Object name (prepared before, or bundled)."""
    hand: str = "allegro"
    """Hand name (see `contactgrasp hands`) or path to a hand card.toml."""
    intent: str = "use"
    """Intent whose contact map drives this stage."""
    common: CommonArgs = Common()

    stage_name = ""

    def __call__(self) -> None:
        from pipeline import stages
        from pipeline.make import run_graph

        factory = getattr(stages, f"{self.stage_name}_stage")
        target = factory(self.common.context(), self.object, self.hand, self.intent)
        _report(*run_graph([target], force={self.stage_name} if self.common.force else False))


@dataclasses.dataclass(frozen=True)
class Optimize(_ItemCommand):
    """Refine every sampled grasp against the intent's contact map with mink contact tasks."""

    stage_name = "optimize"


@dataclasses.dataclass(frozen=True)
class Rank(_ItemCommand):
    """Rank optimized grasps by residual; write ranked.csv and the top-k grasp files."""

    stage_name = "rank"


@dataclasses.dataclass(frozen=True)
class Shake(_ItemCommand):
    """Test the top-k grasps in MuJoCo physics: force6 (DexGraspBench) and a shake trajectory."""

    stage_name = "shake"


@dataclasses.dataclass(frozen=True)
class Run:
    """Run every stage for one object x hand x intent (skipping what is up to date), then its report."""

    object: Annotated[tyro.conf.Positional[str], tyro.conf.arg(metavar="OBJECT")]
    """Object name (prepared before, or bundled)."""
    hand: str = "allegro"
    """Hand name or path to a hand card.toml."""
    intent: str = "use"
    """Intent whose contact map drives optimize and later stages."""
    reports_dir: Path = Path("reports")
    """Where the HTML/CSV report goes."""
    no_report: bool = False
    """Skip the report."""
    common: CommonArgs = Common()

    def __call__(self) -> None:
        from pipeline.make import run_graph, run_stage
        from pipeline.stages import item_stages, report_stage

        ctx = self.common.context()
        _report(*run_graph(item_stages(ctx, self.object, self.hand, self.intent), force=self.common.force))
        if not self.no_report:
            from pipeline.report import build_index

            hand = str(self.hand)
            hands = list(dict.fromkeys([*DEFAULT_HANDS, hand]))
            intents = list(dict.fromkeys([*DEFAULT_INTENTS, self.intent]))
            report = report_stage(ctx, self.reports_dir, self.object, hands, intents)
            _report(run_stage(report, force=self.common.force))
            build_index(ctx.runs_dir, self.reports_dir)


@dataclasses.dataclass(frozen=True)
class Report:
    """Build the HTML and CSV reports of objects already run (default: every object in --runs-dir)."""

    objects: Annotated[tyro.conf.Positional[tuple[str, ...]],
                       tyro.conf.arg(metavar="OBJECT", help_behavior_hint="(default: every object in --runs-dir)")] = ()
    """Objects to report."""
    hands: tuple[str, ...] = DEFAULT_HANDS
    """Hands to include where they have runs."""
    intents: tuple[str, ...] = DEFAULT_INTENTS
    """Intents to include where they have runs."""
    reports_dir: Path = Path("reports")
    """Where the report goes."""
    common: CommonArgs = Common()

    def __call__(self) -> None:
        from pipeline.make import run_stage
        from pipeline.report import build_index
        from pipeline.stages import prepared_objects, report_stage

        ctx = self.common.context()
        objects = list(self.objects) or prepared_objects(ctx)
        if not objects:
            raise InputError(f"no prepared objects in {ctx.runs_dir}; run `contactgrasp run OBJECT` first")
        for name in objects:
            stage = report_stage(ctx, self.reports_dir, name, list(self.hands), list(self.intents))
            _report(run_stage(stage, force=self.common.force))
        build_index(ctx.runs_dir, self.reports_dir)


@dataclasses.dataclass(frozen=True)
class Batch:
    """Run the stage graph of every object x hand x intent, locally or on Ray; failures do not stop it."""

    objects: Annotated[tyro.conf.Positional[tuple[str, ...]],
                       tyro.conf.arg(metavar="OBJECT", help_behavior_hint="(default: the bundled objects)")] = ()
    """Object names or mesh files."""
    hands: tuple[str, ...] = DEFAULT_HANDS
    """Hands (names or card paths)."""
    intents: tuple[str, ...] = DEFAULT_INTENTS
    """Intents."""
    executor: Literal["local", "ray"] = "local"
    """local: a process pool on this machine; ray: Ray tasks (pip install .[ray])."""
    address: Annotated[str | None, tyro.conf.arg(help_behavior_hint="(default: start a local Ray)")] = None
    """Ray cluster address."""
    jobs: int = 1
    """Items run at the same time (processes or Ray tasks)."""
    reports_dir: Path = Path("reports")
    """Where the reports go."""
    no_report: bool = False
    """Skip the reports."""
    summary: Annotated[Path | None, tyro.conf.arg(help_behavior_hint="(default: RUNS_DIR/batch_summary.csv)")] = None
    """Batch summary CSV."""
    common: CommonArgs = Common()

    def __call__(self) -> None:
        from pipeline.batch import run_batch

        failures = run_batch(self)
        if failures:
            raise SystemExit(1)


@dataclasses.dataclass(frozen=True)
class Status:
    """Show which stages are up to date, stale or missing (like `make -n`)."""

    objects: Annotated[tyro.conf.Positional[tuple[str, ...]],
                       tyro.conf.arg(metavar="OBJECT",
                                     help_behavior_hint="(default: every prepared object in --runs-dir)")] = ()
    """Objects."""
    hands: tuple[str, ...] = DEFAULT_HANDS
    """Hands."""
    intents: tuple[str, ...] = DEFAULT_INTENTS
    """Intents."""
    common: CommonArgs = Common()

    def __call__(self) -> None:
        from pipeline.make import graph_state
        from pipeline.stages import (
            contact_stage,
            item_stages,
            prepare_stage,
            prepared_objects,
        )

        ctx = self.common.context()
        objects = list(self.objects) or prepared_objects(ctx)
        if not objects:
            print(f"no prepared objects in {ctx.runs_dir}")
            return
        seen: set = set()
        known: dict = {}
        for name in objects:
            try:
                prepare_stage(ctx, name)
            except ContactGraspError as error:
                print(f"{'error':<10} {name}: {error}")
                continue
            intents = []
            for intent in self.intents:
                try:
                    contact_stage(ctx, name, intent)
                except StageError as error:  # no map and nothing to make one from: once, not per hand
                    print(f"{'missing':<10} {'contact':<9} {name} / {intent}: {error}")
                    continue
                except ContactGraspError:
                    pass  # reported below with the stages it stops
                intents.append(intent)
            for hand in self.hands:
                for intent in intents:
                    try:
                        stages = item_stages(ctx, name, hand, intent)
                    except ContactGraspError as error:
                        print(f"{'error':<10} {name} / {hand} / {intent}: {error}")
                        continue
                    for stage in stages:
                        if stage.folder in seen:
                            continue
                        seen.add(stage.folder)
                        state, inherited = graph_state(stage, known)
                        note = " (after a stale stage upstream)" if inherited else ""
                        print(f"{state.value:<10} {stage.name:<9} {stage.label}{note}")


def _report(*results) -> None:
    for result in results:
        if result.ran:
            print(f"{result.stage} ({result.label}): ran in {result.wall_s:.1f} s -> {result.folder}")
        else:
            print(f"{result.stage} ({result.label}): up to date, nothing to do")


COMMANDS = {
    "prepare": Prepare,
    "contact": Contact,
    "sample": Sample,
    "optimize": Optimize,
    "rank": Rank,
    "shake": Shake,
    "report": Report,
    "run": Run,
    "batch": Batch,
    "status": Status,
    "hands": Hands,
    "eval": Eval,
}


class Terminated(BaseException):
    """SIGTERM arrived: raised in the main thread so that the stages' temporary files and
    folders are removed on the way out, as on Ctrl-C."""


def _terminate(signum: int, frame: object) -> None:
    del frame
    # Workers first: a pool's shutdown on the way out would wait for their queued tasks.
    for child in multiprocessing.active_children():
        child.terminate()
    raise Terminated(signum)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `contactgrasp` console script; returns the exit code."""
    from pipeline.progress import setup_logging

    argv = sys.argv[1:] if argv is None else argv
    verbose = "-v" in argv or "--verbose" in argv
    setup_logging(verbose)
    command = tyro.extras.subcommand_cli_from_dict(
        COMMANDS, prog="contactgrasp", args=argv,
        description="ContactGrasp on MuJoCo: functional grasps from contact maps, proven in physics.")
    previous_handler = signal.signal(signal.SIGTERM, _terminate)
    try:
        command()
    except Terminated:
        print("contactgrasp: terminated", file=sys.stderr)
        return 128 + signal.SIGTERM
    except ContactGraspError as error:
        if verbose:
            log.exception("failed")
        print(f"contactgrasp: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("contactgrasp: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into `head` and the like
        sys.stderr.close()
        return 0
    except SystemExit as exit_:
        return int(exit_.code or 0)
    except Exception as error:  # noqa: BLE001 - the one place that turns bugs into one line
        if verbose:
            log.exception("internal error")
        print(f"contactgrasp: internal error: {type(error).__name__}: {error} "
              f"(rerun with -v for the traceback)", file=sys.stderr)
        return 1
    finally:
        signal.signal(signal.SIGTERM, previous_handler)
    return 0


if __name__ == "__main__":
    sys.exit(main())
