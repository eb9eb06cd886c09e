"""The report opened in headless Chromium: every image and link resolves, nothing is fetched
from the network, the page is not blank; the CSV holds the page's numbers; a missing shake
stage reads "not run"; unchanged images are reused.

The run directory is built by the real stages on the bundled bottle with its bundled
contact spec (few seeds, a short optimization), once per module.
"""

from __future__ import annotations

import base64
import contextlib
import csv
import dataclasses
import json
import shutil
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path
from urllib.parse import unquote, urlparse

import numpy as np
import pytest

from pipeline.grasps import GraspSet
from pipeline.params import Params, ReportParams
from pipeline.png import decode_png

OBJECT = "bottle"
HANDS = ["allegro", "barrett"]
INTENTS = ["use"]
PARAMS = ReportParams(image_width=240, image_height=180, top_k=3)
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
try:  # the DevTools protocol client; in the venv as a dependency of mujoco-studio
    import websockets.sync.client  # noqa: F401
    HAVE_WEBSOCKETS = True
except ImportError:
    HAVE_WEBSOCKETS = False
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run"]


# --------------------------------------------------------------------------- the run


MAX_GRASPS = 24
"""The first grasps of D that are optimized (row i keeps grasp_id i, as rank expects)."""


def small_params() -> Params:
    """Pipeline parameters small enough for a test: a few seeds, short solves, top 3."""
    params = Params()
    return dataclasses.replace(
        params,
        sample=dataclasses.replace(params.sample, n_approach_points=6, n_steps=40, min_grasps=MAX_GRASPS,
                                   max_approach_points=6),
        optimize=dataclasses.replace(params.optimize, max_iterations=10),
        rank=dataclasses.replace(params.rank, top_k=3))


@pytest.fixture(scope="module")
def runs_dir(tmp_path_factory) -> Path:
    """runs/<object>/ from the real stage functions: prepare, contact, sample, optimize, rank, shake."""
    from pipeline import contact
    from pipeline.hands import load_hand
    from pipeline.objects import PreparedObject, bundled_mesh, bundled_spec, prepare_object
    from pipeline.optimize import optimize_grasps
    from pipeline.rank import rank_grasps
    from pipeline.sample import sample_grasps
    from pipeline.shake import shake_grasps

    params = small_params()
    runs = tmp_path_factory.mktemp("runs")
    obj_dir = runs / OBJECT
    prepare_object(bundled_mesh(OBJECT), OBJECT, obj_dir / "prepare", params.prepare)
    obj = PreparedObject.load(obj_dir / "prepare")
    maps = {}
    for intent in INTENTS:
        out = obj_dir / "contact" / intent
        spec = bundled_spec(OBJECT, intent)
        contact.build_contact_map(obj, intent, out, params.contact, seed=0, spec=spec)
        maps[intent] = contact.ContactMap.load(out / "contact_map.npz")
    for hand_name in HANDS:
        hand = load_hand(hand_name)
        sample_dir = obj_dir / hand_name / "sample"
        sample_grasps(obj, hand, sample_dir, params.sample, seed=0)
        sampled = GraspSet.load(sample_dir / "grasps.npz")
        sampled = sampled.subset(np.arange(min(MAX_GRASPS, len(sampled))))
        for intent in INTENTS:
            base = obj_dir / hand_name / intent
            optimize_grasps(obj, maps[intent], sampled, hand, base / "optimize", params.optimize, seed=0, workers=1)
            rank_grasps(GraspSet.load(base / "optimize" / "grasps.npz"), base / "rank", params.rank)
            top = GraspSet.load(base / "rank" / "grasps.npz").subset(np.arange(params.rank.top_k))
            shake_grasps(obj, hand, top, base / "shake", params.shake)
    return runs


@pytest.fixture(scope="module")
def reports(runs_dir, tmp_path_factory) -> Path:
    from pipeline.report import build_index, build_object_report

    reports_dir = tmp_path_factory.mktemp("reports")
    build_object_report(runs_dir, OBJECT, reports_dir / OBJECT, HANDS + ["human20"], INTENTS + ["<b>odd&</b>"],
                        PARAMS)
    build_index(runs_dir, reports_dir)
    return reports_dir


# --------------------------------------------------------------------------- Chromium


class Chromium:
    """Headless Chromium driven over the DevTools protocol (websockets, no extra package)."""

    def __init__(self):
        self.profile = Path(tempfile.mkdtemp(prefix="contactgrasp-chromium-"))
        self.process = subprocess.Popen(
            [CHROMIUM, *CHROMIUM_FLAGS, f"--user-data-dir={self.profile}", "--remote-debugging-port=0",
             "--window-size=1400,1000", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        port_file = self.profile / "DevToolsActivePort"
        deadline = time.monotonic() + 60
        while not port_file.exists() or not port_file.read_text().strip():
            if time.monotonic() > deadline or self.process.poll() is not None:
                self.close()
                raise RuntimeError("chromium did not open its DevTools port")
            time.sleep(0.1)
        port = int(port_file.read_text().split()[0])
        targets = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10).read())
        page = next(t for t in targets if t["type"] == "page")
        from websockets.sync.client import connect

        self.stack = contextlib.ExitStack()
        self.socket = self.stack.enter_context(connect(page["webSocketDebuggerUrl"], max_size=None, open_timeout=30))
        self.next_id = 0
        self.events: list[dict] = []
        self.call("Page.enable")
        self.call("Network.enable")

    def call(self, method: str, **params) -> dict:
        self.next_id += 1
        self.socket.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:
            message = json.loads(self.socket.recv(timeout=60))
            if message.get("id") == self.next_id:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error']}")
                return message["result"]
            self.events.append(message)

    def open(self, path: Path) -> list[str]:
        """Loads a file and waits for its load event; returns every URL the page requested."""
        self.events.clear()
        self.call("Page.navigate", url=path.resolve().as_uri())
        deadline = time.monotonic() + 60
        while not any(e.get("method") == "Page.loadEventFired" for e in self.events):
            if time.monotonic() > deadline:
                raise RuntimeError(f"{path} did not finish loading")
            self.events.append(json.loads(self.socket.recv(timeout=60)))
        return [e["params"]["request"]["url"] for e in self.events if e.get("method") == "Network.requestWillBeSent"]

    def evaluate(self, expression: str):
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        return result["result"]["value"]

    def screenshot(self) -> np.ndarray:
        data = self.call("Page.captureScreenshot", format="png")["data"]
        return decode_png(base64.b64decode(data), name="chromium screenshot")

    def close(self) -> None:
        if hasattr(self, "stack"):
            self.stack.close()
        self.process.terminate()
        try:
            self.process.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.process.kill()
        shutil.rmtree(self.profile, ignore_errors=True)


PAGE_FACTS = """JSON.stringify({
  images: Array.from(document.images).map(i => ({src: i.src, ok: i.complete && i.naturalWidth > 0})),
  links: Array.from(document.querySelectorAll('a[href]')).map(a => a.href),
  ids: Array.from(document.querySelectorAll('[id]')).map(e => e.id),
  svgs: document.querySelectorAll('svg circle').length,
  scripts: document.scripts.length,
  text: document.body.innerText})"""


def check_page(browser: Chromium, page: Path, root: Path) -> dict:
    """Opens ``page``; asserts every image decoded, every link resolves inside ``root``."""
    requested = browser.open(page)
    facts = json.loads(browser.evaluate(PAGE_FACTS))
    outside = [u for u in requested if not u.startswith(("file://", "data:", "about:"))]
    assert not outside, f"{page} fetched from the network: {outside}"
    broken = [i["src"] for i in facts["images"] if not i["ok"]]
    assert not broken, f"{page}: images that did not load: {broken}"
    for href in facts["links"]:
        url = urlparse(href)
        assert url.scheme == "file", f"{page}: link {href} leaves the report"
        target = Path(unquote(url.path))
        assert target.exists(), f"{page}: link {href} points to a missing file"
        assert root.resolve() in target.resolve().parents, f"{page}: link {href} leaves {root}"
        if url.fragment and target.resolve() == page.resolve():
            assert url.fragment in facts["ids"], f"{page}: anchor #{url.fragment} has no target"
    assert facts["scripts"] == 0, "the report is static: no scripts"
    return facts


# --------------------------------------------------------------------------- tests


@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (Debian package `chromium`)")
@pytest.mark.skipif(not HAVE_WEBSOCKETS, reason="the websockets package (DevTools client) is not installed")
def test_report_opens_in_chromium_with_every_image_and_link(reports, runs_dir):
    browser = Chromium()
    try:
        index = check_page(browser, reports / "index.html", reports)
        shot = browser.screenshot()
        object_page = reports / OBJECT / "index.html"
        facts = check_page(browser, object_page, reports)
        object_shot = browser.screenshot()
    finally:
        browser.close()
    assert any(OBJECT in link for link in index["links"])
    assert len(index["images"]) == len(HANDS) * len(INTENTS), "one top-1 thumbnail per hand x intent"
    # Per hand: open + closed; per hand x intent: top-k x views + the contact-energy top-1;
    # per intent: the contact map views.
    views = len(PARAMS.views)
    with_maps = sum((runs_dir / OBJECT / "contact" / i / "contact_map.npz").is_file() for i in INTENTS)
    expected = (len(HANDS) * 2 + len(HANDS) * len(INTENTS) * (PARAMS.top_k + 1) * views + with_maps * views)
    assert len({i["src"] for i in facts["images"]}) == expected
    assert facts["svgs"] > 0, "the rank plot has its points"
    assert "not run" in facts["text"], "the human20 hand and the odd intent have not run"
    for image in (shot, object_shot):
        pixels = image[..., :3].reshape(-1, 3).astype(int)
        assert pixels.std(axis=0).max() > 20, "screenshot is blank"
        assert len(np.unique(pixels[::7], axis=0)) > 100, "screenshot has too few colours to be a page"


@pytest.mark.slow
def test_csv_holds_the_numbers_of_the_stages(reports, runs_dir):
    rows = list(csv.DictReader(open(reports / OBJECT / "grasps.csv")))
    for hand in HANDS:
        for intent in INTENTS:
            ranked = GraspSet.load(runs_dir / OBJECT / hand / intent / "rank" / "grasps.npz")
            mine = [r for r in rows if r["hand"] == hand and r["intent"] == intent]
            assert len(mine) == len(ranked), "one row per grasp of D"
            residual = np.array([float(r["residual"]) for r in mine])
            np.testing.assert_allclose(residual, ranked.scores["residual"], rtol=1e-6, atol=1e-12)
            ce_rank = np.array([float(r["contact_energy_rank"]) for r in mine])
            np.testing.assert_array_equal(ce_rank, ranked.scores["contact_energy_rank"])
            summary = list(csv.DictReader(open(runs_dir / OBJECT / hand / intent / "shake" / "summary.csv")))
            for row, shaken in zip(mine, summary):
                assert row["tests_passed"] == shaken["tests_passed"]
                assert row["worst_translation_mm"] == shaken["worst_translation_mm"]
            shown = [r for r in mine if r["shown_top_k"] == "1"]
            assert len(shown) == PARAMS.top_k and all(r["achieved_contacts"] != "" for r in shown)
            assert all(r["tests_passed"] == "" for r in mine[PARAMS.top_k:]), "unshaken grasps have no shake numbers"
    page = (reports / OBJECT / "index.html").read_text()
    assert "&lt;b&gt;odd&amp;&lt;/b&gt;" in page and "<b>odd&" not in page, "names are escaped"


@pytest.mark.slow
def test_missing_shake_reads_not_run_and_images_are_reused(reports, runs_dir, tmp_path):
    from pipeline.report import build_object_report

    runs = tmp_path / "runs"
    shutil.copytree(runs_dir, runs)
    shutil.rmtree(runs / OBJECT / "barrett" / "use" / "shake")
    out = tmp_path / "reports" / OBJECT
    build_object_report(runs, OBJECT, out, HANDS, INTENTS, PARAMS, previous=reports / OBJECT)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["images"]["rendered"] == 0 and summary["images"]["reused"] > 0
    for png in (reports / OBJECT / "images").rglob("*.png"):
        assert (out / png.relative_to(reports / OBJECT)).read_bytes() == png.read_bytes()
    barrett = [r for r in summary["rows"] if r["hand"] == "barrett"][0]
    assert barrett["shake_run"] is False and barrett["top1_tests_passed"] is None
    rows = [r for r in csv.DictReader(open(out / "grasps.csv")) if r["hand"] == "barrett"]
    assert rows and all(r["shake_run"] == "0" and r["tests_passed"] == "" for r in rows)
    html = (out / "index.html").read_text()
    section = html[html.index('id="barrett-use"'):]
    assert "shake not run" in section


def test_index_links_paper_tables_only_when_present(tmp_path):
    from pipeline.report import build_index

    reports_dir = tmp_path / "reports"
    reports_dir.mkdir()
    page = build_index(tmp_path / "runs", reports_dir).read_text()
    assert "Paper tables: not run" in page and 'href="paper_tables.md"' not in page
    (reports_dir / "paper_tables.md").write_text("# tables written by contactgrasp eval\n")
    page = build_index(tmp_path / "runs", reports_dir).read_text()
    assert 'href="paper_tables.md"' in page and "not run" not in page
