"""One BLAS thread per process wherever the pipeline runs CPU-bound processes side by side.

numpy's OpenBLAS starts one thread per core in every process that imports it. With one
CPU-bound process per core (optimize and sample workers, batch jobs, Ray tasks) those
threads fight over the cores and spin while they wait: on 2 cores, cell_phone x allegro
(400 grasps of its D, 2 optimize workers) ran at 5.9 grasps/s with the default threads and
at 34.5 grasps/s with one thread per worker, while one process alone runs as fast with
either (25.7 and 26.2 grasps/s): the optimizer's matrices are small (22 columns). That one
process still burned 1.5 CPU-seconds per second with numpy's two threads (``optimize.md``),
so the stage's in-process path runs one thread too.
"""

from __future__ import annotations

import os
from typing import Any

from threadpoolctl import threadpool_info, threadpool_limits

# Read by OpenBLAS, MKL and OpenMP runtimes when they load.
THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "OMP_NUM_THREADS")


def use_one_blas_thread() -> None:
    """Limits this process's BLAS and OpenMP thread pools to one thread for the rest of its
    life, and those of the processes it starts: the initializer of every worker process the
    pipeline starts. Pools loaded already are limited now; a library loaded later (a batch
    job imports numpy only when its first task runs) reads the environment."""
    os.environ.update({name: "1" for name in THREAD_VARIABLES})
    threadpool_limits(limits=1)


def one_blas_thread() -> Any:
    """A context manager limiting this process's thread pools to one thread while it runs
    beside its own worker processes (restored on exit)."""
    return threadpool_limits(limits=1)


def blas_threads() -> int:
    """The largest thread count of the BLAS and OpenMP pools numpy uses in this process
    (loads numpy if this process has not)."""
    import numpy  # noqa: F401

    return max((pool["num_threads"] for pool in threadpool_info()), default=0)
