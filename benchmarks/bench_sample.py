"""Sampling speed: grasps/s and contact-energy evaluations/s per hand, batched vs one at a time.

Candidate: the `sample` stage's batched evaluation (numpy forward kinematics of all chains at
once, the object's SDF grid read by ``scipy.ndimage``). Baseline: the same contact energy
evaluated one configuration at a time the plain way (``mujoco.mj_kinematics`` on one MjData,
then ``ObjectSDF.query`` at its virtual contact sites). Both run on the same configurations
and must agree. Then the whole stage with default parameters (|D| >= 2048) per hand on the
bundled bottle: wall time, |D|, grasps/s, rejections, palm-centre coverage.

``--sweep`` also runs every bundled object x hand with default parameters and writes
reports/benchmarks/sample_sweep.md (|D|, time, deepest penetration, coverage per pair).

Run: ``.venv/bin/python -m benchmarks.bench_sample [--sweep] [--object NAME [--hands a,b]]``
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("CONTACTGRASP_NO_PROGRESS", "1")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.common import markdown_table, write_report  # noqa: E402
from pipeline.hands import bundled_hands, load_hand  # noqa: E402
from pipeline.objects import PreparedObject, bundled_mesh, bundled_objects, prepare_object  # noqa: E402
from pipeline.params import PrepareParams, SampleParams  # noqa: E402
from pipeline.sample import GraspSampler, release_workers, sample_grasps  # noqa: E402

OBJECT = "bottle"
CONFIGS = 2048
BASELINE_CONFIGS = 256


def _configs(sampler: GraspSampler, obj, rng, count):
    """Annealing-like states: seeds on the surface, random cone angles, offsets and amplitudes."""
    from pipeline.sample import sample_surface

    points, normals = sample_surface(obj.mesh, count, rng)
    frame = sampler.seed_frames(points, normals, rng.uniform(0, 2 * np.pi, count))
    values = rng.uniform(sampler.var_lower, sampler.var_upper, size=(count, len(sampler.var_lower)))
    values[:, 0] = rng.uniform(-0.03, 0.03, count)
    return points + 0.01 * normals, frame, values


def energy_rates(obj, hand) -> dict[str, float]:
    sampler = GraspSampler(obj, hand, SampleParams())
    centre, frame, values = _configs(sampler, obj, np.random.default_rng(0), CONFIGS)
    # Untimed first pass: the object's exact mesh query builds its hierarchy (and loads its
    # compiled kernels) on first use, 0.7 s on the bottle, which the first hand measured
    # used to pay inside its timing (allegro's batched rate read 1.02x the baseline).
    sampler.contact_energy(*sampler.configure(centre, frame, values))
    start = time.perf_counter()
    xpos, xmat = sampler.configure(centre, frame, values)
    batched = sampler.contact_energy(xpos, xmat)
    batched_s = time.perf_counter() - start
    start = time.perf_counter()
    legal = sampler.legal(xpos, xmat)
    legal_s = time.perf_counter() - start

    model, data = hand.model, mujoco.MjData(hand.model)
    sites = np.asarray(hand.virtual_contact_site_ids)
    palm_pos, palm_mat = sampler.palm_pose(centre, frame, values)
    joints = hand.joints_from_dofs(sampler.dofs_from_amplitudes(values[:, 3:]))
    quat = np.zeros((len(palm_mat), 4))
    for i, m in enumerate(palm_mat):
        mujoco.mju_mat2Quat(quat[i], m.reshape(9))
    baseline = np.empty(BASELINE_CONFIGS)
    start = time.perf_counter()
    for i in range(BASELINE_CONFIGS):
        data.qpos[:] = hand.qpos(palm_pos[i], quat[i], joints[i])
        mujoco.mj_kinematics(model, data)
        d, g = obj.sdf.query(data.site_xpos[sites])
        normal = data.site_xmat[sites].reshape(-1, 3, 3)[:, :, 2]
        towards = -np.where(d < 0, -1.0, 1.0)[:, None] * g
        baseline[i] = np.mean(1000.0 * np.abs(d) + 50.0 * (1.0 - np.sum(normal * towards, axis=1)))
    baseline_s = time.perf_counter() - start
    # Off the grid the batched path measures far contacts approximately; compare on the grid.
    on_grid = np.array([obj.sdf.in_grid(p).all() for p in
                        sampler.kin.frames(xpos[:BASELINE_CONFIGS], xmat[:BASELINE_CONFIGS],
                                           sampler.contact_body, sampler.contact_pos)])
    agree = float(np.max(np.abs(batched[:BASELINE_CONFIGS] - baseline)[on_grid])) if on_grid.any() else float("nan")
    return {"batched_per_s": CONFIGS / batched_s, "baseline_per_s": BASELINE_CONFIGS / baseline_s,
            "legality_per_s": CONFIGS / legal_s, "legal_share": float(legal.mean()),
            "max_difference": agree, "compared": int(on_grid.sum())}


def stage_run(obj, hand, out: Path, workers: int = 1) -> dict:
    start, cpu_start = time.perf_counter(), time.process_time()
    grasps = sample_grasps(obj, hand, out, SampleParams(), seed=0, workers=workers)
    seconds = time.perf_counter() - start
    summary = json.loads((out / "sample.json").read_text())
    # CPU seconds of this process and its workers (their reports for this call: start-up,
    # when this call started them, and abandoned chunks included): less inflated than wall
    # time when others share the cores.
    summary.update({"wall_s": seconds, "cpu_s": time.process_time() - cpu_start + summary["worker_cpu_s"],
                    "grasps_per_s": len(grasps) / seconds, "grasps_set": grasps,
                    "max_penetration_mm": float(grasps.scores["penetration_mm"].max())})
    return summary


def same_grasps(a, b) -> bool:
    """True when two GraspSets hold bitwise the same grasps."""
    return (all(np.array_equal(getattr(a, n), getattr(b, n)) for n in ("palm_pos", "palm_quat", "joints", "dofs"))
            and all(np.array_equal(a.scores[k], b.scores[k]) for k in a.scores))


def prepare(name: str, root: Path) -> PreparedObject:
    out = root / name
    prepare_object(bundled_mesh(name), name, out, PrepareParams())
    return PreparedObject.load(out)


def load_line(start_load: tuple[float, float, float]) -> str:
    """The machine's load average at the start and end: timings on a shared machine depend on it."""
    end = os.getloadavg()
    return (f"Load average (1/5/15 min) at the start: {start_load[0]:.1f}/{start_load[1]:.1f}/"
            f"{start_load[2]:.1f}, at the end: {end[0]:.1f}/{end[1]:.1f}/{end[2]:.1f} on "
            f"{os.cpu_count()} cores; above the core count every wall time here is inflated.\n\n")


STAGE_HEADER = ["hand", "workers", "worker", "|D|", "wall s", "CPU s", "start-up s", "grasps/s", "evals/s", "seeds",
                "candidates", "chunks", "abandoned", "rej. penetration", "rej. self-collision", "rej. < 3 contacts",
                "max penetration mm", "coverage 5 cm", "D as 1 worker"]


def worker_state(summary: dict) -> str:
    """How the run found its worker: started by it, or left running by an earlier run."""
    if summary["workers"] == 1:
        return "none"
    return "running" if summary["workers_reused"] else "started"


def stage_rows(obj, hand, root: Path) -> list[list]:
    """The whole stage with 1 and 2 workers back to back, and whether both gave the same D."""
    rows, first = [], None
    for workers in (1, 2):
        s = stage_run(obj, hand, root / f"sample_{obj.name}_{hand.name}_{workers}", workers)
        first = first or s["grasps_set"]
        rows.append([hand.name, workers, worker_state(s), s["grasps"], s["wall_s"], s["cpu_s"], s["worker_startup_s"],
                     s["grasps_per_s"], s["energy_evaluations"] / s["wall_s"], s["seeds"], s["candidates"],
                     s["chunks"], s["abandoned_chunks"], s["rejected_penetration"], s["rejected_self_collision"],
                     s["rejected_few_contacts"], s["max_penetration_mm"], s["coverage"],
                     "yes" if same_grasps(first, s["grasps_set"]) else "NO"])
        print(obj.name, hand.name, f"workers={workers}", s["grasps"],
              f"{s['wall_s']:.1f} s ({s['cpu_s']:.1f} s CPU, start-up {s['worker_startup_s']:.1f} s)", flush=True)
    return rows


def main() -> None:
    hands = sorted(bundled_hands())
    parser = argparse.ArgumentParser(description="Sampling speed (writes reports/benchmarks/sample.md).")
    parser.add_argument("--sweep", action="store_true",
                        help="also every bundled object x hand (reports/benchmarks/sample_sweep.md)")
    parser.add_argument("--object", default=None,
                        help=f"time the whole stage (1 and 2 workers) on this bundled object only; prints, "
                             f"writes no report (objects: {', '.join(bundled_objects())})")
    parser.add_argument("--hands", default=",".join(hands), help="comma-separated hands (with --object)")
    parser.add_argument("--workers", type=int, default=2, help="worker processes of the sweep's runs")
    args = parser.parse_args()
    start_load = os.getloadavg()
    if args.object is not None:
        with tempfile.TemporaryDirectory() as tmp:
            obj = prepare(args.object, Path(tmp))
            rows = [row for name in args.hands.split(",") for row in stage_rows(obj, load_hand(name), Path(tmp))]
        print(load_line(start_load) + markdown_table(STAGE_HEADER, rows))
        return
    sweep = args.sweep
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        obj = prepare(OBJECT, root)
        rate_rows, stage_table = [], []
        for name in hands:
            hand = load_hand(name)
            r = energy_rates(obj, hand)
            rate_rows.append([name, r["batched_per_s"], r["baseline_per_s"],
                              r["batched_per_s"] / r["baseline_per_s"], r["legality_per_s"],
                              r["max_difference"], r["compared"]])
            stage_table += stage_rows(obj, hand, root)
        body = (
            load_line(start_load) + f"Object: bundled `{OBJECT}`; default `SampleParams` (approach "
            f"points x 4 rolls x 4 distances in chunks of {SampleParams().chunk_points} points with "
            f"their own random streams, at least {SampleParams().n_approach_points} points, more "
            f"chunks until |D| >= {SampleParams().min_grasps}; {SampleParams().n_steps} annealing "
            f"steps per chain, each chain lists its best {SampleParams().keep_per_seed} + "
            f"{SampleParams().spare_per_seed} spare unique states). Goal: D of 2048 grasps in "
            "under 10 s per object and hand.\n\n"
            "## Contact-energy evaluations per second\n\n"
            f"Batched: {CONFIGS} configurations in one call (forward kinematics + energy). Baseline: "
            f"one configuration at a time, `mj_kinematics` + `ObjectSDF.query` ({BASELINE_CONFIGS} "
            "configurations). `max |diff|`: largest energy difference between the two on "
            "configurations whose contacts all lie on the SDF grid. Legality: the coarse "
            "penetration check of the same batch.\n\n"
            + markdown_table(["hand", "batched evals/s", "baseline evals/s", "speed-up",
                              "legality checks/s", "max |diff|", "compared"], rate_rows)
            + "\n\n## Whole stage (default parameters), 1 and 2 workers\n\n"
            "Each hand runs the stage with `workers=1` (this process alone) and `workers=2` (this "
            "process plus one worker process, forked where `pipeline.workers.worker_context` "
            "allows, else spawned; the chunks go to whoever is free) back to back. "
            "`worker`: `started` where the run started its worker (the first 2-worker run of this "
            "process: `wall s` includes the worker's start-up, and `start-up s` is the time from "
            "starting it until it had imported everything; this process samples meanwhile), "
            "`running` where it found the worker of an earlier run (as every stage call of a "
            "process after its first does; the worker only builds the call's sampler, on its "
            "first chunk). `CPU s`: this process plus its worker's report for the run (other "
            "engineers' jobs inflate wall time more than CPU time). `D as 1 worker`: bitwise the "
            "same grasps. "
            "`evals/s` counts the contact-energy evaluations of D's chunks over the run's wall "
            "time; `abandoned`: chunks stopped part-way because D stopped needing them (the "
            "other process completed D meanwhile; their work is in `CPU s` only); "
            "`candidates`: listed states that went through "
            "the checks (a palm found too deep before auto-close counts as a penetration "
            "rejection). `max penetration mm`: the deepest point the final check measured in D; "
            "the check proves every grasp's true depth within 2 mm (tests/test_sample.py audits "
            "a whole default D).\n\n"
            + markdown_table(STAGE_HEADER, stage_table)
        )
        print(write_report("sample", "Sample: grasps and energy evaluations per second", body))

        if sweep:
            rows = []
            for name in bundled_objects():
                sweep_obj = obj if name == OBJECT else prepare(name, root)
                for hand_name in hands:
                    # Once with a worker this run starts, once with it running (the next call's
                    # case): the same D.
                    release_workers()
                    cold = stage_run(sweep_obj, load_hand(hand_name), root / f"sweep_{name}_{hand_name}_cold",
                                     args.workers)
                    s = stage_run(sweep_obj, load_hand(hand_name), root / f"sweep_{name}_{hand_name}",
                                  args.workers)
                    rows.append([name, hand_name, s["grasps"], cold["wall_s"], s["wall_s"], s["cpu_s"],
                                 "yes" if same_grasps(cold["grasps_set"], s["grasps_set"]) else "NO", s["seeds"],
                                 s["chunks"], s["abandoned_chunks"], s["rejected_penetration"], s["rejected_few_contacts"],
                                 s["max_penetration_mm"], s["coverage"]])
                    print(name, hand_name, s["grasps"], f"{cold['wall_s']:.1f} s started, {s['wall_s']:.1f} s "
                          f"running ({s['cpu_s']:.1f} s CPU)", flush=True)
            wanted = SampleParams().min_grasps
            reached = sum(row[2] >= wanted for row in rows)
            fast_cold = sum(row[3] < 10.0 for row in rows)
            fast = sum(row[4] < 10.0 for row in rows)
            body = (load_line(start_load) + f"|D| >= {wanted} on {reached} of {len(rows)} object x hand; "
                    f"under 10 s (the goal) on {fast} of {len(rows)} with the worker running, and on "
                    f"{fast_cold} of {len(rows)} where the call started it.\n\n"
                    f"Every bundled object x hand, default `SampleParams`, seed 0, "
                    f"`workers={args.workers}`, twice: `wall s started`: the call starts its worker "
                    "(a process's first stage call; the wall time includes the worker's start-up); "
                    "`wall s running`: the worker of the call before is running (every later call "
                    "of the process; `CPU s` is this run's, this process and its worker). `same D`: "
                    "the two runs gave bitwise the same grasps. The stage rejects "
                    "grasps that may be deeper than 2 mm (the check proves the bound on the continuous surfaces: cells of "
                    "the hand geoms and of the object whose samples leave room for a deeper point are split and measured "
                    "again), self-colliding, or touching "
                    "the object (within 5 mm) with fewer than 3 links.\n\n"
                    + markdown_table(["object", "hand", "|D|", "wall s started", "wall s running", "CPU s",
                                      "same D", "seeds", "chunks", "abandoned",
                                      "rej. penetration", "rej. < 3 contacts",
                                      "max penetration mm", "coverage 5 cm"], rows))
            print(write_report("sample_sweep", "Sample: every bundled object and hand", body))


if __name__ == "__main__":
    main()
