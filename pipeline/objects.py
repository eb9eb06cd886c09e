"""The `prepare` stage: an object mesh becomes a checked surface, collision pieces, an MJCF and an SDF.

Steps, in order: load (any format trimesh reads; several bodies are merged with a warning),
check (empty, non-finite, implausible scale, degenerate or flat), simplify when there are
too many faces, repair when the surface is open (weld and split cracks, then close holes),
unite separate bodies into one solid, decompose into convex pieces with CoACD in
a child process (it may abort or run away; the convex hull stands in with a warning), then
write the prepare folder described in docs/CONTRACTS.md. Every check runs before anything is
written, and the files are written into a staging folder that is moved in only when complete,
so a refused mesh leaves nothing behind.
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from pipeline.errors import MeshError, InputError, StageError, UnknownNameError
from pipeline.io import write_json, write_text
from pipeline.params.prepare import PrepareParams
from pipeline.progress import progress_bar
from pipeline.sdf import ObjectSDF

log = logging.getLogger("contactgrasp.objects")

BUNDLED_DIR = Path(__file__).resolve().parent.parent / "objects"
"""The project's own objects: objects/<name>/mesh.obj, use.json, handoff.json."""
INTENTS = ("use", "handoff")
MESH_FORMATS = ("obj", "stl", "ply", "off", "glb", "gltf")

_NAME_PATTERN = re.compile(r"[A-Za-z0-9_.\-]+")
# Below this the surface is treated as having no thickness (paper-thin or flat), metres.
_MIN_THICKNESS_M = 1e-4
WELD_TOLERANCE_M = 1e-6
"""Vertices closer than this (1 um: far below any feature, far above float noise) are one."""


# --------------------------------------------------------------------------- names, bundled


def check_name(name: str) -> str:
    """Returns ``name`` if it can name an object folder, else raises InputError.

    Allowed: letters, digits, ``_``, ``-``, ``.``; not ``.`` or ``..`` (they are folders).
    """
    if not isinstance(name, str) or not _NAME_PATTERN.fullmatch(name) or name in (".", ".."):
        raise InputError(
            f"object name {name!r} is not usable as a folder name; use letters, digits, '_', '-' "
            "or '.' (not '.' or '..'), e.g. --name my_mug")
    return name


def bundled_objects() -> list[str]:
    """Names of the objects shipped in objects/, sorted."""
    if not BUNDLED_DIR.is_dir():
        return []
    return sorted(p.name for p in BUNDLED_DIR.iterdir() if (p / "mesh.obj").is_file())


def _bundled_dir(name: str) -> Path:
    check_name(name)
    names = bundled_objects()
    if name not in names:
        raise UnknownNameError("bundled object", name, names, where=str(BUNDLED_DIR))
    return BUNDLED_DIR / name


def bundled_mesh(name: str) -> Path:
    """Path of a bundled object's mesh (OBJ, metres)."""
    return _bundled_dir(name) / "mesh.obj"


def bundled_spec(name: str, intent: str) -> Path:
    """Path of a bundled object's contact spec for ``intent`` ('use' or 'handoff')."""
    folder = _bundled_dir(name)
    specs = sorted(p.stem for p in folder.glob("*.json"))
    if intent not in specs:
        raise UnknownNameError(f"intent of bundled object '{name}'", intent, specs, where=str(folder))
    return folder / f"{intent}.json"


# --------------------------------------------------------------------------- load and check


def load_mesh(path: Path, scale: float = 1.0) -> tuple[trimesh.Trimesh, list[str]]:
    """Reads a mesh file as one triangle mesh in metres, without checking it further.

    Args:
        path: OBJ, STL, PLY, OFF, GLB or GLTF file.
        scale: factor applied to every vertex (0.001 for a file in millimetres).

    Returns:
        The mesh and the warnings raised while reading it (several bodies merged).
    """
    path = Path(path)
    suffix = path.suffix.lower().lstrip(".")
    if not path.is_file():
        raise MeshError(f"mesh file {path} does not exist; give the path of an "
                        f"{'/'.join(MESH_FORMATS).upper()} file")
    if suffix not in MESH_FORMATS:
        raise MeshError(f"{path}: unsupported mesh format '.{suffix}'; convert it to one of "
                        f"{', '.join('.' + f for f in MESH_FORMATS)}")
    try:
        # process=False: merging and cleaning happen below, where each step can be reported.
        loaded = trimesh.load(path, process=False)
    except Exception as error:  # trimesh raises many types for unreadable files
        raise MeshError(f"{path}: cannot be read as .{suffix} ({type(error).__name__}: {error}); "
                        "check that the file is a valid mesh") from None
    warnings: list[str] = []
    if isinstance(loaded, trimesh.Scene):
        meshes = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
        if not meshes:
            raise MeshError(f"{path}: holds no triangle mesh (the file is empty or not a valid .{suffix}); "
                            "export the object's surface as triangles")
        if len(meshes) > 1:
            warnings.append(f"{path.name}: {len(meshes)} meshes in the file were merged into one object")
        mesh = trimesh.util.concatenate(meshes)
    elif isinstance(loaded, trimesh.Trimesh):
        mesh = loaded
    else:
        raise MeshError(f"{path}: is empty (it holds a {type(loaded).__name__}, not triangles); export "
                        "the object's surface as a triangle mesh")
    if len(mesh.faces) == 0 or len(mesh.vertices) == 0:
        raise MeshError(f"{path}: is empty (no triangles); export the object's surface as a triangle mesh")
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    bad = ~np.isfinite(vertices).all(axis=1)
    if bad.any():
        raise MeshError(f"{path}: {int(bad.sum())} of {len(vertices)} vertices are NaN or infinite; "
                        "repair or re-export the mesh")
    if not np.isfinite(scale) or scale <= 0:
        raise InputError(f"--scale {scale}: must be a positive number (0.001 turns millimetres into metres)")
    mesh = trimesh.Trimesh(vertices * scale, np.asarray(mesh.faces), process=False)
    return mesh, warnings


def _scale_hint(extent: float, params: PrepareParams) -> str:
    # The power of ten that brings the largest extent nearest to a hand-sized 10 cm.
    factor = 10.0 ** np.round(np.log10(0.1 / extent))
    scale = params.scale * factor
    return f"--scale {scale:g}"


def check_mesh(mesh: trimesh.Trimesh, path: Path, params: PrepareParams) -> tuple[trimesh.Trimesh, dict, list[str]]:
    """Checks, cleans, simplifies and repairs a mesh read by :func:`load_mesh`.

    Returns:
        The cleaned mesh, a dict of what was found (for info.json) and the warnings.

    Raises:
        MeshError: implausible scale, degenerate or flat surface, too many faces that
            cannot be simplified.
    """
    warnings: list[str] = []
    report: dict = {"faces_input": int(len(mesh.faces)), "vertices_input": int(len(mesh.vertices))}
    extent = float(mesh.extents.max())
    if extent > params.max_extent_m or extent < params.min_extent_m:
        size = "larger" if extent > params.max_extent_m else "smaller"
        limit = params.max_extent_m if extent > params.max_extent_m else params.min_extent_m
        raise MeshError(
            f"{path}: largest extent is {extent:.4g} m after --scale {params.scale:g}, {size} than "
            f"{limit:g} m, implausible for a hand-held object; if the file is not in metres, pass "
            f"{_scale_hint(extent, params)} (the power of ten that makes it about 10 cm across; "
            f"--scale 0.001 reads millimetres)")

    # Merge duplicated vertices (STL stores each triangle on its own), drop zero-area and
    # repeated triangles: these break edge connectivity, hence watertightness and the SDF sign.
    mesh.merge_vertices(digits_vertex=9)
    keep = mesh.nondegenerate_faces(height=1e-9) & mesh.unique_faces()
    mesh.update_faces(keep)
    mesh.remove_unreferenced_vertices()
    if len(mesh.faces) < 4:
        raise MeshError(f"{path}: is degenerate: {len(mesh.faces)} non-degenerate triangles remain after "
                        "removing zero-area and repeated ones; export a closed surface of the object")
    centred = mesh.vertices - mesh.vertices.mean(axis=0)
    principal = np.linalg.svd(centred, compute_uv=False)
    thickness = float(np.ptp(centred @ np.linalg.svd(centred, full_matrices=False)[2][-1]))
    if thickness < max(_MIN_THICKNESS_M, 1e-3 * extent) or principal[-1] <= 0:
        raise MeshError(f"{path}: is degenerate: it has zero volume (all vertices lie within "
                        f"{thickness * 1e3:.3g} mm of a plane); export the object as a closed solid")

    components = trimesh.graph.connected_components(
        mesh.face_adjacency, nodes=np.arange(len(mesh.faces)), engine="scipy")
    report["bodies"] = len(components)

    report["simplified"] = False
    if len(mesh.faces) > params.max_faces:
        mesh = _simplify(mesh, path, params)
        report["simplified"] = True
        warnings.append(f"{path.name}: simplified from {report['faces_input']} to {len(mesh.faces)} "
                        f"faces (prepare.max_faces = {params.max_faces})")

    report["watertight_input"] = bool(mesh.is_watertight)
    report["repaired"] = False
    report["boundary_vertices_welded"] = 0
    report["crack_edges_split"] = 0
    if not mesh.is_watertight:
        # Cracks first: a fan across a crack's loop would add a sheet where there is none.
        welded = weld_vertices(mesh, only=np.unique(_boundary_edges(mesh.faces, len(mesh.vertices))[0]))
        zipped = zip_cracks(mesh)
        holes = fill_holes(mesh)
        report["repaired"] = True
        report["boundary_vertices_welded"] = welded
        report["crack_edges_split"] = zipped
        trimesh.repair.fix_winding(mesh)
        crack_repairs = (([f"{welded} boundary vertices welded"] if welded else [])
                         + ([f"{zipped} edge(s) split at T-junctions"] if zipped else []))
        cracks = f"cracks: {', '.join(crack_repairs)}" if crack_repairs else ""
        if mesh.is_watertight:
            warnings.append(f"{path.name}: the surface was not watertight; {holes} hole(s) were closed"
                            + (f" ({cracks})" if cracks else ""))
        else:
            warnings.append(f"{path.name}: the surface is not watertight and could not be closed "
                            f"({holes} hole(s) filled{'; ' + cracks if cracks else ''}); continuing: the SDF "
                            "sign near the openings and the volume (taken from the convex pieces) are approximate")
    if mesh.is_watertight and mesh.volume < 0:
        mesh.invert()  # inside-out winding: normals must point outward for the SDF sign
    report["bodies_united"] = False
    if len(components) > 1:
        united = unite_bodies(mesh) if mesh.is_watertight else None
        if united is None:
            warnings.append(f"{path.name}: the surface has {len(components)} separate bodies; they are "
                            "prepared together as one object (not united: where they overlap, the SDF "
                            "sign is approximate)")
        else:
            overlap = float(mesh.volume - united.volume)
            mesh = united
            report["bodies_united"] = True
            warnings.append(f"{path.name}: the surface has {len(components)} separate bodies; they were "
                            f"united into one solid (they overlapped by {overlap * 1e6:.3g} cm^3)")
    report["watertight"] = bool(mesh.is_watertight)
    if mesh.is_watertight and abs(mesh.volume) < 1e-9:
        raise MeshError(f"{path}: is degenerate: its enclosed volume is {mesh.volume:.3g} m^3; export "
                        "the object as a closed solid")
    return mesh, report, warnings


def _simplify(mesh: trimesh.Trimesh, path: Path, params: PrepareParams) -> trimesh.Trimesh:
    """Decimates a watertight mesh below ``params.max_faces`` with manifold3d, or refuses."""
    import manifold3d

    refuse = (f"{path}: has {len(mesh.faces)} faces, more than prepare.max_faces = {params.max_faces}")
    if not mesh.is_watertight:
        raise MeshError(f"{refuse}, and it is not watertight, so it cannot be simplified here; decimate "
                        "it first (e.g. MeshLab's quadric edge collapse) or raise prepare.max_faces")
    solid = manifold3d.Manifold(manifold3d.Mesh(
        vert_properties=np.asarray(mesh.vertices, dtype=np.float32),
        tri_verts=np.asarray(mesh.faces, dtype=np.uint32)))
    if solid.status() != manifold3d.Error.NoError:
        raise MeshError(f"{refuse}, and manifold3d rejects it ({solid.status()}); decimate it first "
                        "or raise prepare.max_faces")
    # Grow the allowed surface deviation until the face count fits (at most ~3 % of the size).
    tolerance = 1e-4 * float(mesh.extents.max())
    while tolerance < 0.03 * float(mesh.extents.max()):
        simple = solid.simplify(tolerance).to_mesh()
        if len(simple.tri_verts) <= params.max_faces:
            return trimesh.Trimesh(np.asarray(simple.vert_properties[:, :3], dtype=np.float64),
                                   np.asarray(simple.tri_verts, dtype=np.int64), process=True)
        tolerance *= 2
    raise MeshError(f"{refuse}, and simplifying within 3 % of its size left {len(simple.tri_verts)}; "
                    "decimate it first or raise prepare.max_faces")


def unite_bodies(mesh: trimesh.Trimesh) -> trimesh.Trimesh | None:
    """The boolean union (manifold3d, double precision) of a watertight surface's bodies, or
    None where manifold3d rejects one of them.

    Bodies that overlap (ContactDB's toothpaste cap sits 0.4 cm^3 inside its tube) leave
    surfaces inside the solid: the nearest of them gives a point inside one body and near
    another the outside sign (up to 3 mm on the stapler). Their union has none.
    """
    import manifold3d

    components = trimesh.graph.connected_components(
        mesh.face_adjacency, nodes=np.arange(len(mesh.faces)), engine="scipy")
    union = None
    for faces in components:
        body = mesh.submesh([faces], append=True)
        solid = manifold3d.Manifold(manifold3d.Mesh64(
            vert_properties=np.asarray(body.vertices, dtype=np.float64),
            tri_verts=np.asarray(body.faces, dtype=np.uint32)))
        if solid.status() != manifold3d.Error.NoError:
            return None
        union = solid if union is None else union + solid
    united = union.to_mesh64()
    # Not processed: trimesh's merge would fuse the union's vertices a few nanometres apart
    # where the bodies cross, and open the stapler's surface again.
    return trimesh.Trimesh(np.asarray(united.vert_properties[:, :3], dtype=np.float64),
                           np.asarray(united.tri_verts, dtype=np.int64), process=False)


def _boundary_edges(faces: np.ndarray, n_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """The directed edges (B, 2) whose reverse is missing, and the face (B,) of each."""
    directed = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2).astype(np.int64)
    keys = directed[:, 0] * n_vertices + directed[:, 1]
    reverse = directed[:, 1] * n_vertices + directed[:, 0]
    open_edge = ~np.isin(reverse, keys)
    return directed[open_edge], np.flatnonzero(open_edge) // 3


def weld_vertices(mesh: trimesh.Trimesh, tolerance_m: float = WELD_TOLERANCE_M,
                  only: np.ndarray | None = None) -> int:
    """Joins vertices closer than ``tolerance_m`` into one (the lowest index) and drops the
    faces that collapses; returns the vertices removed. Works in place.

    The exact merge (equal to 1e-9 m) leaves vertices a few nanometres apart: the two sides
    of ContactDB's bowl's seam are 11 nm apart in places. Only boundary vertices are welded
    by ``prepare`` (``only``): closed bodies that touch at coincident corners (the stapler's)
    stay apart, and their union joins them.

    Args:
        mesh: the surface.
        tolerance_m: vertices this close are one, metres.
        only: (K,) the vertex indices that may be welded; all where None.
    """
    from scipy.cluster.hierarchy import DisjointSet
    from scipy.spatial import cKDTree

    candidates = np.arange(len(mesh.vertices)) if only is None else np.asarray(only, dtype=np.int64)
    pairs = candidates[cKDTree(mesh.vertices[candidates]).query_pairs(tolerance_m, output_type="ndarray")] \
        if len(candidates) > 1 else np.zeros((0, 2), dtype=np.int64)
    if len(pairs) == 0:
        return 0
    groups = DisjointSet(range(len(mesh.vertices)))
    for i, j in pairs:
        groups.merge(int(i), int(j))
    target = np.arange(len(mesh.vertices))
    for group in groups.subsets():
        if len(group) > 1:
            target[sorted(group)] = min(group)
    faces = target[mesh.faces]
    kept = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 2] != faces[:, 0])
    removed = int(np.count_nonzero(target != np.arange(len(target))))
    mesh.faces = faces[kept]
    mesh.remove_unreferenced_vertices()
    return removed


def zip_cracks(mesh: trimesh.Trimesh, tolerance_m: float = WELD_TOLERANCE_M, max_passes: int = 16) -> int:
    """Closes T-junction cracks, where two pieces of a surface meet along a curve without
    sharing its vertices: splits every boundary edge at the boundary vertices that lie on its
    interior, so that the two sides share vertices and edges; returns the edges split.

    A crack's boundary loops enclose no area, so a fan or any other patch across them adds a
    sheet where there is none (ContactDB's bowl is two halves whose seam is such a crack;
    its fans reached into its cavity and gave points up to 63 mm from its surface the
    inside sign). Works in place; each split face keeps its winding. A split that would give
    an edge a third face is not a crack's and is left out.

    Args:
        mesh: the surface, its vertices welded (:func:`weld_vertices`).
        tolerance_m: a vertex this close to an edge's interior lies on it, metres.
        max_passes: a face is split along one edge per pass.
    """
    split = 0
    for _ in range(max_passes):
        vertices, faces = mesh.vertices, mesh.faces
        edges, edge_faces = _boundary_edges(faces, len(vertices))
        if len(edges) == 0:
            break
        candidates = np.unique(edges)
        start, end = vertices[edges[:, 0]], vertices[edges[:, 1]]
        along = end - start
        length2 = np.einsum("ij,ij->i", along, along)
        n = len(vertices)
        existing = set((faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2) @ np.array([n, 1])).tolist())
        replaced: dict[int, list[list[int]]] = {}
        for e in np.argsort(-length2):
            face = int(edge_faces[e])
            if face in replaced or length2[e] <= (2 * tolerance_m) ** 2:
                continue
            offset = vertices[candidates] - start[e]
            t = offset @ along[e] / length2[e]
            gap = np.linalg.norm(offset - t[:, None] * along[e], axis=1)
            inner = tolerance_m / np.sqrt(length2[e])
            on = (gap <= tolerance_m) & (t > inner) & (t < 1.0 - inner)
            if not on.any():
                continue
            a, b = int(edges[e, 0]), int(edges[e, 1])
            row = faces[face].tolist()
            c = row[(row.index(b) + 1) % 3]  # the face is (a, b, c) up to rotation
            chain = [a, *candidates[on][np.argsort(t[on])].tolist(), b]
            # The new directed edges: along the old edge, and to and from c.
            added = ([u * n + v for u, v in zip(chain[:-1], chain[1:])]
                     + [v * n + c for v in chain[1:-1]] + [c * n + v for v in chain[1:-1]])
            if any(key in existing for key in added):
                continue  # it would give an edge a third face: not a crack
            existing.update(added)
            replaced[face] = [[u, v, c] for u, v in zip(chain[:-1], chain[1:])]
            split += 1
        if not replaced:
            break
        keep = np.ones(len(faces), dtype=bool)
        keep[list(replaced)] = False
        mesh.faces = np.vstack([faces[keep], *[np.array(new, dtype=np.int64) for new in replaced.values()]])
    return split


def boundary_loops(faces: np.ndarray, n_vertices: int) -> list[list[int]]:
    """The simple closed loops of a consistently wound surface's boundary, each in the
    direction of its boundary edges.

    Boundary edges are the directed edges whose reverse is missing. Where two holes meet at
    one vertex (a pinch: two outgoing boundary edges there, as in three of the ContactDB
    meshes), following the edges from it is ambiguous; the walk then closes a loop whenever
    it comes back to a vertex already on its path, so every loop it returns is simple and
    every boundary edge lies on exactly one. Edges left on an open chain (an in-degree and
    out-degree that differ: an inconsistently wound surface) are in no loop.

    Args:
        faces: (F, 3) triangle vertex indices.
        n_vertices: the number of vertices the indices refer to.

    Returns:
        The loops, each a list of vertex indices (at least 3).
    """
    outgoing: dict[int, list[int]] = {}
    for u, v in _boundary_edges(faces, n_vertices)[0].tolist():
        outgoing.setdefault(u, []).append(v)
    loops = []
    while outgoing:
        path = [next(iter(outgoing))]
        position = {path[0]: 0}
        while path[-1] in outgoing:
            vertex = path[-1]
            following = outgoing[vertex].pop()
            if not outgoing[vertex]:
                del outgoing[vertex]
            if following in position:
                # Back on the path: the part from there is a simple loop; go on from there.
                first = position[following]
                loops.append(path[first:])
                for dropped in path[first + 1:]:
                    del position[dropped]
                del path[first + 1:]
            else:
                position[following] = len(path)
                path.append(following)
    return [loop for loop in loops if len(loop) >= 3]


def fill_holes(mesh: trimesh.Trimesh) -> int:
    """Closes each boundary loop (:func:`boundary_loops`) with a fan around its centroid;
    returns the loops closed.

    Works in place. The fan runs against the loop's direction so the new triangles keep the
    surface's winding. Holes that meet at a pinch vertex are closed as separate loops (before,
    they were left open: ContactDB's stapler and toothpaste prepared open). A crack's loops
    enclose no area and must be closed by :func:`zip_cracks` first.
    """
    n = len(mesh.vertices)
    new_vertices, new_faces = [], []
    for loop in boundary_loops(mesh.faces, n):
        centre_index = n + len(new_vertices)
        new_vertices.append(mesh.vertices[loop].mean(axis=0))
        ring = np.array(loop)
        new_faces.append(np.column_stack([np.roll(ring, -1), ring, np.full(len(ring), centre_index)]))
    if not new_faces:
        return 0
    vertices = np.vstack([mesh.vertices, np.array(new_vertices)])
    faces = np.vstack([mesh.faces, *new_faces])
    mesh.vertices = vertices
    mesh.faces = faces
    return len(new_faces)


# --------------------------------------------------------------------------- CoACD


def _coacd_child(in_path: str, out_path: str, options: dict, parent_pid: int) -> None:
    """Runs CoACD on the mesh in ``in_path`` (npz) and saves its pieces to ``out_path``,
    ending with its parent ``parent_pid`` (a stopped batch's worker, a killed CLI) instead
    of running on as an orphan."""
    from pipeline.workers import end_with_parent

    end_with_parent(parent_pid)
    import coacd

    coacd.set_log_level("error")
    data = np.load(in_path)
    parts = coacd.run_coacd(coacd.Mesh(data["vertices"], data["faces"]), **options)
    arrays = {}
    for i, (vertices, faces) in enumerate(parts):
        arrays[f"v{i}"] = np.asarray(vertices, dtype=np.float64)
        arrays[f"f{i}"] = np.asarray(faces, dtype=np.int64)
    np.savez(out_path, **arrays)


def convex_decomposition(mesh: trimesh.Trimesh, params: PrepareParams,
                         work_dir: Path | None = None) -> tuple[list[trimesh.Trimesh], dict, list[str]]:
    """Convex pieces of ``mesh`` from CoACD in a child process, or its convex hull.

    Args:
        mesh: the checked surface.
        params: the CoACD settings and timeout.
        work_dir: where the child's input and output live while it runs (a folder of the
            system's temporary directory if None). ``prepare_object`` passes its output
            folder where it exists, as the stage engine's temporary folder does: a prepare
            stopped by a signal leaves them there, for the engine's next run to clear,
            instead of in the system's temporary directory.

    Returns:
        The pieces (each a convex hull), a status dict for info.json (status 'ok',
        'timeout', 'failed'; parts; seconds) and warnings.
    """
    # CoACD's voxel remeshing ("preprocess") stays off: measured 50-120 s on small open meshes
    # against 2 s without, and it inflates thin walls; the mesh was already closed where it could be.
    options = dict(threshold=params.coacd_threshold, max_convex_hull=params.coacd_max_parts,
                   preprocess_mode="off",
                   preprocess_resolution=params.coacd_preprocess_resolution,
                   resolution=params.coacd_resolution, mcts_iterations=params.coacd_mcts_iterations,
                   mcts_nodes=params.coacd_mcts_nodes, mcts_max_depth=params.coacd_mcts_max_depth,
                   seed=params.coacd_seed)
    started = time.perf_counter()
    status, message, parts = "ok", "", []
    with tempfile.TemporaryDirectory(prefix="contactgrasp-coacd-", dir=work_dir) as tmp:
        in_path, out_path = os.path.join(tmp, "in.npz"), os.path.join(tmp, "out.npz")
        np.savez(in_path, vertices=np.asarray(mesh.vertices), faces=np.asarray(mesh.faces))
        # A fresh interpreter, not a fork: CoACD may abort() or hang, and a fork would copy the
        # parent's threads (BLAS, ray) half-way; this also works from any __main__.
        code = ("import json, sys; from pipeline.objects import _coacd_child; "
                "_coacd_child(sys.argv[1], sys.argv[2], json.loads(sys.argv[3]), int(sys.argv[4]))")
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(
            [str(Path(__file__).resolve().parent.parent), os.environ.get("PYTHONPATH", "")]))
        try:
            command = [sys.executable, "-c", code, in_path, out_path, json.dumps(options), str(os.getpid())]
            child = subprocess.run(command, env=env, capture_output=True, text=True,
                                   timeout=params.coacd_timeout_s)
            exitcode, stderr = child.returncode, child.stderr.strip().splitlines()
        except subprocess.TimeoutExpired:
            exitcode, stderr = None, []
        if exitcode is None:
            status, message = "timeout", f"CoACD ran past prepare.coacd_timeout_s = {params.coacd_timeout_s:g} s"
        elif exitcode != 0 or not os.path.exists(out_path):
            last = f" ({stderr[-1]})" if stderr else ""
            status, message = "failed", f"CoACD's process ended with exit code {exitcode}{last}"
        else:
            with np.load(out_path) as data:
                count = len(data.files) // 2
                for i in range(count):
                    piece = trimesh.convex.convex_hull(data[f"v{i}"])
                    if piece.volume > 1e-12:
                        parts.append(piece)
            if not parts:
                status, message = "failed", "CoACD returned no piece with volume"
    warnings = []
    if status != "ok":
        parts = [mesh.convex_hull]
        warnings.append(f"{message}; the convex hull is used as the only collision piece")
    info = {"status": status, "parts": len(parts), "seconds": round(time.perf_counter() - started, 3),
            "message": message, "options": options}
    return parts, info, warnings


# --------------------------------------------------------------------------- MJCF


def mass_properties(mesh: trimesh.Trimesh, parts: list[trimesh.Trimesh], density: float) -> dict:
    """Volume, mass, centre of mass and inertia (about the centre of mass, object frame).

    The closed surface gives them exactly; an open one falls back to the union of the convex
    pieces (their overlaps are small, so the error is small).
    """
    if mesh.is_watertight:
        body, source = mesh.copy(), "mesh"
    else:
        body, source = trimesh.util.concatenate(parts), "convex pieces"
    body.density = density
    props = body.mass_properties
    return {"volume_m3": float(props["volume"]), "volume_source": source, "density": float(density),
            "mass_kg": float(props["mass"]), "com_m": np.asarray(props["center_mass"]).tolist(),
            "inertia_kg_m2": np.asarray(props["inertia"]).tolist()}


def object_mjcf(name: str, n_parts: int, mass: dict, friction: tuple[float, float, float]) -> str:
    """The object's MJCF text: body 'object' with a free joint, visual and collision geoms."""
    inertia = np.asarray(mass["inertia_kg_m2"])
    full = " ".join(f"{v:.9g}" for v in inertia[[0, 1, 2, 0, 0, 1], [0, 1, 2, 1, 2, 2]])
    com = " ".join(f"{v:.9g}" for v in mass["com_m"])
    fr = " ".join(f"{v:g}" for v in friction)
    assets = ['    <mesh name="visual" file="mesh.obj" inertia="shell"/>']
    geoms = ['      <geom name="visual" class="visual" mesh="visual"/>']
    for i in range(n_parts):
        assets.append(f'    <mesh name="part_{i:03d}" file="parts/part_{i:03d}.obj"/>')
        geoms.append(f'      <geom name="collision_{i:03d}" class="collision" mesh="part_{i:03d}"/>')
    return "\n".join([
        f'<mujoco model="{name}">',
        '  <compiler angle="radian"/>',
        "  <default>",
        '    <default class="visual">',
        '      <geom type="mesh" group="2" contype="0" conaffinity="0" density="0" rgba="0.8 0.7 0.55 1"/>',
        "    </default>",
        '    <default class="collision">',
        f'      <geom type="mesh" group="3" density="0" friction="{fr}" rgba="0.4 0.6 0.8 0.5"/>',
        "    </default>",
        "  </default>",
        "  <asset>", *assets, "  </asset>",
        "  <worldbody>",
        '    <body name="object">',
        '      <freejoint name="object_free"/>',
        f'      <inertial pos="{com}" mass="{mass["mass_kg"]:.9g}" fullinertia="{full}"/>',
        *geoms,
        "    </body>",
        "  </worldbody>",
        "</mujoco>",
        "",
    ])


# --------------------------------------------------------------------------- the stage


def prepare_object(mesh_path: Path, name: str, out_dir: Path, params: PrepareParams) -> None:
    """Writes the prepare folder of one object: mesh.obj, parts/, object.xml, sdf.npz, info.json.

    The prepared frame is the input mesh's own frame times ``params.scale``.

    Raises:
        MeshError: the mesh is refused; nothing is written to ``out_dir``.
    """
    check_name(name)
    mesh_path = Path(mesh_path)
    out_dir = Path(out_dir)
    started = time.perf_counter()
    with progress_bar(f"prepare {name}: check, CoACD, SDF", 3) as bar:
        mesh, warnings = load_mesh(mesh_path, params.scale)
        mesh, report, more = check_mesh(mesh, mesh_path, params)
        warnings += more
        for text in warnings:
            log.warning(text)
        bar.advance()
        # Not made early: a refused or failed prepare writes no folder.
        parts, coacd_info, more = convex_decomposition(mesh, params,
                                                       work_dir=out_dir if out_dir.is_dir() else None)
        for text in more:
            log.warning(text)
        warnings += more
        mass = mass_properties(mesh, parts, params.density)
        bar.advance()
        sdf = ObjectSDF.build(mesh, params.sdf_resolution, params.sdf_padding_m, params.sdf_max_spacing_m)
        bar.advance()

    info = {
        "name": name, "source": str(mesh_path), "scale": params.scale,
        "vertices": int(len(mesh.vertices)), "faces": int(len(mesh.faces)), **report,
        **mass, "extents_m": mesh.extents.tolist(), "bounds_m": mesh.bounds.tolist(),
        "coacd": coacd_info, "sdf": {"shape": list(sdf.shape), "spacing_m": sdf.spacing},
        "warnings": warnings, "seconds": None,
    }
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.staging-", dir=out_dir.parent))
    try:
        # Every digit: the SDF grid was built from this mesh, and a sliver's sign (sdf.py,
        # SLIVER_HEIGHT_M) can turn on the 5 nm that trimesh's default 8 decimals round away.
        mesh.export(staging / "mesh.obj", include_normals=False, include_texture=False, digits=18)
        (staging / "parts").mkdir()
        for i, part in enumerate(parts):
            part.export(staging / "parts" / f"part_{i:03d}.obj", include_normals=False, include_texture=False)
        write_text(staging / "object.xml", object_mjcf(name, len(parts), mass, params.friction))
        sdf.save(staging / "sdf.npz")
        info["seconds"] = round(time.perf_counter() - started, 3)
        write_json(staging / "info.json", info)
        out_dir.mkdir(parents=True, exist_ok=True)
        for entry in staging.iterdir():
            target = out_dir / entry.name
            if target.is_dir():
                shutil.rmtree(target)
            os.replace(entry, target)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


@dataclass
class PreparedObject:
    """What `prepare` wrote, loaded back.

    Attributes:
        name: the object name.
        path: the prepare folder.
        mesh: the checked surface (metres, object frame).
        parts: convex collision pieces.
        mjcf_path: object.xml (body 'object' with free joint 'object_free').
        info: info.json as a dict.
        sdf: signed distance to ``mesh``.
    """

    name: str
    path: Path
    mesh: trimesh.Trimesh
    parts: list[trimesh.Trimesh]
    mjcf_path: Path
    info: dict
    sdf: ObjectSDF = field(repr=False)

    @classmethod
    def load(cls, prepare_dir: Path) -> "PreparedObject":
        """Reads a prepare folder; raises StageError naming what is missing."""
        prepare_dir = Path(prepare_dir)
        required = ["mesh.obj", "object.xml", "sdf.npz", "info.json"]
        missing = [f for f in required if not (prepare_dir / f).is_file()]
        if missing:
            raise StageError(f"{prepare_dir}: not a prepare folder (missing {', '.join(missing)}); "
                             "run `contactgrasp prepare` for this object first")
        info = json.loads((prepare_dir / "info.json").read_text())
        mesh = trimesh.load(prepare_dir / "mesh.obj", force="mesh", process=False)
        part_files = sorted((prepare_dir / "parts").glob("part_*.obj"))
        parts = [trimesh.load(p, force="mesh", process=False) for p in part_files]
        sdf = ObjectSDF.load(prepare_dir / "sdf.npz", mesh)
        return cls(name=info["name"], path=prepare_dir, mesh=mesh, parts=parts,
                   mjcf_path=prepare_dir / "object.xml", info=info, sdf=sdf)

    def spec(self):
        """A fresh ``mujoco.MjSpec`` of object.xml with the mesh data inlined.

        Inlined vertices make the spec independent of its folder, so it can be attached
        into any scene (``frame.attach_body(obj.spec().body('object'), 'obj/', '')``).
        """
        import mujoco

        spec = mujoco.MjSpec.from_file(str(self.mjcf_path))
        for mesh in spec.meshes:
            surface = self.mesh if mesh.name == "visual" else self.parts[int(mesh.name.split("_")[1])]
            mesh.file = ""
            mesh.uservert = np.asarray(surface.vertices, dtype=np.float32).reshape(-1).tolist()
            mesh.userface = np.asarray(surface.faces, dtype=np.int32).reshape(-1).tolist()
        return spec
