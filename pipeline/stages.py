"""The stage graph: which stage reads what, for one object x hand x intent.

Each ``*_stage`` function returns a :class:`pipeline.make.Stage` whose inputs are the
files, upstream stages, parameter section, seed and source code that decide its
outputs. Modules are imported inside the build functions so that ``contactgrasp
status`` and ``--help`` stay fast.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path
from typing import Any

from pipeline.errors import ContactGraspError, InputError, StageError, UnknownNameError
from pipeline.make import Stage
from pipeline.params import Params, section_dict

log = logging.getLogger("contactgrasp.stages")

STAGE_NAMES = ("prepare", "contact", "sample", "optimize", "rank", "shake", "report")
CONTACT_SOURCES = ("spec", "contactdb", "demo")

# The code version of each stage: its own module, the modules it calls, its parameters.
_CODE = {
    "prepare": ["objects.py", "sdf.py", "params/prepare.py"],
    "contact": ["contact.py", "objects.py", "sdf.py", "hands.py", "geometry.py", "params/contact.py"],
    "sample": ["sample.py", "hands.py", "geometry.py", "sdf.py", "grasps.py", "params/sample.py"],
    "optimize": ["optimize.py", "tasks.py", "hands.py", "geometry.py", "sdf.py", "grasps.py",
                 "params/optimize.py"],
    "rank": ["rank.py", "grasps.py", "params/rank.py"],
    "shake": ["shake.py", "hands.py", "objects.py", "grasps.py", "params/shake.py"],
    "report": ["report.py", "render.py", "export.py", "scene.py", "png.py", "hands.py", "templates",
               "params/report.py"],
}


@dataclasses.dataclass(frozen=True)
class RunContext:
    """What every stage of one invocation shares.

    Attributes:
        runs_dir: root of the run directory.
        params: every parameter section.
        seed: random seed of the stochastic stages (sample, optimize's subsampling).
        workers: worker processes for the stages that parallelize over grasps.
    """

    runs_dir: Path
    params: Params = Params()
    seed: int = 0
    workers: int = 1

    def __post_init__(self) -> None:
        if isinstance(self.workers, bool) or not isinstance(self.workers, int) or self.workers < 1:
            raise InputError(f"--workers {self.workers}: give a whole number >= 1 (1: this process alone, "
                             f"N: it and N - 1 worker processes)")


def object_folder(ctx: RunContext, name: str) -> Path:
    from pipeline.objects import check_name

    return Path(ctx.runs_dir) / check_name(name)


def _hand_dir_name(hand: Any) -> str:
    from pipeline.objects import check_name

    return check_name(hand.name)


def hand_files(hand: Any) -> dict[str, Path]:
    """The files that define a hand: its card and the folder of its MJCF (assets included)."""
    files = {"hand_card": Path(hand.card.path)}
    files["hand_mjcf_dir"] = Path(hand.card.mjcf).parent
    return files


def load_hand_cached(name_or_card: str | Path) -> Any:
    from pipeline.hands import load_hand

    key = str(name_or_card)
    if key not in _HANDS:
        _HANDS[key] = load_hand(name_or_card)
    return _HANDS[key]


_HANDS: dict[str, Any] = {}


# --- prepare -------------------------------------------------------------------------------


def prepare_stage(ctx: RunContext, name: str, mesh: Path | None = None) -> Stage:
    """The prepare stage of object ``name``.

    Args:
        ctx: run context.
        name: object name (a bundled object, or one prepared before).
        mesh: the mesh file; None means the bundled mesh or the one recorded when the
            object was first prepared.
    """
    from pipeline import objects

    folder = object_folder(ctx, name) / "prepare"
    if mesh is None:
        mesh = _recorded_path(folder, "mesh")
    if mesh is None and name in objects.bundled_objects():
        mesh = objects.bundled_mesh(name)
    if mesh is None:
        raise UnknownNameError(
            "object", name, objects.bundled_objects() + prepared_objects(ctx),
            where=f"{ctx.runs_dir} (prepare your own with `contactgrasp prepare MESH --name {name}`)")
    mesh = Path(mesh).resolve()
    params = ctx.params.prepare

    def build(out: Path) -> None:
        objects.prepare_object(mesh, name, out, params)

    return Stage(
        name="prepare", label=name, folder=folder, build=build, files={"mesh": mesh},
        params=section_dict(params), code=_CODE["prepare"], info={"mesh": str(mesh)})


def prepared_objects(ctx: RunContext) -> list[str]:
    """Objects with a prepare folder under the runs directory."""
    root = Path(ctx.runs_dir)
    if not root.is_dir():
        return []
    return sorted(p.name for p in root.iterdir() if (p / "prepare" / "manifest.json").exists())


def _recorded_path(folder: Path, key: str) -> Path | None:
    """A source path recorded in a stage's manifest, if that file still exists."""
    try:
        manifest = json.loads((folder / "manifest.json").read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None
    value = manifest.get("info", {}).get(key)
    return Path(value) if value and Path(value).exists() else None


# --- contact -------------------------------------------------------------------------------


def contact_stage(ctx: RunContext, name: str, intent: str, source: str | None = None,
                  path: Path | None = None) -> Stage:
    """The contact-map stage of object ``name`` and ``intent``.

    Args:
        source: one of ``CONTACT_SOURCES``; None reuses the source recorded for this map,
            else the bundled object's own spec for the intent.
        path: the spec, ContactDB PLY or demonstration grasp file.
    """
    from pipeline import objects
    from pipeline.objects import check_name

    check_name(intent)
    folder = object_folder(ctx, name) / "contact" / intent
    if source is None:
        recorded = _read_info(folder)
        beside = _spec_beside_mesh(ctx, name, intent)
        if recorded and Path(recorded.get("path", "")).exists():
            source, path = recorded["source"], Path(recorded["path"])
        elif name in objects.bundled_objects():
            source, path = "spec", objects.bundled_spec(name, intent)
        elif beside is not None:
            source, path = "spec", beside
        else:
            raise StageError(
                f"no contact map for object '{name}' and intent '{intent}'; make one with "
                f"`contactgrasp contact {name} --intent {intent} --spec FILE` "
                f"(or --contactdb PLY, --demo GRASP), or put a spec beside the mesh as "
                f"<mesh stem>.{intent}.json")
    if source not in CONTACT_SOURCES:
        raise UnknownNameError("contact source", source, CONTACT_SOURCES)
    path = Path(path).resolve()
    prepare = prepare_stage(ctx, name)
    params = ctx.params.contact
    files = {source: path}
    if source == "demo":
        from pipeline.grasps import read_grasp_json
        from pipeline.hands import record_hand

        demo_hand = load_hand_cached(record_hand(read_grasp_json(path), path))
        files.update(hand_files(demo_hand))

    def build(out: Path) -> None:
        from pipeline.contact import build_contact_map
        from pipeline.objects import PreparedObject

        build_contact_map(PreparedObject.load(prepare.folder), intent, out, params, seed=ctx.seed,
                          **{source: path})

    return Stage(
        name="contact", label=f"{name} / {intent}", folder=folder, build=build, files=files,
        upstream=[prepare], params=section_dict(params), code=_CODE["contact"],
        extra={"seed": ctx.seed, "source": source}, info={"source": source, "path": str(path)})


def _spec_beside_mesh(ctx: RunContext, name: str, intent: str) -> Path | None:
    """A spec next to the object's mesh: ``<stem>.<intent>.json``, or ``<intent>.json`` in a
    folder laid out like the bundled objects (``<name>/mesh.obj`` + ``<name>/use.json``)."""
    mesh = _recorded_path(object_folder(ctx, name) / "prepare", "mesh")
    if mesh is None:
        return None
    for candidate in (mesh.with_name(f"{mesh.stem}.{intent}.json"), mesh.parent / f"{intent}.json"):
        if candidate.exists():
            return candidate
    return None


def _read_info(folder: Path) -> dict[str, Any] | None:
    try:
        return json.loads((folder / "manifest.json").read_text()).get("info")
    except (FileNotFoundError, json.JSONDecodeError):
        return None


# --- sample, optimize, rank, shake ---------------------------------------------------------


def sample_stage(ctx: RunContext, name: str, hand_name: str) -> Stage:
    hand = load_hand_cached(hand_name)
    prepare = prepare_stage(ctx, name)
    folder = object_folder(ctx, name) / _hand_dir_name(hand) / "sample"
    params = ctx.params.sample

    def build(out: Path) -> None:
        from pipeline.objects import PreparedObject
        from pipeline.sample import sample_grasps

        sample_grasps(PreparedObject.load(prepare.folder), hand, out, params, seed=ctx.seed, workers=ctx.workers)

    return Stage(
        name="sample", label=f"{name} / {hand.name}", folder=folder, build=build,
        files=hand_files(hand), upstream=[prepare], params=section_dict(params),
        code=_CODE["sample"], extra={"seed": ctx.seed})


def optimize_stage(ctx: RunContext, name: str, hand_name: str, intent: str) -> Stage:
    hand = load_hand_cached(hand_name)
    prepare = prepare_stage(ctx, name)
    contact = contact_stage(ctx, name, intent)
    sample = sample_stage(ctx, name, hand_name)
    folder = object_folder(ctx, name) / _hand_dir_name(hand) / intent / "optimize"
    params = ctx.params.optimize

    def build(out: Path) -> None:
        from pipeline.contact import ContactMap
        from pipeline.grasps import GraspSet
        from pipeline.objects import PreparedObject
        from pipeline.optimize import optimize_grasps

        optimize_grasps(
            PreparedObject.load(prepare.folder), ContactMap.load(contact.folder / "contact_map.npz"),
            GraspSet.load(sample.folder / "grasps.npz"), hand, out, params, seed=ctx.seed,
            workers=ctx.workers)

    return Stage(
        name="optimize", label=f"{name} / {hand.name} / {intent}", folder=folder, build=build,
        files=hand_files(hand), upstream=[prepare, contact, sample], params=section_dict(params),
        code=_CODE["optimize"], extra={"seed": ctx.seed})


def rank_stage(ctx: RunContext, name: str, hand_name: str, intent: str) -> Stage:
    from pipeline.hands import record_card

    optimize = optimize_stage(ctx, name, hand_name, intent)
    folder = optimize.folder.parent / "rank"
    params = ctx.params.rank
    card = record_card(load_hand_cached(hand_name))

    def build(out: Path) -> None:
        from pipeline.grasps import GraspSet
        from pipeline.rank import rank_grasps

        rank_grasps(GraspSet.load(optimize.folder / "grasps.npz"), out, params, hand_card=card)

    return Stage(
        name="rank", label=optimize.label, folder=folder, build=build, upstream=[optimize],
        params=section_dict(params), code=_CODE["rank"],
        extra={"hand_card": str(card)} if card is not None else {})


def shake_stage(ctx: RunContext, name: str, hand_name: str, intent: str) -> Stage:
    hand = load_hand_cached(hand_name)
    prepare = prepare_stage(ctx, name)
    rank = rank_stage(ctx, name, hand_name, intent)
    folder = rank.folder.parent / "shake"
    params = ctx.params.shake

    def build(out: Path) -> None:
        from pipeline.grasps import GraspSet
        from pipeline.objects import PreparedObject
        from pipeline.shake import shake_grasps

        top = GraspSet.load(rank.folder / "grasps.npz")
        shake_grasps(PreparedObject.load(prepare.folder), hand, top.subset(range(min(len(top),
                     ctx.params.rank.top_k))), out, params)

    return Stage(
        name="shake", label=rank.label, folder=folder, build=build, files=hand_files(hand),
        upstream=[prepare, rank], params=section_dict(params), code=_CODE["shake"])


def item_stages(ctx: RunContext, name: str, hand_name: str, intent: str) -> list[Stage]:
    """Every stage of one object x hand x intent, upstream first."""
    return [
        prepare_stage(ctx, name),
        contact_stage(ctx, name, intent),
        sample_stage(ctx, name, hand_name),
        optimize_stage(ctx, name, hand_name, intent),
        rank_stage(ctx, name, hand_name, intent),
        shake_stage(ctx, name, hand_name, intent),
    ]


# --- report --------------------------------------------------------------------------------


def card_hands_with_runs(ctx: RunContext, name: str) -> list[str]:
    """The cards (paths) of the hands loaded from a card that have a rank stage under
    object ``name``, as its manifest records them, where the card is still there."""
    cards = []
    for manifest in sorted(object_folder(ctx, name).glob("*/*/rank/manifest.json")):
        try:
            card = json.loads(manifest.read_text())["inputs"]["extra"].get("hand_card")
        except (json.JSONDecodeError, KeyError, TypeError, AttributeError):
            continue
        if card and Path(card).is_file():
            cards.append(card)
    return list(dict.fromkeys(cards))


def report_stage(ctx: RunContext, reports_dir: Path, name: str, hands: list[str],
                 intents: list[str]) -> Stage:
    """The report of object ``name``: reports/<object>/, over every hand x intent that has run.

    ``hands`` are the bundled or card hands asked for; a hand loaded from a card that has
    runs here (:func:`card_hands_with_runs`) is added, so rebuilding the report keeps it.
    Hands and intents without a rank folder are left out of the page (it says so); a
    missing shake folder is shown as "not run".
    """
    asked = {load_hand_cached(hand).name for hand in hands}
    for card in card_hands_with_runs(ctx, name):
        try:
            found = load_hand_cached(card).name
        except ContactGraspError as error:  # a card edited since its runs: report the rest
            log.warning("report %s: leaving out the runs of the hand card %s: %s", name, card, error)
            continue
        if found not in asked:
            hands = [*hands, card]
            asked.add(found)
    prepare = prepare_stage(ctx, name)
    upstream: list[Stage] = [prepare]
    files: dict[str, Path] = {}
    # An intent without a contact map has no runs to show (and no stage graph to build).
    contacts = {intent: contact_stage_if_present(ctx, name, intent) for intent in intents}
    mapped = [intent for intent in intents if contacts[intent] is not None]
    for hand in hands:
        sample = sample_stage(ctx, name, hand)
        if sample.read_manifest() is None:
            continue
        upstream.append(sample)
        hand_name = load_hand_cached(hand).name
        files.update({f"{hand_name}:{k}": v for k, v in hand_files(load_hand_cached(hand)).items()})
        for intent in mapped:
            for factory in (rank_stage, shake_stage):
                stage = factory(ctx, name, hand, intent)
                if stage.read_manifest() is not None:
                    upstream.append(stage)
    upstream += [contacts[intent] for intent in mapped]
    folder = Path(reports_dir) / object_folder(ctx, name).name
    params = ctx.params.report

    def build(out: Path) -> None:
        from pipeline.report import build_object_report

        # The page being replaced lends its images to the new one where their inputs match.
        build_object_report(Path(ctx.runs_dir), name, out, hands, intents, params,
                            previous=folder if folder.exists() else None)

    return Stage(
        name="report", label=name, folder=folder, build=build, files=files, upstream=upstream,
        params=section_dict(params), code=_CODE["report"],
        extra={"hands": hands, "intents": intents})


def contact_stage_if_present(ctx: RunContext, name: str, intent: str) -> Stage | None:
    """The contact stage when its map exists or can be made from a bundled spec, else None."""
    try:
        stage = contact_stage(ctx, name, intent)
    except (StageError, UnknownNameError):
        return None
    return stage if stage.read_manifest() is not None else None
