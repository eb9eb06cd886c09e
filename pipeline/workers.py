"""What spawned worker processes start from: their initializer's data, passed as a file.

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
import os
import pickle
import tempfile
from collections.abc import Iterator
from typing import Any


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
