"""Headless EGL rendering: images that show the object, the hand and the contacts.

Rendering runs the way the report runs it, in a child process (``python -m
pipeline.render``), because MUJOCO_GL must be set before MuJoCo is imported and this
pytest process may already have imported MuJoCo for other tests.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import InputError, UnknownNameError
from pipeline.params import PrepareParams, ReportParams
from pipeline.png import decode_png, encode_png
from pipeline.report import render_in_child
from shared_data import CONTACTDB_MESHES

REPO = Path(__file__).resolve().parent.parent
MESH = CONTACTDB_MESHES / "cylinder_medium.stl"
SIZE = ReportParams(image_width=240, image_height=180)


def orange(image: np.ndarray) -> np.ndarray:
    """Pixels of the object colour (shaded orange)."""
    r, g, b = (image[..., i].astype(int) for i in range(3))
    return (r > 110) & (r - b > 70) & (g > b) & (r > g)


def blue(image: np.ndarray) -> np.ndarray:
    """Pixels of the hand colour (shaded blue)."""
    r, g, b = (image[..., i].astype(int) for i in range(3))
    return (b > 90) & (b - r > 50)


def magenta(image: np.ndarray) -> np.ndarray:
    """Pixels of the achieved-contact markers."""
    r, g, b = (image[..., i].astype(int) for i in range(3))
    return (r > 120) & (b > 100) & (g < 80)


@pytest.fixture(scope="module")
def prepared(tmp_path_factory) -> Path:
    if not MESH.exists():
        pytest.skip(f"ContactDB mesh {MESH} is absent")
    from pipeline.objects import prepare_object

    out = tmp_path_factory.mktemp("runs") / "cylinder" / "prepare"
    prepare_object(MESH, "cylinder", out, PrepareParams())
    return out


@pytest.fixture(scope="module")
def allegro():
    from pipeline.hands import load_hand

    return load_hand("allegro")


def wrap_grasp(hand, distance_m: float) -> dict:
    """The palm facing the object origin from ``distance_m`` away, fingers 60 % closed."""
    approach = np.asarray(hand.approach_axis, dtype=float)
    dofs = 0.6 * hand.closed_dofs() + 0.4 * hand.open_dofs()
    return {"palm_pos": (-approach * distance_m).tolist(), "palm_quat": [1.0, 0.0, 0.0, 0.0],
            "joints": hand.joints_from_dofs(dofs).tolist()}


def render(tmp_path: Path, jobs: list[dict]) -> tuple[dict, list[dict[str, np.ndarray]]]:
    for i, job in enumerate(jobs):
        views = job.pop("views", ["front"])
        job["outputs"] = {v: str(tmp_path / f"job{i}_{v}.png") for v in views}
    result = render_in_child(jobs, SIZE)
    images = [{v: decode_png(Path(p).read_bytes()) for v, p in job["outputs"].items()} for job in jobs]
    return result, images


def test_png_round_trip_every_channel_count():
    rng = np.random.default_rng(0)
    for shape in [(7, 9), (7, 9, 3), (7, 9, 4)]:
        image = rng.integers(0, 256, shape, dtype=np.uint8)
        back = decode_png(encode_png(image))
        np.testing.assert_array_equal(back.reshape(shape), image)
    with pytest.raises(InputError, match="uint8"):
        encode_png(np.zeros((4, 4, 3)))
    with pytest.raises(InputError, match="not a PNG"):
        decode_png(b"GIF89a...", name="x.gif")


def test_grasp_images_show_hand_object_and_contacts(tmp_path, prepared, allegro):
    near = {"kind": "grasp", "hand": "allegro", "prepare_dir": str(prepared),
            "views": ["front", "side", "top"], **wrap_grasp(allegro, 0.10)}
    far = {"kind": "grasp", "hand": "allegro", "prepare_dir": str(prepared),
           "views": ["front"], **wrap_grasp(allegro, 0.40)}
    result, images = render(tmp_path, [near, far])

    assert result["gl"]["renderer"] and "unknown" not in result["gl"]["renderer"]
    near_contacts = np.array(result["results"][0]["contacts"])
    assert len(near_contacts) >= 3, "a closing hand around the cylinder touches it in several places"
    # Contacts lie on the object: the cylinder is 8 cm across, centred at the origin.
    assert np.all(np.abs(near_contacts) < 0.045)
    assert result["results"][1]["contacts"] == []
    for view, image in images[0].items():
        assert image.shape == (SIZE.image_height, SIZE.image_width, 3)
        assert orange(image).mean() > 0.01, f"object missing in the {view} view"
        assert blue(image).mean() > 0.02, f"hand missing in the {view} view"
    assert max(magenta(img).sum() for img in images[0].values()) > 5, "contact markers not drawn"
    assert magenta(images[1]["front"]).sum() == 0, "a hand 40 cm away has no contacts to mark"
    # The views are different cameras, not copies.
    assert np.abs(images[0]["front"].astype(int) - images[0]["top"].astype(int)).mean() > 5


def test_hand_open_and_closed_differ(tmp_path, allegro):
    jobs = [{"kind": "hand", "hand": "allegro", "pose": pose, "views": ["palm"]} for pose in ("open", "closed")]
    _, images = render(tmp_path, jobs)
    opened, closed = images[0]["palm"], images[1]["palm"]
    for image in (opened, closed):
        assert blue(image).mean() > 0.03
        assert orange(image).sum() == 0, "no object in a hand-only image"
    # Closing curls the fingers in: the silhouette changes substantially.
    assert (blue(opened) != blue(closed)).mean() > 0.02


def test_bad_job_is_a_clear_error(tmp_path, prepared):
    from pipeline.errors import StageError

    job = {"kind": "grasp", "hand": "no_such_hand", "prepare_dir": str(prepared), "palm_pos": [0, 0, 0],
           "palm_quat": [1, 0, 0, 0], "joints": [], "outputs": {"front": str(tmp_path / "x.png")}}
    with pytest.raises(StageError, match="no_such_hand"):
        render_in_child([job], SIZE)
    assert not (tmp_path / "x.png").exists()


def _python(code: str, env_gl: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": env_gl, "PYTHONPATH": str(REPO)}
    env.pop("PYOPENGL_PLATFORM", None)
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                          timeout=120, cwd=REPO)


def test_refuses_a_non_egl_mujoco_and_a_forked_context():
    # MuJoCo imported first with another backend: rendering refuses with the fix.
    done = _python("import mujoco\nimport pipeline.render as r\nr.gl_info()", "osmesa")
    assert done.returncode != 0
    assert "own process" in done.stderr and "MUJOCO_GL" in done.stderr
    # A renderer created in a parent must not be used by a forked child.
    code = (
        "import os, sys\nimport pipeline.render as r\nr.gl_info()\n"
        "import mujoco\nm = mujoco.MjModel.from_xml_string('<mujoco><worldbody/></mujoco>')\n"
        "r._RENDERER.get(m, 8, 8, 10)\npid = os.fork()\n"
        "if pid == 0:\n"
        "    try:\n        r._RENDERER.get(m, 8, 8, 10)\n    except Exception as e:\n"
        "        print('child:', e)\n        os._exit(3)\n    os._exit(0)\n"
        "_, status = os.waitpid(pid, 0)\nprint('status', os.waitstatus_to_exitcode(status))\n")
    done = _python(code, "egl")
    assert "status 3" in done.stdout, done.stdout + done.stderr
    assert "must not cross a fork" in done.stdout


def test_render_module_logs_the_gl_renderer(tmp_path, allegro):
    jobs_path, result_path = tmp_path / "jobs.json", tmp_path / "result.json"
    jobs_path.write_text(json.dumps({"width": 64, "height": 48, "jobs": [
        {"kind": "hand", "hand": "allegro", "pose": "open", "outputs": {"palm": str(tmp_path / "h.png")}}]}))
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    env.pop("MUJOCO_GL", None)  # the module sets it itself
    env.pop("PYOPENGL_PLATFORM", None)
    done = subprocess.run([sys.executable, "-m", "pipeline.render", str(jobs_path), str(result_path)],
                          env=env, capture_output=True, text=True, timeout=120, cwd=REPO)
    assert done.returncode == 0, done.stderr
    assert "rendering with MUJOCO_GL=egl on" in done.stderr
    result = json.loads(result_path.read_text())
    assert result["gl"]["renderer"] in done.stderr
    assert decode_png((tmp_path / "h.png").read_bytes()).shape == (48, 64, 3)


def test_contact_map_colours_follow_labels_and_values():
    from pipeline import render

    colours = render.contact_map_colours(np.array([1.0, 0.0, 0.5, 0.9]), np.array([1, 1, 1, -1]))
    np.testing.assert_allclose(colours[0, :3], render.ATTRACTIVE_RGB, atol=1e-6)
    np.testing.assert_allclose(colours[1, :3], render.MAP_OBJECT_RGBA[:3], atol=1e-6)
    # Stronger attraction: further from grey towards green (the red channel drops).
    assert colours[0, 0] < colours[2, 0] < colours[1, 0]
    np.testing.assert_allclose(colours[3, :3], render.REPULSIVE_RGB, atol=1e-6)
    assert np.all(colours[:, 3] == 1)
    with pytest.raises(UnknownNameError, match="view 'left'.*front"):
        render.get_view("left")


def grey(image: np.ndarray) -> np.ndarray:
    """Pixels of the contact-map object grey (shaded), not the pale backdrop."""
    channels = image[..., :3].astype(int)
    spread = channels.max(axis=-1) - channels.min(axis=-1)
    return (spread < 18) & (channels.mean(axis=-1) > 60) & (channels.mean(axis=-1) < 200)


def green(image: np.ndarray) -> np.ndarray:
    r, g, b = (image[..., i].astype(int) for i in range(3))
    return (g > 100) & (g - r > 50) & (g - b > 50)


def red(image: np.ndarray) -> np.ndarray:
    r, g, b = (image[..., i].astype(int) for i in range(3))
    return (r > 100) & (r - g > 70) & (r - b > 70)


def test_contact_map_shows_attractive_and_repulsive_sides(tmp_path, prepared):
    from pipeline.contact import build_contact_map
    from pipeline.objects import PreparedObject
    from pipeline.params import ContactParams

    # Attractive on the +x half of the cylinder, repulsive elsewhere.
    spec = tmp_path / "half.json"
    spec.write_text(json.dumps({"intent": "use", "regions": [{"shape": "box", "min": [0, -1, -1], "max": [1, 1, 1]}]}))
    build_contact_map(PreparedObject.load(prepared), "use", tmp_path / "map", ContactParams(), seed=0, spec=spec)
    job = {"kind": "contact_map", "prepare_dir": str(prepared), "contact_map": str(tmp_path / "map" / "contact_map.npz"),
           "views": ["front", "top"]}
    _, images = render(tmp_path, [job])
    for view, image in images[0].items():
        object_pixels = grey(image) | green(image) | red(image)
        assert object_pixels.mean() > 0.05, f"object missing in the {view} view"
        # The camera frames the object alone: it sits in the middle of the image.
        rows, cols = np.nonzero(object_pixels)
        assert abs(cols.mean() / image.shape[1] - 0.5) < 0.15 and abs(rows.mean() / image.shape[0] - 0.5) < 0.15
        assert green(image).sum() > 50 and red(image).sum() > 50, f"both labels visible in the {view} view"
        assert blue(image).sum() == 0, "no hand in a contact-map image"
    # Seen from above (azimuth 90: world +x points right in the image) green lies right of red.
    top = images[0]["top"]
    assert np.nonzero(green(top))[1].mean() > np.nonzero(red(top))[1].mean() + 10
