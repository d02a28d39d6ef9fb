"""The shared crash-safe writers (``nlwfs._io``): a reader sees the old file or the new one,
and nothing is left behind when a write fails."""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path

import numpy as np
import pytest
from nlwfs import _io


def _leftovers(d: Path) -> list[str]:
    return sorted(p.name for p in d.iterdir() if ".tmp-" in p.name)


def test_atomic_write_bytes_replaces_and_creates_parents(tmp_path: Path) -> None:
    target = tmp_path / "a" / "b" / "f.bin"
    _io.atomic_write_bytes(target, b"one")
    assert target.read_bytes() == b"one"
    _io.atomic_write_bytes(target, b"two")
    assert target.read_bytes() == b"two"
    assert _leftovers(target.parent) == []


def test_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path: Path) -> None:
    target = tmp_path / "f.txt"
    target.write_text("old")

    def half_then_fail(tmp: Path) -> None:
        tmp.write_text("partial")
        raise RuntimeError("disk full (simulated)")

    with pytest.raises(RuntimeError, match="disk full"):
        _io.atomic_write_with(target, half_then_fail)
    assert target.read_text() == "old"
    assert _leftovers(tmp_path) == []


def test_suffix_and_mode(tmp_path: Path) -> None:
    target = tmp_path / "x.npz"
    seen: list[str] = []

    def write(tmp: Path) -> None:
        seen.append(tmp.name)
        np.savez(tmp, a=np.arange(3))

    _io.atomic_write_with(target, write, suffix=".npz", mode=0o640)
    assert seen[0].startswith(".x.npz.tmp-") and seen[0].endswith(".npz")
    assert np.load(target)["a"].tolist() == [0, 1, 2]
    assert stat.S_IMODE(os.stat(target).st_mode) == 0o640
    assert _leftovers(tmp_path) == []


def test_temporary_names_are_fresh_and_hidden(tmp_path: Path) -> None:
    names = {_io.temp_path(tmp_path / "f.json").name for _ in range(50)}
    assert len(names) == 50
    assert all(n.startswith(".f.json.tmp-") for n in names)


def test_json_writer_handles_numpy_and_paths(tmp_path: Path) -> None:
    target = tmp_path / "r.json"
    obj = {"a": np.float32(1.5), "b": np.arange(2), "c": Path("/x"), "d": (1, 2), "e": float("nan")}
    _io.atomic_write_json(target, obj)
    back = json.loads(target.read_text())
    assert back["a"] == 1.5 and back["b"] == [0, 1] and back["c"] == "/x" and back["d"] == [1, 2]
    assert back["e"] != back["e"]  # NaN kept
    with pytest.raises(TypeError, match="not JSON serialisable: object"):
        _io.atomic_write_json(tmp_path / "bad.json", {"x": object()})
    assert not (tmp_path / "bad.json").exists()


def test_fsync_helpers(tmp_path: Path) -> None:
    (tmp_path / "d" / "e").mkdir(parents=True)
    (tmp_path / "d" / "e" / "f").write_bytes(b"x")
    _io.fsync_tree(tmp_path / "d")
    _io.fsync_tree(tmp_path / "missing")  # nothing to do
    _io.fsync_dir(tmp_path / "missing")  # best effort: no error
    with pytest.raises(FileNotFoundError):
        _io.fsync_path(tmp_path / "missing")


def test_io_is_at_the_bottom() -> None:
    """``_io`` imports nothing of nlwfs, so every writer (and nlwfs_train) can use it."""
    src = Path(_io.__file__).read_text()
    assert "from ." not in src and "import nlwfs" not in src
