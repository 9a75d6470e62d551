"""Atomic writes: the target changes only when the write succeeds, and nothing is left behind."""

import pytest

from addon.core.atomic import atomic_path, write_bytes, write_text


def test_a_successful_write_replaces_the_file(tmp_path):
    target = tmp_path / "index.json"
    target.write_text("old")
    write_text(target, "new")
    assert target.read_text() == "new" and [p.name for p in tmp_path.iterdir()] == ["index.json"]


def test_a_failed_write_keeps_the_old_file_and_removes_its_temporary(tmp_path):
    target = tmp_path / "model.npz"
    write_bytes(target, b"old")
    with pytest.raises(RuntimeError, match="disk full"):
        with atomic_path(target) as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("disk full")
    assert target.read_bytes() == b"old" and [p.name for p in tmp_path.iterdir()] == ["model.npz"]


def test_the_temporary_is_beside_the_target_with_the_suffix_asked(tmp_path):
    with atomic_path(tmp_path / "ref.npz", suffix=".npz") as tmp:
        assert tmp.parent == tmp_path and tmp.name.endswith(".npz") and tmp.exists()
        tmp.write_bytes(b"x")
    assert (tmp_path / "ref.npz").read_bytes() == b"x"
