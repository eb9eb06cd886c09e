"""Worker processes run one BLAS thread each: two CPU-bound workers on two cores with numpy's
default threads ran the optimizer about 6x slower (see pipeline/threads.py)."""

from __future__ import annotations

import multiprocessing
import sys
import threading
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import pipeline.optimize as optimize_module
import pipeline.sample as sample_module
from pipeline.batch import LocalExecutor
from pipeline.hands import load_hand
from pipeline.objects import PreparedObject, prepare_object
from pipeline.params import PrepareParams
from pipeline.params.optimize import OptimizeParams
from pipeline.sdf import portable_sdf
from pipeline.tasks import ContactPoints, HandGeometry
from pipeline.threads import blas_threads, one_blas_thread
from pipeline.workers import load_payload, payload_file, worker_context

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def bottle(tmp_path_factory) -> PreparedObject:
    out = tmp_path_factory.mktemp("bottle") / "prepare"
    prepare_object(ROOT / "objects" / "bottle" / "mesh.obj", "bottle", out, PrepareParams())
    return PreparedObject.load(out)


def attractive_vertices(obj: PreparedObject) -> SimpleNamespace:
    """A small contact map: 64 mesh vertices, all attractive."""
    points = obj.mesh.vertices[:64]
    return SimpleNamespace(points=points, normals=np.tile([0.0, 0.0, 1.0], (len(points), 1)),
                           labels=np.ones(len(points), dtype=np.int8), intent="use", source="test")


# Both ways the stages start their workers (pipeline.workers.worker_context); fork is
# Linux's alone.
START_METHODS = [m for m in ("fork", "spawn") if m in multiprocessing.get_all_start_methods()]


def threads_in_a_worker(method, initializer, *initargs) -> int:
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context(method), initializer=initializer,
                             initargs=initargs) as pool:
        return pool.submit(blas_threads).result()


@pytest.mark.parametrize("method", START_METHODS)
def test_optimize_workers_run_one_blas_thread(bottle, method):
    hand, params = load_hand("allegro"), OptimizeParams()
    contact_map = attractive_vertices(bottle)
    payload = (HandGeometry.from_hand(hand, params), ContactPoints.select(contact_map, params, 0),
               portable_sdf(bottle.sdf), params,
               optimize_module.PenetrationCertificate(hand, bottle, params.max_penetration_m,
                                                      params.certificate_object_spacing_m))
    with payload_file(payload) as path:
        assert threads_in_a_worker(method, optimize_module._init_worker, path) == 1


@pytest.mark.parametrize("method", START_METHODS)
def test_sample_workers_run_one_blas_thread(method):
    shared = multiprocessing.get_context(method).Array("q", 2, lock=False)
    assert threads_in_a_worker(method, sample_module._init_worker, shared) == 1


def test_workers_are_forked_only_from_a_linux_process_without_other_threads(monkeypatch):
    """A fork copies only the calling thread: a lock that another thread holds (a progress bar
    writing to stderr) would stay locked in the worker, so such a process spawns them."""
    monkeypatch.setattr(sys, "platform", "linux")
    release = threading.Event()
    other = threading.Thread(target=release.wait)
    other.start()
    try:
        assert worker_context().get_start_method() == "spawn"
    finally:
        release.set()
        other.join()
    monkeypatch.setattr(threading, "active_count", lambda: 1)  # pytest's own threads aside
    monkeypatch.setattr(sys, "version_info", (3, 11, 7))
    assert worker_context().get_start_method() == "fork"
    monkeypatch.setattr(sys, "version_info", (3, 12, 0))  # warns on a fork beside BLAS threads
    assert worker_context().get_start_method() == "spawn"
    monkeypatch.setattr(sys, "version_info", (3, 11, 7))
    monkeypatch.setattr(sys, "platform", "darwin")
    assert worker_context().get_start_method() == "spawn"


def test_worker_payload_file_loads_back_and_is_removed_even_after_an_error():
    payload = {"grid": np.arange(200_000, dtype=float), "name": "bottle"}  # above a pipe's 64 KiB
    with pytest.raises(RuntimeError, match="stage failed"):
        with payload_file(payload) as path:
            loaded = load_payload(path)
            raise RuntimeError("stage failed")
    assert loaded["name"] == "bottle" and np.array_equal(loaded["grid"], payload["grid"])
    assert not Path(path).exists()


def test_batch_job_processes_run_one_blas_thread():
    executor = LocalExecutor(1)
    try:
        assert executor.pool.submit(blas_threads).result() == 1
    finally:
        executor.close()


def test_the_sampling_process_beside_its_workers_runs_one_thread_and_gets_its_own_back():
    before = blas_threads()
    with one_blas_thread():
        assert blas_threads() == 1
    assert blas_threads() == before


def test_optimizing_in_this_process_runs_one_blas_thread_and_gives_the_threads_back(bottle, monkeypatch):
    before = blas_threads()
    if before == 1:
        pytest.skip("numpy runs one BLAS thread on this machine already: nothing to limit")
    hand, params = load_hand("allegro"), OptimizeParams()
    contact_map = attractive_vertices(bottle)
    seen = []

    class Recording(optimize_module.GraspOptimizer):
        def optimize_all(self, qpos):
            seen.append(blas_threads())
            return super().optimize_all(qpos)

    monkeypatch.setattr(optimize_module, "GraspOptimizer", Recording)
    qpos = hand.qpos(np.array([[0.0, 0.0, 0.25], [0.02, 0.0, 0.25]]), np.array([1.0, 0.0, 0.0, 0.0]),
                     np.zeros(len(hand.joint_names)))
    results = optimize_module.optimize_qpos(HandGeometry.from_hand(hand, params),
                                            ContactPoints.select(contact_map, params, 0), bottle.sdf, qpos,
                                            params, workers=1)
    assert len(results) == 2 and seen and set(seen) == {1}
    assert blas_threads() == before
