"""Atomic file writes and small serialization helpers shared by every stage.

Anything a stage writes outside its own temporary stage folder goes through these,
so an interrupted process never leaves a half-written file behind.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np


def _new_file_mode() -> int:
    """The mode ``open()`` gives a new file under this process's umask (0o644 under 022)."""
    umask = os.umask(0o022)
    os.umask(umask)
    return 0o666 & ~umask


_NEW_FILE_MODE = _new_file_mode()


@contextmanager
def atomic_path(path: Path | str, suffix: str | None = None) -> Iterator[Path]:
    """Yields a temporary path beside ``path``; renames it onto ``path`` on success.

    The temporary keeps ``path``'s suffix (or ``suffix``) so that libraries that pick a
    format from the extension (numpy, trimesh, PIL) write the right one, and gets the
    mode of a plainly written file: ``mkstemp`` makes it owner-only (0o600), which the
    rename would hand on to every artifact, unreadable to the other users of a shared
    runs folder or to a web server serving the reports.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix or path.suffix, dir=path.parent)
    os.fchmod(fd, _NEW_FILE_MODE)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_text(path: Path | str, text: str) -> None:
    """Writes text atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_bytes(path: Path | str, data: bytes) -> None:
    """Writes bytes atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_json(path: Path | str, obj: Any) -> None:
    """Writes JSON atomically, numpy values converted, keys in insertion order."""
    write_text(path, json.dumps(obj, indent=2, default=_json_default) + "\n")


def write_with(path: Path | str, writer: Callable[[Path], None]) -> None:
    """Calls ``writer(tmp_path)`` and renames the result onto ``path``."""
    with atomic_path(path) as tmp:
        writer(tmp)


def save_npz(path: Path | str, **arrays: np.ndarray) -> None:
    """Saves arrays to an ``.npz`` atomically; object arrays are refused (no pickle)."""
    for key, value in arrays.items():
        if np.asarray(value).dtype == object:
            raise TypeError(f"array '{key}' has dtype object; npz files here are read without pickle")
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez(tmp, **arrays)


def load_npz(path: Path | str) -> dict[str, np.ndarray]:
    """Loads every array of an ``.npz`` (without pickle) into a dict."""
    with np.load(path, allow_pickle=False) as data:
        return {key: data[key] for key in data.files}


def read_json(path: Path | str, what: str, error: type[Exception]) -> Any:
    """Reads a JSON file; a missing or malformed file raises ``error`` naming ``what`` and the path."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise error(f"{what} {path} does not exist") from None
    except json.JSONDecodeError as decode_error:
        raise error(f"{what} {path} is not valid JSON ({decode_error})") from None


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot write {type(value).__name__} as JSON")
