"""Optimize on every bundled object: the 2 mm penetration bound and the L_grasp decrease.

``bench_optimize`` measures both goals on one object, the mug, at full size. This sweep
asks whether they hold on every bundled object (thin walls, a blade, a phone's sharp
edges), for every bundled hand and, where ``../shared/data`` is present, for MuJoCo
Menagerie's Allegro hand through its card (``tests/fixtures/menagerie_allegro``): parts
nobody here wrote. Per object x hand x intent: the sampler's default D, every
``EVERY``-th grasp optimized by the stage's ``optimize_grasps`` with its defaults on 2
workers, then measured by ``optimize.dense_penetration_mm`` (25 samples per cm^2 on both
surfaces), the grasps deeper than 1.4 mm there again at 100 per cm^2
(``bench_optimize.recheck_deepest``) and the deepest of them at 400 per cm^2; and counted
where the stage's certificate proves them within 2 mm (``penetration_certified``).

Writes reports/benchmarks/optimize_sweep.md (19 min on 2 cores at 1e68b90 on a fast, quiet
machine, 49 min at d18d943 on a slower one beside a CI run; a sweep of ``make bench``, left out
of ``make bench-quick``).

``--contactdb`` runs the same measures on the ten real ContactDB meshes of ``../shared/data``
instead (each with one map, from a human20 grasp through the ``contact --demo`` source) and
writes reports/benchmarks/optimize_sweep_contactdb.md.

Run: ``.venv/bin/python -m benchmarks.bench_optimize_sweep [--every N] [--objects a,b] [--hands a,b] [--contactdb]``
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("CONTACTGRASP_NO_PROGRESS", "1")

import numpy as np  # noqa: E402

from benchmarks.bench_optimize import RECHECK_FROM_MM, ROOT, recheck_cell, recheck_deepest  # noqa: E402
from benchmarks.bench_sample import prepare  # noqa: E402
from benchmarks.common import markdown_table, write_report  # noqa: E402

EVERY = 8
"""Every EVERY-th grasp of each D is optimized (about 270 of ~2150)."""
FINEST_SAMPLES_PER_CM2 = 400.0
"""The deepest grasp of every item is measured again at this density (0.5 mm apart, ~4 s a
grasp): the 1 mm recheck read 1.41 mm where this one reads 2.03 (hammer x Barrett)."""
INTENTS = ("use", "handoff")
MENAGERIE_CARD = ROOT / "tests" / "fixtures" / "menagerie_allegro" / "card.toml"
SHARED_HAND_XML = ROOT.parent / "shared" / "data" / "menagerie_wonik_allegro" / "right_hand.xml"
CONTACTDB_MESHES = ROOT.parent / "shared" / "data" / "contactdb_meshes"
DEMO_HAND = "human20"
"""The hand whose grasp makes each ContactDB mesh's map (`--contactdb`)."""


def hand_specs(names: list[str] | None) -> list[tuple[str, str | Path]]:
    """(label, load_hand argument) of the bundled hands and, with the shared data present,
    Menagerie's Allegro; ``names`` keeps only those labels."""
    from pipeline.hands import bundled_hands

    hands: list[tuple[str, str | Path]] = [(name, name) for name in bundled_hands()]
    if SHARED_HAND_XML.exists():
        hands.append(("menagerie_allegro", MENAGERIE_CARD))
    return [h for h in hands if names is None or h[0] in names]


def contactdb_objects(root: Path):
    """(name, PreparedObject) of every ContactDB mesh in ``../shared/data`` (STL, metres),
    prepared with the stage's defaults under ``root``."""
    from pipeline.objects import PreparedObject, prepare_object
    from pipeline.params import PrepareParams

    for mesh in sorted(CONTACTDB_MESHES.glob("*.stl")):
        prepare_object(mesh, mesh.stem, root / mesh.stem, PrepareParams())
        yield mesh.stem, PreparedObject.load(root / mesh.stem)


def bundled_items(root: Path, objects: list[str]):
    """(name, PreparedObject, {intent: ContactMap}) of the bundled objects with the maps of
    their ``use`` and ``handoff`` specs."""
    from pipeline.contact import build_contact_map
    from pipeline.params import ContactParams

    for name in objects:
        obj = prepare(name, root / "objects")
        yield name, obj, {intent: build_contact_map(obj, intent, root / name / f"contact_{intent}", ContactParams(),
                                                    seed=0, spec=ROOT / "objects" / name / f"{intent}.json")
                          for intent in INTENTS}


def measure(obj, contact_map, D, hand, out: Path, params, workers: int = 2) -> tuple[list, dict]:
    """Optimize ``D`` with the stage's ``optimize_grasps`` and measure its results: the
    table's cells from *seconds* on, and the numbers the totals add up."""
    from pipeline.optimize import dense_penetration_mm, grasp_qpos, optimize_grasps

    start = time.perf_counter()
    result = optimize_grasps(obj, contact_map, D, hand, out, params, seed=0, workers=workers)
    seconds = time.perf_counter() - start
    qpos = grasp_qpos(hand, result)
    dense = dense_penetration_mm(hand, obj, qpos)
    finer = recheck_deepest(hand, obj, qpos, dense)
    # The deepest grasp by the finest measure so far, once more at 0.5 mm.
    deepest = (np.flatnonzero(dense > RECHECK_FROM_MM)[np.argmax(finer)] if finer.size
               else int(np.argmax(dense)))
    finest = float(dense_penetration_mm(hand, obj, qpos[deepest][None], samples_per_cm2=FINEST_SAMPLES_PER_CM2)[0])
    scores = result.scores
    uncertified = int(np.count_nonzero(scores["penetration_certified"] == 0.0))
    lowered = scores["l_grasp"] < scores["l_grasp_initial"]
    decreased = float(np.mean(lowered))
    reaching = scores["reached_initial"] > 0
    decreased_in_reach = float(np.mean(lowered[reaching])) if reaching.any() else float("nan")
    cells = [seconds, len(D) / seconds, f"{100 * decreased:.1f} %", int(np.count_nonzero(~reaching)),
             f"{100 * decreased_in_reach:.1f} %", float(np.median(scores["residual"])),
             float(np.mean(scores["iterations"])), float(scores["penetration_mm"].max()),
             f"{np.median(dense):.2f} / {dense.max():.2f}", int(np.count_nonzero(dense > 2.0)),
             recheck_cell(finer), finest, f"{len(D) - uncertified} of {len(D)}"]
    stats = {"grasps": len(D), "deep": int(np.count_nonzero(dense > 2.0)),
             "finer_deep": int(np.count_nonzero(finer > 2.0)),
             "max": max(float(dense.max()), float(finer.max(initial=0.0)), finest), "uncertified": uncertified,
             "decreased": decreased, "decreased_in_reach": decreased_in_reach,
             "out_of_reach": int(np.count_nonzero(~reaching))}
    return cells, stats


def main() -> None:
    from pipeline.hands import load_hand
    from pipeline.objects import bundled_objects
    from pipeline.params import OptimizeParams, SampleParams
    from pipeline.recovery import demo_contact_map, thumb_touching_demos
    from pipeline.optimize import grasp_qpos, optimize_grasps
    from pipeline.sample import release_workers, sample_grasps

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--every", type=int, default=EVERY, help="optimize every N-th grasp of each D")
    parser.add_argument("--objects", help="comma-separated bundled objects (default: all)")
    parser.add_argument("--hands", help="comma-separated hands (default: all, Menagerie's Allegro included)")
    parser.add_argument("--contactdb", action="store_true",
                        help="the ContactDB meshes of ../shared/data instead, each with the map of a "
                             f"{DEMO_HAND} grasp (writes optimize_sweep_contactdb.md)")
    args = parser.parse_args()
    if args.contactdb and not CONTACTDB_MESHES.is_dir():
        # Skipped, as the tests that need the shared data are: the report says so.
        print(write_report("optimize_sweep_contactdb", "Optimize: every ContactDB mesh and hand",
                           f"Not run: {CONTACTDB_MESHES} is absent (the shared data lies beside the project)."))
        return
    objects = args.objects.split(",") if args.objects else bundled_objects()
    hands = hand_specs(args.hands.split(",") if args.hands else None)
    params = OptimizeParams()
    started, load_start = time.perf_counter(), os.getloadavg()
    rows, totals = [], {"grasps": 0, "deep": 0, "finer_deep": 0, "max": 0.0, "least_decrease": 1.0,
                        "least_decrease_in_reach": 1.0, "uncertified": 0, "out_of_reach": 0}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        items = (((name, obj, None) for name, obj in contactdb_objects(tmp / "objects")) if args.contactdb
                 else bundled_items(tmp, objects))
        for name, obj, maps in items:
            sampled = {}

            def sampled_D(label, card):
                if label not in sampled:
                    hand = load_hand(card)
                    sampled[label] = hand, sample_grasps(obj, hand, tmp / name / label / "sample", SampleParams(),
                                                         seed=0, workers=2)
                    release_workers()
                return sampled[label]

            if maps is None:
                # The stand-in for a ContactDB demonstration: a human hand's grasp whose
                # thumb touches, through the `contact --demo` source.
                demo_hand, demo_D = sampled_D(DEMO_HAND, DEMO_HAND)
                demo = thumb_touching_demos(obj, demo_hand, grasp_qpos(demo_hand, demo_D), 1)[0]
                maps = {"demo": demo_contact_map(obj, demo_hand, demo)}
            for label, card in hands:
                hand, full_D = sampled_D(label, card)
                D = full_D.subset(np.arange(0, len(full_D), args.every))
                if not rows:
                    # Untimed: a fresh clone compiles the numba kernels on its first grasp
                    # (about a minute), which the first row would otherwise count.
                    optimize_grasps(obj, next(iter(maps.values())), D.subset(np.arange(1)), hand, tmp / "warm_up",
                                    params, seed=0, workers=1)
                for intent, contact_map in maps.items():
                    cells, stats = measure(obj, contact_map, D, hand, tmp / name / label / intent, params)
                    rows.append([name, label, intent, f"{len(D)} of {len(full_D)}", *cells])
                    for key in ("grasps", "deep", "finer_deep", "uncertified", "out_of_reach"):
                        totals[key] += stats[key]
                    totals["max"] = max(totals["max"], stats["max"])
                    totals["least_decrease"] = min(totals["least_decrease"], stats["decreased"])
                    totals["least_decrease_in_reach"] = min(totals["least_decrease_in_reach"],
                                                            stats["decreased_in_reach"])
                    print(rows[-1], flush=True)
    end_load = os.getloadavg()
    header = ["object", "hand", "intent", "grasps (of D)", "seconds", "grasps/s", "L_grasp decreased",
              "starts out of reach", "L_grasp decreased, starts in reach", "median L",
              "mean iterations", "max penetration mm (optimizer)", "dense depth mm: median / max",
              "dense depth > 2 mm", f"1 mm recheck of those > {RECHECK_FROM_MM:g} mm: grasps / max mm / > 2 mm",
              "deepest of them at 0.5 mm", "proven within 2 mm (certificate)"]
    hand_note = ("Menagerie's Allegro (its card in tests/fixtures/menagerie_allegro) is included."
                 if any(label == "menagerie_allegro" for label, _ in hands)
                 else "Menagerie's Allegro is left out: ../shared/data is not beside the project.")
    scope = (f"Every ContactDB mesh of `../shared/data/contactdb_meshes` (STL, metres, prepared with the "
             f"stage's defaults: meshes nobody here wrote) x hand, each mesh's one map the `contact --demo` map "
             f"of the {DEMO_HAND} grasp of its D whose thumb point lies nearest the surface (a stand-in for "
             f"a ContactDB demonstration, whose textured PLY is not in the shared data):"
             if args.contactdb else "Every bundled object x hand x intent:")
    body = f"""
Load average (1/5/15 min) at the start: {load_start[0]:.1f} / {load_start[1]:.1f} / {load_start[2]:.1f}, at the
end: {end_load[0]:.1f} / {end_load[1]:.1f} / {end_load[2]:.1f} on {os.cpu_count()} cores. Total
{(time.perf_counter() - started) / 60:.1f} min.

{scope} the sampler's default D, every {args.every}th grasp
optimized by the stage's `optimize_grasps` (its defaults, 2 workers). {hand_note}
*Max penetration (optimizer)* is the optimizer's own measure, which it holds to 2 mm;
*dense depth* measures the same grasps at 25 samples per cm^2 on both surfaces, every mesh
edge included (`pipeline.optimize.dense_penetration_mm`), and the grasps deeper than
1.4 mm there again at 100 per cm^2 (1 mm apart: the 25-per-cm^2 measure's box edges, cylinder
rims and object edges lie where the optimizer's own samples do), and the deepest grasp of each
item once more at {FINEST_SAMPLES_PER_CM2:g} per cm^2 (0.5 mm apart). None of these measures is a proof;
the stage's certificate (`pipeline.optimize.PenetrationCertificate`) is one, and a descent it
cannot prove is run again under it. A start *out of reach* has no attractive point within the
hand's attraction distance (the paper's 2 cm, Allegro's 5 cm) of any part
(`reached_initial` = 0): its attraction is the parked constant, which no step changes, and its
L_grasp can fall only by repulsion, while the thumb and intersection terms move the hand.
The rates are of a small
D (start-up included) and only compare within this table; `optimize.md` measures the
throughput goal at full size.

- Grasps: {totals["grasps"]}; deeper than 2 mm on the dense measure: {totals["deep"]}, on the 1 mm
  recheck: {totals["finer_deep"]}; deepest of any measure {totals["max"]:.2f} mm (goal: at most 2 mm);
  not proven within 2 mm by the certificate: {totals["uncertified"]}.
- L_grasp decreased on at least {100 * totals["least_decrease"]:.1f} % of every item's grasps (goal: >= 95 %);
  {totals["out_of_reach"]} of the {totals["grasps"]} starts are out of the map's reach, and on those in reach it
  decreased on at least {100 * totals["least_decrease_in_reach"]:.1f} % of every item's.

{markdown_table(header, rows)}
"""
    print(write_report("optimize_sweep_contactdb", "Optimize: every ContactDB mesh and hand", body) if args.contactdb
          else write_report("optimize_sweep", "Optimize: every bundled object and hand", body))


if __name__ == "__main__":
    main()
