"""The `report` stage: one static HTML page and CSV per object, and an index of all objects.

``build_object_report`` reads what the stages wrote under ``runs/<object>/`` (prepare,
contact maps, rank, shake, sample) and writes into its (temporary) stage folder:

- ``index.html``: the object and its contact map per intent, each hand open and closed,
  and per hand x intent the top-k grasps (images from fixed views, rank, residual,
  L_grasp, contact-energy rank, shake results per test and slip), the ContactGrasp top-1
  beside the contact-energy top-1, and an SVG plot of residual rank vs contact-energy rank.
- ``grasps.csv``: one row per grasp of D per hand x intent with every number of the page.
- ``images/``: PNGs (rendered in a child process, see :mod:`pipeline.render`); names carry
  a hash of everything that decides the pixels, so a rebuild reuses unchanged images
  from the previous report instead of rendering them again.
- ``exports/<hand>/``: JSON per top grasp, a DexGraspNet-layout ``.npy`` and an MJCF
  keyframe scene (see :mod:`pipeline.export`); ``data/<hand>/<intent>/``: copies of
  ranked.csv, shake.csv and summary.csv, so every link stays inside the report.
- ``summary.json``: the rows :func:`build_index` puts into ``reports/index.html``.

A missing shake stage is shown as "not run"; hands and intents without a rank stage are
listed as not run. Nothing is estimated or filled in.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import html
import io
import json
import logging
import math
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any
from urllib.parse import quote

import numpy as np

from pipeline.errors import StageError
from pipeline.grasps import GraspSet
from pipeline.io import write_json, write_text
from pipeline.params.report import ReportParams

log = logging.getLogger("contactgrasp.report")

TEMPLATES = Path(__file__).resolve().parent / "templates"
_RENDER_CODE = [Path(__file__).resolve().parent / n for n in ("render.py", "scene.py", "png.py")]
SCORE_COLUMNS = ("residual", "l_grasp", "contact_energy", "contact_energy_rank", "penetration_mm")


# --------------------------------------------------------------------------- reading runs


@dataclasses.dataclass
class ShakeTable:
    """shake.csv and summary.csv of one hand x intent, by grasp row (0 = rank 1).

    Attributes:
        tests: test names in file order.
        per_test: grasp row -> test -> the shake.csv row (strings).
        summary: grasp row -> the summary.csv row (strings).
    """

    tests: list[str]
    per_test: dict[int, dict[str, dict[str, str]]]
    summary: dict[int, dict[str, str]]

    @classmethod
    def load(cls, shake_dir: Path) -> "ShakeTable | None":
        shake_csv, summary_csv = shake_dir / "shake.csv", shake_dir / "summary.csv"
        if not (shake_csv.is_file() and summary_csv.is_file()):
            return None
        per_test: dict[int, dict[str, dict[str, str]]] = {}
        tests: list[str] = []
        for row in _read_csv(shake_csv):
            per_test.setdefault(int(row["grasp"]), {})[row["test"]] = row
            if row["test"] not in tests:
                tests.append(row["test"])
        summary = {int(row["grasp"]): row for row in _read_csv(summary_csv)}
        return cls(tests, per_test, summary)


def _read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


@dataclasses.dataclass
class Run:
    """What the stages wrote for one object x hand x intent.

    Attributes:
        hand, intent: names.
        hand_key: what :func:`pipeline.hands.load_hand` takes (name or card path).
        folder: runs/<object>/<hand>/<intent>.
        ranked: rank's grasps.npz, sorted by residual (with ``grasp_id``).
        top_k: how many of the best grasps the page shows with images.
        shake: shake results of the top grasps, or None when shake has not run.
        sampled: the sample stage's D (before optimization), or None.
    """

    hand: str
    intent: str
    hand_key: str
    folder: Path
    ranked: GraspSet
    top_k: int
    shake: ShakeTable | None
    sampled: GraspSet | None

    @property
    def energy_top(self) -> int:
        """Row (in rank order) of the grasp ranked first by contact energy."""
        return int(np.argmin(self.ranked.scores["contact_energy_rank"]))

    def sampled_grasp(self, row: int) -> GraspSet | None:
        """The grasp at ``row`` as the sampler left it (GraspIt!-style), if D is available."""
        if self.sampled is None:
            return None
        grasp_id = int(self.ranked.extra["grasp_id"][row])
        if grasp_id >= len(self.sampled):
            return None
        return self.sampled.subset([grasp_id])


def _hands_with_runs(object_dir: Path, hands: list[str]) -> list[tuple[str, str, Any]]:
    """(folder name, load key, Hand) of each requested hand that has a folder under the object.

    Card paths map to their hand's name; a bundled name without runs is skipped (the
    stage graph asks for every default hand, run or not).
    """
    from pipeline.hands import bundled_hands, load_hand

    bundled = bundled_hands()
    found = []
    for key in dict.fromkeys(hands):
        if key in bundled:
            if (object_dir / key).is_dir():
                found.append((key, key, load_hand(key)))
            continue
        if not Path(key).exists() and not (object_dir / key).is_dir():
            continue  # neither a card nor a hand that has run here
        hand = load_hand(key)
        if (object_dir / hand.name).is_dir():
            found.append((hand.name, key, hand))
    return found


def load_run(object_dir: Path, hand: str, hand_key: str, intent: str, top_k: int) -> Run | None:
    """The run of one hand x intent, or None when its rank stage has not written output."""
    folder = object_dir / hand / intent
    ranked_path = folder / "rank" / "grasps.npz"
    if not ranked_path.is_file():
        return None
    ranked = GraspSet.load(ranked_path)
    missing = [s for s in SCORE_COLUMNS if s not in ranked.scores]
    if missing or "grasp_id" not in ranked.extra:
        raise StageError(f"{ranked_path} lacks {', '.join(missing) or 'grasp_id'}; re-run `contactgrasp rank`")
    rank_top = len(list((folder / "rank" / "top").glob("grasp_*.json")))
    sample_path = object_dir / hand / "sample" / "grasps.npz"
    return Run(hand=hand, intent=intent, hand_key=hand_key, folder=folder, ranked=ranked,
               top_k=min(top_k, rank_top or len(ranked), len(ranked)),
               shake=ShakeTable.load(folder / "shake"),
               sampled=GraspSet.load(sample_path) if sample_path.is_file() else None)


# --------------------------------------------------------------------------- images


def _file_digest(paths: list[Path]) -> str:
    digest = hashlib.sha256()
    for path in paths:
        if path.is_dir():
            for sub in sorted(p for p in path.rglob("*") if p.is_file()):
                digest.update(sub.name.encode())
                digest.update(sub.read_bytes())
        elif path.is_file():
            digest.update(path.read_bytes())
    return digest.hexdigest()


class ImagePlan:
    """Collects render jobs, names each PNG by a hash of its inputs, reuses old ones.

    Args:
        out_dir: the report folder being written.
        previous: the previous report folder of the same object (reused images), or None.
        params: image size, views and contact threshold.
    """

    def __init__(self, out_dir: Path, previous: Path | None, params: ReportParams):
        self.out_dir = out_dir
        self.previous = previous
        self.params = params
        self.jobs: list[dict[str, Any]] = []
        self.keys: list[str] = []
        self.contacts: dict[str, int] = {}
        self.reused = 0
        self._code = _file_digest(_RENDER_CODE)
        old = (previous / "images" / "render_results.json") if previous else None
        self._old_results = json.loads(old.read_text()) if old and old.is_file() else {}

    def add(self, job: dict[str, Any], stem: str, views: list[str], inputs: str) -> tuple[dict[str, str], str]:
        """Plans ``job`` writing ``images/<stem>_<view>-<key>.png``.

        Args:
            job: a render job without ``outputs`` (see :func:`pipeline.render.run_jobs`).
            stem: image path stem below images/.
            views: view names.
            inputs: digest of the files the job reads (object, hand, contact map).

        Returns:
            (view -> path relative to the report folder, the cache key).
        """
        # Paths are left out of the key (the digests in ``inputs`` cover their contents), so
        # moving the run directory keeps the cache.
        content = {k: v for k, v in job.items() if k not in ("prepare_dir", "contact_map")}
        key_text = json.dumps({"job": content, "views": views, "inputs": inputs, "code": self._code,
                               "size": [self.params.image_width, self.params.image_height],
                               "threshold": self.params.contact_threshold_mm}, sort_keys=True)
        key = hashlib.sha256(key_text.encode()).hexdigest()[:12]
        relative = {view: f"images/{stem}_{view}-{key}.png" for view in views}
        reusable = self.previous is not None and all((self.previous / p).is_file() for p in relative.values())
        if reusable and (job["kind"] != "grasp" or key in self._old_results):
            for path in relative.values():
                target = self.out_dir / path
                target.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(self.previous / path, target)
            if key in self._old_results:
                self.contacts[key] = self._old_results[key]
            self.reused += len(relative)
        else:
            outputs = {view: str(self.out_dir / path) for view, path in relative.items()}
            self.jobs.append({**job, "outputs": outputs})
            self.keys.append(key)
        return relative, key

    @property
    def rendered(self) -> int:
        """Images the child process renders (the rest are reused)."""
        return sum(len(job["outputs"]) for job in self.jobs)

    def run(self) -> dict[str, str]:
        """Renders the planned jobs in a child process; returns its GL renderer strings."""
        gl: dict[str, str] = {}
        if self.jobs:
            for job in self.jobs:
                for path in job["outputs"].values():
                    Path(path).parent.mkdir(parents=True, exist_ok=True)
            result = render_in_child(self.jobs, self.params)
            gl = result["gl"]
            for key, job, job_result in zip(self.keys, self.jobs, result["results"]):
                if job["kind"] == "grasp":
                    self.contacts[key] = len(job_result["contacts"])
        elif self._old_results.get("_gl"):
            gl = self._old_results["_gl"]
        write_json(self.out_dir / "images" / "render_results.json", {**self.contacts, "_gl": gl})
        return gl


def render_in_child(jobs: list[dict[str, Any]], params: ReportParams) -> dict[str, Any]:
    """Runs ``python -m pipeline.render`` on ``jobs`` with MUJOCO_GL=egl; returns its result.

    A child process owns the EGL context, so it is never shared with this process or
    with forked workers, and MUJOCO_GL is set before that process imports MuJoCo.
    """
    with tempfile.TemporaryDirectory(prefix="contactgrasp-render-") as tmp:
        jobs_path, result_path = Path(tmp) / "jobs.json", Path(tmp) / "result.json"
        write_json(jobs_path, {"width": params.image_width, "height": params.image_height,
                               "contact_threshold_m": params.contact_threshold_mm / 1000.0,
                               "jobs": jobs})
        env = {**os.environ, "MUJOCO_GL": "egl"}
        env.pop("PYOPENGL_PLATFORM", None)
        root = str(Path(__file__).resolve().parent.parent)
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        try:
            done = subprocess.run([sys.executable, "-m", "pipeline.render", str(jobs_path), str(result_path)],
                                  env=env, capture_output=True, text=True, timeout=params.render_timeout_s)
        except subprocess.TimeoutExpired:
            raise StageError(f"rendering {len(jobs)} images took over {params.render_timeout_s:.0f} s; "
                             "raise report.render_timeout_s or lower report.top_k") from None
        for line in done.stderr.splitlines():
            if line.startswith("INFO contactgrasp.render"):
                log.info("%s", line.split(": ", 1)[-1])
        if done.returncode != 0:
            tail = " | ".join(done.stderr.strip().splitlines()[-3:])
            raise StageError(f"rendering failed (python -m pipeline.render exited {done.returncode}): {tail}")
        return json.loads(result_path.read_text())


# --------------------------------------------------------------------------- the SVG plot


def rank_plot_svg(residual_rank: np.ndarray, energy_rank: np.ndarray, highlight: int,
                  title: str, width: int = 420, height: int = 360) -> str:
    """An SVG scatter of contact-energy rank (y) against residual rank (x), log-log.

    Args:
        residual_rank: (M,) 1-based ranks by residual.
        energy_rank: (M,) 1-based ranks by contact energy.
        highlight: how many of the best residual ranks to draw as the top-k (filled).
        title: plot title (escaped here).

    Returns:
        The ``<svg>`` element as text (no scripts, no external references).
    """
    m = max(int(np.max(residual_rank, initial=1)), int(np.max(energy_rank, initial=1)), 2)
    left, right, top, bottom = 56, 14, 30, 44
    plot_w, plot_h = width - left - right, height - top - bottom
    log_max = math.log10(m)

    def sx(rank: float) -> float:
        return left + plot_w * math.log10(rank) / log_max

    def sy(rank: float) -> float:
        return top + plot_h * (1 - math.log10(rank) / log_max)

    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
             f'viewBox="0 0 {width} {height}" role="img" aria-label="{html.escape(title)}">',
             f'<rect x="{left}" y="{top}" width="{plot_w}" height="{plot_h}" fill="#fafafa" stroke="#999"/>',
             f'<text x="{width / 2:.1f}" y="18" text-anchor="middle" font-size="13">{html.escape(title)}</text>']
    tick = 1
    while tick <= m:
        x, y = sx(tick), sy(tick)
        parts.append(f'<line x1="{x:.1f}" y1="{top}" x2="{x:.1f}" y2="{top + plot_h}" stroke="#e3e3e3"/>')
        parts.append(f'<line x1="{left}" y1="{y:.1f}" x2="{left + plot_w}" y2="{y:.1f}" stroke="#e3e3e3"/>')
        parts.append(f'<text x="{x:.1f}" y="{top + plot_h + 14}" text-anchor="middle" font-size="10">{tick}</text>')
        parts.append(f'<text x="{left - 4}" y="{y + 3:.1f}" text-anchor="end" font-size="10">{tick}</text>')
        tick *= 10
    parts.append(f'<line x1="{sx(1):.1f}" y1="{sy(1):.1f}" x2="{sx(m):.1f}" y2="{sy(m):.1f}" '
                 'stroke="#bbb" stroke-dasharray="4 3"/>')
    order = np.argsort(residual_rank)
    for i in order:
        r, e = float(residual_rank[i]), float(energy_rank[i])
        filled = r <= highlight
        colour = "#d62728" if filled else "#1f77b4"
        parts.append(f'<circle cx="{sx(r):.1f}" cy="{sy(e):.1f}" r="{3.2 if filled else 2.2}" '
                     f'fill="{colour}" fill-opacity="{0.9 if filled else 0.45}">'
                     f'<title>residual rank {int(r)}, contact-energy rank {int(e)}</title></circle>')
    parts.append(f'<text x="{left + plot_w / 2:.1f}" y="{height - 8}" text-anchor="middle" font-size="11">'
                 'rank by residual (ContactGrasp), log</text>')
    parts.append(f'<text x="14" y="{top + plot_h / 2:.1f}" text-anchor="middle" font-size="11" '
                 f'transform="rotate(-90 14 {top + plot_h / 2:.1f})">rank by contact energy, log</text>')
    parts.append("</svg>")
    return "\n".join(parts)


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman rank correlation of two rank vectors (NaN for fewer than 3 grasps)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if len(a) < 3 or np.std(a) == 0 or np.std(b) == 0:
        return float("nan")
    return float(np.corrcoef(a, b)[0, 1])


# --------------------------------------------------------------------------- the page


def _fmt(value: Any, digits: int = 4) -> str:
    """A number for the page and the CSV: 4 significant digits, '' for missing."""
    if value is None or value == "":
        return ""
    if isinstance(value, str):
        try:
            value = float(value)
        except ValueError:
            return value
    value = float(value)
    if math.isnan(value):
        return "nan"
    if value.is_integer() and abs(value) < 1e9:
        return str(int(value))
    return f"{value:.{digits}g}"


def _url(path: str) -> str:
    return quote(path, safe="/#")


def _grasp_rows(run: Run) -> list[dict[str, Any]]:
    """Per grasp (rank order) the numbers of the page: scores and shake results."""
    rows = []
    ranked = run.ranked
    further = sorted(set(ranked.scores) - set(SCORE_COLUMNS))
    for row in range(len(ranked)):
        item: dict[str, Any] = {
            "rank": row + 1, "grasp_id": int(ranked.extra["grasp_id"][row]),
            **{name: float(ranked.scores[name][row]) for name in (*SCORE_COLUMNS, *further)},
        }
        shake = run.shake.summary.get(row) if run.shake else None
        if shake is not None:
            item["shake"] = {
                "tests_passed": int(shake["tests_passed"]), "tests": int(shake["tests"]),
                "worst_translation_mm": shake["worst_translation_mm"],
                "worst_rotation_deg": shake["worst_rotation_deg"],
                "unstable_tests": int(shake["unstable_tests"]), "rejected": int(shake["rejected"]),
                "initial_penetration_mm": shake.get("initial_penetration_mm", ""),
                "per_test": {t: run.shake.per_test.get(row, {}).get(t) for t in run.shake.tests},
            }
        rows.append(item)
    return rows


def _plan_grasp_images(plan: ImagePlan, run: Run, grasps: GraspSet, index: int, stem: str,
                       prepare_dir: Path, inputs: str) -> tuple[dict[str, str], str]:
    """Plans the views of grasp ``index`` of ``grasps``; returns (view -> path, cache key)."""
    job = {"kind": "grasp", "hand": run.hand_key, "prepare_dir": str(prepare_dir),
           "palm_pos": grasps.palm_pos[index].tolist(), "palm_quat": grasps.palm_quat[index].tolist(),
           "joints": grasps.joints[index].tolist()}
    return plan.add(job, stem, list(plan.params.views), inputs)


def build_object_report(runs_dir: Path, name: str, out_dir: Path, hands: list[str], intents: list[str],
                        params: ReportParams = ReportParams(), previous: Path | None = None) -> None:
    """Writes reports/<object>/ (into the stage's temporary ``out_dir``).

    Args:
        runs_dir: the run directory root.
        name: object name (runs/<name>/prepare must exist).
        out_dir: the folder to write into (the engine renames it into place).
        hands: hand names or card paths to include where they have runs.
        intents: intents to include where they have runs.
        params: report parameters.
        previous: an earlier report of this object whose unchanged images are reused
            (default: the sibling folder ``out_dir.parent / name`` when it exists).

    Raises:
        StageError: the object is not prepared, or an upstream file is inconsistent.
    """
    from pipeline import export
    from pipeline.hands import record_card
    from pipeline.objects import PreparedObject

    runs_dir, out_dir = Path(runs_dir), Path(out_dir)
    object_dir = runs_dir / name
    prepare_dir = object_dir / "prepare"
    obj = PreparedObject.load(prepare_dir)
    if previous is None:
        candidate = out_dir.parent / name
        previous = candidate if candidate.is_dir() and candidate.resolve() != out_dir.resolve() else None
    out_dir.mkdir(parents=True, exist_ok=True)
    plan = ImagePlan(out_dir, previous, params)
    object_inputs = _file_digest([prepare_dir / "object.xml", prepare_dir / "mesh.obj", prepare_dir / "parts"])

    # Contact maps per intent.
    maps = []
    for intent in intents:
        npz = object_dir / "contact" / intent / "contact_map.npz"
        entry: dict[str, Any] = {"intent": intent, "images": None, "summary": None}
        if npz.is_file():
            job = {"kind": "contact_map", "prepare_dir": str(prepare_dir), "contact_map": str(npz)}
            entry["images"], _ = plan.add(job, f"contact_map/{_safe(intent)}", list(params.views),
                                          object_inputs + _file_digest([npz]))
            entry["summary"] = _contact_summary(npz)
        maps.append(entry)

    hand_pairs = _hands_with_runs(object_dir, hands)
    hand_sections = []
    runs: list[Run] = []
    for hand_name, hand_key, hand in hand_pairs:
        hand_inputs = _file_digest([Path(hand.card.path), Path(hand.card.mjcf).parent])
        poses = {}
        for pose in ("open", "closed"):
            job = {"kind": "hand", "hand": hand_key, "pose": pose}
            poses[pose] = plan.add(job, f"hands/{_safe(hand_name)}_{pose}", ["palm"], hand_inputs)[0]["palm"]
        section: dict[str, Any] = {"hand": hand_name, "poses": poses, "dofs": hand.num_dofs,
                                   "joints": hand.num_joints, "intents": []}
        for intent in intents:
            run = load_run(object_dir, hand_name, hand_key, intent, params.top_k)
            if run is None:
                section["intents"].append({"intent": intent, "run": None})
                continue
            runs.append(run)
            section["intents"].append(_plan_run(plan, run, prepare_dir, object_inputs + hand_inputs))
        hand_sections.append(section)

    gl = plan.run()

    # Contacts counted by the renderer, exports and the copies of the stage tables.
    cards = {hand_name: record_card(hand) for hand_name, _, hand in hand_pairs}
    for section in hand_sections:
        for block in section["intents"]:
            if block.get("run") is None:
                continue
            run = block["run"]
            for item in block["top"]:
                item["contacts"] = plan.contacts.get(item["image_key"])
            for side in block["versus"]:
                side["contacts"] = plan.contacts.get(side["image_key"])
            base = f"data/{_safe(run.hand)}/{_safe(run.intent)}"
            block["links"] = {"ranked_csv": _copy(run.folder / "rank" / "ranked.csv", out_dir, f"{base}/ranked.csv")}
            if run.shake is not None:
                block["links"]["shake_csv"] = _copy(run.folder / "shake" / "shake.csv", out_dir, f"{base}/shake.csv")
                block["links"]["summary_csv"] = _copy(run.folder / "shake" / "summary.csv", out_dir,
                                                      f"{base}/summary.csv")
            for item in block["top"]:
                item["json"] = f"exports/{_safe(run.hand)}/{_safe(run.intent)}/grasp_{item['rank'] - 1:03d}.json"
                export.export_grasp_json(run.ranked, item["rank"] - 1, out_dir / item["json"], rank=item["rank"],
                                         hand_card=cards[run.hand])
    exports = _write_exports(out_dir, obj, runs, hand_pairs, params)

    rows = _csv_rows(name, hand_sections)
    write_text(out_dir / "grasps.csv", _csv_text(rows))
    summary = _index_rows(name, hand_sections, maps)
    write_json(out_dir / "summary.json", {"object": name, "rows": summary, "gl": gl,
                                          "images": {"rendered": plan.rendered, "reused": plan.reused}})
    log.info("report %s: %d images rendered, %d reused", name, plan.rendered, plan.reused)
    page = _environment().get_template("object.html").render(
        object=name, info=obj.info, maps=maps, hands=hand_sections, exports=exports, gl=gl,
        params=params, url=_url, fmt=_fmt, views=list(params.views))
    write_text(out_dir / "index.html", page)


def _safe(name: str) -> str:
    """A file-name-safe version of a hand/intent name (they are checked names already)."""
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name) or "_"


def _copy(source: Path, out_dir: Path, relative: str) -> str:
    target = out_dir / relative
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(source, target)
    return relative


def _contact_summary(npz: Path) -> dict[str, Any]:
    from pipeline.contact import ContactMap

    cmap = ContactMap.load(npz)
    return {"points": len(cmap.points), "attractive": int(np.sum(cmap.attractive)),
            "repulsive": int(np.sum(cmap.repulsive)), "source": cmap.source,
            "mean_value": float(np.mean(cmap.values)) if len(cmap.values) else float("nan")}


def _plan_run(plan: ImagePlan, run: Run, prepare_dir: Path, inputs: str) -> dict[str, Any]:
    """Plans the images of one hand x intent; returns the template block."""
    rows = _grasp_rows(run)
    stem = f"grasps/{_safe(run.hand)}/{_safe(run.intent)}"
    top = []
    for row in range(run.top_k):
        images, key = _plan_grasp_images(plan, run, run.ranked, row, f"{stem}/rank{row + 1:03d}",
                                         prepare_dir, inputs)
        top.append({**rows[row], "images": images, "image_key": key})
    energy_row = run.energy_top
    versus = [{**rows[0], "label": "ContactGrasp top-1 (lowest residual)", "images": top[0]["images"] if top else {},
               "image_key": top[0]["image_key"] if top else "", "pose_kind": "optimized",
               "pose": "after optimization"}]
    sampled = run.sampled_grasp(energy_row)
    source = sampled if sampled is not None else run.ranked.subset([energy_row])
    which = "sampled" if sampled is not None else "optimized"
    images, key = _plan_grasp_images(plan, run, source, 0, f"{stem}/energy_top1_{which}", prepare_dir, inputs)
    versus.append({**rows[energy_row], "label": "contact-energy top-1 (GraspIt! ranking)", "images": images,
                   "image_key": key, "pose_kind": which, "pose": "as sampled, before optimization" if sampled is not None
                   else "after optimization (sample stage output not found)"})
    residual_rank = np.arange(1, len(run.ranked) + 1)
    energy_rank = run.ranked.scores["contact_energy_rank"]
    title = f"{run.hand} / {run.intent}: {len(run.ranked)} grasps"
    return {
        "intent": run.intent, "run": run, "count": len(run.ranked), "top": top, "versus": versus,
        "shake_tests": run.shake.tests if run.shake else None,
        "plot": rank_plot_svg(residual_rank, energy_rank, run.top_k, title),
        "spearman": spearman(residual_rank, energy_rank),
        "energy_top_residual_rank": energy_row + 1,
        "rows": rows,
    }


def _write_exports(out_dir: Path, obj, runs: list[Run], hand_pairs, params: ReportParams) -> list[dict[str, Any]]:
    """Per hand: the DexGraspNet .npy and the MJCF keyframe scene of its top grasps."""
    from pipeline import export

    exports = []
    for hand_name, _, hand in hand_pairs:
        hand_runs = [r for r in runs if r.hand == hand_name]
        if not hand_runs:
            continue
        sets = [r.ranked.subset(np.arange(r.top_k)) for r in hand_runs]
        folder = f"exports/{_safe(hand_name)}"
        npy = f"{folder}/{_safe(obj.name)}.npy"
        export.save_dexgraspnet_npy(out_dir / npy, sets)
        scene_xml = f"{folder}/scene.xml"
        export.write_keyframe_scene(out_dir / scene_xml, hand, obj, sets)
        exports.append({"hand": hand_name, "npy": npy, "scene": scene_xml,
                        "keyframes": [export.keyframe_name(s.intent, i + 1) for s in sets for i in range(len(s))]})
    return exports


# --------------------------------------------------------------------------- CSV and index


def _csv_rows(name: str, hand_sections: list[dict[str, Any]]) -> list[dict[str, Any]]:
    rows = []
    for section in hand_sections:
        for block in section["intents"]:
            if block.get("run") is None:
                continue
            shown = {item["rank"]: item for item in block["top"]}
            energy = block["versus"][1]
            tests = block["shake_tests"] or []
            for item in block["rows"]:
                row: dict[str, Any] = {"object": name, "hand": section["hand"], "intent": block["intent"]}
                row.update({k: v for k, v in item.items() if k != "shake"})
                row["shown_top_k"] = int(item["rank"] in shown)
                row["contact_energy_top1"] = int(item["rank"] == energy["rank"])
                contacts = shown[item["rank"]].get("contacts") if item["rank"] in shown else (
                    energy.get("contacts") if item["rank"] == energy["rank"] and energy["pose_kind"] == "optimized" else None)
                row["achieved_contacts"] = contacts
                shake = item.get("shake")
                row["shake_run"] = int(block["shake_tests"] is not None)
                for key in ("tests_passed", "tests", "worst_translation_mm", "worst_rotation_deg",
                            "unstable_tests", "rejected", "initial_penetration_mm"):
                    row[key] = shake[key] if shake else None
                for test in tests:
                    result = shake["per_test"].get(test) if shake else None
                    row[f"{test}_pass"] = result["pass"] if result else None
                    row[f"{test}_translation_mm"] = result["translation_mm"] if result else None
                    row[f"{test}_rotation_deg"] = result["rotation_deg"] if result else None
                row["grasp_json"] = shown[item["rank"]].get("json") if item["rank"] in shown else None
                rows.append(row)
    return rows


def _csv_text(rows: list[dict[str, Any]]) -> str:
    columns: list[str] = []
    for row in rows:
        columns += [c for c in row if c not in columns]
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(columns or ["object"])
    for row in rows:
        writer.writerow(["" if row.get(c) is None else (_fmt(row[c], 8) if isinstance(row[c], float) else row[c])
                         for c in columns])
    return buffer.getvalue()


def _index_rows(name: str, hand_sections: list[dict[str, Any]], maps) -> list[dict[str, Any]]:
    rows = []
    for section in hand_sections:
        for block in section["intents"]:
            entry: dict[str, Any] = {"object": name, "hand": section["hand"], "intent": block["intent"],
                                     "run": block.get("run") is not None}
            if block.get("run") is not None:
                top1, energy = block["versus"]
                shake_top = [item.get("shake") for item in block["top"]]
                entry.update({
                    "grasps": block["count"], "top_k": len(block["top"]),
                    "thumbnail": top1["images"].get(next(iter(top1["images"]), ""), ""),
                    "top1_residual": top1["residual"], "top1_l_grasp": top1["l_grasp"],
                    "energy_top1_l_grasp": energy["l_grasp"],
                    "energy_top1_residual_rank": block["energy_top_residual_rank"],
                    "spearman": block["spearman"],
                    "shake_run": block["shake_tests"] is not None,
                    "top1_tests_passed": shake_top[0]["tests_passed"] if shake_top and shake_top[0] else None,
                    "tests": shake_top[0]["tests"] if shake_top and shake_top[0] else None,
                    "top_k_held_all": (sum(1 for s in shake_top if s and s["tests_passed"] == s["tests"])
                                       if block["shake_tests"] is not None else None),
                })
            rows.append(entry)
    return rows


def build_index(runs_dir: Path, reports_dir: Path) -> Path:
    """Writes reports/index.html from every reports/<object>/summary.json; returns its path.

    Args:
        runs_dir: the run directory (objects prepared there but not reported are listed).
        reports_dir: the reports root.
    """
    runs_dir, reports_dir = Path(runs_dir), Path(reports_dir)
    objects = []
    for summary_path in sorted(reports_dir.glob("*/summary.json")):
        summary = json.loads(summary_path.read_text())
        folder = summary_path.parent.name
        for row in summary["rows"]:
            if row.get("thumbnail"):
                row["thumbnail"] = f"{folder}/{row['thumbnail']}"
        objects.append({"name": summary["object"], "page": f"{folder}/index.html", "rows": summary["rows"],
                        "csv": f"{folder}/grasps.csv"})
    reported = {o["name"] for o in objects}
    unreported = sorted(p.parent.name for p in runs_dir.glob("*/prepare/info.json")
                        if p.parent.parent.name not in reported) if runs_dir.is_dir() else []
    tables = [name for name in ("paper_tables.md", "paper_tables.csv") if (reports_dir / name).is_file()]
    page = _environment().get_template("index.html").render(
        objects=objects, unreported=[p for p in unreported], tables=tables, url=_url, fmt=_fmt)
    path = reports_dir / "index.html"
    write_text(path, page)
    return path


def _environment():
    import jinja2

    return jinja2.Environment(loader=jinja2.FileSystemLoader(str(TEMPLATES)), autoescape=True,
                              undefined=jinja2.StrictUndefined, trim_blocks=True, lstrip_blocks=True)


def discover(object_dir: Path) -> tuple[list[str], list[str]]:
    """Hand folders and intents that have stage output under runs/<object>/."""
    hands, intents = [], []
    for hand_dir in sorted(p for p in Path(object_dir).iterdir() if p.is_dir()):
        if hand_dir.name in ("prepare", "contact") or hand_dir.name.startswith("."):
            continue
        hands.append(hand_dir.name)
        intents += [p.name for p in sorted(hand_dir.iterdir()) if p.is_dir() and p.name != "sample"]
    contact = Path(object_dir) / "contact"
    if contact.is_dir():
        intents += [p.name for p in sorted(contact.iterdir()) if p.is_dir()]
    return hands, list(dict.fromkeys(intents))


def build_report(runs_dir: Path, reports_dir: Path, objects: list[str],
                 params: ReportParams = ReportParams(), hand_cards: dict[str, str] | None = None) -> Path:
    """Reports every object in ``objects`` over the hands and intents it has run, then the index.

    The stage engine (``contactgrasp report``) calls :func:`build_object_report` itself;
    this is the same without the engine's manifest: each object folder is written beside
    its target and swapped in when complete.

    Args:
        runs_dir, reports_dir: the run directory and the reports root.
        objects: object names.
        params: report parameters.
        hand_cards: hand folder name -> card path for hands that are not bundled.

    Returns:
        The path of reports/index.html.
    """
    runs_dir, reports_dir = Path(runs_dir), Path(reports_dir)
    for name in objects:
        object_dir = runs_dir / name
        if not (object_dir / "prepare").is_dir():
            existing = sorted(p.name for p in runs_dir.glob("*/prepare")) if runs_dir.is_dir() else []
            raise StageError(f"object '{name}' has no prepare folder in {runs_dir} (prepared: "
                             f"{', '.join(p for p in existing) or 'none'}); run `contactgrasp prepare` first")
        hands, intents = discover(object_dir)
        hands = [(hand_cards or {}).get(h, h) for h in hands]
        target = reports_dir / name
        tmp = reports_dir / f".{name}.tmp-{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        try:
            build_object_report(runs_dir, name, tmp, hands, intents, params,
                                previous=target if target.is_dir() else None)
            old = reports_dir / f".{name}.old-{os.getpid()}"
            if target.exists():
                os.replace(target, old)
            os.replace(tmp, target)
            shutil.rmtree(old, ignore_errors=True)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return build_index(runs_dir, reports_dir)
