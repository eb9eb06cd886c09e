"""`contactgrasp eval`: the ContactGrasp paper's Table I and Table II on our hands and objects.

Table I: L_grasp (the contact term of the optimizer's objective, lower is better) of the
top-ranked grasp when D is ranked by ContactGrasp's residual, against the top grasp of
GraspIt!'s contact-energy ranking (scored as sampled, not optimized), per hand and
intent, averaged over the objects; plus the demonstrating hand's top grasp mapped onto
another hand by kinematic retargeting (:mod:`pipeline.retarget`), scored the same way.

Table II: the rank of the first *correct* grasp of D, under the residual ranking (the
optimized grasps) and under the contact-energy ranking (the sampled grasps), median
over the objects. Ground truth comes from a demonstration: for each object and intent
the demonstrating hand's top grasp on the spec-based map becomes a contact map (contact
source ``demo``), and every hand runs the pipeline again from scratch against it, with
a seed of its own, in a run directory of its own. A grasp is correct when

- ``contact``: its contact with the object agrees with the demonstration's: of the map's
  surface points within ``contact_distance_m`` of the hand, at least ``min_precision``
  are among the demonstration's, and it covers at least ``min_recall`` of those;
- ``pose`` (demonstrating hand only): palm within ``palm_distance_m`` and
  ``palm_angle_deg`` of the demonstration and joints within ``joint_rms_rad`` RMS.

Both criteria are reported for the demonstrating hand, the contact criterion for every
hand. The runs live under ``runs_dir`` (default ``runs/eval``): ``spec/`` for the normal
pipeline (Table I and the demonstrations) and ``demo_<hand>/`` for the ground-truth runs
(intents ``<intent>_demo``), so they never collide with ``runs/``.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import logging
import shlex
import shutil
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Annotated, Any

import mujoco
import numpy as np
import tyro

from pipeline.cli_args import SetOverrides, set_items
from pipeline.errors import InputError, StageError, UnknownNameError
from pipeline.geometry import nearest_part
from pipeline.grasps import GraspSet, pose_distance, read_grasp_json
from pipeline.io import write_text
from pipeline.rank import ranking_order

log = logging.getLogger("contactgrasp.evaluate")

PAPER_HANDS = {"human20": "HumanHand", "allegro": "Allegro", "barrett": "Barrett"}
"""Our bundled hands -> the paper's names for them."""

PAPER_TABLE_I = {
    ("human20", "use"): (-0.07, 0.17), ("allegro", "use"): (-0.06, 0.32),
    ("barrett", "use"): (-0.03, 0.19), ("human20", "handoff"): (-0.14, 0.19),
    ("allegro", "handoff"): (-0.11, 0.41), ("barrett", "handoff"): (-0.04, 0.22),
}
"""Paper, Table I: L_grasp of the top grasp, (ContactGrasp, contact energy)."""

PAPER_TABLE_II = {
    ("human20", "use"): (3, 4484), ("allegro", "use"): (22, 1289), ("barrett", "use"): (6, 2362),
    ("human20", "handoff"): (1, 3751), ("allegro", "handoff"): (22, 1258),
    ("barrett", "handoff"): (24, 830),
}
"""Paper, Table II: median rank of the correct grasp, (residual, contact energy)."""


@dataclasses.dataclass(frozen=True)
class EvalParams:
    """What counts as a correct grasp, and the retargeting baseline's sampling."""

    contact_distance_m: float = 0.005
    """A surface point is in contact with a hand when within this distance of its collision
    geometry (issue: 5 mm; the same distance the demo contact source uses)."""
    min_precision: float = 0.5
    """Contact criterion: at least this fraction of the grasp's contact points are contact
    points of the demonstration."""
    min_recall: float = 0.5
    """Contact criterion: the grasp touches at least this fraction of the demonstration's
    contact points."""
    palm_distance_m: float = 0.02
    """Pose criterion: palm position within this distance of the demonstration (issue: 2 cm)."""
    palm_angle_deg: float = 20.0
    """Pose criterion: palm orientation within this angle of the demonstration (issue: 20 deg)."""
    joint_rms_rad: float = 0.2
    """Pose criterion: RMS joint difference to the demonstration (issue: 0.2 rad)."""
    retarget_points: int = 50
    """Points per finger chain of the retargeting baseline (Tosun et al.: 50)."""
    chunk: int = 64
    """Grasps whose contacts are computed at once while looking for the first correct one."""


# --------------------------------------------------------------------------------------
# Metrics


def grasp_contacts(hand: Any, grasps: GraspSet, points: np.ndarray, distance_m: float,
                   index: Sequence[int] | np.ndarray | None = None) -> np.ndarray:
    """Which surface points each grasp touches.

    Args:
        hand: the grasps' hand (``pipeline.hands.Hand``).
        grasps: M grasps in the object frame.
        points: (N, 3) object surface points, metres.
        distance_m: a point is touched when its signed distance to the nearest collision
            part of the hand is at most this (inside counts too).
        index: the rows of ``grasps`` to evaluate (default all).

    Returns:
        (len(index), N) bool.
    """
    rows = np.arange(len(grasps)) if index is None else np.asarray(index, dtype=int)
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    model = hand.model
    data = mujoco.MjData(model)
    qpos = hand.qpos(grasps.palm_pos[rows], grasps.palm_quat[rows], grasps.joints[rows])
    touched = np.zeros((len(rows), len(points)), dtype=bool)
    for i, q in enumerate(qpos):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        dist, *_ = nearest_part(model, data, hand.collision_geom_ids, points)
        touched[i] = dist <= distance_m
    return touched


def contact_agreement(contacts: np.ndarray, demo: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Precision and recall of grasp contacts against the demonstration's.

    Args:
        contacts: (M, N) bool, the points each grasp touches.
        demo: (N,) bool, the points the demonstration touches.

    Returns:
        precision (M,): touched points that the demonstration touches / touched points
        (0 for a grasp touching nothing); recall (M,): demonstration points the grasp
        touches / demonstration points (0 if the demonstration touches nothing).
    """
    contacts = np.atleast_2d(np.asarray(contacts, dtype=bool))
    demo = np.asarray(demo, dtype=bool)
    both = (contacts & demo).sum(axis=1)
    touched = contacts.sum(axis=1)
    precision = np.divide(both, touched, out=np.zeros(len(contacts)), where=touched > 0)
    recall = both / demo.sum() if demo.any() else np.zeros(len(contacts))
    return precision, recall


def pose_errors(grasps: GraspSet, demo: GraspSet, index: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Distance of each grasp's pose to the demonstration's (same hand).

    Args:
        grasps: M grasps of the demonstrating hand.
        demo: the demonstration (its first grasp is used).
        index: rows of ``grasps`` (default all).

    Returns:
        palm_distance_m (M,), palm_angle_rad (M,) (the rotation between the two palm
        orientations, in [0, pi]) and joint_rms_rad (M,).

    Raises:
        InputError: the grasps and the demonstration have different joints.
    """
    if list(grasps.joint_names) != list(demo.joint_names):
        raise InputError(f"pose comparison needs the same hand: {grasps.hand} has joints "
                         f"{grasps.joint_names}, the demonstration ({demo.hand}) {demo.joint_names}")
    rows = np.arange(len(grasps)) if index is None else np.asarray(index, dtype=int)
    return pose_distance(grasps.palm_pos[rows], grasps.palm_quat[rows], grasps.joints[rows],
                         demo.palm_pos[0], demo.palm_quat[0], demo.joints[0])


def first_correct_rank(order: np.ndarray, is_correct: Callable[[np.ndarray], np.ndarray],
                       chunk: int = 64) -> int | None:
    """1-based rank of the first correct grasp when D is visited in ``order``.

    Args:
        order: (M,) grasp indices, best first.
        is_correct: maps (C,) grasp indices to (C,) bool; called on consecutive chunks,
            so grasps after the first correct one are never evaluated.
        chunk: grasps per call.

    Returns:
        The rank (1 = the top grasp is correct), or None when no grasp is correct.
    """
    order = np.asarray(order, dtype=int)
    for start in range(0, len(order), chunk):
        hits = np.flatnonzero(np.asarray(is_correct(order[start:start + chunk]), dtype=bool))
        if hits.size:
            return start + int(hits[0]) + 1
    return None


@dataclasses.dataclass(frozen=True)
class Correctness:
    """Decides which grasps of one hand match one demonstration.

    Attributes:
        hand: the hand of the grasps judged.
        demo_hand: the demonstrating hand.
        demo: the demonstration grasp (one row).
        points: (N, 3) surface points contact is measured on (the demo contact map's).
        params: the bounds.
    """

    hand: Any
    demo_hand: Any
    demo: GraspSet
    points: np.ndarray
    params: EvalParams

    @property
    def demo_contacts(self) -> np.ndarray:
        """(N,) bool, the points the demonstration touches."""
        return grasp_contacts(self.demo_hand, self.demo, self.points, self.params.contact_distance_m)[0]

    def criteria(self) -> list[str]:
        """``contact`` for every hand, and ``pose`` too for the demonstrating hand."""
        same = self.hand.name == self.demo_hand.name
        return ["pose", "contact"] if same else ["contact"]

    def judge(self, grasps: GraspSet, criterion: str, demo_contacts: np.ndarray
              ) -> Callable[[np.ndarray], np.ndarray]:
        """A function from grasp indices of ``grasps`` to 'correct under ``criterion``'."""
        p = self.params
        if criterion == "pose":
            def correct(index: np.ndarray) -> np.ndarray:
                distance, angle, joint_rms = pose_errors(grasps, self.demo, index)
                return ((distance <= p.palm_distance_m) & (angle <= np.deg2rad(p.palm_angle_deg))
                        & (joint_rms <= p.joint_rms_rad))
            return correct
        if criterion == "contact":
            def correct(index: np.ndarray) -> np.ndarray:
                contacts = grasp_contacts(self.hand, grasps, self.points, p.contact_distance_m, index)
                precision, recall = contact_agreement(contacts, demo_contacts)
                return (precision >= p.min_precision) & (recall >= p.min_recall)
            return correct
        raise UnknownNameError("correctness criterion", criterion, ["contact", "pose"])


def criterion_text(params: EvalParams) -> dict[str, str]:
    """The stated definitions of a correct grasp, as the report prints them."""
    return {
        "pose": (f"demonstrating hand only: palm within {params.palm_distance_m * 100:g} cm and "
                 f"{params.palm_angle_deg:g} deg of the demonstration, joints within "
                 f"{params.joint_rms_rad:g} rad RMS"),
        "contact": (f"every hand: of the contact-map points within {params.contact_distance_m * 1000:g} mm "
                    f"of the hand, precision >= {params.min_precision:g} and recall >= "
                    f"{params.min_recall:g} against the demonstration's contact points"),
    }


# --------------------------------------------------------------------------------------
# L_grasp of grasps that were not optimized (contact-energy top grasp, retargeted grasp)


def score_l_grasp(hand: Any, contact_map: Any, grasps: GraspSet, params: Any, seed: int) -> np.ndarray:
    """L_grasp (M,) of ``grasps`` as they are, by the optimizer's own ``l_grasp``.

    Args:
        hand: the grasps' hand.
        contact_map: the map L_grasp is measured against.
        grasps: M grasps.
        params: the optimize parameter section (weights, activation distances).
        seed: the optimize stage's seed (it picks the same subsample of the map).
    """
    from pipeline.optimize import l_grasp

    return np.asarray(l_grasp(hand, contact_map, grasps, params, seed=seed), dtype=float)


# --------------------------------------------------------------------------------------
# The harness


@dataclasses.dataclass(frozen=True)
class EvalSetup:
    """Everything one evaluation run needs.

    Attributes:
        objects: object names (bundled or prepared under ``runs_dir/spec``).
        hands: hand names or card paths.
        intents: the intents evaluated (each object needs a spec for each).
        demo_hand: the hand whose top spec-map grasp is the demonstration.
        retarget_to: hands the demonstration is retargeted onto for Table I.
        runs_dir: root of the evaluation's run directories.
        params: every parameter section (``pipeline.params.Params``).
        eval_params: the correctness bounds.
        seed: seed of the spec runs; the ground-truth run of ``hands[k]`` uses seed + 1 + k.
        workers: worker processes of the optimize stage.
    """

    objects: tuple[str, ...]
    hands: tuple[str, ...]
    intents: tuple[str, ...]
    demo_hand: str
    retarget_to: tuple[str, ...]
    runs_dir: Path
    params: Any
    eval_params: EvalParams
    seed: int = 0
    workers: int = 1

    def spec_context(self):
        from pipeline.stages import RunContext

        return RunContext(Path(self.runs_dir) / "spec", self.params, self.seed, self.workers)

    def demo_context(self, hand_index: int):
        from pipeline.objects import check_name
        from pipeline.stages import RunContext, load_hand_cached

        name = check_name(load_hand_cached(self.hands[hand_index]).name)
        return RunContext(Path(self.runs_dir) / f"demo_{name}", self.params,
                          self.seed + 1 + hand_index, self.workers)


def demo_intent(intent: str) -> str:
    """The intent name of the ground-truth runs (kept apart from the spec-map intent)."""
    return f"{intent}_demo"


def _item_folder(ctx: Any, name: str, hand: Any, intent: str) -> Path:
    from pipeline.stages import object_folder

    return object_folder(ctx, name) / hand.name / intent


def _share_prepare(source_ctx: Any, target_ctx: Any, name: str) -> None:
    """Copies an up-to-date prepare folder into another run directory.

    Its manifest hashes only the folder's inputs (mesh bytes, parameters, code), so the
    copy is up to date there too and prepare (CoACD, the SDF) does not run again.
    """
    import os

    from pipeline.make import State, state_of
    from pipeline.stages import prepare_stage

    target = prepare_stage(target_ctx, name)
    if state_of(target) is State.UP_TO_DATE:
        return
    source = prepare_stage(source_ctx, name)
    target.folder.parent.mkdir(parents=True, exist_ok=True)
    staging = target.folder.parent / f".{target.folder.name}.copy-{os.getpid()}"
    shutil.rmtree(staging, ignore_errors=True)
    shutil.copytree(source.folder, staging)
    if target.folder.exists():
        shutil.rmtree(target.folder)
    os.replace(staging, target.folder)


@dataclasses.dataclass(frozen=True)
class Failure:
    """An item that could not run; the tables leave it out and the report lists it."""

    phase: str
    object: str
    hand: str
    intent: str
    error: str


def _run_item(failures: list[Failure], phase: str, name: str, hand: str, intent: str,
              stages: Callable[[], list[Any]]) -> bool:
    """Runs the stages of one item; an error is recorded, not raised, so that one object
    the sampler cannot grasp (or a bug in one stage) does not stop a long evaluation."""
    from pipeline.errors import ContactGraspError
    from pipeline.make import run_graph

    try:
        run_graph(stages())
        return True
    except Exception as error:  # noqa: BLE001 - listed in the tables' file, with its type
        text = str(error) if isinstance(error, ContactGraspError) else f"{type(error).__name__}: {error}"
        log.warning("eval: %s run of %s / %s / %s failed: %s", phase, name, hand, intent, text)
        failures.append(Failure(phase, name, hand, intent, text))
        return False


def run_spec_phase(setup: EvalSetup, failures: list[Failure]) -> None:
    """The normal pipeline (spec-based maps) for every object x hand x intent, up to rank."""
    from pipeline.stages import load_hand_cached, rank_stage

    ctx = setup.spec_context()
    hands = list(dict.fromkeys([*setup.hands, setup.demo_hand, *setup.retarget_to]))
    for name in setup.objects:
        for intent in setup.intents:
            for hand in hands:
                _run_item(failures, "spec", name, load_hand_cached(hand).name, intent,
                          lambda: [rank_stage(ctx, name, hand, intent)])


def demo_path(setup: EvalSetup, name: str, intent: str) -> Path:
    """The demonstration of ``name`` / ``intent``: the demonstrating hand's top spec-map grasp."""
    from pipeline.stages import load_hand_cached

    hand = load_hand_cached(setup.demo_hand)
    path = _item_folder(setup.spec_context(), name, hand, intent) / "rank" / "top" / "grasp_000.json"
    if not path.exists():
        raise StageError(f"no demonstration for {name} / {intent}: {path} is missing; the spec run of "
                         f"{hand.name} did not rank any grasp (run `contactgrasp rank {name} --hand "
                         f"{hand.name} --intent {intent} --runs-dir {setup.runs_dir}/spec`)")
    return path


def run_demo_phase(setup: EvalSetup, failures: list[Failure]) -> None:
    """Every hand again, from scratch with its own seed, against the demonstration maps."""
    from pipeline.stages import contact_stage, load_hand_cached, rank_stage

    for k, hand in enumerate(setup.hands):
        ctx = setup.demo_context(k)
        hand_name = load_hand_cached(hand).name
        for name in setup.objects:
            _share_prepare(setup.spec_context(), ctx, name)
            for intent in setup.intents:
                made = _run_item(failures, "ground truth", name, hand_name, intent, lambda: [
                    contact_stage(ctx, name, demo_intent(intent), source="demo",
                                  path=demo_path(setup, name, intent))])
                if made:
                    _run_item(failures, "ground truth", name, hand_name, intent,
                              lambda: [rank_stage(ctx, name, hand, demo_intent(intent))])


def _ranked(ctx: Any, name: str, hand: Any, intent: str) -> bool:
    """Whether the item has a complete rank folder (else it failed and is left out)."""
    folder = _item_folder(ctx, name, hand, intent) / "rank"
    return (folder / "manifest.json").is_file() and (folder / "grasps.npz").is_file()


def _load_item(ctx: Any, name: str, hand: Any, intent: str) -> tuple[GraspSet, GraspSet]:
    """(ranked, sampled): rank/grasps.npz (sorted, grasp_id) and sample/grasps.npz (D)."""
    from pipeline.stages import object_folder

    ranked = GraspSet.load(_item_folder(ctx, name, hand, intent) / "rank" / "grasps.npz")
    sampled = GraspSet.load(object_folder(ctx, name) / hand.name / "sample" / "grasps.npz")
    if len(ranked) != len(sampled) or ranked.extra["grasp_id"].max(initial=-1) >= len(sampled):
        raise StageError(f"{name} / {hand.name} / {intent}: rank has {len(ranked)} grasps but D has "
                         f"{len(sampled)}; rerun optimize and rank (they must keep every grasp of D)")
    return ranked, sampled


def _contact_map(ctx: Any, name: str, intent: str) -> Any:
    from pipeline.contact import ContactMap
    from pipeline.stages import object_folder

    return ContactMap.load(object_folder(ctx, name) / "contact" / intent / "contact_map.npz")


def table_one_records(setup: EvalSetup) -> list[dict[str, Any]]:
    """Per object x hand x intent: L_grasp of the top grasp under both rankings; plus the
    retargeted demonstration on each ``retarget_to`` hand."""
    from pipeline.retarget import retarget_grasp
    from pipeline.stages import load_hand_cached

    ctx = setup.spec_context()
    records = []
    demo_hand = load_hand_cached(setup.demo_hand)
    for name in setup.objects:
        for intent in setup.intents:
            hands = [load_hand_cached(h) for h in setup.hands]
            if not any(_ranked(ctx, name, h, intent) for h in [*hands, demo_hand]):
                continue
            contact_map = _contact_map(ctx, name, intent)
            for hand in hands:
                if not _ranked(ctx, name, hand, intent):
                    continue
                ranked, sampled = _load_item(ctx, name, hand, intent)
                best_energy = int(ranking_order(sampled.scores["contact_energy"])[0])
                energy_l = score_l_grasp(hand, contact_map, sampled.subset([best_energy]),
                                         setup.params.optimize, ctx.seed)[0]
                records.append({
                    "table": "I", "object": name, "hand": hand.name, "intent": intent,
                    "contactgrasp": float(ranked.scores["l_grasp"][0]),
                    "contact_energy": float(energy_l),
                    "contactgrasp_grasp_id": int(ranked.extra["grasp_id"][0]),
                    "contact_energy_grasp_id": best_energy,
                })
            if not _ranked(ctx, name, demo_hand, intent):
                continue
            demo_ranked, _ = _load_item(ctx, name, demo_hand, intent)
            for target_name in setup.retarget_to:
                target = load_hand_cached(target_name)
                if not _ranked(ctx, name, target, intent):
                    continue
                mapped = retarget_grasp(demo_hand, demo_ranked, 0, target, setup.eval_params.retarget_points)
                value = score_l_grasp(target, contact_map, mapped.grasp, setup.params.optimize,
                                      ctx.seed)[0]
                target_ranked, _ = _load_item(ctx, name, target, intent)
                records.append({
                    "table": "I-retarget", "object": name, "hand": f"{demo_hand.name}-{target.name}",
                    "intent": intent, "retarget": float(value),
                    "contactgrasp": float(target_ranked.scores["l_grasp"][0]),
                    "chain_rms_mm": round(1000 * float(np.mean(list(mapped.chain_rms_m.values()))), 2),
                })
    return records


def table_two_records(setup: EvalSetup) -> list[dict[str, Any]]:
    """Per object x hand x intent x criterion: rank of the first correct grasp under the
    residual ranking (optimized grasps) and the contact-energy ranking (sampled grasps)."""
    from pipeline.stages import load_hand_cached

    p = setup.eval_params
    demo_hand = load_hand_cached(setup.demo_hand)
    records = []
    for k, hand_name in enumerate(setup.hands):
        hand = load_hand_cached(hand_name)
        ctx = setup.demo_context(k)
        for name in setup.objects:
            for intent in setup.intents:
                intent_name = demo_intent(intent)
                if not _ranked(ctx, name, hand, intent_name):
                    continue
                demo = GraspSet.from_records([read_grasp_json(demo_path(setup, name, intent))])
                points = np.asarray(_contact_map(ctx, name, intent_name).points)
                judge = Correctness(hand, demo_hand, demo, points, p)
                demo_contacts = judge.demo_contacts
                ranked, sampled = _load_item(ctx, name, hand, intent_name)
                energy_order = ranking_order(sampled.scores["contact_energy"])
                for criterion in judge.criteria():
                    by_residual = first_correct_rank(
                        np.arange(len(ranked)), judge.judge(ranked, criterion, demo_contacts), p.chunk)
                    by_energy = first_correct_rank(
                        energy_order, judge.judge(sampled, criterion, demo_contacts), p.chunk)
                    records.append({
                        "table": "II", "object": name, "hand": hand.name, "intent": intent,
                        "criterion": criterion, "n_grasps": len(ranked),
                        "demo_contact_points": int(demo_contacts.sum()),
                        "rank_residual": by_residual, "rank_contact_energy": by_energy,
                    })
    return records


# --------------------------------------------------------------------------------------
# Aggregation into the paper's cells


def _not_found_rank(record: dict[str, Any], key: str) -> int:
    """A missing correct grasp counts as rank |D| + 1 (behind every grasp of D)."""
    value = record[key]
    return record["n_grasps"] + 1 if value is None else int(value)


def table_one_cells(records: list[dict[str, Any]], hands: Sequence[str], intents: Sequence[str]
                    ) -> list[dict[str, Any]]:
    """Table I cells: means over objects, the paper's values, and whether the claim holds.

    The claim of a hand row: ContactGrasp's top-1 L_grasp is lower than the contact-energy
    top-1's. Of a retargeting row: ContactGrasp on the target hand is lower than the
    retargeted demonstration.
    """
    cells = []
    for intent in intents:
        for hand in hands:
            rows = [r for r in records if r["table"] == "I" and r["hand"] == hand and r["intent"] == intent]
            if not rows:
                continue
            ours = float(np.mean([r["contactgrasp"] for r in rows]))
            baseline = float(np.mean([r["contact_energy"] for r in rows]))
            paper = PAPER_TABLE_I.get((hand, intent), (None, None))
            cells.append({
                "table": "I", "hand": hand, "intent": intent, "baseline": "contact energy",
                "contactgrasp": ours, "baseline_value": baseline,
                "paper_contactgrasp": paper[0], "paper_baseline": paper[1],
                "objects": len(rows),
                "objects_holding": sum(r["contactgrasp"] < r["contact_energy"] for r in rows),
                "claim_holds": ours < baseline,
            })
        pairs = sorted({r["hand"] for r in records if r["table"] == "I-retarget" and r["intent"] == intent})
        for pair in pairs:
            rows = [r for r in records if r["table"] == "I-retarget" and r["hand"] == pair
                    and r["intent"] == intent]
            ours = float(np.mean([r["contactgrasp"] for r in rows]))
            baseline = float(np.mean([r["retarget"] for r in rows]))
            cells.append({
                "table": "I", "hand": pair, "intent": intent, "baseline": "retargeting",
                "contactgrasp": ours, "baseline_value": baseline,
                "paper_contactgrasp": None, "paper_baseline": None, "objects": len(rows),
                "objects_holding": sum(r["contactgrasp"] < r["retarget"] for r in rows),
                "claim_holds": ours < baseline,
            })
    return cells


def table_two_cells(records: list[dict[str, Any]], hands: Sequence[str], intents: Sequence[str]
                    ) -> list[dict[str, Any]]:
    """Table II cells: median rank and median percentile of the first correct grasp.

    The claim: the median rank under the residual ranking is lower than under contact
    energy. A cell where no object has a correct grasp under the residual ranking fails.
    """
    cells = []
    for intent in intents:
        for hand in hands:
            for criterion in ("pose", "contact"):
                rows = [r for r in records if r["hand"] == hand and r["intent"] == intent
                        and r["criterion"] == criterion]
                if not rows:
                    continue
                summary = {}
                for ranking in ("residual", "contact_energy"):
                    ranks = np.array([_not_found_rank(r, f"rank_{ranking}") for r in rows])
                    sizes = np.array([r["n_grasps"] for r in rows])
                    summary[ranking] = {
                        "median": float(np.median(ranks)),
                        "percentile": float(np.median(100.0 * np.minimum(ranks, sizes) / sizes)),
                        "found": sum(r[f"rank_{ranking}"] is not None for r in rows),
                    }
                paper = PAPER_TABLE_II.get((hand, intent), (None, None))
                cells.append({
                    "table": "II", "hand": hand, "intent": intent, "criterion": criterion,
                    "median_rank_residual": summary["residual"]["median"],
                    "median_percentile_residual": summary["residual"]["percentile"],
                    "found_residual": summary["residual"]["found"],
                    "median_rank_contact_energy": summary["contact_energy"]["median"],
                    "median_percentile_contact_energy": summary["contact_energy"]["percentile"],
                    "found_contact_energy": summary["contact_energy"]["found"],
                    "paper_residual": paper[0], "paper_contact_energy": paper[1],
                    "objects": len(rows), "median_grasps": float(np.median([r["n_grasps"] for r in rows])),
                    "claim_holds": bool(summary["residual"]["found"] > 0 and summary["residual"]["median"]
                                        < summary["contact_energy"]["median"]),
                })
    return cells


# --------------------------------------------------------------------------------------
# Writing the tables


def _md_table(header: list[str], rows: list[list[Any]]) -> str:
    def cell(value: Any) -> str:
        if value is None:
            return "-"
        if isinstance(value, bool):
            return "yes" if value else "**FAILS**"
        if isinstance(value, float):
            return f"{value:.3g}" if abs(value) >= 1e-3 or value == 0 else f"{value:.2e}"
        return str(value)

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def _hand_label(hand: str) -> str:
    if "-" in hand:
        source, target = hand.split("-", 1)
        return f"{PAPER_HANDS.get(source, source)} - {PAPER_HANDS.get(target, target)}"
    return f"{PAPER_HANDS.get(hand, hand)} ({hand})" if hand in PAPER_HANDS else hand


def tables_markdown(setup: EvalSetup, table_one: list[dict[str, Any]], table_two: list[dict[str, Any]],
                    records: list[dict[str, Any]], command: str, failures: Sequence[Failure] = ()) -> str:
    """The text of paper_tables.md: the command, the setup, both tables, every failing cell
    and every item that could not run."""
    sample = setup.params.sample
    criteria = criterion_text(setup.eval_params)
    lines = [
        "# ContactGrasp's Table I and Table II on our hands and objects",
        "",
        f"- command: `{command}`",
        f"- objects ({len(setup.objects)}): {', '.join(setup.objects)}",
        f"- hands: {', '.join(setup.hands)}; intents: {', '.join(setup.intents)}",
        f"- D per object x hand: {sample.n_approach_points} approach points (more, up to "
        f"{sample.max_approach_points}, while |D| < {sample.min_grasps}) x "
        f"{len(sample.roll_angles_deg)} rolls x {len(sample.approach_distances_m)} distances, "
        f"best {sample.keep_per_seed} per annealing run",
        f"- runs: `{setup.runs_dir}/spec` (seed {setup.seed}) and `{setup.runs_dir}/demo_<hand>` "
        f"(hand k of the list: seed {setup.seed} + 1 + k)",
        f"- demonstration: the top-ranked {setup.demo_hand} grasp on the spec-based map of each "
        f"object and intent, turned into a contact map by the `demo` contact source",
        "",
        "## Table I: L_grasp of the top-ranked grasp (lower is better)",
        "",
        "Our L_grasp is the optimizer's contact term (pipeline.optimize.l_grasp): a sum of squared "
        "weighted residuals, so it is >= 0 and its scale differs from the paper's; the claim "
        "compared is the ordering within a row. Contact-energy column: the grasp of D with the lowest "
        "GraspIt! contact energy, scored as sampled (not optimized). Mean over objects.",
        "",
        _md_table(
            ["Hand", "Intent", "ContactGrasp (ours)", "Baseline (ours)", "Baseline",
             "ContactGrasp (paper)", "Baseline (paper)", "Objects where ours < baseline", "Claim holds"],
            [[_hand_label(c["hand"]), c["intent"], c["contactgrasp"], c["baseline_value"], c["baseline"],
              c["paper_contactgrasp"], c["paper_baseline"], f"{c['objects_holding']}/{c['objects']}",
              c["claim_holds"]] for c in table_one]),
        "",
        "## Table II: median rank of the first correct grasp in D (lower is better)",
        "",
        "Residual ranking: the optimized grasps sorted by residual; contact-energy ranking: the "
        "sampled grasps sorted by contact energy. An object without any correct grasp counts as "
        "rank |D| + 1. Percentile = rank / |D| x 100 (median over objects).",
        "",
        "Correct grasp:",
        "",
        f"- `pose`: {criteria['pose']};",
        f"- `contact`: {criteria['contact']}.",
        "",
        _md_table(
            ["Hand", "Intent", "Criterion", "Residual: median rank", "Residual: percentile",
             "Contact energy: median rank", "Contact energy: percentile", "Residual (paper)",
             "Contact energy (paper)", "Objects with a correct grasp (residual / CE)", "Median size of D",
             "Claim holds"],
            [[_hand_label(c["hand"]), c["intent"], c["criterion"], c["median_rank_residual"],
              c["median_percentile_residual"], c["median_rank_contact_energy"],
              c["median_percentile_contact_energy"], c["paper_residual"], c["paper_contact_energy"],
              f"{c['found_residual']} / {c['found_contact_energy']} of {c['objects']}", c["median_grasps"],
              c["claim_holds"]] for c in table_two]),
        "",
        "## Cells that fail the paper's claim",
        "",
    ]
    failing = [c for c in [*table_one, *table_two] if not c["claim_holds"]]
    if failing:
        for c in failing:
            what = c.get("criterion", c.get("baseline"))
            lines.append(f"- Table {c['table']}, {_hand_label(c['hand'])}, {c['intent']}, {what}")
    else:
        lines.append("None: every cell holds.")
    lines += ["", "## Items that did not run (left out of the tables)", ""]
    if failures:
        lines += [f"- {f.phase}: {f.object} / {f.hand} / {f.intent}: {f.error}" for f in failures]
    else:
        lines.append("None.")
    lines += ["", "## Per object", "",
              _md_table(["Table", "Object", "Hand", "Intent", "Values"],
                        [[r["table"], r["object"], r["hand"], r["intent"],
                          ", ".join(f"{k}={_plain(v)}" for k, v in r.items()
                                    if k not in ("table", "object", "hand", "intent"))]
                         for r in records]), ""]
    return "\n".join(lines)


def _plain(value: Any) -> str:
    if value is None:
        return "none"
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def tables_csv(table_one: list[dict[str, Any]], table_two: list[dict[str, Any]], command: str) -> str:
    """paper_tables.csv: one row per cell of both tables; the first line is the command."""
    columns = ["table", "hand", "intent", "baseline", "criterion", "ours_contactgrasp", "ours_baseline",
               "paper_contactgrasp", "paper_baseline", "ours_contactgrasp_percentile",
               "ours_baseline_percentile", "objects", "objects_found_contactgrasp",
               "objects_found_baseline", "claim_holds"]
    buffer = io.StringIO()
    buffer.write(f"# command: {command}\n")
    writer = csv.DictWriter(buffer, fieldnames=columns, lineterminator="\n", restval="")
    writer.writeheader()
    for c in table_one:
        writer.writerow({"table": "I", "hand": c["hand"], "intent": c["intent"], "baseline": c["baseline"],
                         "criterion": "", "ours_contactgrasp": f"{c['contactgrasp']:.6g}",
                         "ours_baseline": f"{c['baseline_value']:.6g}",
                         "paper_contactgrasp": _plain_csv(c["paper_contactgrasp"]),
                         "paper_baseline": _plain_csv(c["paper_baseline"]), "objects": c["objects"],
                         "claim_holds": c["claim_holds"]})
    for c in table_two:
        writer.writerow({"table": "II", "hand": c["hand"], "intent": c["intent"],
                         "baseline": "contact energy", "criterion": c["criterion"],
                         "ours_contactgrasp": f"{c['median_rank_residual']:g}",
                         "ours_baseline": f"{c['median_rank_contact_energy']:g}",
                         "paper_contactgrasp": _plain_csv(c["paper_residual"]),
                         "paper_baseline": _plain_csv(c["paper_contact_energy"]),
                         "ours_contactgrasp_percentile": f"{c['median_percentile_residual']:.4g}",
                         "ours_baseline_percentile": f"{c['median_percentile_contact_energy']:.4g}",
                         "objects": c["objects"], "objects_found_contactgrasp": c["found_residual"],
                         "objects_found_baseline": c["found_contact_energy"],
                         "claim_holds": c["claim_holds"]})
    return buffer.getvalue()


def _plain_csv(value: Any) -> str:
    return "" if value is None else f"{value:g}"


# --------------------------------------------------------------------------------------
# Entry point


def evaluate_main(objects: Sequence[str] = (), hands: Sequence[str] = ("human20", "allegro", "barrett"),
                  intents: Sequence[str] = ("use", "handoff"), demo_hand: str = "human20",
                  retarget_to: Sequence[str] = ("allegro",), runs_dir: Path = Path("runs/eval"),
                  out: Path = Path("reports/paper_tables"), seed: int = 0, workers: int = 1,
                  params: Any = None, eval_params: EvalParams = EvalParams(),
                  command: str | None = None) -> tuple[Path, Path]:
    """Runs the evaluation end to end and writes ``<out>.md`` and ``<out>.csv``.

    Args:
        objects: objects to evaluate (default: every bundled object).
        hands: hands of the tables (names or card paths).
        intents: intents of the tables.
        demo_hand: the hand whose top spec-map grasp is each demonstration.
        retarget_to: hands the demonstration is retargeted onto (Table I's extra rows).
        runs_dir: root of the evaluation's own run directories.
        out: path of the tables without suffix.
        seed: seed of the spec runs (ground-truth run of hand k: seed + 1 + k).
        workers: optimize worker processes.
        params: ``pipeline.params.Params`` (default: the paper's values).
        eval_params: correctness bounds.
        command: the command line recorded in the files (default: this process's argv).

    Returns:
        The paths of the markdown and CSV files.

    Raises:
        UnknownNameError: an object is neither bundled nor prepared under ``runs_dir/spec``.
        InputError: no objects, hands or intents, or a ``retarget_to`` hand shares too few
            finger roles with ``demo_hand``.
    """
    from pipeline.objects import bundled_objects
    from pipeline.params import Params
    from pipeline.retarget import shared_roles
    from pipeline.stages import load_hand_cached, prepared_objects

    params = Params() if params is None else params
    setup_objects = tuple(objects) or tuple(bundled_objects())
    if not setup_objects or not hands or not intents:
        raise InputError("contactgrasp eval needs at least one object, hand and intent "
                         f"(got objects {list(setup_objects)}, hands {list(hands)}, intents {list(intents)})")
    hand_names = tuple(load_hand_cached(h).name for h in hands)
    for target in retarget_to:  # refused now, not after the runs
        shared_roles(load_hand_cached(demo_hand), load_hand_cached(target))
    setup = EvalSetup(objects=setup_objects, hands=tuple(hands), intents=tuple(intents),
                      demo_hand=demo_hand, retarget_to=tuple(retarget_to), runs_dir=Path(runs_dir),
                      params=params, eval_params=eval_params, seed=seed, workers=workers)
    known = set(bundled_objects()) | set(prepared_objects(setup.spec_context()))
    for name in setup_objects:
        if name not in known:
            raise UnknownNameError("object", name, known, where=f"objects/ or {setup.runs_dir}/spec")
    command = command or invocation()

    log.info("eval: spec runs of %d objects x %d hands x %d intents", len(setup_objects),
             len(hand_names), len(intents))
    failures: list[Failure] = []
    run_spec_phase(setup, failures)
    log.info("eval: ground-truth runs against the demonstrations")
    run_demo_phase(setup, failures)
    records_one = table_one_records(setup)
    records_two = table_two_records(setup)
    table_one = table_one_cells(records_one, hand_names, intents)
    table_two = table_two_cells(records_two, hand_names, intents)
    out = Path(out)
    md_path, csv_path = out.with_suffix(".md"), out.with_suffix(".csv")
    write_text(md_path, tables_markdown(setup, table_one, table_two, [*records_one, *records_two], command,
                                        failures))
    write_text(csv_path, tables_csv(table_one, table_two, command))
    for cell in [*table_one, *table_two]:
        if not cell["claim_holds"]:
            log.warning("eval: Table %s, %s / %s fails the paper's claim", cell["table"], cell["hand"],
                        cell["intent"])
    return md_path, csv_path


def invocation() -> str:
    """This process's command line as a user would type it (for the tables' files)."""
    if sys.argv and Path(sys.argv[0]).name == "evaluate.py":
        return shlex.join([Path(sys.executable).name, "-m", "pipeline.evaluate", *sys.argv[1:]])
    return shlex.join(["contactgrasp", *sys.argv[1:]])


@dataclasses.dataclass(frozen=True)
class Eval:
    """Reproduce the paper's Table I (top-1 L_grasp) and Table II (rank of the correct grasp)."""

    objects: Annotated[tyro.conf.Positional[tuple[str, ...]],
                       tyro.conf.arg(metavar="OBJECT", help_behavior_hint="(default: every bundled object)")] = ()
    """Objects to evaluate."""
    hands: tuple[str, ...] = ("human20", "allegro", "barrett")
    """Hands of the tables (names or card paths)."""
    intents: tuple[str, ...] = ("use", "handoff")
    """Intents of the tables."""
    demo_hand: str = "human20"
    """Hand whose top spec-map grasp is the demonstration of each object and intent."""
    retarget_to: tuple[str, ...] = ("allegro",)
    """Hands the demonstration is retargeted onto for Table I's retargeting rows."""
    n_approach_points: int | None = None
    """Approach points of the sampler (|D| scales with it; default: sample.n_approach_points)."""
    min_precision: float = EvalParams.min_precision
    """Contact criterion: least fraction of a grasp's contact points that the demonstration touches."""
    min_recall: float = EvalParams.min_recall
    """Contact criterion: least fraction of the demonstration's contact points the grasp touches."""
    out: Path = Path("reports/paper_tables")
    """Output path without suffix: .md and .csv are written."""
    runs_dir: Path = Path("runs/eval")
    """Root of the evaluation's run directories (spec/ and demo_<hand>/)."""
    seed: int = 0
    """Seed of the spec runs; the ground-truth run of hand k uses seed + 1 + k."""
    workers: int = 1
    """Worker processes of the optimize stage."""
    params: Path | None = None
    """A TOML file of parameter overrides, one table per stage."""
    set: SetOverrides = ()
    """Parameter overrides SECTION.FIELD=VALUE (e.g. sample.n_steps=100); repeat --set or list
    several after one."""
    verbose: Annotated[bool, tyro.conf.arg(aliases=["-v"])] = False
    """Debug logs, and a traceback on errors."""

    def __call__(self) -> None:
        from pipeline.params import load_params

        params = load_params(self.params, set_items(self.set))
        if self.n_approach_points is not None:
            params = params.with_overrides({"sample": {"n_approach_points": self.n_approach_points}},
                                           source="--n-approach-points")
        eval_params = dataclasses.replace(EvalParams(), min_precision=self.min_precision,
                                          min_recall=self.min_recall)
        md_path, csv_path = evaluate_main(
            objects=self.objects, hands=self.hands, intents=self.intents, demo_hand=self.demo_hand,
            retarget_to=self.retarget_to, runs_dir=self.runs_dir, out=self.out, seed=self.seed,
            workers=self.workers, params=params, eval_params=eval_params)
        print(f"wrote {md_path} and {csv_path}")


if __name__ == "__main__":
    # `python -m pipeline.evaluate ...` until `contactgrasp eval` is wired into pipeline/cli.py.
    from pipeline.progress import setup_logging

    setup_logging("-v" in sys.argv or "--verbose" in sys.argv)
    tyro.cli(Eval)()
