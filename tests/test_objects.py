"""The prepare stage: bad inputs are refused cleanly, good ones become an MJCF that settles."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest
import trimesh

from pipeline.errors import InputError, MeshError, StageError, UnknownNameError
from pipeline.objects import (
    BUNDLED_DIR, PreparedObject, boundary_loops, bundled_mesh, bundled_objects, bundled_spec, check_name,
    fill_holes, prepare_object, weld_vertices, zip_cracks)
from pipeline.params import PrepareParams
from shared_data import CONTACTDB_MESHES

CONTACTDB = CONTACTDB_MESHES
SHOWCASE = ["mug", "wine_glass", "flashlight", "knife", "cell_phone", "computer_mouse", "hammer", "bottle"]
FAST = PrepareParams(coacd_max_parts=4, sdf_resolution=32, sdf_max_spacing_m=0.01)


def write_obj(path: Path, vertices, faces) -> Path:
    lines = [f"v {x:.12g} {y:.12g} {z:.12g}" for x, y, z in np.asarray(vertices, dtype=float).tolist()]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in np.asarray(faces)]
    path.write_text("\n".join(lines) + "\n")
    return path


def refused(tmp_path: Path, mesh_path: Path, params: PrepareParams = FAST) -> str:
    """Runs prepare expecting a MeshError; checks nothing is left behind; returns the message."""
    out = tmp_path / "runs" / "thing" / "prepare"
    with pytest.raises(MeshError) as caught:
        prepare_object(mesh_path, "thing", out, params)
    leftovers = list((tmp_path / "runs").rglob("*")) if (tmp_path / "runs").exists() else []
    assert [p for p in leftovers if p.is_file()] == [], "a refused mesh left files behind"
    message = str(caught.value)
    assert "\n" not in message and str(mesh_path) in message
    return message


def prepared(tmp_path: Path, mesh: trimesh.Trimesh | Path, params: PrepareParams = FAST) -> PreparedObject:
    path = mesh if isinstance(mesh, Path) else write_obj(tmp_path / "in.obj", mesh.vertices, mesh.faces)
    out = tmp_path / "runs" / "thing" / "prepare"
    prepare_object(path, "thing", out, params)
    return PreparedObject.load(out)


# --------------------------------------------------------------------------- names and bundled


@pytest.mark.parametrize("name", ["mug", "Mug_2", "knife-v1.2", "a"])
def test_check_name_accepts(name):
    assert check_name(name) == name


@pytest.mark.parametrize("name", ["", ".", "..", "a/b", "../up", "with space", "mug\n", "tab\t"])
def test_check_name_refuses_with_a_hint(name):
    with pytest.raises(InputError, match="letters, digits"):
        check_name(name)


def test_bundled_objects_are_the_showcase_set():
    names = bundled_objects()
    assert set(SHOWCASE) <= set(names) and len(names) >= 8
    for name in names:
        assert bundled_mesh(name).is_file()
        for intent in ("use", "handoff"):
            spec = json.loads(bundled_spec(name, intent).read_text())
            assert spec["intent"] == intent and spec["regions"]


def test_unknown_bundled_names_list_what_exists():
    with pytest.raises(UnknownNameError, match="available: .*mug"):
        bundled_mesh("teapot")
    with pytest.raises(UnknownNameError, match="available: handoff, use"):
        bundled_spec("mug", "throw")


def test_generate_script_reproduces_the_committed_meshes():
    """The same surfaces, not the same bytes: manifold3d releases triangulate a shape
    differently (with 4.0 every committed mesh's vertices move by under 3 um, and the mug and
    knife have a few vertices fewer)."""
    sys.path.insert(0, str(BUNDLED_DIR))
    try:
        import generate
    finally:
        sys.path.pop(0)
    for name, build in generate.OBJECTS.items():
        shape, use, handoff = build()
        mesh = generate.to_trimesh(shape)
        assert mesh.is_watertight
        committed = trimesh.load(BUNDLED_DIR / name / "mesh.obj", process=False, force="mesh")
        for a, b in ((mesh, committed), (committed, mesh)):
            # 10 um: far above the OBJ's 0.1 um rounding, far below what any stage resolves.
            assert np.abs(trimesh.proximity.signed_distance(a, b.vertices)).max() < 1e-5, name
        assert mesh.volume == pytest.approx(committed.volume, rel=1e-5), name
        assert mesh.area == pytest.approx(committed.area, rel=1e-5), name
        assert generate.spec_text("use", use) == (BUNDLED_DIR / name / "use.json").read_text()
        assert generate.spec_text("handoff", handoff) == (BUNDLED_DIR / name / "handoff.json").read_text()
        # Hand-held sizes: larger than 5 cm, smaller than 35 cm.
        assert 0.05 < mesh.extents.max() < 0.35, name


# --------------------------------------------------------------------------- bad input


def test_missing_file_and_unknown_format(tmp_path):
    assert "does not exist" in refused(tmp_path, tmp_path / "nothing.obj")
    other = tmp_path / "model.fbx"
    other.write_text("not a mesh")
    assert "unsupported mesh format '.fbx'" in refused(tmp_path, other)


def test_empty_mesh(tmp_path):
    path = tmp_path / "empty.obj"
    path.write_text("# nothing here\n")
    assert "holds no triangle mesh" in refused(tmp_path, path)
    garbage = tmp_path / "garbage.stl"
    garbage.write_text("not a mesh at all\n")
    assert "holds no triangle mesh (the file is empty or not a valid .stl)" in refused(tmp_path, garbage)
    only_points = write_obj(tmp_path / "points.obj", np.eye(3), np.zeros((0, 3), int))
    assert "is empty" in refused(tmp_path, only_points)


def test_nan_and_inf_vertices(tmp_path):
    box = trimesh.creation.box((0.05, 0.05, 0.05))
    vertices = box.vertices.copy()
    vertices[2, 1] = np.nan
    vertices[5, 0] = np.inf
    message = refused(tmp_path, write_obj(tmp_path / "nan.obj", vertices, box.faces))
    assert "2 of 8 vertices are NaN or infinite" in message


def test_flat_mesh_has_zero_volume(tmp_path):
    grid = trimesh.creation.box((0.1, 0.1, 0.0))  # a square of zero thickness
    message = refused(tmp_path, write_obj(tmp_path / "flat.obj", grid.vertices, grid.faces))
    assert "degenerate" in message and "zero volume" in message


def test_all_degenerate_triangles(tmp_path):
    vertices = [[0, 0, 0], [0.05, 0, 0], [0.1, 0, 0], [0.1, 0.1, 0]]
    faces = [[0, 1, 2], [0, 0, 3], [1, 2, 0]]  # collinear and repeated corners
    assert "degenerate" in refused(tmp_path, write_obj(tmp_path / "sliver.obj", vertices, faces))


def test_millimetre_mesh_gets_the_scale_hint(tmp_path):
    mug_mm = trimesh.creation.cylinder(radius=40.0, height=95.0)  # a mug modelled in millimetres
    message = refused(tmp_path, write_obj(tmp_path / "mug_mm.obj", mug_mm.vertices, mug_mm.faces))
    assert "largest extent is 95 m" in message and "--scale 0.001" in message
    tiny = trimesh.creation.box((0.004, 0.003, 0.002))
    message = refused(tmp_path, write_obj(tmp_path / "tiny.obj", tiny.vertices, tiny.faces))
    assert "smaller than 0.01 m" in message and "--scale" in message
    # The hint is right: with it the same file prepares.
    obj = prepared(tmp_path, tmp_path / "mug_mm.obj", dataclasses.replace(FAST, scale=0.001))
    assert np.allclose(obj.info["extents_m"], [0.08, 0.08, 0.095], atol=1e-3)


def test_too_many_faces_simplified_when_closed(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.04)  # 5120 faces
    obj = prepared(tmp_path, sphere, dataclasses.replace(FAST, max_faces=1000))
    assert obj.info["simplified"] and obj.info["faces"] <= 1000 and obj.info["faces_input"] == 5120
    assert obj.mesh.is_watertight
    assert obj.info["volume_m3"] == pytest.approx(sphere.volume, rel=0.05)
    assert any("simplified from 5120" in w for w in obj.info["warnings"])


def test_too_many_faces_refused_when_open(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.04)
    keep = sphere.triangles_center[:, 2] < 0.035  # cut a cap off: an open bowl
    message = refused(tmp_path, write_obj(tmp_path / "open.obj", sphere.vertices, sphere.faces[keep]),
                      dataclasses.replace(FAST, max_faces=1000))
    assert "more than prepare.max_faces = 1000" in message and "not watertight" in message


def test_open_mesh_warns_repairs_and_continues(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.03)
    centres = sphere.triangles_center
    holes = [np.argmax(centres[:, 2]), np.argmin(centres[:, 2]), np.argmax(centres[:, 0])]
    faces = np.delete(sphere.faces, holes, axis=0)  # three triangular holes, far apart
    obj = prepared(tmp_path, trimesh.Trimesh(sphere.vertices, faces, process=False))
    assert not obj.info["watertight_input"] and obj.info["repaired"] and obj.info["watertight"]
    assert any("not watertight; 3 hole(s) were closed" in w for w in obj.info["warnings"])
    assert obj.info["volume_m3"] == pytest.approx(sphere.volume, rel=0.01)
    assert obj.sdf.signed_distance(np.zeros((1, 3)))[0] == pytest.approx(-0.03, abs=1e-3)


def test_fill_holes_keeps_the_winding():
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.03)
    centres = sphere.triangles_center
    holes = [np.argmax(centres[:, 1]), np.argmin(centres[:, 1])]
    mesh = trimesh.Trimesh(sphere.vertices, np.delete(sphere.faces, holes, axis=0), process=False)
    assert fill_holes(mesh) == 2
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0


def test_fill_holes_closes_holes_that_meet_at_one_vertex():
    """Two holes sharing a vertex (a pinch, as in ContactDB's bowl, stapler and toothpaste)
    make two outgoing boundary edges there; both holes are closed, as separate loops."""
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.03)
    vertex = 0
    around = np.flatnonzero(np.any(sphere.faces == vertex, axis=1))
    first = around[0]
    # A second face at the vertex that shares no edge with the first: the holes touch at
    # the vertex alone.
    second = next(f for f in around[1:] if len(set(sphere.faces[f]) & set(sphere.faces[first])) == 1)
    mesh = trimesh.Trimesh(sphere.vertices, np.delete(sphere.faces, [first, second], axis=0), process=False)
    loops = boundary_loops(mesh.faces, len(mesh.vertices))
    assert sorted(len(loop) for loop in loops) == [3, 3] and all(vertex in loop for loop in loops)
    assert fill_holes(mesh) == 2
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume == pytest.approx(sphere.volume, rel=0.01)


def cube_with_crack(twin_offset_m: float | None = None) -> trimesh.Trimesh:
    """A 4 cm cube whose top face is split at the midpoint of one of its edges, which the
    side face below does not share (a T-junction); with ``twin_offset_m``, that side face's
    copy of the edge's far corner is a second vertex that far away."""
    box = trimesh.creation.box((0.04, 0.04, 0.04))
    vertices, faces = box.vertices.copy(), box.faces.copy()
    top = np.flatnonzero(box.face_normals[:, 2] > 0.9)[0]
    a, b, c = faces[top]
    middle = len(vertices)
    vertices = np.vstack([vertices, (vertices[a] + vertices[b]) / 2])
    faces = np.vstack([np.delete(faces, top, axis=0), [[a, middle, c], [middle, b, c]]])
    if twin_offset_m is not None:
        side = next(i for i, f in enumerate(faces) if {a, b} <= set(f.tolist()) and i < len(faces) - 2)
        twin = len(vertices)
        vertices = np.vstack([vertices, vertices[b] + twin_offset_m])
        faces[side][faces[side] == b] = twin
    return trimesh.Trimesh(vertices, faces, process=False)


def test_zip_cracks_splits_t_junctions_without_adding_area():
    """A crack closes by splitting, with no patch: the volume stays the cube's."""
    mesh = cube_with_crack()
    assert not mesh.is_watertight
    assert zip_cracks(mesh) == 1
    assert fill_holes(mesh) == 0
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume == pytest.approx(0.04**3, rel=1e-9)


def test_weld_vertices_joins_near_duplicates_only():
    mesh = cube_with_crack(1e-8)  # 10 nm: one vertex
    assert weld_vertices(mesh) == 1 and zip_cracks(mesh) == 1 and mesh.is_watertight
    mesh = cube_with_crack(1e-4)  # 0.1 mm: a gap (the midpoint is off the moved edge too)
    assert weld_vertices(mesh) == 0 and zip_cracks(mesh) == 0 and not mesh.is_watertight


def test_prepare_closes_a_crack_without_a_patch(tmp_path):
    obj = prepared(tmp_path, cube_with_crack(1e-8))
    assert obj.info["boundary_vertices_welded"] == 1 and obj.info["crack_edges_split"] == 1
    assert obj.info["watertight"] and obj.info["volume_m3"] == pytest.approx(0.04**3, rel=1e-6)
    assert any("0 hole(s) were closed (cracks: 1 boundary vertices welded, 1 edge(s) split at T-junctions)" in w
               for w in obj.info["warnings"])


@pytest.mark.skipif(not CONTACTDB.is_dir(), reason=f"{CONTACTDB} is absent")
@pytest.mark.parametrize("stl", ["bowl.stl", "stapler.stl", "toothpaste.stl"])
def test_open_contactdb_meshes_are_closed(stl):
    """ContactDB's three open meshes: cracks (the bowl's seam, the toothpaste's) and holes,
    some meeting at pinch vertices; all of them close (test_contactdb_meshes_prepare checks
    the prepared SDF's sign)."""
    mesh = trimesh.load(CONTACTDB / stl)
    assert not mesh.is_watertight
    mesh.merge_vertices(digits_vertex=9)
    assert zip_cracks(mesh) + fill_holes(mesh) > 0
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0


def test_multi_body_file_is_merged_with_a_warning(tmp_path):
    a = trimesh.creation.box((0.04, 0.04, 0.04))
    b = trimesh.creation.box((0.02, 0.02, 0.02))
    b.apply_translation((0.06, 0, 0))
    scene = trimesh.Scene([a, b])
    path = tmp_path / "two.glb"
    scene.export(path)
    obj = prepared(tmp_path, path)
    assert obj.info["bodies"] == 2
    assert any("2 meshes in the file were merged" in w for w in obj.info["warnings"])
    assert any("2 separate bodies" in w for w in obj.info["warnings"])
    assert obj.info["volume_m3"] == pytest.approx(0.04**3 + 0.02**3, rel=1e-6)


def test_overlapping_bodies_are_united(tmp_path):
    """Two boxes that overlap by 1 cm: one solid of their union's volume, and a point inside
    the first box, 2 mm from the second box's buried face, has the inside sign (the nearest
    face of the concatenated surfaces gave it the outside one)."""
    a = trimesh.creation.box((0.04, 0.04, 0.04))
    b = trimesh.creation.box((0.04, 0.02, 0.02))
    b.apply_translation((0.03, 0, 0))  # from x = 0.01 to 0.05: 1 cm inside a
    mesh = trimesh.util.concatenate([a, b])
    obj = prepared(tmp_path, mesh)
    assert obj.info["bodies"] == 2 and obj.info["bodies_united"] and obj.info["watertight"]
    assert any("united into one solid" in w for w in obj.info["warnings"])
    assert obj.info["volume_m3"] == pytest.approx(0.04**3 + 0.03 * 0.02 * 0.02, rel=1e-6)
    buried = np.array([[0.008, 0.0, 0.0]])  # inside a, 2 mm from b's face at x = 0.01
    assert obj.sdf.signed_distance(buried)[0] < -0.005


def test_coacd_timeout_falls_back_to_the_hull(tmp_path):
    mug = bundled_mesh("mug")
    obj = prepared(tmp_path, mug, dataclasses.replace(FAST, coacd_timeout_s=0.05))
    assert obj.info["coacd"]["status"] == "timeout" and len(obj.parts) == 1
    assert any("convex hull is used" in w for w in obj.info["warnings"])
    mujoco.MjModel.from_xml_path(str(obj.mjcf_path))


def test_load_refuses_a_folder_that_is_not_prepared(tmp_path):
    with pytest.raises(StageError, match="missing mesh.obj, object.xml, sdf.npz, info.json"):
        PreparedObject.load(tmp_path)


# --------------------------------------------------------------------------- the artifact


def test_box_mass_inertia_and_mjcf(tmp_path):
    size = np.array([0.06, 0.04, 0.02])
    obj = prepared(tmp_path, trimesh.creation.box(size), dataclasses.replace(FAST, density=800.0))
    mass = 800.0 * size.prod()
    assert obj.info["mass_kg"] == pytest.approx(mass, rel=1e-9)
    model = mujoco.MjModel.from_xml_path(str(obj.mjcf_path))
    body = model.body("object")
    assert body.mass[0] == pytest.approx(mass, rel=1e-6)
    expected = mass / 12 * np.array([size[1] ** 2 + size[2] ** 2, size[0] ** 2 + size[2] ** 2, size[0] ** 2 + size[1] ** 2])
    assert np.allclose(np.sort(body.inertia), np.sort(expected), rtol=1e-5)
    visual = [g for g in range(model.ngeom) if model.geom_group[g] == 2]
    collision = [g for g in range(model.ngeom) if model.geom_group[g] == 3]
    assert len(visual) == 1 and len(collision) == len(obj.parts) >= 1
    assert model.geom_contype[visual[0]] == 0 and model.geom_conaffinity[visual[0]] == 0
    assert all(model.geom_contype[g] == 1 for g in collision)
    assert model.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE and model.joint(0).name == "object_free"
    for part in obj.parts:
        assert part.is_convex


def settle(obj: PreparedObject, seconds: float = 2.0) -> tuple[mujoco.MjModel, mujoco.MjData]:
    """Drops the object from 1 cm above a plane (attached through obj.spec()) and steps.

    1 ms steps: at MuJoCo's default 2 ms the 70 g mug keeps chattering on its base (0.1 rad/s
    after 10 s; 0.3 rad/s at 4 ms implicitfast), at 1 ms it rests (6e-4 rad/s).
    """
    world = mujoco.MjSpec()
    world.option.timestep = 0.001
    world.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1, 1, 0.1])
    frame = world.worldbody.add_frame(pos=[0, 0, 0.01 - obj.mesh.bounds[0][2]])
    frame.attach_body(obj.spec().body("object"), "obj/", "")
    model = world.compile()
    data = mujoco.MjData(model)
    for _ in range(int(seconds / model.opt.timestep)):
        mujoco.mj_step(model, data)
    return model, data


def check_settled(obj: PreparedObject) -> None:
    model, data = settle(obj)
    assert [w.number for w in data.warning] == [0] * len(data.warning), "MuJoCo warned"
    assert np.all(np.isfinite(data.qpos))
    assert np.abs(data.qvel).max() < 0.05, f"{obj.name} still moving: {np.abs(data.qvel).max()}"
    # Resting on the plane: the lowest point of the collision pieces touches z = 0.
    rotation = data.xmat[1].reshape(3, 3)
    lowest = min((np.asarray(p.vertices) @ rotation.T + data.xpos[1])[:, 2].min() for p in obj.parts)
    assert abs(lowest) < 2e-3
    assert data.ncon > 0


def test_small_box_prepares_and_settles(tmp_path):
    obj = prepared(tmp_path, trimesh.creation.box((0.05, 0.04, 0.03)))
    check_settled(obj)
    assert obj.info["coacd"]["status"] == "ok"


@pytest.fixture(scope="module")
def bundled_prepared(tmp_path_factory) -> dict[str, PreparedObject]:
    root = tmp_path_factory.mktemp("bundled")
    out = {}
    for name in bundled_objects():
        prepare_object(bundled_mesh(name), name, root / name, PrepareParams())
        out[name] = PreparedObject.load(root / name)
    return out


@pytest.mark.slow
@pytest.mark.parametrize("name", SHOWCASE)
def test_bundled_object_prepares_compiles_and_settles(bundled_prepared, name):
    obj = bundled_prepared[name]
    assert obj.info["watertight"] and obj.info["warnings"] == []
    assert obj.info["coacd"]["status"] == "ok"
    assert 0.01 < obj.info["mass_kg"] < 1.0
    mujoco.MjModel.from_xml_path(str(obj.mjcf_path))
    check_settled(obj)


@pytest.mark.slow
@pytest.mark.skipif(not CONTACTDB.is_dir(), reason=f"{CONTACTDB} is absent")
@pytest.mark.parametrize("stl", sorted(p.name for p in CONTACTDB.glob("*.stl")) if CONTACTDB.is_dir() else [])
def test_contactdb_meshes_prepare(tmp_path, stl):
    """Every ContactDB mesh prepares closed, its SDF's sign is that of the generalized
    winding number of the file's own surface (open or not) away from the surface, and its
    grid's sign is the saved surface's at every node."""
    name = Path(stl).stem
    prepare_object(CONTACTDB / stl, name, tmp_path / name, PrepareParams())
    obj = PreparedObject.load(tmp_path / name)
    assert obj.parts and obj.info["mass_kg"] > 0
    assert obj.info["watertight"]
    mujoco.MjModel.from_xml_path(str(obj.mjcf_path))
    source = trimesh.load(CONTACTDB / stl)
    rng = np.random.default_rng(0)
    points = rng.uniform(source.bounds[0] - 0.02, source.bounds[1] + 0.02, size=(3000, 3))
    winding = winding_number(source.triangles, points)
    distance = obj.sdf.signed_distance(points)
    # Within 2 mm of the surface a hole's fan and the open file differ; a winding number
    # between 0.1 and 0.9 lies by a hole.
    clear = (np.abs(distance) > 2e-3) & ((winding < 0.1) | (winding > 0.9))
    assert clear.mean() > 0.8
    wrong = (distance < 0)[clear] != (winding > 0.5)[clear]
    assert not wrong.any(), f"{wrong.sum()} points with the wrong sign, up to {np.abs(distance[clear][wrong]).max() * 1e3:.1f} mm"
    # Every grid node has the sign of the saved surface (the water bottle's grid, built
    # before its near-duplicate vertices were welded, had 272 nodes inside out).
    sdf = obj.sdf
    axes = [sdf.origin[i] + sdf.spacing * np.arange(n) for i, n in enumerate(sdf.values.shape)]
    nodes = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    exact = sdf.exact.query(nodes)[0]
    grid = sdf.values.reshape(-1)
    away = np.abs(exact) > 1e-4
    assert np.array_equal(np.sign(grid[away]), np.sign(exact[away])), \
        f"{np.count_nonzero(np.sign(grid[away]) != np.sign(exact[away]))} grid nodes with the wrong sign"


def winding_number(triangles: np.ndarray, points: np.ndarray, chunk: int = 100) -> np.ndarray:
    """(N,) generalized winding number (Jacobson et al. 2013) of points (N, 3) with respect
    to triangles (F, 3, 3): 1 inside a closed outward surface, 0 outside, and close to
    those about a surface with small holes. Van Oosterom and Strackee's solid angle."""
    out = np.empty(len(points))
    for start in range(0, len(points), chunk):
        rel = triangles[None] - points[start:start + chunk, None, None]  # (n, F, 3, 3)
        a, b, c = rel[:, :, 0], rel[:, :, 1], rel[:, :, 2]
        la, lb, lc = (np.linalg.norm(x, axis=2) for x in (a, b, c))
        det = np.einsum("nfi,nfi->nf", a, np.cross(b, c))
        dots = (np.einsum("nfi,nfi->nf", a, b) * lc + np.einsum("nfi,nfi->nf", b, c) * la
                + np.einsum("nfi,nfi->nf", c, a) * lb)
        out[start:start + chunk] = np.arctan2(det, la * lb * lc + dots).sum(axis=1) / (2 * np.pi)
    return out
