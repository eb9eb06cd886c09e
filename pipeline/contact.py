"""The `contact` stage: a contact map on the object surface, from a spec, ContactDB or a demo grasp.

A contact map is N points sampled uniformly at random on the prepared surface, their outward
normals, a contact value in [0, 1] per point, and a label: +1 (attractive) where the value is
at least ``tau_t``, -1 (repulsive) elsewhere (ContactGrasp, Sec. III). Three sources fill the
values:

* ``spec``: a JSON file of regions (box, sphere, halfspace) in the prepared mesh frame; a point
  takes the largest value of the regions that contain it, 0 elsewhere.
* ``contactdb``: a ContactDB textured PLY whose first colour channel holds the contact per
  vertex; values are interpolated barycentrically at the points, optionally after ContactDB's
  sigmoid stretch. The PLY must lie in the prepared frame (shared coordinates).
* ``demo``: a grasp record of any hand; points within ``demo_distance_m`` of the hand's
  collision geometry are the attractive ones.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from pipeline.errors import ContactMapError, InputError, StageError, UnknownNameError
from pipeline.io import load_npz, read_json, save_npz, write_json
from pipeline.params.contact import ContactParams

log = logging.getLogger("contactgrasp.contact")

REGION_SHAPES = {"box": ("min", "max"), "sphere": ("center", "radius"), "halfspace": ("point", "normal")}
"""Region shapes of a spec file and the keys each needs (plus an optional "value")."""


@dataclass
class ContactMap:
    """Contact values on points of the object surface (object frame, metres).

    Attributes:
        points: (N, 3) surface points.
        normals: (N, 3) outward unit normals at the points.
        values: (N,) contact values in [0, 1].
        labels: (N,) int8, +1 attractive, -1 repulsive.
        intent: e.g. 'use' or 'handoff'.
        source: where the values came from, e.g. 'spec:/path/use.json'.
    """

    points: np.ndarray
    normals: np.ndarray
    values: np.ndarray
    labels: np.ndarray
    intent: str
    source: str

    @property
    def attractive(self) -> np.ndarray:
        """(N,) bool, label +1."""
        return self.labels > 0

    @property
    def repulsive(self) -> np.ndarray:
        """(N,) bool, label -1."""
        return self.labels < 0

    def save(self, path: Path) -> None:
        """Writes an npz (atomic; strings as 0-d unicode arrays, no pickle)."""
        save_npz(path, points=self.points, normals=self.normals, values=self.values,
                 labels=self.labels.astype(np.int8), intent=np.str_(self.intent), source=np.str_(self.source))

    @classmethod
    def load(cls, path: Path) -> "ContactMap":
        """Reads a map written by :meth:`save`; StageError naming the file if it cannot."""
        path = Path(path)
        try:
            data = load_npz(path)
            return cls(points=data["points"], normals=data["normals"], values=data["values"],
                       labels=data["labels"].astype(np.int8), intent=str(data["intent"]),
                       source=str(data["source"]))
        except FileNotFoundError:
            raise StageError(f"contact map {path} does not exist; run `contactgrasp contact` first") from None
        except (OSError, KeyError, ValueError) as error:
            raise StageError(f"contact map {path} is unreadable ({error}); run `contactgrasp contact` again") from None

    def summary(self) -> dict[str, Any]:
        """Counts and value statistics for contact_map.json."""
        return {"intent": self.intent, "source": self.source, "points": int(len(self.points)),
                "attractive": int(self.attractive.sum()), "repulsive": int(self.repulsive.sum()),
                "value_mean": float(self.values.mean()), "value_max": float(self.values.max())}


# --------------------------------------------------------------------------- surface sampling


def sample_surface(mesh: trimesh.Trimesh, count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``count`` points uniformly at random on the surface (by area) and their face normals."""
    rng = np.random.default_rng(seed)
    areas = np.asarray(mesh.area_faces)
    faces = rng.choice(len(areas), size=count, p=areas / areas.sum())
    r = rng.random((count, 2))
    flip = r.sum(axis=1) > 1
    r[flip] = 1 - r[flip]
    tri = np.asarray(mesh.triangles)[faces]
    points = tri[:, 0] + r[:, :1] * (tri[:, 1] - tri[:, 0]) + r[:, 1:] * (tri[:, 2] - tri[:, 0])
    return points, np.asarray(mesh.face_normals)[faces]


def surface_guard_points(mesh: trimesh.Trimesh, spacing_m: float, sharp_angle_deg: float,
                         seed: int = 0, edge_spacing_m: float | None = None,
                         crease_radius_m: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Points covering the object surface about ``spacing_m`` apart, its sharp edges first.

    Points that watch the surface for hand parts sinking into it: points along every edge
    whose faces meet at more than ``sharp_angle_deg`` (a rim, a corner: where a convex
    object first presses into a part), at most ``edge_spacing_m`` apart, then a dense random
    sample thinned to its first point in every cubic cell of edge ``spacing_m`` that holds
    no edge point. On the bundled mug at 3 mm: 7.3 k points, every surface
    point within 3.7 mm of one (p99 2.6 mm). Deterministic for a mesh and ``seed``.

    Args:
        mesh: the object surface, metres.
        spacing_m: cell edge of the thinning, metres (> 0).
        sharp_angle_deg: dihedral angle above which an edge is sampled, degrees.
        seed: seed of the random sample.
        edge_spacing_m: largest gap between the points along a sharp edge, metres
            (default ``spacing_m``).
        crease_radius_m: an edge below the angle is sampled too where the surface bends
            across it more tightly than this radius, metres: its dihedral angle times the
            radius exceeds the distance across it between its two faces' centres (a
            rounded corner cut into facets that each turn less than the angle), faces
            narrower than a quarter of the radius counted that wide. 0: the angle alone.

    Returns:
        points (P, 3) and their unit normals (P, 3) (an edge point: the mean of its two
        faces' normals).
    """
    surface, surface_normals = sample_surface(mesh, max(1, int(np.ceil(6.0 * mesh.area / spacing_m**2))), seed)
    angles = np.asarray(mesh.face_adjacency_angles)
    all_ends = np.asarray(mesh.vertices)[np.asarray(mesh.face_adjacency_edges)]
    sharp = angles > np.radians(sharp_angle_deg)
    if crease_radius_m > 0.0:
        # The faces' width across the edge: their centres' distance, less its part along
        # the edge (long thin faces along a crease have centres far apart along it).
        centres = np.asarray(mesh.triangles_center)[np.asarray(mesh.face_adjacency)]
        apart = centres[:, 0] - centres[:, 1]
        direction = all_ends[:, 1] - all_ends[:, 0]
        direction /= np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-12)
        across = np.linalg.norm(apart - np.einsum("ij,ij->i", apart, direction)[:, None] * direction, axis=1)
        # Slivers (faces a fraction of a millimetre wide) zig-zag by a few degrees on smooth
        # scans: a face counts at least a quarter of the crease radius wide.
        sharp |= angles * crease_radius_m > np.maximum(across, 0.25 * crease_radius_m)
    ends = all_ends[sharp]
    edge_spacing_m = spacing_m if edge_spacing_m is None else edge_spacing_m
    steps = np.maximum(1, np.ceil(np.linalg.norm(ends[:, 1] - ends[:, 0], axis=1) / edge_spacing_m)).astype(int)
    along = np.concatenate([np.arange(n + 1) / n for n in steps]) if len(steps) else np.zeros(0)
    start = np.repeat(ends[:, 0], steps + 1, axis=0)
    edge_points = start + along[:, None] * (np.repeat(ends[:, 1], steps + 1, axis=0) - start)
    pair_normals = np.asarray(mesh.face_normals)[np.asarray(mesh.face_adjacency)[sharp]].sum(axis=1)
    pair_normals /= np.maximum(np.linalg.norm(pair_normals, axis=1, keepdims=True), 1e-12)
    edge_normals = np.repeat(pair_normals, steps + 1, axis=0)
    # Edges meeting at a vertex list it twice: once is enough.
    _, once = np.unique(np.round(edge_points / (1e-6 * spacing_m)), axis=0, return_index=True)
    once = np.sort(once)
    edge_points, edge_normals = edge_points[once], edge_normals[once]
    # The random points keep one per cell, in cells that no edge point holds.
    cells = np.floor(np.concatenate([edge_points, surface]) / spacing_m).astype(np.int64)
    _, first, cell_of = np.unique(cells, axis=0, return_index=True, return_inverse=True)
    cell_of = cell_of.reshape(-1)
    held = np.zeros(len(first), dtype=bool)
    held[cell_of[:len(edge_points)]] = True
    keep = np.sort(first[~held])
    random_index = keep - len(edge_points)
    return (np.concatenate([edge_points, surface[random_index]]),
            np.concatenate([edge_normals, surface_normals[random_index]]))


def labels_from_values(values: np.ndarray, tau_t: float) -> np.ndarray:
    """+1 where value >= tau_t, else -1 (int8)."""
    return np.where(values >= tau_t, 1, -1).astype(np.int8)


# --------------------------------------------------------------------------- spec


def _vector(path: Path, where: str, value: Any, length: int = 3) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        array = np.zeros(0)
    if array.shape != (length,) or not np.isfinite(array).all():
        raise ContactMapError(f"spec {path}: {where} must be a list of {length} finite numbers, got {value!r}")
    return array


def read_spec(path: Path) -> dict[str, Any]:
    """Reads and validates a region spec; returns {'intent': str, 'regions': [checked dicts]}."""
    path = Path(path)
    spec = read_json(path, "spec file", ContactMapError)
    example = '{"intent": "use", "regions": [{"shape": "sphere", "center": [0, 0, 0.05], "radius": 0.02}]}'
    if not isinstance(spec, dict) or not isinstance(spec.get("regions"), list) or not spec["regions"]:
        raise ContactMapError(f"spec {path}: needs a non-empty list 'regions', e.g. {example}")
    if not isinstance(spec.get("intent"), str):
        raise ContactMapError(f"spec {path}: needs a string 'intent', e.g. {example}")
    regions = []
    for i, region in enumerate(spec["regions"]):
        where = f"regions[{i}]"
        if not isinstance(region, dict) or region.get("shape") not in REGION_SHAPES:
            shape = region.get("shape") if isinstance(region, dict) else region
            raise UnknownNameError(f"region shape at {where}", str(shape), REGION_SHAPES, where=str(path))
        shape = region["shape"]
        needed = REGION_SHAPES[shape]
        unknown = set(region) - {"shape", "value", *needed}
        missing = [k for k in needed if k not in region]
        if missing or unknown:
            problem = f"lacks {', '.join(missing)}" if missing else f"has unknown keys {', '.join(sorted(unknown))}"
            raise ContactMapError(f"spec {path}: {where} ({shape}) {problem}; a {shape} takes "
                                  f"{', '.join(needed)} and an optional value")
        value = region.get("value", 1.0)
        if not isinstance(value, (int, float)) or not 0.0 <= float(value) <= 1.0:
            raise ContactMapError(f"spec {path}: {where}.value must be a number in [0, 1], got {value!r}")
        checked = {"shape": shape, "value": float(value)}
        if shape == "box":
            checked["min"] = _vector(path, f"{where}.min", region["min"])
            checked["max"] = _vector(path, f"{where}.max", region["max"])
            if np.any(checked["min"] > checked["max"]):
                raise ContactMapError(f"spec {path}: {where} has min > max along some axis; swap them")
        elif shape == "sphere":
            checked["center"] = _vector(path, f"{where}.center", region["center"])
            radius = region["radius"]
            if not isinstance(radius, (int, float)) or not np.isfinite(radius) or radius <= 0:
                raise ContactMapError(f"spec {path}: {where}.radius must be a positive number (metres), got {radius!r}")
            checked["radius"] = float(radius)
        else:
            checked["point"] = _vector(path, f"{where}.point", region["point"])
            normal = _vector(path, f"{where}.normal", region["normal"])
            if np.linalg.norm(normal) < 1e-12:
                raise ContactMapError(f"spec {path}: {where}.normal must not be zero")
            checked["normal"] = normal / np.linalg.norm(normal)
        regions.append(checked)
    return {"intent": spec["intent"], "regions": regions}


def region_contains(region: dict[str, Any], points: np.ndarray) -> np.ndarray:
    """(N,) bool: which points a checked region holds (boundaries included).

    A halfspace holds the side its normal points to: {p : (p - point) . normal >= 0}.
    """
    if region["shape"] == "box":
        return np.all((points >= region["min"]) & (points <= region["max"]), axis=1)
    if region["shape"] == "sphere":
        return np.linalg.norm(points - region["center"], axis=1) <= region["radius"]
    return (points - region["point"]) @ region["normal"] >= 0


def spec_values(regions: list[dict[str, Any]], points: np.ndarray) -> np.ndarray:
    """(N,) the largest value of the regions holding each point, 0 where none does."""
    values = np.zeros(len(points))
    for region in regions:
        values = np.where(region_contains(region, points), np.maximum(values, region["value"]), values)
    return values


# --------------------------------------------------------------------------- ContactDB


def contactdb_sigmoid(values: np.ndarray, k: float, x0: float) -> np.ndarray:
    """ContactDB's stretch of raw thermal values: a sigmoid, rescaled so 0 -> 0 and 1 -> 1."""
    def s(x):
        return 1.0 / (1.0 + np.exp(-k * (x - x0)))

    return (s(values) - s(0.0)) / (s(1.0) - s(0.0))


def read_contactdb_ply(path: Path) -> tuple[trimesh.Trimesh, np.ndarray]:
    """A ContactDB textured mesh and its per-vertex contact (first colour channel, in [0, 1])."""
    path = Path(path)
    if not path.is_file():
        raise ContactMapError(f"ContactDB mesh {path} does not exist; give an <object>_textured.ply")
    try:
        mesh = trimesh.load(path, process=False, force="mesh")
    except Exception as error:  # trimesh raises many types for unreadable files
        raise ContactMapError(f"ContactDB mesh {path} cannot be read ({type(error).__name__}: {error})") from None
    colors = getattr(mesh.visual, "vertex_colors", None) if mesh.visual.kind == "vertex" else None
    if len(mesh.faces) == 0 or colors is None or len(colors) != len(mesh.vertices):
        raise ContactMapError(f"ContactDB mesh {path} has no per-vertex colours (or no faces); a ContactDB "
                              "<object>_textured.ply stores the contact in the vertices' first colour channel")
    return mesh, np.asarray(colors[:, 0], dtype=float) / 255.0


def contactdb_values(obj, path: Path, points: np.ndarray, params: ContactParams) -> np.ndarray:
    """Contact values at ``points`` from a ContactDB PLY registered by shared coordinates."""
    from pipeline.sdf import MeshDistance

    mesh, vertex_values = read_contactdb_ply(path)
    distance = MeshDistance(mesh)  # its answers name the PLY's own faces
    gap, closest, _, face = distance.query_with_faces(points)
    back = obj.sdf.signed_distance(np.asarray(mesh.vertices))
    mean_gap, mean_back = float(np.abs(gap).mean()), float(np.abs(back).mean())
    if max(mean_gap, mean_back) > params.registration_tolerance_m:
        raise ContactMapError(
            f"ContactDB mesh {path} does not overlap object '{obj.name}': the mean distance between the "
            f"surfaces is {max(mean_gap, mean_back) * 1e3:.1f} mm (> contact.registration_tolerance_m = "
            f"{params.registration_tolerance_m * 1e3:g} mm; PLY centre {np.round(mesh.bounds.mean(0), 3).tolist()}, "
            f"object centre {np.round(obj.mesh.bounds.mean(0), 3).tolist()}); prepare the object from the "
            "same mesh, or bring both into one frame with the same --scale")
    tri = np.asarray(mesh.vertices)[mesh.faces[face]]  # (N,3,3)
    bary = trimesh.triangles.points_to_barycentric(tri, closest)
    bary = np.clip(bary, 0, 1)
    bary /= bary.sum(axis=1, keepdims=True)
    values = np.einsum("nk,nk->n", bary, vertex_values[mesh.faces[face]])
    if params.contactdb_sigmoid:
        values = contactdb_sigmoid(values, params.contactdb_sigmoid_k, params.contactdb_sigmoid_x0)
    return np.clip(values, 0.0, 1.0)


# --------------------------------------------------------------------------- demo grasp


def demo_values(path: Path, points: np.ndarray, params: ContactParams) -> tuple[np.ndarray, str]:
    """1 at points within ``demo_distance_m`` of the demonstrating hand's collision geoms, else 0."""
    import mujoco

    from pipeline.geometry import nearest_part, update_kinematics
    from pipeline.grasps import read_grasp_json
    from pipeline.hands import load_hand, record_hand

    record = read_grasp_json(path)
    hand = load_hand(record_hand(record, path))
    joints = record["joints"]
    if not isinstance(joints, dict):
        raise InputError(f"grasp file {path}: 'joints' must map joint names to angles (radians)")
    missing = [n for n in hand.joint_names if n not in joints]
    unknown = sorted(set(joints) - set(hand.joint_names))
    if unknown:
        raise UnknownNameError(f"joint of hand '{hand.name}'", unknown[0], hand.joint_names, where=str(path))
    if missing:
        raise InputError(f"grasp file {path}: no angle for joint(s) {', '.join(missing)} of hand '{hand.name}'")
    palm = record["palm"]
    try:
        pos = _vector(path, "palm.pos", palm["pos"])
        quat = _vector(path, "palm.quat", palm["quat"], length=4)
    except (KeyError, TypeError):
        raise InputError(f"grasp file {path}: 'palm' needs 'pos' [x, y, z] and 'quat' [w, x, y, z]") from None
    data = mujoco.MjData(hand.model)
    data.qpos[:] = hand.qpos(pos, quat, np.array([float(joints[n]) for n in hand.joint_names]))
    update_kinematics(hand.model, data)
    dist = nearest_part(hand.model, data, np.asarray(hand.collision_geom_ids), points)[0]
    return (dist <= params.demo_distance_m).astype(float), hand.name


# --------------------------------------------------------------------------- the stage


def build_contact_map(obj, intent: str, out_dir: Path, params: ContactParams, seed: int,
                      spec: Path | None = None, contactdb: Path | None = None,
                      demo: Path | None = None) -> ContactMap:
    """Builds one contact map and writes contact_map.npz and contact_map.json into ``out_dir``.

    Args:
        obj: the ``PreparedObject``.
        intent: the intent this map stands for ('use', 'handoff', ...).
        out_dir: the stage folder.
        params: contact parameters (n_points, tau_t, ContactDB and demo options).
        seed: seed of the surface sampling.
        spec, contactdb, demo: exactly one source file.

    Raises:
        ContactMapError: a bad source file, or a map with no attractive or no repulsive point.
    """
    sources = {k: v for k, v in {"spec": spec, "contactdb": contactdb, "demo": demo}.items() if v is not None}
    if len(sources) != 1:
        raise InputError(f"contact map for '{obj.name}': give exactly one of --spec, --contactdb, --demo "
                         f"(got {', '.join(sources) or 'none'})")
    (kind, path), = sources.items()
    path = Path(path)
    if not intent or not isinstance(intent, str):
        raise InputError("contact map: --intent must be a non-empty name such as 'use' or 'handoff'")
    if params.n_points < 2:
        raise InputError(f"contact.n_points = {params.n_points}: need at least 2 points")
    points, normals = sample_surface(obj.mesh, params.n_points, seed)
    source = f"{kind}:{path}"
    if kind == "spec":
        parsed = read_spec(path)
        if parsed["intent"] != intent:
            raise ContactMapError(f"spec {path} is for intent '{parsed['intent']}', not '{intent}'; pass "
                                  f"--intent {parsed['intent']} or the spec written for '{intent}'")
        values = spec_values(parsed["regions"], points)
    elif kind == "contactdb":
        values = contactdb_values(obj, path, points, params)
    else:
        values, hand_name = demo_values(path, points, params)
        source = f"demo:{path} (hand {hand_name})"
    labels = labels_from_values(values, params.tau_t)
    where = f"contact map for '{obj.name}' / {intent} from {path}"
    if not (labels > 0).any():
        raise ContactMapError(f"{where} has no attractive point (largest value {values.max():.3g} < tau_t = "
                              f"{params.tau_t:g}; object bounds {np.round(obj.mesh.bounds, 3).tolist()} m): "
                              "the regions or contacts miss the surface")
    if (labels > 0).all():
        raise ContactMapError(f"{where} has only attractive points (every value >= tau_t = {params.tau_t:g}): "
                              "nothing is left to keep the hand away from; cover less of the surface")
    cmap = ContactMap(points=points, normals=normals, values=values, labels=labels, intent=intent, source=source)
    out_dir = Path(out_dir)
    cmap.save(out_dir / "contact_map.npz")
    write_json(out_dir / "contact_map.json", {**cmap.summary(), "tau_t": params.tau_t, "seed": seed,
                                              "object": obj.name})
    log.info("%s: %d attractive, %d repulsive", where, int(cmap.attractive.sum()), int(cmap.repulsive.sum()))
    return cmap
