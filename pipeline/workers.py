"""How the stages' worker processes start, and what they start from.

:func:`worker_context` picks the start method: fork where it is safe, spawn elsewhere.

A spawned child reads its initializer's arguments from a pipe only after it has imported the
parent's ``__main__`` module (about 2 s for the CLI: MuJoCo, mink, numba kernels). The parent
writes them in ``Process.start()``, and a payload larger than the pipe buffer (64 KiB; an
object's SDF grid is 1.2-2.0 MB) blocks that write until the child reads it. The parent then
stalls for the child's whole import, and a pool's workers start one after the other: the
sample stage's own chunks began 1.9 s late on the bottle x Allegro, out of 11 s. With the
payload in a file, the arguments are a path, the start returns at once and the workers
import side by side while the parent works.
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing
import os
import pickle
import signal
import sys
import tempfile
import threading
from collections.abc import Iterator
from multiprocessing.context import BaseContext
from typing import Any

from pipeline.threads import use_one_blas_thread

_PR_SET_PDEATHSIG = 1  # prctl option: the signal a process gets when its parent ends (Linux)


def worker_context() -> BaseContext:
    """The start method of the sample and optimize stages' worker processes.

    A forked worker begins as a copy of this process, its imports and loaded compiled
    kernels included: a sampling worker was ready in 0.03 s instead of 1.1 s, and the
    optimize stage's two workers no longer import MuJoCo, mink and numba's cached kernels
    again (2.4 s). Fork copies only the calling thread, so a lock that another thread holds
    at that moment (a progress bar writing to stderr, a pool's feeder) would stay locked in
    the child: fork is used on Linux while this process runs no other Python thread, spawn
    otherwise, and on other systems (macOS's system libraries are not fork-safe). The
    threads left are numpy's and scipy's OpenBLAS pools, which prepare themselves for a fork;
    Python 3.12 and later warn on any fork of a process with threads, so there the workers
    are spawned too. Either way their results are the same.
    """
    if (sys.platform.startswith("linux") and sys.version_info < (3, 12)
            and threading.active_count() == 1):
        return multiprocessing.get_context("fork")
    return multiprocessing.get_context("spawn")


@contextlib.contextmanager
def payload_file(value: Any) -> Iterator[str]:
    """Pickles ``value`` into a private temporary file for worker initializers to load.

    Yields:
        The file's path, valid until the block exits (then the file is removed): keep the
        block open until every worker has run its initializer, e.g. around the pool's life.
    """
    descriptor, path = tempfile.mkstemp(prefix="contactgrasp-worker-", suffix=".pickle")
    try:
        with os.fdopen(descriptor, "wb") as stream:
            pickle.dump(value, stream, protocol=pickle.HIGHEST_PROTOCOL)
        yield path
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)


def load_payload(path: str) -> Any:
    """The value that :func:`payload_file` wrote to ``path`` (in the worker's initializer)."""
    with open(path, "rb") as stream:
        return pickle.load(stream)


def start_worker() -> None:
    """What every worker process of the pipeline runs first (its pool's initializer, or the
    first call of one): SIGTERM's default action, one BLAS thread
    (:func:`pipeline.threads.use_one_blas_thread`), and an end together with its parent
    (:func:`end_with_parent`)."""
    # A forked worker inherits the CLI's SIGTERM handler (pipeline.cli), which would turn
    # the signal into an exception in whatever task the worker runs, and the pool would
    # carry on: a worker ends on SIGTERM.
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    end_with_parent()
    use_one_blas_thread()


def end_with_parent(parent_pid: int | None = None) -> None:
    """Has the kernel send this process SIGTERM when its parent process ends (Linux).

    A pool's workers otherwise outlive a parent that is killed (SIGTERM from ``kill`` or a
    scheduler, SIGKILL from the OOM killer): they are adopted by init and run their queued
    tasks to the end, a batch's workers writing whole stages into the run directory after
    the batch was stopped. A worker's own workers (a batch task's optimize pool) and its
    CoACD process do the same, so the whole tree ends. The request holds for the thread
    that started this process: the main thread of every pool here, and for a
    ``subprocess`` child the thread that waits for it. A no-op on other systems, and in
    the main process unless ``parent_pid`` is given.

    Args:
        parent_pid: the process that started this one, for a child that ``subprocess``
            started (CoACD's); None: multiprocessing's parent (none in the main process).
    """
    if parent_pid is None:
        parent = multiprocessing.parent_process()
        if parent is None:
            return
        parent_pid = parent.pid
    if not sys.platform.startswith("linux"):
        return
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0) != 0:
        return  # not granted (e.g. a seccomp sandbox): the worker behaves as before
    if os.getppid() != parent_pid:
        os._exit(1)  # the parent ended before the request: no signal will come
