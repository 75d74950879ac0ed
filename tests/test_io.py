"""Atomic writes: content, permissions like a plain write, nothing half-written on failure."""

import os
import stat

import numpy as np
import pytest

from fastunc.io import atomic_save_npz, atomic_write_json, atomic_write_text, read_json, read_torch


def test_atomic_write_has_plain_file_permissions(tmp_path):
    old = os.umask(0o022)
    try:
        p = atomic_write_text(tmp_path / "sub" / "a.txt", "hello")
        plain = tmp_path / "plain.txt"
        plain.write_text("x")
    finally:
        os.umask(old)
    assert p.read_text() == "hello"
    assert stat.S_IMODE(p.stat().st_mode) == stat.S_IMODE(plain.stat().st_mode) == 0o644


def test_failed_write_leaves_no_file_and_no_temp(tmp_path):
    with pytest.raises(TypeError):
        atomic_write_json(tmp_path / "bad.json", {"x": object()})
    assert list(tmp_path.iterdir()) == []
    atomic_save_npz(tmp_path / "a.npz", x=np.arange(3))
    assert [f.name for f in tmp_path.iterdir()] == ["a.npz"]


def test_readers_name_the_file(tmp_path):
    (tmp_path / "bad.json").write_text("{\n oops")
    with pytest.raises(ValueError, match=r"bad.json:2"):
        read_json(tmp_path / "bad.json")
    (tmp_path / "bad.pt").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="bad.pt"):
        read_torch(tmp_path / "bad.pt")
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        read_torch(tmp_path / "missing.pt")


def test_remove_stale_temps_removes_only_interrupted_writes(tmp_path):
    from fastunc.io import atomic_write_text, remove_stale_temps

    atomic_write_text(tmp_path / "checkpoint.pt", "kept")
    stale = tmp_path / ".checkpoint.pt.k3j4h5.tmp"  # what a SIGKILL during atomic_write_bytes leaves
    stale.write_bytes(b"partial")
    (tmp_path / "notes.tmp").write_text("a user's file, not ours")
    (tmp_path / ".hidden").write_text("not a temp")
    assert remove_stale_temps(tmp_path) == [stale]
    assert sorted(p.name for p in tmp_path.iterdir()) == [".hidden", "checkpoint.pt", "notes.tmp"]
    assert remove_stale_temps(tmp_path / "missing") == []
