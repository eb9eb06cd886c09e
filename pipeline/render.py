"""Headless images of grasps, contact maps and hands with MuJoCo's EGL renderer.

Run rendering in its own process. ``MUJOCO_GL`` is read once, when MuJoCo is first
imported, so this module sets it to ``egl`` (when unset) before importing MuJoCo and
refuses to render if MuJoCo was already imported with another backend. An EGL context
must never cross a fork either: the process keeps one renderer, and a forked child that
touches its parent's renderer gets an error. :mod:`pipeline.report` therefore runs
``python -m pipeline.render JOBS.json RESULT.json`` as a child process with a job list
(see :func:`run_jobs`). On a GPU machine EGL uses the NVIDIA driver, on a CPU-only machine
Mesa's software rasterizer (llvmpipe); :func:`gl_info` says which, and it is logged.

Colours: hand blue, object orange, achieved contacts magenta; contact maps green
(attractive, brighter = higher value) and red (repulsive) on a grey object.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import dataclasses  # noqa: E402  (MUJOCO_GL must be set before anything imports mujoco)
import json  # noqa: E402
import logging  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import TYPE_CHECKING, Any  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from pipeline import scene  # noqa: E402
from pipeline.errors import ContactGraspError, InputError, SimulationError, UnknownNameError  # noqa: E402
from pipeline.io import write_json  # noqa: E402
from pipeline.png import write_png  # noqa: E402

if TYPE_CHECKING:
    from pipeline.hands import Hand
    from pipeline.objects import PreparedObject

log = logging.getLogger("contactgrasp.render")

HAND_RGBA = (0.25, 0.45, 0.85, 0.85)  # slightly see-through: contacts under fingers show
OBJECT_RGBA = (0.95, 0.60, 0.20, 1.0)
CONTACT_RGBA = (0.90, 0.10, 0.85, 1.0)
MAP_OBJECT_RGBA = (0.78, 0.78, 0.78, 1.0)
ATTRACTIVE_RGB = np.array([0.10, 0.80, 0.20])
REPULSIVE_RGB = np.array([0.90, 0.10, 0.10])
VISUAL_GROUP = 2
COLLISION_GROUP = 3


@dataclasses.dataclass(frozen=True)
class View:
    """A fixed camera direction in the object frame.

    Attributes:
        name: used in file names (``grasp_000_front.png``).
        azimuth_deg: MuJoCo free-camera azimuth, degrees.
        elevation_deg: MuJoCo free-camera elevation, degrees (negative looks down).
    """

    name: str
    azimuth_deg: float
    elevation_deg: float


VIEWS = {
    "front": View("front", 135.0, -20.0),
    "side": View("side", 45.0, -20.0),
    "top": View("top", 90.0, -70.0),
}
"""The fixed views every grasp and contact map is rendered from."""


def get_view(name: str) -> View:
    """The fixed view called ``name``; UnknownNameError lists the views that exist."""
    if name not in VIEWS:
        raise UnknownNameError("view", name, VIEWS, where="pipeline.render.VIEWS")
    return VIEWS[name]


# --------------------------------------------------------------------------- renderer


class _ProcessRenderer:
    """The one mujoco.Renderer of this process, rebound when the model changes.

    A Renderer's GL resources belong to one model, so switching models closes the old
    renderer first: at most one EGL context is alive per process.
    """

    def __init__(self) -> None:
        self.pid = os.getpid()
        self.renderer: mujoco.Renderer | None = None
        self.model: mujoco.MjModel | None = None
        self.size: tuple[int, int] = (0, 0)
        self.max_geom = 0
        self.gl: dict[str, str] | None = None

    def get(self, model: mujoco.MjModel, width: int, height: int, max_geom: int) -> mujoco.Renderer:
        if os.getpid() != self.pid:
            raise SimulationError(
                "the renderer was created in process %d and used in forked process %d; an EGL "
                "context must not cross a fork: render in a fresh process (python -m pipeline.render)"
                % (self.pid, os.getpid()))
        _check_backend()
        if (self.renderer is None or self.model is not model or self.size != (width, height)
                or self.max_geom < max_geom):
            self.close()
            _fit_offscreen_buffer(model, width, height)
            self.renderer = mujoco.Renderer(model, height=height, width=width, max_geom=max_geom)
            self.model, self.size, self.max_geom = model, (width, height), max_geom
            if self.gl is None:
                self.gl = _query_gl_strings()
                log.info("rendering with MUJOCO_GL=%s on %s (%s)", os.environ.get("MUJOCO_GL"),
                         self.gl["renderer"], self.gl["version"])
        return self.renderer

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
        self.renderer = None
        self.model = None


_RENDERER = _ProcessRenderer()


def _check_backend() -> None:
    """Raises unless MuJoCo picked its EGL context class (decided when mujoco was imported)."""
    from mujoco.rendering.classic import gl_context

    module = getattr(getattr(gl_context, "GLContext", None), "__module__", "")
    if not module.startswith("mujoco.egl"):
        raise SimulationError(
            f"MuJoCo was imported before pipeline.render with another GL backend (context class "
            f"from {module or 'none'}; MUJOCO_GL is now {os.environ.get('MUJOCO_GL', '')!r}); "
            "render in its own process (python -m pipeline.render) or set MUJOCO_GL=egl "
            "before anything imports mujoco")


def _fit_offscreen_buffer(model: mujoco.MjModel, width: int, height: int) -> None:
    # The offscreen framebuffer size is part of the model; grow it to the image size.
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, height)


def _query_gl_strings() -> dict[str, str]:
    """GL_RENDERER/GL_VENDOR/GL_VERSION of the current context (via PyOpenGL)."""
    try:
        from OpenGL import GL

        def text(key: int) -> str:
            value = GL.glGetString(key)
            return value.decode() if isinstance(value, bytes) else str(value)

        return {"renderer": text(GL.GL_RENDERER), "vendor": text(GL.GL_VENDOR),
                "version": text(GL.GL_VERSION)}
    except Exception as error:  # noqa: BLE001  (the strings are informative only)
        return {"renderer": f"unknown ({error})", "vendor": "unknown", "version": "unknown"}


def gl_info() -> dict[str, str]:
    """GL renderer strings of this process's context (renders a 1-pixel scene if needed)."""
    if _RENDERER.gl is None:
        model = mujoco.MjModel.from_xml_string("<mujoco><worldbody/></mujoco>")
        _RENDERER.get(model, 8, 8, 10)
        _RENDERER.close()
    assert _RENDERER.gl is not None
    return dict(_RENDERER.gl)


def close() -> None:
    """Frees this process's renderer (it is recreated on the next render)."""
    _RENDERER.close()


# --------------------------------------------------------------------------- scenes


@dataclasses.dataclass
class Scene:
    """A compiled scene ready for rendering.

    Attributes:
        model, data: MuJoCo model and data.
        hand_geoms: (G,) geom ids of the hand (all groups).
        object_geoms: (H,) geom ids of the object (all groups), empty without object.
        qpos_index: (hand.model.nq,) where the hand's qpos goes in ``data.qpos``.
    """

    model: mujoco.MjModel
    data: mujoco.MjData
    hand_geoms: np.ndarray
    object_geoms: np.ndarray
    qpos_index: np.ndarray

    def set_hand_qpos(self, hand_qpos: np.ndarray) -> None:
        """Poses the hand with a (hand.model.nq,) qpos and runs forward kinematics."""
        self.data.qpos[:] = self.model.qpos0
        self.data.qpos[self.qpos_index] = hand_qpos
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_comPos(self.model, self.data)

    def achieved_contacts(self, threshold_m: float) -> np.ndarray:
        """Object-surface points touched by the hand's collision geoms, (P, 3).

        For each hand collision geom, the nearest point on the object's collision parts
        counts as a contact when it lies within ``threshold_m`` of the geom (or inside it).
        """
        model, data = self.model, self.data
        hand = self.hand_geoms[model.geom_group[self.hand_geoms] == COLLISION_GROUP]
        parts = self.object_geoms[model.geom_group[self.object_geoms] == COLLISION_GROUP]
        fromto = np.zeros(6)
        points = []
        for g in hand:
            best, best_point = threshold_m, None
            for p in parts:
                distance = mujoco.mj_geomDistance(model, data, int(g), int(p), threshold_m, fromto)
                if distance < best:
                    best, best_point = distance, fromto[3:].copy()
            if best_point is not None:
                points.append(best_point)
        return np.array(points).reshape(-1, 3)


def build_scene(hand: "Hand | None", obj: "PreparedObject | None", hand_rgba=HAND_RGBA,
                object_rgba=OBJECT_RGBA) -> Scene:
    """Composes and compiles the hand and/or object scene with report colours and lights."""
    if hand is None and obj is None:
        raise InputError("build_scene needs a hand, an object or both")
    spec = scene.grasp_scene_spec(hand, obj)
    _add_backdrop(spec)
    what = " + ".join(x.name for x in (hand, obj) if x is not None)
    model = scene.compile_spec(spec, what)
    empty = np.zeros(0, dtype=int)
    hand_geoms = scene.subtree_geoms(model, model.body(hand.palm_body).id) if hand else empty
    object_geoms = scene.subtree_geoms(model, scene.object_body_id(model)) if obj else empty
    _paint(model, hand_geoms, hand_rgba)
    _paint(model, object_geoms, object_rgba)
    # Soft, bright headlight plus the backdrop's directional lights read well on a page.
    model.vis.headlight.ambient[:] = 0.35
    model.vis.headlight.diffuse[:] = 0.45
    model.vis.headlight.specular[:] = 0.1
    qpos_index = scene.hand_qpos_index(model, hand) if hand else empty
    return Scene(model, mujoco.MjData(model), hand_geoms, object_geoms, qpos_index)


def _add_backdrop(spec: mujoco.MjSpec) -> None:
    spec.add_texture(name="report_sky", type=mujoco.mjtTexture.mjTEXTURE_SKYBOX,
                     builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT, rgb1=[1.0, 1.0, 1.0],
                     rgb2=[0.86, 0.89, 0.93], width=64, height=64)
    for direction in ([0.3, 0.5, -1.0], [-0.5, -0.3, -0.4]):
        spec.worldbody.add_light(name=f"report_light_{len(spec.lights)}",
                                 type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
                                 dir=direction, pos=[0, 0, 1], diffuse=[0.35] * 3,
                                 specular=[0.05] * 3, castshadow=False)


def _paint(model: mujoco.MjModel, geoms: np.ndarray, rgba) -> None:
    # A material would override the geom colour; drop it so the groups are unmistakable.
    model.geom_matid[geoms] = -1
    model.geom_rgba[geoms] = rgba


# --------------------------------------------------------------------------- cameras


def _visible_bounds(model: mujoco.MjModel, data: mujoco.MjData, geoms: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre (3,) and radius (m) of a sphere around the visual geoms in ``geoms``."""
    geoms = geoms[model.geom_group[geoms] == VISUAL_GROUP] if len(geoms) else geoms
    if len(geoms) == 0:
        return np.zeros(3), 0.1
    centres = data.geom_xpos[geoms]
    radii = model.geom_rbound[geoms]
    low = (centres - radii[:, None]).min(axis=0)
    high = (centres + radii[:, None]).max(axis=0)
    centre = (low + high) / 2
    radius = float(np.max(np.linalg.norm(centres - centre, axis=1) + radii))
    return centre, max(radius, 1e-3)


def _camera(model: mujoco.MjModel, centre: np.ndarray, radius: float, view: View) -> mujoco.MjvCamera:
    camera = mujoco.MjvCamera()
    camera.type = mujoco.mjtCamera.mjCAMERA_FREE
    camera.lookat[:] = centre
    camera.azimuth = view.azimuth_deg
    camera.elevation = view.elevation_deg
    # At this distance the bounding sphere just fits the vertical field of view, so no
    # view clips the subject, whatever its shape.
    half_fov = math.radians(model.vis.global_.fovy) / 2
    camera.distance = radius / math.sin(half_fov)
    return camera


def _view_towards(direction: np.ndarray, name: str) -> View:
    """A view whose camera sits on the ``direction`` side of the subject."""
    d = np.asarray(direction, dtype=float) / np.linalg.norm(direction)
    forward = -d  # MuJoCo's camera looks along (cos el cos az, cos el sin az, sin el)
    return View(name, math.degrees(math.atan2(forward[1], forward[0])),
                math.degrees(math.asin(np.clip(forward[2], -1, 1))))


def _add_spheres(renderer: mujoco.Renderer, points: np.ndarray, radius: float, rgba: np.ndarray) -> None:
    """Adds marker spheres to the renderer's scene; ``rgba`` is (4,) or (P, 4)."""
    user_scene = renderer.scene
    rgba = np.broadcast_to(np.asarray(rgba, dtype=np.float32), (len(points), 4))
    free = user_scene.maxgeom - user_scene.ngeom
    if len(points) > free:
        raise SimulationError(f"{len(points)} markers exceed the scene's free geoms ({free})")
    size = np.array([radius, radius, radius])
    eye = np.eye(3).reshape(-1)
    for point, colour in zip(points, rgba):
        mujoco.mjv_initGeom(user_scene.geoms[user_scene.ngeom], mujoco.mjtGeom.mjGEOM_SPHERE,
                            size, np.asarray(point, dtype=float), eye, colour)
        user_scene.ngeom += 1


def render_views(scene_: Scene, views: list[View], width: int, height: int,
                 subject_geoms: np.ndarray | None = None, markers: list[tuple] = ()) -> list[np.ndarray]:
    """Renders the posed scene from each view.

    Args:
        scene_: a posed :class:`Scene`.
        views: camera directions.
        width, height: image size in pixels.
        subject_geoms: geoms the camera frames (default: hand and object).
        markers: ``(points (P,3), radius_m, rgba (4,) or (P,4))`` marker sphere sets.

    Returns:
        One (height, width, 3) uint8 image per view.
    """
    model, data = scene_.model, scene_.data
    if subject_geoms is None:
        subject_geoms = np.concatenate([scene_.hand_geoms, scene_.object_geoms])
    centre, radius = _visible_bounds(model, data, subject_geoms)
    n_markers = sum(len(m[0]) for m in markers)
    renderer = _RENDERER.get(model, width, height, max_geom=model.ngeom + n_markers + 64)
    option = mujoco.MjvOption()
    option.geomgroup[:] = 0
    option.geomgroup[VISUAL_GROUP] = 1
    option.geomgroup[0] = 1  # geoms in the default group (e.g. meshes without classes)
    images = []
    for view in views:
        renderer.update_scene(data, camera=_camera(model, centre, radius, view), scene_option=option)
        for points, marker_radius, rgba in markers:
            _add_spheres(renderer, points, marker_radius, rgba)
        images.append(renderer.render().copy())
    return images


# --------------------------------------------------------------------------- images


def render_grasp(scene_: Scene, hand_qpos: np.ndarray, views: list[View], width: int, height: int,
                 contact_threshold_m: float = 0.005) -> tuple[list[np.ndarray], np.ndarray]:
    """Images of one grasp with its achieved contacts marked.

    Args:
        scene_: a hand + object :class:`Scene` (from :func:`build_scene`).
        hand_qpos: (hand.model.nq,) the grasp as the hand's qpos (``Hand.qpos``).
        views: camera directions.
        width, height: image size, pixels.
        contact_threshold_m: hand-object distance under which a point counts as touched.

    Returns:
        (images, contacts): one (H, W, 3) uint8 image per view and the (P, 3) contact points.
    """
    scene_.set_hand_qpos(hand_qpos)
    contacts = scene_.achieved_contacts(contact_threshold_m)
    _, radius = _visible_bounds(scene_.model, scene_.data, scene_.object_geoms)
    marker = max(0.05 * radius, 0.003)
    images = render_views(scene_, views, width, height, markers=[(contacts, marker, CONTACT_RGBA)])
    return images, contacts


def contact_map_colours(values: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Per-point colours of a contact map, (N, 4) float32.

    Attractive points blend from the object grey to green with their value; repulsive
    points are red. Alpha is 1 everywhere.
    """
    grey = np.array(MAP_OBJECT_RGBA[:3])
    t = np.clip(np.asarray(values, dtype=float), 0, 1)[:, None]
    rgb = np.where(np.asarray(labels)[:, None] < 0, REPULSIVE_RGB, grey + t * (ATTRACTIVE_RGB - grey))
    return np.concatenate([rgb, np.ones((len(rgb), 1))], axis=1).astype(np.float32)


def render_contact_map(scene_: Scene, points: np.ndarray, values: np.ndarray, labels: np.ndarray,
                       views: list[View], width: int, height: int, min_value: float = 0.05) -> list[np.ndarray]:
    """Images of a contact map on the object (hand hidden).

    Args:
        scene_: an object-only scene painted ``MAP_OBJECT_RGBA``, kinematics done.
        points: (N, 3) surface points, object frame.
        values: (N,) contact values in [0, 1].
        labels: (N,) +1 attractive, -1 repulsive.
        views, width, height: as in :func:`render_views`.
        min_value: attractive points below this value are left grey (not drawn).

    Returns:
        One (H, W, 3) uint8 image per view.
    """
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    values = np.asarray(values, dtype=float).reshape(-1)
    labels = np.asarray(labels).reshape(-1)
    if not (len(points) == len(values) == len(labels)):
        raise InputError(f"contact map arrays disagree: {len(points)} points, {len(values)} values, "
                         f"{len(labels)} labels")
    shown = (labels < 0) | (values >= min_value)
    radius = _marker_radius(points)
    colours = contact_map_colours(values, labels)
    # Spheres centred on the surface show as discs on it: no normal offset needed.
    return render_views(scene_, views, width, height, subject_geoms=scene_.object_geoms,
                        markers=[(points[shown], radius, colours[shown])])


def _marker_radius(points: np.ndarray) -> float:
    """About half the typical spacing of the points, so markers tile the surface."""
    if len(points) < 2:
        return 0.002
    extent = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))
    # N points on a surface of area ~ extent^2 are about extent / sqrt(N) apart.
    return max(0.6 * extent / math.sqrt(len(points)), 5e-4)


def hand_view(hand: "Hand") -> View:
    """A three-quarter view facing the palm (camera on the approach side, raised)."""
    approach = np.asarray(hand.approach_axis, dtype=float)
    approach /= np.linalg.norm(approach)
    side = np.cross(approach, [0.0, 0.0, 1.0])
    if np.linalg.norm(side) < 1e-6:
        side = np.cross(approach, [1.0, 0.0, 0.0])
    side /= np.linalg.norm(side)
    return _view_towards(approach + 0.5 * side + 0.4 * np.cross(side, approach), "palm")


def render_hand(scene_: Scene, hand: "Hand", dofs: np.ndarray, width: int, height: int) -> np.ndarray:
    """The hand alone with its palm at the origin and the given DOFs, (H, W, 3) uint8."""
    joints = hand.joints_from_dofs(np.asarray(dofs, dtype=float))
    qpos = hand.qpos(np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), joints)
    scene_.set_hand_qpos(qpos)
    return render_views(scene_, [hand_view(hand)], width, height)[0]


# --------------------------------------------------------------------------- job runner


def run_jobs(jobs: list[dict[str, Any]], width: int, height: int,
             contact_threshold_m: float = 0.005) -> dict[str, Any]:
    """Renders a list of image jobs in this process and writes every PNG atomically.

    Jobs (JSON-ready dicts), each naming its outputs as ``{view_name: png_path}``:

    - ``{"kind": "grasp", "hand": NAME_OR_CARD, "prepare_dir": DIR, "palm_pos": [3],
      "palm_quat": [4], "joints": [J], "outputs": {...}}``
    - ``{"kind": "contact_map", "prepare_dir": DIR, "contact_map": NPZ, "outputs": {...}}``
    - ``{"kind": "hand", "hand": NAME_OR_CARD, "pose": "open" | "closed", "outputs": {"palm": PNG}}``

    Returns:
        ``{"gl": gl_info(), "results": [{"outputs": ..., "contacts": [[x, y, z], ...]}, ...]}``
        in job order (contacts for grasp jobs only).
    """
    from pipeline.hands import load_hand
    from pipeline.objects import PreparedObject

    hands: dict[str, Any] = {}
    objects: dict[str, Any] = {}
    scenes: dict[tuple, Scene] = {}

    def get_hand(key: str):
        if key not in hands:
            hands[key] = load_hand(key)
        return hands[key]

    def get_scene(kind: str, hand_key: str | None, prepare_dir: str | None) -> Scene:
        key = (kind, hand_key, prepare_dir)
        if key not in scenes:
            if prepare_dir is not None and prepare_dir not in objects:
                objects[prepare_dir] = PreparedObject.load(Path(prepare_dir))
            obj = objects.get(prepare_dir) if prepare_dir else None
            rgba = MAP_OBJECT_RGBA if kind == "contact_map" else OBJECT_RGBA
            scenes.clear()  # one compiled scene (and renderer) at a time keeps memory flat
            scenes[key] = build_scene(get_hand(hand_key) if hand_key else None, obj, object_rgba=rgba)
        return scenes[key]

    # Jobs of one scene run together so each scene compiles (and binds the renderer) once.
    order = sorted(range(len(jobs)), key=lambda i: (jobs[i]["kind"], jobs[i].get("hand") or "",
                                                     jobs[i].get("prepare_dir") or ""))
    results: list[dict[str, Any]] = [{} for _ in jobs]
    for i in order:
        job = jobs[i]
        kind, outputs = job["kind"], job["outputs"]
        views = [get_view(name) for name in outputs] if kind != "hand" else []
        result: dict[str, Any] = {"outputs": outputs}
        if kind == "grasp":
            s = get_scene(kind, job["hand"], job["prepare_dir"])
            hand = get_hand(job["hand"])
            qpos = hand.qpos(np.array(job["palm_pos"]), np.array(job["palm_quat"]), np.array(job["joints"]))
            images, contacts = render_grasp(s, qpos, views, width, height, contact_threshold_m)
            result["contacts"] = contacts.tolist()
        elif kind == "contact_map":
            from pipeline.contact import ContactMap

            s = get_scene(kind, None, job["prepare_dir"])
            cmap = ContactMap.load(Path(job["contact_map"]))
            mujoco.mj_kinematics(s.model, s.data)
            images = render_contact_map(s, cmap.points, cmap.values, cmap.labels, views, width, height)
        elif kind == "hand":
            s = get_scene(kind, job["hand"], None)
            hand = get_hand(job["hand"])
            dofs = hand.open_dofs() if job["pose"] == "open" else hand.closed_dofs()
            images = [render_hand(s, hand, dofs, width, height)]
        else:
            raise InputError(f"render job {i} has unknown kind {kind!r}; use grasp, contact_map or hand")
        for path, image in zip(outputs.values(), images):
            write_png(path, image)
        results[i] = result
    info = gl_info()
    close()
    return {"gl": info, "results": results}


def main(argv: list[str] | None = None) -> int:
    """``python -m pipeline.render JOBS.json RESULT.json``: the child-process entry point.

    JOBS.json holds ``{"width": W, "height": H, "contact_threshold_m": T, "jobs": [...]}``
    (see :func:`run_jobs`); RESULT.json receives run_jobs' result.
    """
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 2:
        print("usage: python -m pipeline.render JOBS.json RESULT.json", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    spec = json.loads(Path(argv[0]).read_text())
    try:
        result = run_jobs(spec["jobs"], int(spec["width"]), int(spec["height"]),
                          float(spec.get("contact_threshold_m", 0.005)))
    except ContactGraspError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    write_json(argv[1], result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
