"""Prepare time per bundled object, and signed-distance queries per second by method.

Run from the repository root: ``.venv/bin/python -m benchmarks.bench_prepare``.
Writes reports/benchmarks/prepare.md. Methods compared in the same run, on the same points:

* ``ObjectSDF`` (the choice): trilinear grid, exact within one cell of the surface and off the grid;
* ``ObjectSDF`` grid only (``exact_band_cells = 0``): trilinear everywhere inside the grid;
* ``MeshDistance``: the exact query (compiled: the nearest triangle of the mesh by a bounding-volume
  hierarchy; point-triangle distance, pseudo-normal sign), and as its baseline the numpy path's
  candidates (the triangles of the 8 nearest surface samples, from a KD-tree) through the same
  compiled triangle pass, on the whole point set and in calls of the optimizer's size;
* ``trimesh.proximity.signed_distance``: the baseline the issue names.
"""

from __future__ import annotations

import dataclasses
import logging
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh

from benchmarks.common import markdown_table, write_report
from pipeline.objects import PreparedObject, bundled_mesh, bundled_objects, prepare_object
from pipeline.params import PrepareParams
from pipeline.sdf import MeshDistance

SDF_OBJECTS = ["mug", "knife", "wine_glass"]
N_UNIFORM, N_NEAR, N_TRIMESH = 100_000, 100_000, 1_000


def rate(fn, points: np.ndarray) -> tuple[float, np.ndarray]:
    """Best of three of points/s, and the result."""
    best, out = np.inf, None
    for _ in range(3):
        start = time.perf_counter()
        out = fn(points)
        best = min(best, time.perf_counter() - start)
    return len(points) / best, np.asarray(out)


def prepare_times(root: Path) -> list[list[object]]:
    """Per bundled object: name, faces, CoACD parts, CoACD s, the rest s, total s, grid shape."""
    # An untimed prepare first: otherwise the first object's "rest" carries the compiled
    # kernels' compile (a fresh clone's numba cache is empty: bottle 5.5 instead of 2.1 s)
    # or their load from the cache.
    smallest = min(bundled_objects(), key=lambda name: bundled_mesh(name).stat().st_size)
    prepare_object(bundled_mesh(smallest), smallest, root / "warm_up", PrepareParams())
    rows = []
    for name in bundled_objects():
        start = time.perf_counter()
        prepare_object(bundled_mesh(name), name, root / name, PrepareParams())
        seconds = time.perf_counter() - start
        obj = PreparedObject.load(root / name)
        info = obj.info
        rows.append([name, info["faces"], info["coacd"]["parts"], info["coacd"]["seconds"],
                     seconds - info["coacd"]["seconds"], seconds, "x".join(map(str, info["sdf"]["shape"]))])
    return rows


def sdf_rows(root: Path) -> list[list[object]]:
    rows = []
    rng = np.random.default_rng(0)
    for name in SDF_OBJECTS:
        obj = PreparedObject.load(root / name)
        mesh = obj.mesh
        exact = MeshDistance(mesh)
        grid_only = dataclasses.replace(obj.sdf, exact_band_cells=0.0, _exact=obj.sdf.exact, _table=None)
        uniform = rng.uniform(mesh.bounds[0] - 0.04, mesh.bounds[1] + 0.04, size=(N_UNIFORM, 3))
        near = mesh.sample(N_NEAR, seed=1) + rng.normal(scale=0.003, size=(N_NEAR, 3))
        for label, points in [("uniform in bounds + 4 cm", uniform), ("within ~3 mm of surface", near)]:
            truth = exact.query(points)[0]
            methods = [
                ("ObjectSDF (grid + exact band)", obj.sdf.signed_distance, points),
                ("ObjectSDF grid only", grid_only.signed_distance, points),
                ("MeshDistance (exact)", lambda p: exact.query(p)[0], points),
                ("MeshDistance, KD-tree candidates (baseline)", lambda p: kd_candidates_query(exact, p), points),
                # trimesh refuses far points (MemoryError on candidate faces) and is slow: a subset.
                ("trimesh.proximity.signed_distance", lambda p: -trimesh.proximity.signed_distance(mesh, p),
                 points[np.argsort(np.abs(truth))[: N_TRIMESH]] if label.startswith("uniform") else points[:N_TRIMESH]),
            ]
            for method, fn, pts in methods:
                qps, out = rate(fn, pts)
                ref = exact.query(pts)[0]
                err = np.abs(out - ref)
                sign = int(np.sum((np.sign(out) != np.sign(ref)) & (np.abs(ref) > 1e-4)))
                rows.append([name, label, method, len(pts), qps, err.max() * 1e3, float(np.percentile(err, 99) * 1e3), sign])
    return rows


def kd_candidates_query(exact: MeshDistance, points: np.ndarray) -> np.ndarray:
    """Signed distances from the triangles of the nearest surface samples (the numpy path's
    candidates, found by the KD-tree), through the same triangle pass as the exact query."""
    return exact.query_with_faces(points, candidate_faces=exact.sample_candidates(points))[0]


def small_call_rows(root: Path, size: int = 45, calls: int = 400) -> list[list[object]]:
    """Microseconds per call of ``size`` points near the surface (the optimizer asks the
    exact query for a few dozen hand samples per configuration), both exact methods."""
    rows = []
    rng = np.random.default_rng(1)
    for name in SDF_OBJECTS:
        mesh = PreparedObject.load(root / name).mesh
        exact = MeshDistance(mesh)
        batches = [mesh.sample(size, seed=int(seed)) + rng.normal(scale=0.002, size=(size, 3))
                   for seed in rng.integers(0, 2**31, size=calls)]
        timings = []
        for fn in (lambda p: exact.query(p)[0], lambda p: kd_candidates_query(exact, p)):
            fn(batches[0])  # builds the hierarchy or the KD-tree, compiles
            best = np.inf
            for _ in range(3):
                start = time.perf_counter()
                for batch in batches:
                    fn(batch)
                best = min(best, time.perf_counter() - start)
            timings.append(1e6 * best / calls)
        rows.append([name, len(exact.faces), len(exact._samples), size, timings[0], timings[1],
                     timings[1] / timings[0]])
    return rows


def main() -> None:
    logging.getLogger("contactgrasp").setLevel(logging.ERROR)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        prep = prepare_times(root)
        sdf = sdf_rows(root)
        small = small_call_rows(root)
    total = sum(r[5] for r in prep)
    body = "\n\n".join([
        "## Prepare time per bundled object (default PrepareParams)",
        markdown_table(["object", "faces", "CoACD parts", "CoACD s", "rest s (checks, SDF, files)", "total s", "SDF grid"], prep),
        f"All {len(prep)} objects: {total:.1f} s.",
        "## Signed-distance queries",
        "Errors against the exact query (MeshDistance), in mm; sign flips counted where |d| > 0.1 mm. "
        f"trimesh runs on {N_TRIMESH} points (for the uniform set: the ones nearest the surface, "
        "since it raises MemoryError on far points).",
        markdown_table(["object", "points", "method", "n", "points/s", "max err mm", "p99 err mm", "sign flips"], sdf),
        "Calls of the optimizer's size (45 points within ~2 mm of the surface; best of 3 passes over 400 "
        "calls): the exact query against its baseline, the KD-tree candidates, in the same run.",
        markdown_table(["object", "triangles (both test these)", "KD-tree samples (5 mm split)", "points per call",
                        "exact us per call",
                        "KD-tree candidates us per call", "speed-up"], small),
        "## Choice",
        "ObjectSDF: a trilinear grid (<= 3 mm cells) answers most queries; points within one cell of "
        "the surface and off the grid go to the exact query. Grid only is fastest but flips the sign "
        "inside walls thinner than a cell (knife blade, glass) and errs by ~1 mm at the surface; the "
        "exact query alone is exact but several times slower away from the surface; trimesh is orders "
        "of magnitude slower and fails on points far from the mesh.",
    ])
    path = write_report("prepare", "prepare: time per object and signed-distance methods", body)
    print(path.read_text())


if __name__ == "__main__":
    main()
