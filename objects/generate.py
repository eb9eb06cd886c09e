"""Generates the bundled household objects: objects/<name>/mesh.obj, use.json, handoff.json.

Run from the repository root: ``.venv/bin/python objects/generate.py``. The shapes are
built with manifold3d (revolved profiles, extrusions, rounded boxes, boolean unions), so every
mesh is closed and free of self-intersections; the script is deterministic and rewrites the
same bytes each run with one manifold3d release (another release may triangulate the same
surface differently: tests/test_objects.py checks the surfaces, not the bytes). Sizes are those of real objects, in metres; every object stands or lies
on z = 0 in its own frame. Each contact spec is written next to the geometry it refers to, in
the format `contactgrasp contact --spec` reads (docs/CONTRACTS.md, issue 3).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import manifold3d as mf
import numpy as np
import trimesh

HERE = Path(__file__).resolve().parent
SEGMENTS = 48  # segments around revolved shapes: round enough to hold, few enough for CoACD


# --------------------------------------------------------------------------- shape helpers


def revolve(profile: list[tuple[float, float]]) -> mf.Manifold:
    """A solid of revolution about z from a closed (radius, height) polygon, counter-clockwise."""
    return mf.Manifold.revolve(mf.CrossSection([np.array(profile, dtype=np.float64)]), SEGMENTS)


def rounded_box(size: tuple[float, float, float], radius: float, center=(0.0, 0.0, 0.0)) -> mf.Manifold:
    """A box of outer ``size`` whose edges are rounded with ``radius`` (hull of 8 spheres)."""
    half = np.array(size) / 2 - radius
    corners = [mf.Manifold.sphere(radius, 16).translate(tuple(half * np.array(s)))
               for s in np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).T.reshape(-1, 3)]
    return mf.Manifold.batch_hull(corners).translate(tuple(center))


def box(lo, hi) -> mf.Manifold:
    lo, hi = np.array(lo, dtype=float), np.array(hi, dtype=float)
    return mf.Manifold.cube(tuple(hi - lo)).translate(tuple(lo))


def arc(radius_fn, z0: float, z1: float, n: int) -> list[tuple[float, float]]:
    """Points (r(z), z) for z from z0 to z1."""
    return [(float(radius_fn(z)), float(z)) for z in np.linspace(z0, z1, n)]


# --------------------------------------------------------------------------- the objects


def mug():
    """A 9.5 cm mug (8 cm across) with a loop handle on +x."""
    r_out, r_in, height, floor = 0.040, 0.0355, 0.095, 0.006
    cup = revolve([(0, 0), (r_out, 0), (r_out, height), (r_in, height), (r_in, floor), (0, floor)])
    # Handle: a torus with a 7 mm round section, stretched vertically, in the xz-plane.
    ring = mf.Manifold.revolve(mf.CrossSection.circle(0.0065, 24).translate((0.024, 0)), 48)
    ring = ring.rotate((90, 0, 0)).scale((1.0, 1.0, 1.35)).translate((r_out, 0, 0.050))
    ring = ring - mf.Manifold.cylinder(height, r_in, r_in, SEGMENTS).translate((0, 0, floor))
    shape = cup + ring
    handle = {"shape": "box", "min": [0.041, -0.012, 0.010], "max": [0.080, 0.012, 0.090]}
    use = [handle]
    # Hand-over: hold the cup on the side away from the handle, leave the handle to the receiver.
    handoff = [{"shape": "halfspace", "point": [-0.010, 0, 0], "normal": [-1, 0, 0]}]
    return shape, use, handoff


def wine_glass():
    """A 19 cm wine glass: 7 cm foot, 9 mm stem, bowl 8.4 cm across with a 3 mm wall."""
    foot_r, stem_r, stem_top, rim_z, wall = 0.035, 0.0045, 0.090, 0.190, 0.003

    def bowl_r(z):  # half of an egg: widest (4.2 cm) at z = 0.145, 3.7 cm at the rim
        t = np.clip((z - stem_top) / (0.145 - stem_top), 0, 1)
        lower = 0.042 * np.sin(0.5 * np.pi * t) ** 0.7
        upper = 0.042 - 0.005 * ((z - 0.145) / (rim_z - 0.145)) ** 2
        return np.where(z <= 0.145, np.maximum(lower, stem_r), upper)

    outer = arc(bowl_r, stem_top, rim_z, 24)
    inner = [(max(r - wall, 0.0), z) for r, z in arc(bowl_r, stem_top + 0.012, rim_z, 24)][::-1]
    inner[-1] = (0.0, inner[-1][1])
    profile = [(0, 0), (foot_r, 0), (foot_r, 0.003), (0.010, 0.006), (stem_r, 0.012), (stem_r, stem_top - 0.004),
               *outer, *inner]
    shape = revolve(profile)
    use = [{"shape": "box", "min": [-0.01, -0.01, 0.015], "max": [0.01, 0.01, 0.088]}]
    handoff = [{"shape": "halfspace", "point": [0, 0, 0.110], "normal": [0, 0, 1]}]
    return shape, use, handoff


def flashlight():
    """A 17 cm flashlight standing on its tail: 3.2 cm grip, 4.4 cm head, a button on +x."""
    r_body, r_head = 0.016, 0.022
    profile = [(0, 0), (r_body - 0.001, 0), (r_body, 0.002), (r_body, 0.125), (r_head, 0.145),
               (r_head, 0.170), (0, 0.170)]
    body = revolve(profile)
    button = rounded_box((0.008, 0.010, 0.014), 0.002, center=(r_body + 0.001, 0, 0.105))
    shape = body + button
    use = [
        {"shape": "sphere", "center": [0.018, 0, 0.105], "radius": 0.010, "value": 1.0},  # thumb on the button
        {"shape": "box", "min": [-0.03, -0.03, 0.040], "max": [0.03, 0.03, 0.120], "value": 0.6},  # the grip
    ]
    handoff = [{"shape": "halfspace", "point": [0, 0, 0.130], "normal": [0, 0, 1]}]  # the head
    return shape, use, handoff


def knife():
    """A 24 cm kitchen knife lying flat: 11 cm handle (-x), 13 cm blade (+x), edge on -y."""
    handle = rounded_box((0.110, 0.024, 0.018), 0.006, center=(-0.055, 0, 0))
    bolster = rounded_box((0.012, 0.028, 0.010), 0.003, center=(0.002, 0.001, 0))
    # Blade outline in the xy-plane: straight spine at y = +0.012, edge curving up to the tip.
    xs = np.linspace(0.0, 0.130, 20)
    edge = -0.012 + 0.021 * (xs / 0.130) ** 2.5
    outline = [*[(float(x), float(y)) for x, y in zip(xs, edge)], (0.0, 0.012)]  # counter-clockwise
    blade = mf.CrossSection([np.array(outline)]).extrude(0.003).translate((0, 0, -0.0015))
    shape = handle + bolster + blade
    use = [{"shape": "box", "min": [-0.115, -0.02, -0.02], "max": [-0.002, 0.02, 0.02]}]
    # Hand-over: pinch the blade near its back (the spine), edge away, handle free for the receiver.
    handoff = [{"shape": "box", "min": [0.015, 0.004, -0.01], "max": [0.100, 0.02, 0.01]}]
    return shape, use, handoff


def cell_phone():
    """A 14.7 x 7.2 x 0.8 cm phone lying screen up (+z), top end on +x."""
    size = (0.147, 0.072, 0.008)
    shape = rounded_box(size, 0.0035, center=(0, 0, 0.004))
    use = [  # held in the palm for texting: fingers on the long sides and the back
        {"shape": "box", "min": [-0.06, 0.028, -0.01], "max": [0.05, 0.05, 0.02], "value": 1.0},
        {"shape": "box", "min": [-0.06, -0.05, -0.01], "max": [0.05, -0.028, 0.02], "value": 1.0},
        {"shape": "halfspace", "point": [0, 0, 0.001], "normal": [0, 0, -1], "value": 0.6},
    ]
    handoff = [{"shape": "halfspace", "point": [0.045, 0, 0], "normal": [1, 0, 0]}]  # the top end
    return shape, use, handoff


def computer_mouse():
    """An 11 x 6.2 x 3.8 cm mouse, buttons toward +x, on a flat base."""
    dome = mf.Manifold.sphere(1.0, 48).scale((0.055, 0.031, 0.038))
    shape = dome ^ box((-0.06, -0.04, 0.0), (0.06, 0.04, 0.05))
    use = [
        {"shape": "box", "min": [0.015, -0.03, 0.018], "max": [0.06, 0.03, 0.05], "value": 1.0},   # fingers on the buttons
        {"shape": "box", "min": [-0.06, -0.025, 0.025], "max": [0.0, 0.025, 0.05], "value": 0.7},  # palm on the back
        {"shape": "box", "min": [-0.03, 0.02, 0.0], "max": [0.02, 0.04, 0.03], "value": 0.7},      # thumb on the left side
    ]
    handoff = [{"shape": "halfspace", "point": [-0.02, 0, 0], "normal": [-1, 0, 0]}]  # the rear
    return shape, use, handoff


def hammer():
    """A 30 cm claw-less hammer standing on its handle end, head across x."""
    handle = revolve([(0, 0), (0.0125, 0), (0.0140, 0.010), (0.0140, 0.150), (0.0110, 0.265), (0, 0.265)])
    head = rounded_box((0.110, 0.026, 0.030), 0.004, center=(0.010, 0, 0.276))
    face = mf.Manifold.cylinder(0.020, 0.016, 0.016, 32).rotate((0, 90, 0)).translate((0.055, 0, 0.276))
    shape = handle + head + face
    use = [{"shape": "box", "min": [-0.03, -0.03, 0.015], "max": [0.03, 0.03, 0.140]}]
    handoff = [{"shape": "halfspace", "point": [0, 0, 0.255], "normal": [0, 0, 1]}]  # the head
    return shape, use, handoff


def bottle():
    """A 23.5 cm bottle, 7 cm across, closed with its cap."""
    def shoulder(z):
        t = (z - 0.150) / 0.045
        return 0.013 + 0.022 * 0.5 * (1 + np.cos(np.pi * t))

    profile = [(0, 0), (0.033, 0), (0.035, 0.003), (0.035, 0.150), *arc(shoulder, 0.151, 0.195, 10),
               (0.013, 0.215), (0.015, 0.215), (0.015, 0.235), (0, 0.235)]
    shape = revolve(profile)
    use = [{"shape": "box", "min": [-0.05, -0.05, 0.030], "max": [0.05, 0.05, 0.140]}]   # the body, to pour
    handoff = [{"shape": "halfspace", "point": [0, 0, 0.170], "normal": [0, 0, 1]}]     # the neck and cap
    return shape, use, handoff


OBJECTS = {
    "mug": mug, "wine_glass": wine_glass, "flashlight": flashlight, "knife": knife,
    "cell_phone": cell_phone, "computer_mouse": computer_mouse, "hammer": hammer, "bottle": bottle,
}


# --------------------------------------------------------------------------- writing


def to_trimesh(shape: mf.Manifold) -> trimesh.Trimesh:
    if shape.status() != mf.Error.NoError or shape.is_empty():
        raise RuntimeError(f"manifold3d could not build the shape: {shape.status()}")
    # Booleans leave a few near-coincident vertices; collapsing edges under 10 micrometres
    # keeps them from merging into non-manifold edges once the OBJ rounds the coordinates.
    mesh = shape.simplify(1e-5).to_mesh64()
    return trimesh.Trimesh(np.asarray(mesh.vert_properties)[:, :3], np.asarray(mesh.tri_verts), process=False)


def obj_text(mesh: trimesh.Trimesh) -> str:
    """OBJ with 7 decimals (0.1 micrometre): fixed formatting, so the file is reproducible."""
    lines = [f"v {x:.7f} {y:.7f} {z:.7f}" for x, y, z in mesh.vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in mesh.faces]
    return "\n".join(lines) + "\n"


def spec_text(intent: str, regions: list[dict]) -> str:
    return json.dumps({"intent": intent, "regions": regions}, indent=2) + "\n"


def main(names: list[str]) -> None:
    for name in names or OBJECTS:
        shape, use, handoff = OBJECTS[name]()
        mesh = to_trimesh(shape)
        folder = HERE / name
        folder.mkdir(exist_ok=True)
        (folder / "mesh.obj").write_text(obj_text(mesh))
        (folder / "use.json").write_text(spec_text("use", use))
        (folder / "handoff.json").write_text(spec_text("handoff", handoff))
        print(f"{name:15s} {len(mesh.faces):6d} faces, extents {np.round(mesh.extents * 100, 1)} cm, "
              f"watertight {mesh.is_watertight}, volume {mesh.volume * 1e6:.0f} cm^3")


if __name__ == "__main__":
    main(sys.argv[1:])
