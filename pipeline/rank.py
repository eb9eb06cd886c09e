"""The `rank` stage: order the optimized grasps of D by their residual.

ContactGrasp scores each grasp of D, after it was optimized against the intent's
contact map, by the residual of its contact tasks (lower is better: the paper's
negative score). The stage sorts D by that residual, records where each grasp stood
under GraspIt!'s contact-energy ranking (the baseline of the paper's Table II), and
keeps the best ``top_k`` as separate grasp files for the shake test and the report.

Outputs in ``out_dir``:

- ``ranked.csv``: one row per grasp, best first (see :data:`CSV_COLUMNS`).
- ``grasps.npz``: the whole set sorted by residual (:class:`GraspSet`), with the extra
  ``grasp_id`` (M,) = the row of each grasp in D and the score ``contact_energy_rank``.
- ``top/grasp_000.json`` ...: the best ``top_k`` grasps as records.
"""

from __future__ import annotations

import csv
import io
import logging
from pathlib import Path

import numpy as np

from pipeline.errors import InputError, StageError, name_list
from pipeline.export import export_grasp_json
from pipeline.grasps import GraspSet
from pipeline.io import write_text
from pipeline.params.rank import RankParams

log = logging.getLogger("contactgrasp.rank")

REQUIRED_SCORES = ("residual", "l_grasp", "contact_energy", "penetration_mm")
"""Scores the optimize stage must have written for a grasp set to be ranked."""

CSV_COLUMNS = ("rank", "grasp_id", "residual", "l_grasp", "contact_energy", "contact_energy_rank",
               "penetration_mm", "grasp_file")
"""The leading columns of ranked.csv; further scores of the set follow before grasp_file."""


def ranking_order(values: np.ndarray) -> np.ndarray:
    """Indices that sort ``values`` ascending (lower is better); NaN last, ties by index.

    Args:
        values: (M,) scores.

    Returns:
        (M,) integer indices, best first. A stable sort keeps equal scores in the
        order of D, so the ranking is deterministic.
    """
    values = np.asarray(values, dtype=float)
    # NaN (a failed optimization) ranks after every finite score, also after +inf.
    key = np.where(np.isnan(values), np.inf, values)
    order = np.lexsort((np.arange(len(values)), key, np.isnan(values)))
    return order


def ranks_of(values: np.ndarray) -> np.ndarray:
    """1-based rank of every entry of ``values`` under :func:`ranking_order`.

    Args:
        values: (M,) scores, lower is better.

    Returns:
        (M,) int array; ``ranks_of(v)[i]`` is the position of grasp ``i`` (1 = best).
    """
    order = ranking_order(values)
    ranks = np.empty(len(order), dtype=int)
    ranks[order] = np.arange(1, len(order) + 1)
    return ranks


def rank_grasps(optimized: GraspSet, out_dir: Path, params: RankParams,
                hand_card: Path | None = None) -> None:
    """Sorts the optimized grasps by residual and writes ranked.csv, grasps.npz and top/.

    Args:
        optimized: D after optimization (M grasps) with at least the scores of
            :data:`REQUIRED_SCORES`; its row order is D's order, so row i gets
            ``grasp_id`` i unless the set already carries a ``grasp_id`` extra.
        out_dir: the (temporary) stage folder to write into.
        params: ``top_k`` = how many of the best grasps get their own JSON file.
        hand_card: the card of a hand that is not bundled, written into those files
            (``pipeline.hands.record_card``) so that they load as demonstrations.

    Raises:
        StageError: the set is empty or lacks a required score.
        InputError: ``params.top_k`` is negative.
    """
    _check_rankable(optimized, params)
    out_dir = Path(out_dir)
    grasp_id = optimized.extra.get("grasp_id", np.arange(len(optimized)))
    scores = dict(optimized.scores)
    scores["contact_energy_rank"] = ranks_of(scores["contact_energy"]).astype(float)
    with_ids = GraspSet(
        hand=optimized.hand, object=optimized.object, intent=optimized.intent,
        joint_names=list(optimized.joint_names), dof_names=list(optimized.dof_names),
        palm_pos=optimized.palm_pos, palm_quat=optimized.palm_quat, joints=optimized.joints,
        dofs=optimized.dofs, scores=scores,
        extra={**optimized.extra, "grasp_id": np.asarray(grasp_id, dtype=int)})

    ranked = with_ids.subset(ranking_order(scores["residual"]))
    top_k = min(params.top_k, len(ranked))
    top_files = [f"top/grasp_{i:03d}.json" for i in range(top_k)]
    for i, name in enumerate(top_files):
        export_grasp_json(ranked, i, out_dir / name, rank=i + 1, hand_card=hand_card)
    ranked.save(out_dir / "grasps.npz")
    write_text(out_dir / "ranked.csv", ranked_csv(ranked, top_files))
    log.info("ranked %d grasps of %s / %s / %s; best residual %.4g", len(ranked), ranked.object,
             ranked.hand, ranked.intent, ranked.scores["residual"][0])


def ranked_csv(ranked: GraspSet, top_files: list[str]) -> str:
    """The text of ranked.csv for a set already sorted best first.

    Args:
        ranked: the sorted set, with the ``grasp_id`` extra and ``contact_energy_rank``.
        top_files: the grasp files of the first ``len(top_files)`` rows; the other rows
            point into grasps.npz as ``grasps.npz#ROW`` (ROW = rank - 1).

    Returns:
        CSV text: header :data:`CSV_COLUMNS` with any further scores before grasp_file.
    """
    leading = [c for c in CSV_COLUMNS if c not in ("rank", "grasp_id", "grasp_file")]
    further = sorted(set(ranked.scores) - set(leading))
    columns = ["rank", "grasp_id", *leading, *further, "grasp_file"]
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(columns)
    score_columns = [ranked.scores[name] for name in [*leading, *further]]
    for row in range(len(ranked)):
        grasp_file = top_files[row] if row < len(top_files) else f"grasps.npz#{row}"
        values = [_format_score(name, column[row])
                  for name, column in zip([*leading, *further], score_columns)]
        writer.writerow([row + 1, int(ranked.extra["grasp_id"][row]), *values, grasp_file])
    return buffer.getvalue()


def _format_score(name: str, value: float) -> str:
    if name.endswith("_rank") or name == "iterations":
        return str(int(value)) if np.isfinite(value) else "nan"
    return format(float(value), ".9g")


def _check_rankable(optimized: GraspSet, params: RankParams) -> None:
    where = f"grasps of {optimized.object or '?'} / {optimized.hand} / {optimized.intent or '?'}"
    if len(optimized) == 0:
        raise StageError(f"{where}: the optimized set is empty; rerun `contactgrasp optimize` "
                         "(and check that sample produced grasps)")
    missing = [name for name in REQUIRED_SCORES if name not in optimized.scores]
    if missing:
        raise StageError(
            f"{where} lack the score(s) {', '.join(missing)} (present: {name_list(optimized.scores)}); "
            "rank reads the output of `contactgrasp optimize`, rerun it")
    if params.top_k < 0:
        raise InputError(f"rank.top_k = {params.top_k} is negative; give 0 or more")
