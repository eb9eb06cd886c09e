"""Recovery of a known grasp from its own contact map, 50 trials per hand and start size.

For each hand: a D is sampled on the bundled mug; the demonstrations are the 50 grasps of
D whose thumb contact point is closest to the surface (the thumb term assumes it touches).
Per trial the demonstration's contact map is the real ``contact --demo`` map (surface
points within ``ContactParams.demo_distance_m`` of the hand's collision geometry are
attractive), the demonstration is perturbed and optimized (``pipeline.recovery``).
Success: palm within 5 mm and 5 deg of the demonstration, joint RMS error below 0.1 rad.

Start sizes (``PERTURBATIONS``): the issue's (palm up to 2 cm and 20 deg, joint noise
0.1 rad), the same followed by basin hopping (more search: does a lower L lead back to the
demonstration?), half and a quarter of it (the basin of convergence), joint noise alone (does
the map pin the palm down?) and the demonstration itself (is the demonstration the
objective's optimum?). Every trial runs once per variant of ``VARIANTS`` (objective and
optimizer) on the same starts; "drive-out" is the stage's default
(``OptimizeParams.drive_out_penetrating_start``: a start deeper than 2 mm is first driven out
of the object, then optimized as before); the other variants switch that phase off. The table also counts the starts deeper than the stage's 2 mm bound and the results
still deeper than it. Each failure is classed as stuck (never left the start), a local minimum (L
above ten times L at the demonstration) or another optimum (L as low as the
demonstration's, elsewhere). A last table repeats the issue-size starts of the 5 mm band,
drive-out variant on other demonstrations: the 50 grasps of D whose demo maps attract the most links
(``pipeline.recovery.contact_rich_demos``), to see whether more contact pins the pose down.
The issue's protocol is also run on every bundled object (``BUNDLED_OBJECTS``: the trials
of each hand shared out over them, the widest restart search, every restart choice, with
the equivalent-pose probe on their demonstrations). Two more sections: the optimizer's multi-start (``OptimizeParams.restarts``: palm poses
drawn around the start, the result of least L kept, or the one whose contact reproduces
the map best: fewest labels differing, or least band violation), and a probe for poses the map cannot
tell from the demonstration (``pipeline.recovery.equivalent_pose``: the palm walked off it
while the map's terms stay as low as at the demonstration).
Run as ``.venv/bin/python -m benchmarks.bench_optimize_recovery``.
"""

from __future__ import annotations

import dataclasses
import itertools
import multiprocessing
import os
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from benchmarks.common import markdown_table, write_report
from pipeline.recovery import (
    HOP_KICK,
    OUTCOMES,
    Perturbation,
    RecoveryCriterion,
    TrialResult,
)

ROOT = Path(__file__).resolve().parent.parent
OBJECT = "mug"
HANDS = ("human20", "allegro", "barrett")
TRIALS = int(os.environ.get("RECOVERY_TRIALS", "50"))
TRUTH_STARTS = 10
WORKERS = 2
# The demo map's own contact definition: attractive = within 5 mm of the hand, so
# attraction is satisfied within 5 mm and repulsion keeps parts 5 mm off.
BAND = {"attract_tolerance_m": 0.005, "repulse_distance_m": 0.005}
NO_DRIVE_OUT = {"drive_out_penetrating_start": False}
BAND_VARIANT = "contact band 5 mm, drive-out"
VARIANTS = {
    "paper (tolerance 0)": NO_DRIVE_OUT,
    "contact band 5 mm (d_r 5 mm)": BAND | NO_DRIVE_OUT,
    BAND_VARIANT: BAND,
}
"""Variants run on the same trials: OptimizeParams overrides (the stage default drives a
penetrating start out of the object first; the first two variants are the optimizer
without that phase, as it was before)."""
BAND_SWEEP_M = (0.002, 0.003, 0.005, 0.01, 0.015, 0.02)
"""Contact band widths of the band sweep (issue-size starts, drive-out): the demo map's
contact distance, the attraction tolerance and the repulsion distance all set to it. A
narrower band pins the parts closer but gives fewer attractive points; a wider one more
points but a wider set of poses of zero L."""
ISSUE = Perturbation()
HOPS = 16
PALM_KICK = ISSUE.scaled(0.5, 0.5, 0.0)
"""A basin hop's kick that leaves the joints alone."""
DENSITY_ROWS = {
    "map of 2048 points, drive-out": (2048, 0, HOP_KICK),
    "map of 4096 points, drive-out": (4096, 0, HOP_KICK),
    "map of 8192 points, drive-out": (8192, 0, HOP_KICK),
    "map of 16384 points, drive-out": (16384, 0, HOP_KICK),
    f"map of 8192 points, drive-out, {HOPS} basin hops": (8192, HOPS, HOP_KICK),
    f"map of 8192 points, drive-out, {HOPS} palm-only basin hops": (8192, HOPS, PALM_KICK),
}
"""The density sweep (issue-size starts, 5 mm band, drive-out): name -> (contact map
points, basin hops, their kick). The demo map is sampled with that many surface points,
and the optimizer's subsampling caps (500 attractive, 2000 repulsive at the default 2048)
are scaled with it. A denser map marks the demonstration's contact patches more finely."""
RESTART_ROWS = {
    "map of 8192 points, drive-out, 16 palm restarts": (8192, 16, 0.02),
    "map of 8192 points, drive-out, reach 5 cm, 16 palm restarts": (8192, 16, 0.05),
    "map of 8192 points, drive-out, reach 5 cm, 48 palm restarts": (8192, 48, 0.05),
}
"""Restarts (issue-size starts, 5 mm band, drive-out): name -> (contact map points,
``OptimizeParams.restarts``, ``attract_distance_m``). Besides the trial's start, that many
palm poses drawn around it with the issue's palm perturbation (2 cm, 20 deg: the
demonstration's palm lies within that of the start; the joints stay the start's) are
optimized, and the result of lowest L within the bound is kept (the optimizer's own
multi-start). The reach is the distance within which an attractive point pulls its
nearest part (the paper's 2 cm; 5 cm is the authors' Allegro value, which the Allegro
card sets in any case)."""
BUNDLED_OBJECTS = tuple(sorted(folder.name for folder in (ROOT / "objects").iterdir()
                               if (folder / "mesh.obj").is_file()))
BUNDLED_VARIANT = "map of 8192 points, drive-out, reach 5 cm, 48 palm restarts"
"""The issue asks for its rate "on bundled objects": per hand, its TRIALS trials are shared
out over every bundled object (the first objects in name order get one more where they
do not divide evenly), each object's demonstrations its own D's thumb-nearest grasps,
optimized with the widest search of the restart rows (the last one), its results kept by
every restart choice (``OptimizeParams.restart_choice``: least L, fewest label
disagreements or least band violation, all scored on the same runs)."""
BUNDLED_KIND = "issue-size, bundled objects"
EQUIVALENCE_POINTS = (8192, 32768)
EQUIVALENCE_OFFSETS_M = (0.002, 0.004, 0.006, 0.008, 0.010)
EQUIVALENCE_DIRECTIONS = np.vstack([np.eye(3), -np.eye(3)])
"""The equivalent-pose probe (``pipeline.recovery.equivalent_pose``): per demonstration
and map density, the palm is walked off the demonstration along the six world axes in
2 mm steps up to 1 cm while the map stays satisfied (strict objective,
``pipeline.recovery.strict_demo_params``)."""
PERTURBATIONS = {
    "issue: 2 cm, 20 deg, 0.1 rad": (ISSUE, 0),
    f"issue, then {HOPS} basin hops": (ISSUE, HOPS),
    "half: 1 cm, 10 deg, 0.05 rad": (ISSUE.scaled(0.5, 0.5, 0.5), 0),
    "quarter: 5 mm, 5 deg, 0.025 rad": (ISSUE.scaled(0.25, 0.25, 0.25), 0),
    "joints only: 0.1 rad": (ISSUE.scaled(0.0, 0.0, 1.0), 0),
    "from the demo": (ISSUE.scaled(0.0, 0.0, 0.0), 0),
}
"""Start sizes: (perturbation, basin hops after the first optimization)."""
ISSUE_KIND = next(iter(PERTURBATIONS))
TOUCHED_ROWS = ((BAND_VARIANT, ISSUE_KIND),
                *((name, "density") for name, (points, hops, _) in DENSITY_ROWS.items()
                  if points == max(p for p, _, _ in DENSITY_ROWS.values()) or hops))
"""(variant, start kind) of the issue-size rows whose joint errors are split into the joints
the demo map touches and the others: the default map, the densest one and the hops."""
RICH_KIND = "issue-size, demos touching the most links"
CRITERION = RecoveryCriterion()
BOUND_MM = 2.0
"""The stage's penetration bound (OptimizeParams.max_penetration_m), millimetres."""
MAP_CHOICES = ("labels", "band")
"""The restart choices besides least L (``OptimizeParams.restart_choice``) that the
restart tables score on the same runs."""

_CACHE: dict = {}


def _prepared(prepare_dir: str):
    """The prepared object of ``prepare_dir``, loaded once per worker."""
    from pipeline.objects import PreparedObject

    key = ("object", prepare_dir)
    if key not in _CACHE:
        _CACHE[key] = PreparedObject.load(Path(prepare_dir))
    return _CACHE[key]


def _shares(total: int, parts: int) -> list[int]:
    """``total`` split into ``parts`` counts differing by at most one, larger first."""
    return [total // parts + (i < total % parts) for i in range(parts)]


def _band_name(width_m: float) -> str:
    return f"band {1e3 * width_m:g} mm, drive-out"


def _variant(name: str) -> tuple[dict, object]:
    """(OptimizeParams overrides, demo map ContactParams) of a variant, band width or map density."""
    from pipeline.params import ContactParams

    if name in VARIANTS:
        return VARIANTS[name], ContactParams()
    if name in DENSITY_ROWS or name in RESTART_ROWS:
        points = DENSITY_ROWS[name][0] if name in DENSITY_ROWS else RESTART_ROWS[name][0]
        search = {}
        if name in RESTART_ROWS:
            _, restarts, reach = RESTART_ROWS[name]
            search = {"restarts": restarts, "attract_distance_m": reach}
        return BAND | _caps(points) | search, dataclasses.replace(ContactParams(), n_points=points)
    width = next(w for w in BAND_SWEEP_M if _band_name(w) == name)
    return ({"attract_tolerance_m": width, "repulse_distance_m": width},
            dataclasses.replace(ContactParams(), demo_distance_m=width))


def _caps(points: int) -> dict:
    """The optimizer's subsampling caps grown with a map of ``points`` points (500
    attractive and 2000 repulsive at the default 2048), so that it uses the denser map."""
    from pipeline.params import ContactParams, OptimizeParams

    scale = points / ContactParams().n_points
    defaults = OptimizeParams()
    return {"max_attractive_points": round(defaults.max_attractive_points * scale),
            "max_repulsive_points": round(defaults.max_repulsive_points * scale)}


def equivalence(task: tuple) -> tuple[float, list[tuple[float, float, int, int]]]:
    """Equivalent-pose probe: (hand name, prepare dir, demo qpos, map points) -> (L_grasp
    at the demonstration, per direction of ``EQUIVALENCE_DIRECTIONS`` where the walk found
    a pose (palm mm, angle deg, labels differing, attractive points))."""
    from pipeline.hands import load_hand
    from pipeline.optimize import GraspOptimizer
    from pipeline.params import ContactParams, OptimizeParams
    from pipeline.recovery import demo_contact_map, equivalent_pose, strict_demo_params
    from pipeline.tasks import ContactPoints, HandGeometry

    hand_name, prepare_dir, demo, points = task
    contact_params = dataclasses.replace(ContactParams(), n_points=points)
    key = (hand_name, prepare_dir, "equivalence", points)
    if key not in _CACHE:
        hand = load_hand(hand_name)
        params = strict_demo_params(contact_params, dataclasses.replace(OptimizeParams(), **_caps(points)))
        _CACHE[key] = (hand, _prepared(prepare_dir), params, HandGeometry.from_hand(hand, params))
    hand, obj, params, geometry = _CACHE[key]
    demo_map = demo_contact_map(obj, hand, demo, contact_params)
    contact = ContactPoints.select(demo_map, params, 0)
    optimizer = GraspOptimizer(geometry, contact, obj.sdf, params)
    # The demonstration may sink a few hundredths of a millimetre into the object, which
    # the map's terms count (surface points inside a part): a pose that satisfies the map
    # as well as it does is one they cannot rank below it.
    demo_l_grasp = optimizer.evaluate(demo)[1]
    found = []
    for direction in EQUIVALENCE_DIRECTIONS:
        pose = equivalent_pose(optimizer, obj, hand, demo, demo_map, direction, EQUIVALENCE_OFFSETS_M,
                               contact_params,
                               l_grasp_bound=max(EQUIVALENCE_BOUND, demo_l_grasp))
        if pose is not None:
            found.append((pose.palm_mm, pose.angle_deg, pose.labels_differing, pose.attractive))
    return demo_l_grasp, found


EQUIVALENCE_BOUND = 1e-9
"""L_grasp below which the probe counts the map as satisfied (with lambda_a / N_a ~ 0.2-2,
every point within ~0.05 mm of its band)."""


def trial(task: tuple) -> TrialResult | None:
    """One recovery: (hand name, prepare dir, demo qpos, start qpos, variant, hops) -> result,
    or None where the demonstration touches the object nowhere within the variant's band."""
    from pipeline.errors import ContactMapError
    from pipeline.hands import load_hand
    from pipeline.optimize import GraspOptimizer
    from pipeline.params import OptimizeParams
    from pipeline.recovery import (
        demo_contact_map,
        joints_moving,
        run_trial,
        touched_links,
    )
    from pipeline.tasks import ContactPoints, HandGeometry

    hand_name, prepare_dir, demo, start, variant, hops = task
    overrides, contact_params = _variant(variant)
    key = (hand_name, prepare_dir, variant)
    if key not in _CACHE:
        hand = load_hand(hand_name)
        params = dataclasses.replace(OptimizeParams(), **overrides)
        _CACHE[key] = (hand, _prepared(prepare_dir), params, HandGeometry.from_hand(hand, params))
    hand, obj, params, geometry = _CACHE[key]
    try:
        contact_map = demo_contact_map(obj, hand, demo, contact_params)
    except ContactMapError:
        return None  # no surface point within the band of the demonstrating hand
    optimizer = GraspOptimizer(geometry, ContactPoints.select(contact_map, params, 0), obj.sdf, params)
    # Only the variants whose joint errors are split need the touched links.
    touched = (joints_moving(hand, touched_links(obj, hand, demo[None], contact_params)[0])
               if variant in {name for name, _ in TOUCHED_ROWS} else None)
    kick = DENSITY_ROWS[variant][2] if variant in DENSITY_ROWS else HOP_KICK
    return run_trial(optimizer, hand, demo, start, hops=hops, kick=kick, rng=np.random.default_rng(1),
                     touched=touched)


def _choice_columns(results: list[TrialResult], trials: int) -> list[str]:
    """The restart tables' "label choice", "band choice" and "any start within" rates of
    ``results`` (the trials with a map) over ``trials`` trials."""
    chosen = [sum(res.chosen_met(choice, CRITERION, BOUND_MM) for res in results) for choice in MAP_CHOICES]
    within = sum(res.any_start_met(CRITERION) for res in results)
    return [f"{100 * count / trials:.0f} %" for count in chosen] + [f"{100 * within / trials:.0f} %"]


def _equivalence_columns(found: list) -> list:
    """The equivalent-pose table's columns after hand and map points, from the probe's
    answers (:func:`equivalence`) of one set of demonstrations."""
    off = [max((p for p in poses if p[0] >= CRITERION.palm_mm or p[1] >= CRITERION.angle_deg),
               key=lambda p: max(p[0] / CRITERION.palm_mm, p[1] / CRITERION.angle_deg), default=None)
           for _, poses in found]
    witnesses = [w for w in off if w is not None]
    if not witnesses:
        return [len(found), sum(l_grasp > EQUIVALENCE_BOUND for l_grasp, _ in found), "0 %", "-", "-", "-", "-"]
    labels = [w[2] for w in witnesses]
    return [len(found), sum(l_grasp > EQUIVALENCE_BOUND for l_grasp, _ in found),
            f"{100 * len(witnesses) / len(found):.0f} %",
            float(np.median([w[0] for w in witnesses])), float(np.median([w[1] for w in witnesses])),
            f"{np.median(labels):.0f} ({min(labels)}-{max(labels)})", f"{np.median([w[3] for w in witnesses]):.0f}"]


def _band_sweep_verdict(band_rows: list[list]) -> str:
    """One sentence on the band sweep's best success rate per hand, from its rows."""
    best: dict[str, tuple[int, str]] = {}
    for row in band_rows:
        rate = int(row[5].rstrip(" %"))
        if row[0] not in best or rate > best[row[0]][0]:
            best[row[0]] = (rate, row[1])
    parts = ", ".join(f"{hand} {rate} % ({variant.split(',')[0]})" for hand, (rate, variant) in best.items())
    return f"Best success per hand: {parts} (goal 90 %)."


def _density_verdict(density_rows: list[list]) -> str:
    """One sentence on the success rates of the density sweep per hand, from its rows."""
    parts = []
    for hand_name in HANDS:
        rates = [f"{row[5]} ({row[1].removeprefix('map of ').replace(', drive-out', '')})"
                 for row in density_rows if row[0] == hand_name]
        parts.append(f"{hand_name} " + ", ".join(rates))
    return "Success: " + "; ".join(parts) + "."


def main() -> None:
    from pipeline.hands import load_hand
    from pipeline.objects import PreparedObject, prepare_object
    from pipeline.optimize import grasp_qpos
    from pipeline.params import PrepareParams, SampleParams
    from pipeline.recovery import (
        contact_rich_demos,
        links_touching,
        perturb,
        thumb_touching_demos,
    )
    from pipeline.sample import sample_grasps

    started = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        prepare_object(ROOT / "objects" / OBJECT / "mesh.obj", OBJECT, tmp / "prepare", PrepareParams())
        obj = PreparedObject.load(tmp / "prepare")
        tasks, kinds, links, probes, mug_qpos = [], [], {}, [], {}
        sample_params = dataclasses.replace(SampleParams(), n_approach_points=16, min_grasps=1, max_approach_points=16)
        for hand_name in HANDS:
            hand = load_hand(hand_name)
            D = sample_grasps(obj, hand, tmp / hand_name, sample_params, seed=0)
            qpos = mug_qpos[hand_name] = grasp_qpos(hand, D)
            demos = thumb_touching_demos(obj, hand, qpos, TRIALS)
            rich, rich_links = contact_rich_demos(obj, hand, qpos, TRIALS)
            links[hand_name] = (links_touching(obj, hand, demos), rich_links)
            rng = np.random.default_rng(0)
            for demo in rich:
                tasks.append((hand_name, str(tmp / "prepare"), demo, perturb(hand, demo, rng, ISSUE), BAND_VARIANT, 0))
                kinds.append((hand_name, RICH_KIND, BAND_VARIANT))
            for kind, (perturbation, hops) in PERTURBATIONS.items():
                rng = np.random.default_rng(0)
                count = TRUTH_STARTS if kind == "from the demo" else len(demos)
                for demo in demos[:count]:
                    start = perturb(hand, demo, rng, perturbation)
                    for variant in VARIANTS:
                        tasks.append((hand_name, str(tmp / "prepare"), demo, start, variant, hops))
                        kinds.append((hand_name, kind, variant))
                    if kind == ISSUE_KIND:
                        for width in BAND_SWEEP_M:
                            tasks.append((hand_name, str(tmp / "prepare"), demo, start, _band_name(width), 0))
                            kinds.append((hand_name, "band sweep", _band_name(width)))
                        for name, (_, density_hops, _) in DENSITY_ROWS.items():
                            tasks.append((hand_name, str(tmp / "prepare"), demo, start, name, density_hops))
                            kinds.append((hand_name, "density", name))
                        for name in RESTART_ROWS:
                            tasks.append((hand_name, str(tmp / "prepare"), demo, start, name, 0))
                            kinds.append((hand_name, "restarts", name))
            for points in EQUIVALENCE_POINTS:
                probes.extend((hand_name, str(tmp / "prepare"), demo, points) for demo in demos)
        bundled_objects, bundled_probes = [None] * len(tasks), []
        rngs = {hand_name: np.random.default_rng(0) for hand_name in HANDS}
        for name, count in zip(BUNDLED_OBJECTS, _shares(TRIALS, len(BUNDLED_OBJECTS))):
            if count == 0:
                continue
            if name == OBJECT:  # prepared and sampled above
                prepare_dir, bundled = tmp / "prepare", obj
            else:
                prepare_dir = tmp / "bundled" / name / "prepare"
                prepare_object(ROOT / "objects" / name / "mesh.obj", name, prepare_dir, PrepareParams())
                bundled = PreparedObject.load(prepare_dir)
            for hand_name in HANDS:
                hand = load_hand(hand_name)
                qpos = (mug_qpos[hand_name] if name == OBJECT else grasp_qpos(
                    hand, sample_grasps(bundled, hand, tmp / "bundled" / name / hand_name, sample_params, seed=0)))
                for demo in thumb_touching_demos(bundled, hand, qpos, count):
                    start = perturb(hand, demo, rngs[hand_name], ISSUE)
                    tasks.append((hand_name, str(prepare_dir), demo, start, BUNDLED_VARIANT, 0))
                    kinds.append((hand_name, BUNDLED_KIND, BUNDLED_VARIANT))
                    bundled_objects.append(name)
                    bundled_probes.append((hand_name, str(prepare_dir), demo, EQUIVALENCE_POINTS[0]))
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(WORKERS, mp_context=context) as pool:
            results = list(pool.map(trial, tasks, chunksize=4))
            probed = list(pool.map(equivalence, probes, chunksize=2))
            bundled_probed = list(pool.map(equivalence, bundled_probes, chunksize=2))

    def row(hand_name: str, variant: str, kind: str, label: str) -> list:
        mapped = [res for res, k in zip(results, kinds) if k == (hand_name, kind, variant)]
        r = [res for res in mapped if res is not None]
        outcomes = [res.outcome(CRITERION) for res in r]
        # A demonstration without a map counts as a failed trial.
        return [hand_name, variant, label, len(mapped), len(mapped) - len(r),
                f"{100 * outcomes.count('recovered') / len(mapped):.0f} %",
                sum(res.palm_mm < CRITERION.palm_mm and res.angle_deg < CRITERION.angle_deg for res in r),
                sum(res.joint_rms_rad < CRITERION.joint_rms_rad for res in r),
                *[outcomes.count(o) for o in OUTCOMES[1:]],
                sum(res.start_depth_mm > BOUND_MM for res in r), sum(res.penetration_mm > BOUND_MM for res in r),
                float(np.median([res.palm_mm for res in r])), float(np.median([res.angle_deg for res in r])),
                float(np.median([res.joint_rms_rad for res in r])),
                float(np.median([res.iterations for res in r]))]

    rows = [row(hand_name, variant, kind, kind)
            for hand_name, variant, kind in itertools.product(HANDS, VARIANTS, PERTURBATIONS)]
    band_rows = [row(hand_name, _band_name(width), "band sweep", ISSUE_KIND)
                 for hand_name, width in itertools.product(HANDS, BAND_SWEEP_M)]
    density_rows = []
    for hand_name, name in itertools.product(HANDS, DENSITY_ROWS):
        seconds = [res.cpu_seconds for res, k in zip(results, kinds) if k == (hand_name, "density", name) and res]
        density_rows.append(row(hand_name, name, "density", ISSUE_KIND) + [float(np.median(seconds))])
    restart_rows = []
    for hand_name, name in itertools.product(HANDS, RESTART_ROWS):
        mapped = [res for res, k in zip(results, kinds) if k == (hand_name, "restarts", name)]
        r = [res for res in mapped if res]
        restart_rows.append(row(hand_name, name, "restarts", ISSUE_KIND) + _choice_columns(r, len(mapped))
                            + [float(np.median([res.cpu_seconds for res in r]))])
    equivalence_rows = [
        [hand_name, points, *_equivalence_columns(
            [f for f, task in zip(probed, probes) if task[0] == hand_name and task[3] == points])]
        for hand_name, points in itertools.product(HANDS, EQUIVALENCE_POINTS)]
    bundled_rows, bundled_object_rows = [], []
    for hand_name in HANDS:
        found = [f for f, task in zip(bundled_probed, bundled_probes) if task[0] == hand_name]
        off = _equivalence_columns(found)[2]
        mapped = [res for res, k in zip(results, kinds) if k == (hand_name, BUNDLED_KIND, BUNDLED_VARIANT)]
        bundled_rows.append(row(hand_name, BUNDLED_VARIANT, BUNDLED_KIND, BUNDLED_KIND)
                            + _choice_columns([res for res in mapped if res], len(mapped)) + [off])
        per_object = []
        for name in BUNDLED_OBJECTS:
            r = [res for res, k, o in zip(results, kinds, bundled_objects)
                 if k == (hand_name, BUNDLED_KIND, BUNDLED_VARIANT) and o == name]
            recovered = sum(res is not None and res.outcome(CRITERION) == "recovered" for res in r)
            by_map = [sum(res is not None and res.chosen_met(choice, CRITERION, BOUND_MM) for res in r)
                      for choice in MAP_CHOICES]
            per_object.append(f"{recovered} / {len(r)} ({', '.join(f'{c} {n}' for c, n in zip(MAP_CHOICES, by_map))})")
        bundled_object_rows.append([hand_name, *per_object])
    touched_rows = []
    for hand_name, (variant, kind) in itertools.product(HANDS, TOUCHED_ROWS):
        r = [res for res, k in zip(results, kinds) if k == (hand_name, kind, variant) and res]
        palm = [res.palm_mm < CRITERION.palm_mm and res.angle_deg < CRITERION.angle_deg for res in r]
        joints = len(load_hand(hand_name).joint_qpos_adr)
        touched_rows.append([
            hand_name, variant, len(r), f"{np.mean([res.touched_joints for res in r]):.1f} of {joints}",
            f"{100 * np.mean([res.outcome(CRITERION) == 'recovered' for res in r]):.0f} %",
            f"{100 * np.mean(palm):.0f} %",
            f"{100 * np.mean([p and res.touched_joint_rms_rad < CRITERION.joint_rms_rad for p, res in zip(palm, r)]):.0f} %",
            float(np.nanmedian([res.touched_joint_rms_rad for res in r])),
            float(np.median([res.joint_rms_rad for res in r]))])
    rich_rows = [row(hand_name, BAND_VARIANT, RICH_KIND, RICH_KIND) for hand_name in HANDS]
    link_rows = [[hand_name, f"{np.mean(thumb):.1f} ({thumb.min()}-{thumb.max()})",
                  f"{np.mean(rich):.1f} ({rich.min()}-{rich.max()})"]
                 for hand_name, (thumb, rich) in links.items()]
    header = ["hand", "variant", "start", "trials", "no map", "success", "palm within", "joints within", "stuck",
              "local min", "other optimum", f"starts > {BOUND_MM:g} mm deep", f"results > {BOUND_MM:g} mm deep",
              "median palm error mm", "median angle deg", "median joint RMS rad", "median iterations"]
    load = os.getloadavg()
    body = f"""
Load average at the end (1/5/15 min): {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} on 2 cores.

Object `{OBJECT}`; contact maps from `pipeline.contact.build_contact_map(..., demo=...)`
(`pipeline.recovery.demo_contact_map`); per hand the {TRIALS} grasps of a sampled D with the
thumb point nearest the surface are the demonstrations. Success: palm within
{CRITERION.palm_mm:g} mm and {CRITERION.angle_deg:g} deg, joint RMS < {CRITERION.joint_rms_rad:g} rad
(goal: >= 90 % at the issue's start size). Failures: *stuck* = the optimizer never left the
start, *local min* = it ended with L above ten times L at the demonstration, *other optimum* =
it ended with L as low as the demonstration's but elsewhere (the map does not determine the
pose to within the criterion). Depths are the optimizer's measure (hand samples inside the
object, contact points inside hand parts); "drive-out" counts the QP solves of both phases. Basin hops: the best grasp so far is kicked by half the issue's
perturbation and optimized again, keeping a lower L ({HOPS} times; the demonstration never
enters the search). Total {time.perf_counter() - started:.0f} s with {WORKERS} workers.

*Palm within* counts the results whose palm alone meets the criterion ({CRITERION.palm_mm:g} mm and
{CRITERION.angle_deg:g} deg), *joints within* those whose joint RMS alone does: a success needs both.

{markdown_table(header, rows)}

## All bundled objects, issue-size starts

The issue asks for the rate over 50 trials per hand "on bundled objects": here the
{TRIALS} trials of each hand are shared out over the {len(BUNDLED_OBJECTS)} bundled objects
({", ".join(f"{name} {count}" for name, count in zip(BUNDLED_OBJECTS, _shares(TRIALS, len(BUNDLED_OBJECTS))))}),
the demonstrations of each object the thumb-nearest grasps of its own D (sampled as
above), the starts drawn with the issue's perturbation, the optimizer the widest search of
the restart table below (its "{BUNDLED_VARIANT}" row: an 8192-point demo map, 5 mm band,
drive-out, attraction from 5 cm, 48 palm restarts). *Success* keeps the result of least L
(`restart_choice = "residual"`, the default), *label choice* on the same runs the one of
fewest label disagreements (`restart_choice = "labels"`), *band choice* the one of least
band violation (`"band"`), *any start within* is what a
perfect choice would reach (see the restart section). *Off the criterion* is the
equivalent-pose probe's column (see its section below) on these demonstrations,
8192-point maps.

{markdown_table(header + ["label choice", "band choice", "any start within", "off the criterion"], bundled_rows)}

Recovered per object (least L, of the trials on it; in brackets the label and band choices):

{markdown_table(["hand", *BUNDLED_OBJECTS], bundled_object_rows)}

## Contact band width, issue-size starts

The same starts and demonstrations as the issue rows above, drive-out on; per row one band
width w: the demo map's contact distance (`ContactParams.demo_distance_m`), the attraction
tolerance and the repulsion distance all w. The 5 mm row is the "contact band 5 mm,
drive-out" variant again; *no map*: the demonstration has no surface point within w of
the hand (the map has no attractive point), a failed trial. {_band_sweep_verdict(band_rows)}

{markdown_table(header, band_rows)}

## Contact map density, issue-size starts

The same starts and demonstrations as the issue rows above, 5 mm band, drive-out on; per
row the demo map sampled with N surface points (`ContactParams.n_points`, default 2048),
the optimizer's subsampling caps (`max_attractive_points`, `max_repulsive_points`) scaled
by N / 2048 so that it uses the denser map; the 2048 row is the "{BAND_VARIANT}" variant
again. The last column is the median CPU time of one trial (its optimization, basin hops
included). {_density_verdict(density_rows)}

{markdown_table(header + ["median CPU s per trial"], density_rows)}

## Restarts around the start

The same issue-size starts and demonstrations, the 8192-point map of the density rows, 5 mm
band, drive-out on, with the optimizer's own multi-start (`OptimizeParams.restarts`):
besides the trial's start, that many palm poses drawn around it with the issue's palm
perturbation (2 cm, 20 deg: the demonstration's palm lies within that of the start; the
joints stay the start's) are optimized, and the result of lowest L within the 2 mm bound is
kept (*success*). *Label choice*: on the same runs, the result within the bound whose own
demo map (points within 5 mm of the hand) differs from the given map in the fewest labels,
ties by L (`restart_choice = "labels"`): L sees repulsive points only where a part lies
directly above them, the labels every one a part comes near. *Band choice*: the result
within the bound of least band violation, ties by L (`restart_choice = "band"`): the sum of
squared distances by which points lie on the wrong side of 5 mm (an attractive point
farther from the hand, a repulsive one nearer), which tells apart results that miss the
same number of labels by different margins. *Reach 5 cm*: attractive points pull their nearest part from 5 cm instead of the
paper's 2 cm (`attract_distance_m`; the Allegro card sets 5 cm in any case). *Any start
within*: the trials where the result of at least one of the starts meets the criterion,
whichever L picks: what a perfect choice among these local optima would reach. Iterations
count the QP solves of all starts. Compare the "map of 8192 points, drive-out" rows above.

{markdown_table(header + ["label choice", "band choice", "any start within", "median CPU s per trial"],
                 restart_rows)}

## Poses the map cannot tell from the demonstration

Per demonstration (the {TRIALS} above) and map density, `pipeline.recovery.equivalent_pose`
holds the palm at the demonstration's palm position moved 2, 4, ... 10 mm along each of
the six world axes in turn (`tasks.PalmPositionTask`), optimizing the rest of the pose
from the last pose found, while the map stays satisfied: L_grasp (the map's own terms) at
most {EQUIVALENCE_BOUND:g} with the demo map's contact definition
(`pipeline.recovery.strict_demo_params`: every attractive point within 5 mm of its nearest
part, every repulsive point farther than 5 mm, no normal gate), and at most 2 mm of
penetration; where L_grasp at the demonstration itself is larger (the column *L_grasp at
the demonstration > {EQUIVALENCE_BOUND:g}*: it sinks a few hundredths of a millimetre into
the object, and surface points inside a part count), at most that. *Off the criterion*: the demonstrations
with such a pose {CRITERION.palm_mm:g} mm or {CRITERION.angle_deg:g} deg or more away from
them. Such a pose costs the map's terms no more than the demonstration, so only the other
terms (thumb, intersection) and the search's path decide between the two; a method that
sees only the map has to tell apart two poses whose own demo maps differ in the labels
counted (their farthest pose per demonstration; median (range)). Not a bound on the
success rate (a start need not lead to such a pose), and a lower bound on such poses: six
straight walks, not a search of the whole set.

{markdown_table(["hand", "map points", "demonstrations", f"L_grasp at the demonstration > {EQUIVALENCE_BOUND:g}",
                 "off the criterion",
                 "median palm shift mm", "median angle deg", "labels differing", "median attractive points"],
                equivalence_rows)}

## Joints the map touches

A demo map's attractive points lie on the links the demonstration touches; a joint that
moves none of them (`pipeline.recovery.joints_moving`: the touched links' own joints and
their ancestors') changes no attraction, and repulsion sees it only if its links come
within the band of the surface. Its start error (0.1 rad noise) mostly stays. Per issue-size
row: the touched joints (mean over trials), the success rate, the rate of the palm
criterion alone, and the rate with the joint criterion judged on the touched joints only
(what the rate would be if the other joints' error, the perturbation's, were not counted).

{markdown_table(["hand", "variant", "trials", "joints touched", "success", "palm within",
                 "palm within and touched joints < 0.1 rad", "median touched-joint RMS rad",
                 "median joint RMS rad"], touched_rows)}

## Demonstrations that touch with more links

Links a demonstration touches: the distinct hand bodies nearest to its demo map's
attractive points (`pipeline.recovery.links_touching`), mean (range) over the
{TRIALS} demonstrations of each set:

{markdown_table(["hand", "thumb-nearest demos (the rows above)", "demos touching the most links"], link_rows)}

The variant {BAND_VARIANT} from issue-size starts (drawn as above, seed 0) around
the demonstrations touching the most links; compare its success with the
"{BAND_VARIANT}" / "{ISSUE_KIND}" rows of the first table:

{markdown_table(header, rich_rows)}
"""
    path = write_report("optimize_recovery", "optimize: recovery of a demonstrated grasp", body)
    print(path.read_text())


if __name__ == "__main__":
    main()
