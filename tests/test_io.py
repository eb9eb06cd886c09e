"""Atomic writes (pipeline.io): the result replaces the target whole, with a plain file's mode."""

from __future__ import annotations

import os
import stat

import numpy as np
import pytest

from pipeline.io import load_npz, save_npz, write_json, write_text, write_with


def current_umask() -> int:
    umask = os.umask(0o022)
    os.umask(umask)
    return umask


def test_written_files_get_the_mode_a_plain_write_gives(tmp_path):
    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    write_text(tmp_path / "a.txt", "x")
    write_json(tmp_path / "a.json", {"x": 1})
    save_npz(tmp_path / "a.npz", x=np.arange(3))
    expected = stat.S_IMODE(plain.stat().st_mode)
    assert expected == 0o666 & ~current_umask()
    for name in ("a.txt", "a.json", "a.npz"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == expected, name


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "grasps.npz"
    save_npz(target, x=np.arange(3))
    with pytest.raises(TypeError, match="dtype object"):
        save_npz(target, x=np.array([{"a": 1}], dtype=object))

    def failing(path):
        path.write_bytes(b"half")
        raise RuntimeError("interrupted")

    with pytest.raises(RuntimeError):
        write_with(target, failing)
    assert np.array_equal(load_npz(target)["x"], np.arange(3))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["grasps.npz"]
