"""Contact maps from region specs, ContactDB PLYs and demonstration grasps."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import mujoco
import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from shared_data import CONTACTDB_MESHES

from pipeline.contact import (
    ContactMap, build_contact_map, contactdb_sigmoid, read_contactdb_ply, read_spec, sample_surface,
    spec_values, surface_guard_points)
from pipeline.errors import ContactMapError, InputError, UnknownNameError
from pipeline.objects import PreparedObject, bundled_mesh, bundled_objects, bundled_spec, prepare_object
from pipeline.params import ContactParams, OptimizeParams, PrepareParams

FAST = PrepareParams(coacd_max_parts=2, sdf_resolution=32)
BOX = (0.08, 0.06, 0.04)
PARAMS = ContactParams(n_points=1024)


@pytest.fixture(scope="module")
def box_obj(tmp_path_factory) -> PreparedObject:
    root = tmp_path_factory.mktemp("box")
    mesh = trimesh.creation.box(BOX)
    mesh.export(root / "box.obj")
    prepare_object(root / "box.obj", "box", root / "prepare", FAST)
    return PreparedObject.load(root / "prepare")


def write_spec(path: Path, intent: str, regions: list) -> Path:
    path.write_text(json.dumps({"intent": intent, "regions": regions}))
    return path


def assert_empty(folder: Path) -> None:
    assert not folder.exists() or not any(folder.iterdir()), f"{folder} is not empty"


# --------------------------------------------------------------------------- spec


def test_spec_takes_the_largest_containing_value_and_labels_by_tau(tmp_path, box_obj):
    regions = [
        {"shape": "halfspace", "point": [0, 0, 0.0], "normal": [0, 0, 1], "value": 0.2},  # top half
        {"shape": "box", "min": [0.0, -1, -1], "max": [1, 1, 1], "value": 0.5},           # +x half
        {"shape": "sphere", "center": [0.04, 0.0, 0.0], "radius": 0.025},                  # value 1 by default
    ]
    spec = write_spec(tmp_path / "use.json", "use", regions)
    cmap = build_contact_map(box_obj, "use", tmp_path / "out", PARAMS, seed=0, spec=spec)
    p = cmap.points
    in_sphere = np.linalg.norm(p - [0.04, 0, 0], axis=1) <= 0.025
    expected = np.where(in_sphere, 1.0, np.where(p[:, 0] >= 0, 0.5, np.where(p[:, 2] >= 0, 0.2, 0.0)))
    assert np.array_equal(cmap.values, expected)
    assert np.array_equal(cmap.labels, np.where(expected >= PARAMS.tau_t, 1, -1))
    assert (cmap.values == 0.2).any() and np.all(cmap.labels[cmap.values == 0.2] == -1)  # below tau_t
    assert cmap.intent == "use" and cmap.source.startswith("spec:")
    summary = json.loads((tmp_path / "out" / "contact_map.json").read_text())
    assert summary["attractive"] == int(cmap.attractive.sum()) and summary["points"] == 1024


def test_points_are_on_the_surface_with_outward_normals_and_seeded(tmp_path, box_obj):
    points, normals = sample_surface(box_obj.mesh, 2000, seed=3)
    assert np.abs(box_obj.sdf.signed_distance(points)).max() < 1e-6
    assert np.allclose(np.linalg.norm(normals, axis=1), 1)
    outward = box_obj.sdf.signed_distance(points + 1e-3 * normals)
    assert np.all(outward > 0)
    again, _ = sample_surface(box_obj.mesh, 2000, seed=3)
    other, _ = sample_surface(box_obj.mesh, 2000, seed=4)
    assert np.array_equal(points, again) and not np.array_equal(points, other)
    # Uniform by area: the share of points on the two largest faces matches their share of area.
    top_bottom = np.isclose(np.abs(points[:, 2]), BOX[2] / 2).mean()
    area = 2 * BOX[0] * BOX[1] / (2 * (BOX[0] * BOX[1] + BOX[0] * BOX[2] + BOX[1] * BOX[2]))
    assert top_bottom == pytest.approx(area, abs=0.04)


@pytest.mark.parametrize("edge_spacing", [None, 0.002])
def test_guard_points_cover_the_surface_and_its_sharp_edges(box_obj, edge_spacing):
    """Every surface point lies within the cell diagonal of a guard point, each of the box's
    12 edges carries points at most the edge spacing apart (the cell's by default), and the
    points sit on the surface with outward normals, the same for the same seed."""
    spacing = 0.004
    points, normals = surface_guard_points(box_obj.mesh, spacing, sharp_angle_deg=20.0, edge_spacing_m=edge_spacing)
    assert np.abs(box_obj.sdf.signed_distance(points)).max() < 1e-6
    assert np.all(box_obj.sdf.signed_distance(points + 1e-3 * normals) > 0)
    probe, _ = sample_surface(box_obj.mesh, 20000, seed=7)
    gap, _ = cKDTree(points).query(probe)
    assert gap.max() <= np.sqrt(3) * spacing
    half = np.asarray(BOX) / 2
    on_edge = np.sum(np.isclose(np.abs(points), half, atol=1e-9), axis=1) >= 2
    for axis in range(3):
        for signs in ((-1, -1), (-1, 1), (1, -1), (1, 1)):
            others = [a for a in range(3) if a != axis]
            edge = points[on_edge & np.all(np.isclose(points[:, others], np.multiply(signs, half[others])), axis=1)]
            along = np.sort(np.concatenate([edge[:, axis], [-half[axis], half[axis]]]))
            assert np.diff(along).max() <= (edge_spacing or spacing) + 1e-9, (axis, signs)
    again, _ = surface_guard_points(box_obj.mesh, spacing, sharp_angle_deg=20.0, edge_spacing_m=edge_spacing)
    assert np.array_equal(points, again)
    # A smooth surface (no edge above the angle) gets the thinned random sample alone.
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.03)
    smooth, _ = surface_guard_points(sphere, spacing, sharp_angle_deg=20.0)
    assert not np.isin(sphere.vertices, smooth).all(axis=1).any()


def test_guard_points_follow_a_rounded_crease_cut_into_shallow_facets():
    """A cylinder cut into 20 facets turns 18 deg at each side edge, below the 20 deg angle.
    At a 3 mm radius, tighter than the crease radius (4 mm), every side edge carries points
    the edge spacing apart, as a sharp edge does; at 30 mm, or with the crease radius 0,
    none does (a side edge holds only its two rim corners)."""
    spacing, edge_spacing, height = 0.004, 0.002, 0.04

    def side_edge_counts(radius: float, crease_radius: float) -> np.ndarray:
        mesh = trimesh.creation.cylinder(radius=radius, height=height, sections=20)
        points, _ = surface_guard_points(mesh, spacing, sharp_angle_deg=20.0, edge_spacing_m=edge_spacing,
                                         crease_radius_m=crease_radius)
        corners = radius * np.stack([np.cos(np.arange(20) * np.pi / 10), np.sin(np.arange(20) * np.pi / 10)], axis=1)
        on_line = np.linalg.norm(points[:, None, :2] - corners[None], axis=2) < 1e-9
        return on_line.sum(axis=0)

    assert np.all(side_edge_counts(0.003, 0.004) >= height / edge_spacing + 1)
    assert np.all(side_edge_counts(0.03, 0.004) <= 2)
    assert np.all(side_edge_counts(0.003, 0.0) <= 2)


@pytest.mark.skipif(not CONTACTDB_MESHES.exists(), reason="../shared/data is not beside the project")
def test_a_scanned_surface_of_slivers_gets_few_crease_points():
    """ContactDB's light bulb is a scan of 14 k faces, many of them slivers ~0.15 mm wide
    that zig-zag by 6-10 deg on its smooth glass: the crease radius must not take those for
    creases (without the floor on the faces' width it quadrupled the guard points)."""
    mesh = trimesh.load(CONTACTDB_MESHES / "light_bulb.stl", force="mesh")
    params = OptimizeParams()
    plain, _ = surface_guard_points(mesh, params.guard_spacing_m, params.guard_sharp_angle_deg,
                                    edge_spacing_m=params.guard_edge_spacing_m)
    creased, _ = surface_guard_points(mesh, params.guard_spacing_m, params.guard_sharp_angle_deg,
                                      edge_spacing_m=params.guard_edge_spacing_m,
                                      crease_radius_m=params.guard_crease_radius_m)
    assert len(plain) <= len(creased) <= 1.05 * len(plain)


def test_save_load_round_trip(tmp_path, box_obj):
    spec = write_spec(tmp_path / "s.json", "handoff", [{"shape": "halfspace", "point": [0, 0, 0], "normal": [1, 0, 0]}])
    cmap = build_contact_map(box_obj, "handoff", tmp_path / "out", PARAMS, seed=1, spec=spec)
    loaded = ContactMap.load(tmp_path / "out" / "contact_map.npz")
    for field in dataclasses.fields(ContactMap):
        a, b = getattr(cmap, field.name), getattr(loaded, field.name)
        assert (np.array_equal(a, b) if isinstance(a, np.ndarray) else a == b), field.name
    assert loaded.labels.dtype == np.int8


@pytest.mark.parametrize("regions, expected", [
    ([{"shape": "cone", "center": [0, 0, 0]}], "available: box, halfspace, sphere"),
    ([{"shape": "sphere", "center": [0, 0, 0]}], "lacks radius"),
    ([{"shape": "sphere", "center": [0, 0], "radius": 0.1}], "center must be a list of 3"),
    ([{"shape": "sphere", "center": [0, 0, 0], "radius": -1}], "radius must be a positive"),
    ([{"shape": "box", "min": [1, 0, 0], "max": [0, 1, 1]}], "min > max"),
    ([{"shape": "halfspace", "point": [0, 0, 0], "normal": [0, 0, 0]}], "normal must not be zero"),
    ([{"shape": "box", "min": [0, 0, 0], "max": [1, 1, 1], "value": 2}], "value must be a number in [0, 1]"),
    ([{"shape": "box", "min": [0, 0, 0], "max": [1, 1, 1], "colour": 1}], "unknown keys colour"),
    ([], "non-empty list 'regions'"),
])
def test_bad_specs_are_refused_with_the_fix(tmp_path, box_obj, regions, expected):
    spec = write_spec(tmp_path / "bad.json", "use", regions)
    with pytest.raises((ContactMapError, UnknownNameError)) as caught:
        build_contact_map(box_obj, "use", tmp_path / "out", PARAMS, seed=0, spec=spec)
    assert expected in str(caught.value) and str(spec) in str(caught.value)
    assert_empty(tmp_path / "out")


def test_spec_file_problems(tmp_path, box_obj):
    with pytest.raises(ContactMapError, match="does not exist"):
        build_contact_map(box_obj, "use", tmp_path / "out", PARAMS, seed=0, spec=tmp_path / "none.json")
    broken = tmp_path / "broken.json"
    broken.write_text("{'intent': use")
    with pytest.raises(ContactMapError, match="not valid JSON"):
        build_contact_map(box_obj, "use", tmp_path / "out", PARAMS, seed=0, spec=broken)
    other = write_spec(tmp_path / "h.json", "handoff", [{"shape": "sphere", "center": [0, 0, 0], "radius": 0.03}])
    with pytest.raises(ContactMapError, match="is for intent 'handoff', not 'use'; pass --intent handoff"):
        build_contact_map(box_obj, "use", tmp_path / "out", PARAMS, seed=0, spec=other)
    with pytest.raises(InputError, match="exactly one of --spec, --contactdb, --demo"):
        build_contact_map(box_obj, "use", tmp_path / "out", PARAMS, seed=0, spec=other, demo=other)
    assert_empty(tmp_path / "out")


def test_no_attractive_and_all_attractive_maps_are_errors(tmp_path, box_obj):
    miss = write_spec(tmp_path / "miss.json", "use", [{"shape": "sphere", "center": [1, 1, 1], "radius": 0.05}])
    with pytest.raises(ContactMapError, match="has no attractive point"):
        build_contact_map(box_obj, "use", tmp_path / "out", PARAMS, seed=0, spec=miss)
    everything = write_spec(tmp_path / "all.json", "use", [{"shape": "box", "min": [-1, -1, -1], "max": [1, 1, 1]}])
    with pytest.raises(ContactMapError, match="has only attractive points"):
        build_contact_map(box_obj, "use", tmp_path / "out", PARAMS, seed=0, spec=everything)
    weak = write_spec(tmp_path / "weak.json", "use", [{"shape": "box", "min": [-1, -1, -1], "max": [1, 1, 1], "value": 0.1}])
    with pytest.raises(ContactMapError, match="largest value 0.1 < tau_t = 0.3"):
        build_contact_map(box_obj, "use", tmp_path / "out", PARAMS, seed=0, spec=weak)
    assert_empty(tmp_path / "out")


# --------------------------------------------------------------------------- bundled specs


@pytest.mark.parametrize("name", bundled_objects())
def test_bundled_specs_label_a_sensible_part_of_the_surface(name):
    mesh = trimesh.load(bundled_mesh(name), force="mesh")
    points, _ = sample_surface(mesh, 4000, seed=0)
    shares = {}
    for intent in ("use", "handoff"):
        spec = read_spec(bundled_spec(name, intent))
        assert spec["intent"] == intent
        values = spec_values(spec["regions"], points)
        shares[intent] = (values >= ContactParams().tau_t)
        # Some of the surface is for the hand, most of it is not all for the hand.
        assert 0.03 < shares[intent].mean() < 0.75, (name, intent, shares[intent].mean())
    # Use and hand-over grasps touch mostly different places (the handle is free in a hand-over).
    overlap = (shares["use"] & shares["handoff"]).sum() / max(shares["use"].sum(), 1)
    assert overlap < 0.35, (name, overlap)


def test_knife_use_is_the_handle_and_handoff_the_blade_back():
    mesh = trimesh.load(bundled_mesh("knife"), force="mesh")
    points, _ = sample_surface(mesh, 4000, seed=0)
    use = spec_values(read_spec(bundled_spec("knife", "use"))["regions"], points) >= 0.3
    handoff = spec_values(read_spec(bundled_spec("knife", "handoff"))["regions"], points) >= 0.3
    handle = points[:, 0] < 0
    assert use[handle].mean() > 0.9 and not use[~handle].any()
    assert not handoff[handle].any()
    # On the blade, hand-over contacts sit on the spine side (+y), away from the edge (-y).
    assert np.all(points[handoff, 1] > 0)


# --------------------------------------------------------------------------- ContactDB


def write_contactdb_ply(path: Path, mesh: trimesh.Trimesh, values: np.ndarray) -> np.ndarray:
    """Writes a ContactDB-style PLY: contact in the red channel of each vertex."""
    red = np.round(values * 255).astype(np.uint8)
    colors = np.column_stack([red, np.full_like(red, 7), np.full_like(red, 200), np.full_like(red, 255)])
    textured = trimesh.Trimesh(mesh.vertices, mesh.faces, vertex_colors=colors, process=False)
    textured.export(path)
    return red / 255.0


def test_contactdb_ply_reads_back_its_values(tmp_path):
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.04)
    values = np.random.default_rng(0).random(len(mesh.vertices))
    written = write_contactdb_ply(tmp_path / "ball_textured.ply", mesh, values)
    read_mesh, read_values = read_contactdb_ply(tmp_path / "ball_textured.ply")
    assert np.allclose(read_mesh.vertices, mesh.vertices)
    assert np.array_equal(read_values, written)


def test_contactdb_values_interpolate_to_the_samples(tmp_path, box_obj):
    # A finer copy of the same box, contact rising linearly with x: interpolation is exact for it.
    fine = trimesh.Trimesh(*trimesh.remesh.subdivide_to_size(box_obj.mesh.vertices, box_obj.mesh.faces, 0.01))
    ramp = (fine.vertices[:, 0] + BOX[0] / 2) / BOX[0]
    write_contactdb_ply(tmp_path / "box_textured.ply", fine, ramp)
    cmap = build_contact_map(box_obj, "use", tmp_path / "out", PARAMS, seed=0, contactdb=tmp_path / "box_textured.ply")
    expected = (cmap.points[:, 0] + BOX[0] / 2) / BOX[0]
    assert np.abs(cmap.values - expected).max() < 1 / 255 + 1e-9
    assert np.array_equal(cmap.labels, np.where(cmap.values >= PARAMS.tau_t, 1, -1))
    stretched = build_contact_map(box_obj, "use", tmp_path / "out2", dataclasses.replace(PARAMS, contactdb_sigmoid=True),
                                  seed=0, contactdb=tmp_path / "box_textured.ply")
    assert np.allclose(stretched.values, contactdb_sigmoid(cmap.values, 10.0, 0.4))


def test_contactdb_sigmoid_keeps_the_ends_and_stretches_the_middle():
    x = np.linspace(0, 1, 101)
    y = contactdb_sigmoid(x, 10.0, 0.4)
    assert y[0] == pytest.approx(0) and y[-1] == pytest.approx(1) and np.all(np.diff(y) > 0)
    assert contactdb_sigmoid(np.array([0.4]), 10.0, 0.4)[0] < 0.5 < contactdb_sigmoid(np.array([0.5]), 10.0, 0.4)[0]


def test_contactdb_mesh_elsewhere_is_refused(tmp_path, box_obj):
    shifted = box_obj.mesh.copy()
    shifted.apply_translation((0.12, 0, 0))
    write_contactdb_ply(tmp_path / "far_textured.ply", shifted, np.full(len(shifted.vertices), 0.5))
    with pytest.raises(ContactMapError, match="does not overlap object 'box'") as caught:
        build_contact_map(box_obj, "use", tmp_path / "out", PARAMS, seed=0, contactdb=tmp_path / "far_textured.ply")
    assert "mean distance between the surfaces" in str(caught.value)
    assert_empty(tmp_path / "out")


def test_contactdb_ply_without_colours_is_refused(tmp_path, box_obj):
    box_obj.mesh.export(tmp_path / "plain.ply")
    with pytest.raises(ContactMapError, match="no per-vertex colours"):
        build_contact_map(box_obj, "use", tmp_path / "out", PARAMS, seed=0, contactdb=tmp_path / "plain.ply")


# --------------------------------------------------------------------------- demo grasp


def demo_record(hand, palm_pos, joints=None) -> dict:
    joints = np.zeros(len(hand.joint_names)) if joints is None else joints
    return {"hand": hand.name, "object": "box", "intent": "use",
            "palm": {"pos": list(map(float, palm_pos)), "quat": [0.0, 1.0, 0.0, 0.0]},
            "joints": {n: float(v) for n, v in zip(hand.joint_names, joints)}}


def hand_distance(hand, record, points) -> np.ndarray:
    from pipeline.geometry import nearest_part, update_kinematics

    data = mujoco.MjData(hand.model)
    data.qpos[:] = hand.qpos(np.array(record["palm"]["pos"]), np.array(record["palm"]["quat"]),
                             np.array([record["joints"][n] for n in hand.joint_names]))
    update_kinematics(hand.model, data)
    return nearest_part(hand.model, data, np.asarray(hand.collision_geom_ids), points)[0]


def test_demo_grasp_marks_the_touched_surface(tmp_path, box_obj):
    from pipeline.hands import load_hand

    hand = load_hand("allegro")
    top_centre = np.array([[0.0, 0.0, BOX[2] / 2]])
    # Fingers pointing down (palm turned 180 degrees about x) over the box; lower the hand
    # until its nearest part is 2 mm above the centre of the top face.
    record = demo_record(hand, [0.0, 0.0, BOX[2] / 2 + 0.2])
    for _ in range(3):
        gap = hand_distance(hand, record, top_centre)[0]
        record["palm"]["pos"][2] -= gap - 0.002
    assert hand_distance(hand, record, top_centre)[0] == pytest.approx(0.002, abs=2e-4)
    path = tmp_path / "demo.json"
    path.write_text(json.dumps(record))
    cmap = build_contact_map(box_obj, "use", tmp_path / "out", PARAMS, seed=0, demo=path)
    near = hand_distance(hand, record, cmap.points) <= PARAMS.demo_distance_m
    assert near.any() and np.array_equal(cmap.attractive, near)
    assert np.all(cmap.points[cmap.attractive, 2] > 0)  # only the top face is touched
    assert "hand allegro" in cmap.source

    record["palm"]["pos"][2] += 0.05  # lifted 5 cm: nothing touches
    path.write_text(json.dumps(record))
    with pytest.raises(ContactMapError, match="has no attractive point"):
        build_contact_map(box_obj, "use", tmp_path / "out2", PARAMS, seed=0, demo=path)
    assert_empty(tmp_path / "out2")


def test_demo_grasp_with_unknown_joint_lists_the_joints(tmp_path, box_obj):
    from pipeline.hands import load_hand

    hand = load_hand("allegro")
    record = demo_record(hand, [0, 0, 0.2])
    record["joints"]["wrist"] = 0.3
    path = tmp_path / "demo.json"
    path.write_text(json.dumps(record))
    with pytest.raises(UnknownNameError, match="unknown joint of hand 'allegro' 'wrist'.*available: ffj0"):
        build_contact_map(box_obj, "use", tmp_path / "out", PARAMS, seed=0, demo=path)
